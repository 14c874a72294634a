"""Differentiable SSIM with an 11×11 Gaussian window: a fused numba kernel on CPU, conv2d elsewhere.

The structural similarity of Wang et al. (2004) with the usual constants (K1 = 0.01,
K2 = 0.03, Gaussian window σ = 1.5 truncated at 11×11, population covariances). On CPU
(float32 / float64) a ``torch.autograd.Function`` computes the five blurred statistics, the map
and its derivatives in one numba pass and the gradient analytically in another
(``_ssim_kernels``: no autograd graph, no per-op overhead; ``docs/training.md``, "Profile").
On other devices (fused-ssim is GPU-only and not a dependency) two separable ``conv2d`` passes
per statistic with autograd's backward compute the same values. The ``"valid"`` map and its mean
equal scikit-image's
``structural_similarity(..., gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``
(which averages only the pixels at least 5 from the border).
"""

from __future__ import annotations

import numpy as np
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


class _FusedSSIM(torch.autograd.Function):
    """SSIM of ``[B, C, H, W]`` CPU images by ``_ssim_kernels``: the map, or with ``weights``
    (``[B, 1 or C, H_out, W_out]``, no gradient) its weighted mean; gradients to both images."""

    @staticmethod
    def forward(ctx, image_a, image_b, weights, taps, pad, c1, c2):  # noqa: PLR0913 - autograd's signature
        from arthrosplat.splat import _ssim_kernels as kernels

        batch, channels, height, width = image_a.shape
        rows, back_index, back_weight = kernels.row_tables(height, taps, pad)
        taps_np = np.asarray(taps)
        h_out = rows.shape[0]
        w_out = width + 2 * pad - len(taps) + 1
        planes = batch * channels
        a = image_a.detach().reshape(planes, height, width).contiguous()
        b = image_b.detach().reshape(planes, height, width).contiguous()
        values = torch.empty(planes, h_out, w_out, dtype=image_a.dtype)
        deriv = torch.empty(4 if ctx.needs_input_grad[1] else 3, planes, h_out, w_out, dtype=image_a.dtype)
        kernels.ssim_forward(a.numpy(), b.numpy(), taps_np, rows, pad, c1, c2, values.numpy(), deriv.numpy())
        if weights is None:
            g, g_div, scale = None, 1, 1.0
            result = values.view(batch, channels, h_out, w_out)
        else:
            weight_channels = weights.shape[1] if weights.dim() == 4 else 1
            if weight_channels not in (1, channels):
                raise ValueError(f"SSIM mask of shape {tuple(weights.shape)} for {channels}-channel images")
            weights = weights.detach().to(image_a.dtype).expand(batch, weight_channels, h_out, w_out)
            total = weights.sum().clamp_min(1e-12) * (channels // weight_channels)
            result = (values.view(batch, channels, h_out, w_out) * weights).sum() / total
            g = weights.reshape(-1, h_out, w_out).contiguous()
            g_div = channels // weight_channels
            scale = 1.0 / float(total)
        ctx.save_for_backward(a, b)
        ctx.state = (deriv, g, g_div, scale, taps_np, back_index, back_weight, pad, image_a.shape)
        return result

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        from arthrosplat.splat import _ssim_kernels as kernels

        a, b = ctx.saved_tensors
        deriv, g, g_div, scale, taps_np, back_index, back_weight, pad, shape = ctx.state
        if g is None:
            g = grad_output.reshape(deriv.shape[1:]).to(a.dtype).contiguous()
        else:
            scale = scale * float(grad_output)
        d = deriv.numpy()
        grads = []
        for needed, (x, y, d_mu) in zip(ctx.needs_input_grad[:2], ((a, b, d[0]), (b, a, d[-1]))):
            if not needed:
                grads.append(None)
                continue
            grad = torch.empty_like(a)
            kernels.ssim_backward(
                x.numpy(),
                y.numpy(),
                g.numpy(),
                g_div,
                scale,
                d_mu,
                d[1],
                d[2],
                taps_np,
                back_index,
                back_weight,
                pad,
                grad.numpy(),
            )
            grads.append(grad.view(shape))
        return grads[0], grads[1], None, None, None, None, None


def _fused(
    image_a: torch.Tensor,
    image_b: torch.Tensor,
    weights: torch.Tensor | None,
    window_size: int,
    sigma: float,
    data_range: float,
    padding: str,
) -> torch.Tensor:
    """:class:`_FusedSSIM` with the window and constants of ``ssim_map``."""
    from arthrosplat.splat.rasterizer import _torch_single_threaded

    taps = tuple(gaussian_window(window_size, sigma, dtype=torch.float64).tolist())
    pad = window_size // 2 if padding == "same" else 0
    run = _torch_single_threaded(_FusedSSIM.apply)
    return run(image_a, image_b, weights, taps, pad, (_K1 * data_range) ** 2, (_K2 * data_range) ** 2)


def _fusable(image_a: torch.Tensor, image_b: torch.Tensor) -> bool:
    """The numba kernel's domain: CPU float32/float64 images of one dtype."""
    return (
        image_a.device.type == "cpu"
        and image_b.device.type == "cpu"
        and image_a.dtype == image_b.dtype
        and image_a.dtype in (torch.float32, torch.float64)
    )


def _check(image_a: torch.Tensor, image_b: torch.Tensor, window_size: int, padding: str) -> None:
    if image_a.shape != image_b.shape or image_a.dim() != 4:
        raise ValueError(
            f"ssim_map needs two [B, C, H, W] images of one shape, got {tuple(image_a.shape)} "
            f"and {tuple(image_b.shape)}"
        )
    if padding not in ("valid", "same"):
        raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
    if window_size % 2 != 1:
        raise ValueError(f"window_size must be odd, got {window_size}")
    smallest = window_size // 2 + 1 if padding == "same" else window_size
    if min(image_a.shape[2:]) < smallest:
        raise ValueError(
            f"images of {tuple(image_a.shape[2:])} px are too small for a {window_size}-tap "
            f"window with {padding!r} padding"
        )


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
    _check(image_a, image_b, window_size, padding)
    if _fusable(image_a, image_b):
        return _fused(image_a, image_b, None, window_size, sigma, data_range, padding)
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
    ``"same"`` map, so only pixels inside the mask count. On CPU the mask gets no gradient.
    """
    if mask is None:
        return ssim_map(image_a, image_b, padding=kwargs.pop("padding", "valid"), **kwargs).mean()
    if _fusable(image_a, image_b):
        window_size = kwargs.get("window_size", 11)
        _check(image_a, image_b, window_size, "same")
        return _fused(
            image_a, image_b, mask, window_size, kwargs.get("sigma", 1.5), kwargs.get("data_range", 1.0), "same"
        )
    values = ssim_map(image_a, image_b, padding="same", **kwargs)
    weights = mask.to(values.dtype).expand_as(values)
    return (values * weights).sum() / weights.sum().clamp_min(1e-12)
