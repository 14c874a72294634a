"""Differentiable SSIM on CPU (or any torch device) with an 11×11 Gaussian window.

The structural similarity of Wang et al. (2004) with the usual constants (K1 = 0.01,
K2 = 0.03, Gaussian window σ = 1.5 truncated at 11×11, population covariances), computed
with two separable ``conv2d`` passes per statistic so that the backward pass is autograd's.
fused-ssim is GPU-only; this costs about as much as pytorch-msssim on CPU.
The ``"valid"`` map and its mean equal scikit-image's
``structural_similarity(..., gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``
(which averages only the pixels at least 5 from the border).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

_K1 = 0.01
_K2 = 0.03


def gaussian_window(size: int = 11, sigma: float = 1.5, *, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Normalised 1D Gaussian taps ``[size]`` centred on the middle tap."""
    offsets = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    taps = torch.exp(-0.5 * (offsets / sigma) ** 2)
    return (taps / taps.sum()).to(dtype)


def _filter(x: torch.Tensor, taps: torch.Tensor, padding: str) -> torch.Tensor:
    """Separable Gaussian blur of ``x [B, C, H, W]`` channel by channel."""
    channels = x.shape[1]
    size = taps.shape[0]
    if padding == "same":
        half = size // 2
        x = F.pad(x, (half, half, half, half), mode="reflect")
    horizontal = taps.view(1, 1, 1, size).expand(channels, 1, 1, size)
    vertical = taps.view(1, 1, size, 1).expand(channels, 1, size, 1)
    x = F.conv2d(x, horizontal, groups=channels)
    return F.conv2d(x, vertical, groups=channels)


def ssim_map(
    image_a: torch.Tensor,
    image_b: torch.Tensor,
    *,
    window_size: int = 11,
    sigma: float = 1.5,
    data_range: float = 1.0,
    padding: str = "valid",
) -> torch.Tensor:
    """Per-pixel, per-channel SSIM of two image batches.

    Args:
        image_a, image_b: ``[B, C, H, W]`` float images in ``0..data_range``.
        window_size, sigma: the Gaussian window (11, 1.5 as in Wang et al.).
        data_range: value range of the images (1.0 for 0..1).
        padding: ``"valid"`` → ``[B, C, H - 10, W - 10]`` (no border effects; skimage's mean),
            ``"same"`` → ``[B, C, H, W]`` with reflected borders (for per-pixel masks).

    Returns:
        SSIM map, 1 where the images agree, differentiable in both inputs.
    """
    if image_a.shape != image_b.shape or image_a.dim() != 4:
        raise ValueError(
            f"ssim_map needs two [B, C, H, W] images of one shape, got {tuple(image_a.shape)} "
            f"and {tuple(image_b.shape)}"
        )
    if padding not in ("valid", "same"):
        raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
    taps = gaussian_window(window_size, sigma, dtype=image_a.dtype).to(image_a.device)
    c1 = (_K1 * data_range) ** 2
    c2 = (_K2 * data_range) ** 2
    # Two conv passes, the statistics stacked along channels: those of ``image_b`` alone apart, so
    # that when it is a constant target (training) autograd neither keeps nor back-propagates
    # them: 6 of the 15 blurred channels (docs/training.md, "Profile").
    channels = image_a.shape[1]
    mu_a, e_aa, e_ab = torch.split(
        _filter(torch.cat([image_a, image_a * image_a, image_a * image_b], dim=1), taps, padding), channels, dim=1
    )
    mu_b, e_bb = torch.split(_filter(torch.cat([image_b, image_b * image_b], dim=1), taps, padding), channels, dim=1)
    var_a = e_aa - mu_a * mu_a
    var_b = e_bb - mu_b * mu_b
    cov_ab = e_ab - mu_a * mu_b
    numerator = (2 * mu_a * mu_b + c1) * (2 * cov_ab + c2)
    denominator = (mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2)
    return numerator / denominator


def ssim(image_a: torch.Tensor, image_b: torch.Tensor, mask: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
    """Mean SSIM (a scalar tensor) of ``[B, C, H, W]`` images.

    Without ``mask``: the mean of the ``"valid"`` map (scikit-image's definition). With
    ``mask [B, 1, H, W]`` (weights ≥ 0, e.g. the FOV disc): the mask-weighted mean of the
    ``"same"`` map, so only pixels inside the mask count.
    """
    if mask is None:
        return ssim_map(image_a, image_b, padding=kwargs.pop("padding", "valid"), **kwargs).mean()
    values = ssim_map(image_a, image_b, padding="same", **kwargs)
    weights = mask.to(values.dtype).expand_as(values)
    return (values * weights).sum() / weights.sum().clamp_min(1e-12)
