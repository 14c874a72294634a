"""The fused geometric loss pass (splat/geometry_loss.py) against losses.py's PyTorch compositions."""

from __future__ import annotations

import pytest
import torch

from arthrosplat.splat import geometry_loss
from arthrosplat.splat.geometry_loss import geometric_terms

WEIGHTS = {"depth": 0.2, "consistency": 0.06, "normal": 0.03, "smoothness": 0.005}


def _inputs(height: int, width: int, dtype: torch.dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.8 * width, 0.0, width / 2], [0.0, 0.8 * width, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    yy, xx = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    depth = (3.0 + 0.3 * torch.rand(height, width, generator=g) + 0.01 * xx).to(dtype)
    normals = torch.randn(height, width, 3, generator=g, dtype=dtype) + torch.tensor([0.0, 0.0, -2.0], dtype=dtype)
    normals[0, 0] = 0.0  # a zero normal (no coverage): stays zero, no NaN
    mask = (((xx - width / 2) ** 2 + (yy - height / 2) ** 2) < (0.48 * width) ** 2).to(dtype)
    target = (3.0 + 0.3 * torch.rand(height, width, generator=g)).to(dtype)
    target[torch.rand(height, width, generator=g) < 0.1] = 0.0  # invalid pseudo depth
    pseudo = torch.nn.functional.normalize(torch.randn(height, width, 3, generator=g, dtype=dtype), dim=-1)
    maps = {
        "target_depth": target,
        "pseudo_normals": pseudo,
        "geometric": mask * torch.rand(height, width, generator=g, dtype=dtype),
        "consistency": mask * torch.rand(height, width, generator=g, dtype=dtype),
        "smoothness": mask,
    }
    return depth, normals, K, maps


def _run(depth, normals, K, maps, weights, fused):
    """Terms and the gradients to the depth and normal channels of a ``RGB+ED+N`` render."""
    rgb = torch.full((*depth.shape, 3), 0.5, dtype=depth.dtype)
    channels = torch.cat([rgb, depth[..., None], normals], dim=-1).requires_grad_()
    terms = geometric_terms(channels, K, weights, maps, fused=fused)
    total = sum(weights[name] * value for name, value in terms.items())
    total.backward()
    grad = torch.zeros_like(channels) if channels.grad is None else channels.grad
    assert (grad[..., :3] == 0).all()  # no term reaches the colours
    return {name: float(value.detach()) for name, value in terms.items()}, grad[..., 3], grad[..., 4:7]


@pytest.mark.parametrize(
    ("dtype", "shape", "tolerance"), [(torch.float64, (23, 31), 1e-10), (torch.float32, (64, 80), 1e-4)]
)
def test_fused_matches_torch_values_and_gradients(dtype, shape, tolerance):
    depth, normals, K, maps = _inputs(*shape, dtype)
    fused, grad_d, grad_n = _run(depth, normals, K, maps, WEIGHTS, True)
    reference, ref_d, ref_n = _run(depth, normals, K, maps, WEIGHTS, False)
    assert set(fused) == set(WEIGHTS)
    for name in WEIGHTS:
        assert fused[name] == pytest.approx(reference[name], rel=tolerance, abs=tolerance)
    assert torch.isfinite(grad_d).all() and torch.isfinite(grad_n).all()
    assert (grad_d - ref_d).abs().max() <= tolerance * ref_d.abs().max()
    assert (grad_n - ref_n).abs().max() <= tolerance * ref_n.abs().max()
    assert ref_d.abs().max() > 0 and ref_n.abs().max() > 0


@pytest.mark.parametrize("active", [("depth",), ("consistency",), ("normal", "smoothness"), ("depth", "smoothness")])
def test_fused_single_terms_match_torch(active):
    depth, normals, K, maps = _inputs(12, 9, torch.float64, seed=1)
    weights = {name: (WEIGHTS[name] if name in active else 0.0) for name in WEIGHTS}
    fused, grad_d, grad_n = _run(depth, normals, K, maps, weights, True)
    reference, ref_d, ref_n = _run(depth, normals, K, maps, weights, False)
    assert set(fused) == set(active) == set(reference)
    for name in active:
        assert fused[name] == pytest.approx(reference[name], rel=1e-10)
    torch.testing.assert_close(grad_d, ref_d, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(grad_n, ref_n, rtol=1e-9, atol=1e-14)


def test_two_pixel_wide_map_and_no_valid_depth():
    depth, normals, K, maps = _inputs(5, 2, torch.float64, seed=2)
    maps["target_depth"] = torch.zeros_like(maps["target_depth"])
    fused, grad_d, grad_n = _run(depth, normals, K, maps, WEIGHTS, True)
    reference, ref_d, ref_n = _run(depth, normals, K, maps, WEIGHTS, False)
    assert fused["depth"] == 0.0 == reference["depth"]
    for name in WEIGHTS:
        assert fused[name] == pytest.approx(reference[name], rel=1e-10, abs=1e-14)
    torch.testing.assert_close(grad_d, ref_d, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(grad_n, ref_n, rtol=1e-9, atol=1e-14)


def test_training_loss_uses_the_fused_pass_on_cpu(monkeypatch):
    """The trainer's default CPU path runs the numba pass and gives losses.py's old composition."""
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.losses import (
        depth_l1,
        depth_to_normals,
        normal_cosine_loss,
        normal_smoothness,
        normalize_normals,
    )
    from arthrosplat.splat.render import training_loss
    from arthrosplat.splat.scene import View

    height, width = 16, 20
    depth, normals, K, maps = _inputs(height, width, torch.float32, seed=3)
    g = torch.Generator().manual_seed(4)
    channels = torch.cat([torch.rand(height, width, 3, generator=g), depth[..., None], normals], dim=-1)
    alpha = torch.rand(height, width, generator=g)
    confidence = torch.rand(height, width, generator=g)
    view = View(
        frame=0,
        image=torch.rand(height, width, 3, generator=g),
        mask=maps["smoothness"],
        viewmat=torch.eye(4),
        K=K,
        depth=maps["target_depth"],
        confidence=confidence,
        normals=maps["pseudo_normals"],
    )
    calls = []
    original = geometry_loss._FusedGeometry.apply

    def spy(*args):
        calls.append(1)
        return original(*args)

    monkeypatch.setattr(geometry_loss._FusedGeometry, "apply", spy)
    conf = TrainConfig(device="cpu")
    weights = conf.losses.at(0.3)
    _, terms = training_loss(conf, weights, view, channels, alpha, {})
    assert calls, "training_loss did not take the fused geometric pass"
    rendered = normalize_normals(normals)
    geometric = view.mask * confidence
    expected = {
        "depth": depth_l1(depth, view.depth, geometric),
        "consistency": normal_cosine_loss(rendered, depth_to_normals(depth, K), view.mask * alpha),
        "normal": normal_cosine_loss(rendered, view.normals, geometric),
        "smoothness": normal_smoothness(rendered, view.mask),
    }
    for name, value in expected.items():
        assert terms[name] == pytest.approx(float(value), rel=1e-5)
