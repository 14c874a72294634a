"""Training losses and SSIM against independent formulas (scikit-image, NumPy, analytic surfaces)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from arthrosplat.splat.config import LossWeights
from arthrosplat.splat.losses import (
    depth_l1,
    depth_to_normals,
    normal_cosine_loss,
    normal_smoothness,
    opacity_regulariser,
    photometric_loss,
)
from arthrosplat.splat.ssim import gaussian_window, ssim, ssim_map


@pytest.mark.parametrize("shape", [(3, 40, 50), (1, 23, 31), (3, 64, 48)])
def test_ssim_matches_scikit_image(shape):
    rng = np.random.default_rng(sum(shape))
    a = rng.random(shape)
    b = np.clip(a + 0.15 * rng.standard_normal(shape), 0, 1)
    expected = structural_similarity(a, b, channel_axis=0, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False, data_range=1.0)
    ours = ssim(torch.tensor(a)[None], torch.tensor(b)[None]).item()
    assert ours == pytest.approx(expected, abs=1e-10)
    _, full = structural_similarity(a, b, channel_axis=0, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, data_range=1.0, full=True)
    valid = ssim_map(torch.tensor(a)[None], torch.tensor(b)[None])[0].numpy()
    np.testing.assert_allclose(valid, full[:, 5:-5, 5:-5], atol=1e-10)


def test_ssim_of_identical_images_is_one_and_gradient_is_exact():
    image = torch.rand(1, 3, 20, 24, dtype=torch.float64)
    assert ssim(image, image).item() == pytest.approx(1.0)
    a = torch.rand(1, 2, 16, 16, dtype=torch.float64, requires_grad=True)
    b = torch.rand(1, 2, 16, 16, dtype=torch.float64)
    mask = (torch.rand(1, 1, 16, 16, dtype=torch.float64) > 0.3).double()
    assert torch.autograd.gradcheck(lambda x: ssim(x, b, mask), (a,))


def test_gaussian_window_is_normalised_11_taps():
    taps = gaussian_window()
    assert taps.shape == (11,)
    assert taps.sum().item() == pytest.approx(1.0)
    expected = np.exp(-0.5 * (np.arange(-5, 6) / 1.5) ** 2)
    np.testing.assert_allclose(taps.numpy(), expected / expected.sum(), rtol=1e-6)


def test_photometric_loss_is_l1_plus_dssim_and_ignores_outside_mask():
    rng = np.random.default_rng(1)
    render = torch.tensor(rng.random((30, 34, 3)))
    target = torch.tensor(rng.random((30, 34, 3)))
    weight = torch.zeros(30, 34, dtype=torch.float64)
    weight[5:25, 6:30] = 1.0
    l1 = np.abs(render.numpy() - target.numpy())[5:25, 6:30].mean()
    assert photometric_loss(render, target, weight, ssim_lambda=0.0).item() == pytest.approx(l1)
    full = photometric_loss(render, target, weight, ssim_lambda=0.2).item()
    inside = weight[..., None]
    d_ssim = 1 - ssim((render * inside).permute(2, 0, 1)[None], (target * inside).permute(2, 0, 1)[None],
                      weight[None, None]).item()
    assert full == pytest.approx(0.8 * l1 + 0.2 * d_ssim)
    changed = render.clone()
    changed[:5] = 0.0  # outside the mask
    unchanged = photometric_loss(render, target, weight).item()
    assert photometric_loss(changed, target, weight).item() == pytest.approx(unchanged)


def test_depth_l1_is_relative_to_the_median_and_skips_invalid():
    rng = np.random.default_rng(2)
    target = rng.uniform(2, 4, (12, 10))
    target[0, :] = 0.0
    target[1, 0] = 0.0  # an odd count of valid pixels: torch and NumPy medians agree
    render = target + rng.normal(0, 0.1, target.shape)
    weight = rng.random(target.shape)
    valid = target > 0
    expected = (np.abs(render - target) / np.median(target[valid]) * weight * valid).sum() / (weight * valid).sum()
    assert depth_l1(torch.tensor(render), torch.tensor(target), torch.tensor(weight)).item() == pytest.approx(expected)


def _K(width: int, height: int, f: float = 50.0) -> torch.Tensor:
    return torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]], dtype=torch.float64)


def _rays(width: int, height: int, K: torch.Tensor) -> torch.Tensor:
    u = torch.arange(width, dtype=torch.float64) + 0.5
    v = torch.arange(height, dtype=torch.float64) + 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], torch.ones_like(uu)], dim=-1)


def test_depth_to_normals_of_a_slanted_plane():
    W, H = 40, 30
    K = _K(W, H)
    normal = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    normal = normal / normal.norm()
    offset = -2.0  # plane n·X = offset, in front of the camera
    rays = _rays(W, H, K)
    depth = offset / (rays @ normal)
    assert (depth > 0).all()
    normals = depth_to_normals(depth, K)
    np.testing.assert_allclose(normals.reshape(-1, 3).numpy(), np.tile(normal.numpy(), (W * H, 1)), atol=1e-9)


def test_depth_to_normals_of_a_sphere_faces_the_camera():
    W, H = 48, 48
    K = _K(W, H, f=40.0)
    centre = torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)
    radius = 4.0
    rays = _rays(W, H, K)
    # Nearest intersection of each ray t·r with the sphere.
    a = (rays * rays).sum(-1)
    b = -2 * (rays @ centre)
    c = centre @ centre - radius ** 2
    t = (-b - torch.sqrt(b * b - 4 * a * c)) / (2 * a)
    points = rays * t[..., None]
    expected = (points - centre) / radius
    normals = depth_to_normals(points[..., 2], K)
    inner = slice(4, -4)
    angle = torch.rad2deg(torch.arccos((normals * expected).sum(-1).clamp(-1, 1)))[inner, inner]
    assert float(angle.max()) < 1.0
    assert (normals[..., 2] < 0).all()


def test_normal_losses_against_numpy():
    rng = np.random.default_rng(3)
    n1 = rng.normal(size=(9, 11, 3))
    n1 /= np.linalg.norm(n1, axis=-1, keepdims=True)
    n2 = rng.normal(size=(9, 11, 3))
    n2 /= np.linalg.norm(n2, axis=-1, keepdims=True)
    w = rng.random((9, 11))
    expected = ((1 - (n1 * n2).sum(-1)) * w).sum() / w.sum()
    assert normal_cosine_loss(torch.tensor(n1), torch.tensor(n2), torch.tensor(w)).item() == pytest.approx(expected)
    du = np.abs(np.diff(n1, axis=1)).sum(-1)
    dv = np.abs(np.diff(n1, axis=0)).sum(-1)
    wu = np.minimum(w[:, 1:], w[:, :-1])
    wv = np.minimum(w[1:], w[:-1])
    expected_smooth = 0.5 * ((du * wu).sum() / wu.sum() + (dv * wv).sum() / wv.sum())
    assert normal_smoothness(torch.tensor(n1), torch.tensor(w)).item() == pytest.approx(expected_smooth)
    constant = torch.tensor(np.tile([0.0, 0.0, -1.0], (9, 11, 1)))
    assert normal_smoothness(constant, torch.tensor(w)).item() == 0.0


def test_opacity_regulariser_formula():
    o = np.linspace(0, 1, 21)
    expected = np.exp(-((o - 0.5) ** 2) / 0.05).mean()
    assert opacity_regulariser(torch.tensor(o)).item() == pytest.approx(expected)
    assert opacity_regulariser(torch.tensor([0.5])).item() == pytest.approx(1.0)


def test_loss_weight_schedules_are_the_authors_but_a_stronger_depth_term_and_no_opacity_term():
    weights = LossWeights()
    for p in (0.0, 0.25, 0.5, 1.0):
        at = weights.at(p)
        assert at["depth"] == pytest.approx(0.2 - 0.1 * p)
        assert at["normal"] == pytest.approx(0.04 - 0.03 * p)
        assert at["consistency"] == pytest.approx(0.01 + 0.1 * min(2 * p, 1))
        assert at["smoothness"] == 0.005 and at["opacity"] == 0.0    # measured off (docs/training.md)
    off = LossWeights(consistency_start=0.0, consistency_ramp=0.0)
    assert off.at(0.7)["consistency"] == 0.0
