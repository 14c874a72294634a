"""``PD`` render modes: the ray–plane depth of surfels, against independent geometry."""

from __future__ import annotations

import math

import pytest
import torch

from arthrosplat.splat import rasterization

W, H = 40, 32
K = torch.tensor([[40.0, 0.0, W / 2], [0.0, 40.0, H / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def tilted_plane_surfels(tilt_deg: float, n_side: int = 7, spacing: float = 0.25, sigma: float = 0.25,
                         depth: float = 4.0, opacity: float = 0.6):
    """Overlapping flat Gaussians covering the plane z = depth + tan(tilt)·x (camera = world)."""
    t = math.radians(tilt_deg)
    # Plane normal (facing the camera) and the quaternion turning +z into it (rotation about y).
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    angle = math.pi - t  # +z rotated by π − t about y points back at the camera, tilted by t
    quat = torch.tensor([math.cos(angle / 2), *(axis * math.sin(angle / 2)).tolist()], dtype=torch.float64)
    ticks = (torch.arange(n_side, dtype=torch.float64) - (n_side - 1) / 2) * spacing
    a, b = torch.meshgrid(ticks, ticks, indexing="ij")
    # In-plane directions: e1 along the tilted x, e2 = y.
    e1 = torch.tensor([math.cos(t), 0.0, math.sin(t)], dtype=torch.float64)
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    means = torch.tensor([0.0, 0.0, depth], dtype=torch.float64) + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
    n = len(means)
    return dict(
        means=means, quats=quat.expand(n, 4).clone(),
        scales=torch.tensor([sigma, sigma, 1e-5], dtype=torch.float64).expand(n, 3).clone(),
        opacities=torch.full((n,), opacity, dtype=torch.float64),
        colors=torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64),
        viewmats=torch.eye(4, dtype=torch.float64)[None], Ks=K[None],
    ), (depth, math.tan(t))


def plane_z(depth: float, slope: float) -> torch.Tensor:
    """Exact z of the plane z = depth + slope·x along every pixel ray (x = z·rx)."""
    u = torch.arange(W, dtype=torch.float64) + 0.5
    rx = ((u - K[0, 2]) / K[0, 0])[None, :].expand(H, W)
    return depth / (1.0 - slope * rx)


@pytest.mark.parametrize("tilt", [0.0, 40.0, 60.0])
def test_plane_depth_is_exact_on_a_shared_plane_where_expected_depth_is_biased(tilt):
    scene, (depth, slope) = tilted_plane_surfels(tilt)
    truth = plane_z(depth, slope)
    pd, alpha, _ = rasterization(**scene, width=W, height=H, render_mode="PD", backend="cpu")
    ed, _, _ = rasterization(**scene, width=W, height=H, render_mode="ED", backend="cpu")
    covered = alpha[0, ..., 0] > 0.9
    assert covered.sum() > 100
    pd_err = (pd[0, ..., 0] - truth)[covered].abs().max()
    assert pd_err < 2e-4 * depth        # float32 compositing
    if tilt >= 40:
        # The nearer of overlapping discs dominate the blend: expected depth lies in front.
        ed_bias = ((ed[0, ..., 0] - truth) / truth)[covered].median()
        assert ed_bias < -0.01


def test_plane_depth_channel_layout_and_colours_match_the_other_modes():
    scene, _ = tilted_plane_surfels(30.0)
    bg = torch.tensor([[0.2, 0.3, 0.4]], dtype=torch.float64)
    with_pd, alpha_pd, meta = rasterization(**scene, width=W, height=H, render_mode="RGB+PD+N", backgrounds=bg)
    with_ed, alpha_ed, _ = rasterization(**scene, width=W, height=H, render_mode="RGB+ED+N", backgrounds=bg)
    assert with_pd.shape == with_ed.shape == (1, H, W, 7)
    assert meta["render_mode"] == "RGB+PD+N"
    torch.testing.assert_close(with_pd[..., :3], with_ed[..., :3], atol=1e-6, rtol=0)
    torch.testing.assert_close(with_pd[..., 4:], with_ed[..., 4:], atol=1e-6, rtol=0)
    torch.testing.assert_close(alpha_pd, alpha_ed)
    rgb_pd, _, _ = rasterization(**scene, width=W, height=H, render_mode="RGB+PD")
    assert rgb_pd.shape == (1, H, W, 4)
    torch.testing.assert_close(rgb_pd[..., 3], with_pd[..., 3])


def test_edge_on_pixels_fall_back_to_expected_depth():
    scene, _ = tilted_plane_surfels(0.0)
    # Discs in the plane x = 0, which holds the camera centre: every ray meets it edge-on.
    grid = scene["means"]
    scene["means"] = torch.stack([torch.zeros(len(grid), dtype=torch.float64), grid[:, 1], 4.0 + grid[:, 0]], dim=1)
    half = math.pi / 4
    quat = torch.tensor([math.cos(half), 0.0, math.sin(half), 0.0], dtype=torch.float64)
    scene["quats"] = quat.expand_as(scene["quats"]).clone()
    scene["scales"] = torch.tensor([0.25, 0.25, 0.02], dtype=torch.float64).expand_as(scene["scales"]).clone()
    pd, alpha, _ = rasterization(**scene, width=W, height=H, render_mode="PD")
    ed, _, _ = rasterization(**scene, width=W, height=H, render_mode="ED")
    hit = alpha[0, ..., 0] > 0.05
    assert hit.sum() > 10
    torch.testing.assert_close(pd[0][hit], ed[0][hit])
    assert torch.isfinite(pd).all()
    torch.testing.assert_close(pd[0][~hit & (alpha[0, ..., 0] == 0)], ed[0][~hit & (alpha[0, ..., 0] == 0)])


def test_plane_depth_gradients_match_finite_differences():
    scene, _ = tilted_plane_surfels(35.0, n_side=3, spacing=0.4, sigma=0.3)
    scene["scales"] = scene["scales"].clone()
    scene["scales"][:, 2] = 0.01
    gen = torch.Generator().manual_seed(1)
    scene["means"] = scene["means"] + 0.05 * torch.randn(scene["means"].shape, generator=gen, dtype=torch.float64)
    scene["quats"] = scene["quats"] + 0.05 * torch.randn(scene["quats"].shape, generator=gen, dtype=torch.float64)
    weights = torch.rand(1, H, W, generator=gen, dtype=torch.float64)

    def loss(means, quats):
        out, _, _ = rasterization(means, quats, scene["scales"], scene["opacities"], scene["colors"],
                                  scene["viewmats"], scene["Ks"], W, H, render_mode="PD", backend="cpu")
        return (out[..., 0] * weights).sum()

    means = scene["means"].clone().requires_grad_(True)
    quats = scene["quats"].clone().requires_grad_(True)
    loss(means, quats).backward()
    for name, tensor, grad in (("means", scene["means"], means.grad), ("quats", scene["quats"], quats.grad)):
        for index in [(0, 2), (4, 0), (4, 2), (7, 1)] if name == "means" else [(0, 1), (4, 2), (8, 0)]:
            step = 1e-4
            plus, minus = tensor.clone(), tensor.clone()
            plus[index] += step
            minus[index] -= step
            args = {"means": scene["means"], "quats": scene["quats"]}
            numeric = (loss(**{**args, name: plus}) - loss(**{**args, name: minus})) / (2 * step)
            assert float(grad[index]) == pytest.approx(float(numeric), rel=0.05, abs=0.05), (name, index)
