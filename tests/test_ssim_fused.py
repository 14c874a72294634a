"""The fused numba SSIM (``splat/_ssim_kernels.py``) against an independent scipy computation,
the conv2d path it replaces on CPU, and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage

from arthrosplat.splat import ssim as ssim_module
from arthrosplat.splat.ssim import ssim, ssim_map


def _scipy_ssim_map(a: np.ndarray, b: np.ndarray, padding: str) -> np.ndarray:
    """Wang et al.'s SSIM of ``[C, H, W]`` float64 images by scipy: separable 11-tap σ 1.5 Gaussian,
    mirrored borders (scipy's "mirror" is numpy's / torch's "reflect")."""
    offsets = np.arange(11) - 5.0
    taps = np.exp(-0.5 * (offsets / 1.5) ** 2)
    taps /= taps.sum()

    def blur(x):
        return ndimage.correlate1d(ndimage.correlate1d(x, taps, axis=1, mode="mirror"), taps, axis=2, mode="mirror")

    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    out = (2 * mu_a * mu_b + c1) * (2 * cov + c2) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return out if padding == "same" else out[:, 5:-5, 5:-5]


def _pair(shape, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=g, dtype=torch.float64)
    b = (a + 0.25 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return a.to(dtype), b.to(dtype)


@pytest.mark.parametrize("padding", ["same", "valid"])
@pytest.mark.parametrize("shape", [(1, 3, 40, 52), (2, 1, 17, 12), (1, 3, 11, 30)])
def test_fused_map_matches_scipy(padding, shape):
    if padding == "same" and min(shape[2:]) < 6 or padding == "valid" and min(shape[2:]) < 11:
        pytest.skip("too small")
    a, b = _pair(shape, sum(shape))
    ours = ssim_map(a, b, padding=padding).numpy()
    for i in range(shape[0]):
        np.testing.assert_allclose(ours[i], _scipy_ssim_map(a[i].numpy(), b[i].numpy(), padding), atol=1e-12)
    ours32 = ssim_map(a.float(), b.float(), padding=padding).numpy()
    assert np.abs(ours32 - ours).max() < 1e-5


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_fused_equals_the_conv2d_path_in_value_and_gradient(monkeypatch, dtype, tol):
    a, b = _pair((1, 3, 48, 64), 7, dtype)
    mask = (torch.rand(1, 1, 48, 64, generator=torch.Generator().manual_seed(1)) > 0.3).to(dtype)
    x = a.clone().requires_grad_()
    fused = ssim(x, b, mask)
    fused.backward()
    fused_map = ssim_map(a, b, padding="same")
    monkeypatch.setattr(ssim_module, "_fusable", lambda *_: False)
    y = a.clone().requires_grad_()
    reference = ssim(y, b, mask)
    reference.backward()
    assert abs(float(fused) - float(reference)) < tol
    assert torch.allclose(fused_map, ssim_map(a, b, padding="same"), atol=tol)
    scale = float(y.grad.abs().max())
    assert scale > 0
    assert float((x.grad - y.grad).abs().max()) < tol * scale * 10
    assert fused.grad_fn is not None and type(fused.grad_fn).__name__.startswith("_FusedSSIM")


@pytest.mark.parametrize("padding", ["same", "valid"])
def test_fused_map_gradcheck_in_both_images(padding):
    a, b = _pair((2, 2, 13, 15), 3)
    a.requires_grad_()
    b.requires_grad_()
    assert torch.autograd.gradcheck(lambda x, y: ssim_map(x, y, padding=padding), (a, b))


@pytest.mark.parametrize("mask_channels", [1, 3])
def test_fused_masked_mean_gradcheck(mask_channels):
    a, b = _pair((2, 3, 12, 14), 5)
    a.requires_grad_()
    b.requires_grad_()
    mask = torch.rand(2, mask_channels, 12, 14, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x, y: ssim(x, y, mask), (a, b))
    # The weighted mean as written out: Σ w·S / Σ w over the expanded mask.
    values = ssim_map(a.detach(), b.detach(), padding="same")
    weights = mask.expand_as(values)
    assert float(ssim(a, b, mask)) == pytest.approx(float((values * weights).sum() / weights.sum()), abs=1e-12)


def test_fused_ssim_rejects_too_small_images():
    a, b = _pair((1, 1, 10, 20), 0)
    with pytest.raises(ValueError, match="too small"):
        ssim_map(a, b, padding="valid")
    a, b = _pair((1, 1, 5, 20), 0)
    with pytest.raises(ValueError, match="too small"):
        ssim(a, b, torch.ones(1, 1, 5, 20, dtype=torch.float64))
