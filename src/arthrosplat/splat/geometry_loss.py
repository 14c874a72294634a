"""The geometric loss terms of one training view in one fused pass (CPU), with their backward.

:func:`geometric_terms` returns the same values as the PyTorch compositions in ``losses.py``
(``depth_l1``, ``normal_cosine_loss`` of the rendered normal against ``depth_to_normals`` of the
rendered depth and against the pseudo normals, ``normal_smoothness``, all on
``normalize_normals`` of the rendered normal), with the same gradients, but computes them in one
numba pass forward and one backward (``_geometry_kernels``) instead of ~60 PyTorch ops and their
autograd graph over ``[H, W, 3]`` maps (``docs/training.md``, "Profile"). Elsewhere (CUDA, other
dtypes, maps smaller than 2×2) it runs the PyTorch compositions themselves.
"""

from __future__ import annotations

import numpy as np
import torch

from arthrosplat.splat.losses import (
    depth_l1,
    depth_to_normals,
    normal_cosine_loss,
    normal_smoothness,
    normalize_normals,
)

TERMS = ("depth", "consistency", "normal", "smoothness")


def _fusable(channels: torch.Tensor) -> bool:
    """The numba kernel's domain: a CPU float32/float64 ``[H, W, ≥ 7]`` render of at least 2×2 pixels."""
    return (
        channels.device.type == "cpu"
        and channels.dtype in (torch.float32, torch.float64)
        and channels.dim() == 3
        and channels.shape[0] >= 2
        and channels.shape[1] >= 2
        and channels.shape[2] >= 7
    )


class _FusedGeometry(torch.autograd.Function):
    """``[4]`` term values (depth, consistency, normal, smoothness; 0 where off) of the render
    ``channels [H, W, C]`` (depth at channel 3, raw normal at 4..6: ``RGB+ED+N``); gradient to
    ``channels`` only (zero in the other channels), so autograd adds no slice buffers."""

    @staticmethod
    def forward(ctx, channels, maps, xc, yc, scale, flags):  # noqa: PLR0913 - autograd's signature
        from arthrosplat.splat import _geometry_kernels as kernels

        ch = channels.detach().numpy()
        d = ch[..., 3]
        height, width = d.shape
        unit = np.empty((height, width, 3), dtype=ch.dtype)
        length = np.empty((height, width), dtype=ch.dtype)
        kernels.unit_normals(ch[..., 4:7], unit, length)
        sums = np.zeros((height, 10))
        kernels.geometry_forward(d, unit, *maps, xc, yc, scale, flags, sums)
        total = sums.sum(axis=0)
        weights = np.maximum(total[1::2], 1e-12)
        ratio = total[0::2] / weights
        values = np.array([ratio[0], ratio[1], ratio[2], 0.5 * (ratio[3] + ratio[4])]) * flags
        ctx.state = (ch, unit, length, maps, xc, yc, scale, weights, flags)
        return torch.from_numpy(values).to(channels.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_output):
        from arthrosplat.splat import _geometry_kernels as kernels

        ch, unit, length, maps, xc, yc, scale, weights, flags = ctx.state
        up = grad_output.detach().double().numpy()
        # A term that is off has coefficient 0: the kernel then never reads its (placeholder) maps.
        on = flags.astype(np.float64)
        coef = np.array(
            [
                on[0] * up[0] / weights[0],
                on[1] * up[1] / weights[1],
                on[2] * up[2] / weights[2],
                on[3] * 0.5 * up[3] / weights[3],
                on[3] * 0.5 * up[3] / weights[4],
            ]
        )
        grad = np.zeros_like(ch)
        scratch_u = np.empty_like(unit) if flags[1] else unit[:1, :1]
        scratch_v = np.empty_like(unit) if flags[1] else unit[:1, :1]
        kernels.geometry_backward(
            ch[..., 3], unit, length, *maps, xc, yc, scale, coef, grad[..., 3], grad[..., 4:7], scratch_u, scratch_v
        )
        return torch.from_numpy(grad), None, None, None, None, None


def geometric_terms(
    channels: torch.Tensor,
    K: torch.Tensor,
    weights: dict[str, float],
    maps: dict[str, torch.Tensor | None],
    fused: bool = True,
) -> dict[str, torch.Tensor]:
    """The active geometric terms of one view (scalar tensors), as ``train.training_loss`` adds them.

    ``channels [H, W, C]``: the render with the rendered z-depth at channel 3 and the rendered
    (unnormalised) camera-frame normal at channels 4..6 (``RGB+ED+N``; ``C = 4`` when no normal
    term is on); gradient flows back to it. ``K [3, 3]`` the view's pixel
    intrinsics. ``weights``: the schedule's weights (a term is computed when its weight is > 0).
    ``maps`` (no gradient): ``"target_depth" [H, W]`` (pseudo depth, ≤ 0 invalid),
    ``"pseudo_normals" [H, W, 3]`` (unit), ``"geometric" [H, W]`` (weight of the depth and
    normal-prior terms), ``"consistency" [H, W]`` (weight of the depth–normal term),
    ``"smoothness" [H, W]`` (weight of the smoothness term). ``fused=False`` (or outside the
    kernel's domain): the PyTorch compositions of ``losses.py``.
    """
    active = {name: weights.get(name, 0.0) > 0 for name in TERMS}
    if not any(active.values()):
        return {}
    if not (fused and _fusable(channels)):
        return _torch_terms(channels[..., 3], channels[..., 4:7], K, active, maps)
    dtype = channels.dtype
    height, width = channels.shape[:2]
    target = maps.get("target_depth")
    scale = 1.0
    if active["depth"]:
        assert target is not None, "the depth term needs the 'target_depth' map"
        valid = target > 0
        if not bool(valid.any()):
            active["depth"] = False  # as depth_l1: a zero term
        else:
            scale = float(target[valid].median().clamp_min(1e-12))
    # Maps of inactive terms are never read: a 1×1 placeholder stands in for them.
    needs = {
        "target_depth": active["depth"],
        "pseudo_normals": active["normal"],
        "geometric": active["depth"] or active["normal"],
        "consistency": active["consistency"],
        "smoothness": active["smoothness"],
    }
    arrays = {key: _array(maps.get(key), needed, key, dtype) for key, needed in needs.items()}
    kernel_maps = tuple(
        arrays[key] for key in ("target_depth", "pseudo_normals", "geometric", "consistency", "geometric", "smoothness")
    )
    xc, yc = _coefficients(K, height, width, dtype)
    flags = np.array([active[name] for name in TERMS], dtype=np.bool_)
    from arthrosplat.splat.rasterizer import _torch_single_threaded

    values = _torch_single_threaded(_FusedGeometry.apply)(channels.contiguous(), kernel_maps, xc, yc, scale, flags)
    return {name: values[k] for k, name in enumerate(TERMS) if weights.get(name, 0.0) > 0}


def _array(tensor: torch.Tensor | None, needed: bool, key: str, dtype: torch.dtype) -> np.ndarray:
    """The map as a C-contiguous numpy array of ``dtype`` (a placeholder of its rank when not needed)."""
    rank = 3 if key == "pseudo_normals" else 2
    if not needed:
        return np.zeros((1,) * rank, dtype=np.float32 if dtype == torch.float32 else np.float64)
    assert tensor is not None, f"geometric_terms needs the {key!r} map"
    return tensor.detach().to(dtype).contiguous().numpy()


def _coefficients(K: torch.Tensor, height: int, width: int, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    """Per-column ``(u + 0.5 − cx) / fx`` and per-row ``(v + 0.5 − cy) / fy``, as ``depth_to_normals``."""
    K = K.detach().to(dtype)
    u = torch.arange(width, dtype=dtype) + 0.5
    v = torch.arange(height, dtype=dtype) + 0.5
    return ((u - K[0, 2]) / K[0, 0]).numpy(), ((v - K[1, 2]) / K[1, 1]).numpy()


def _torch_terms(
    depth: torch.Tensor,
    normals: torch.Tensor,
    K: torch.Tensor,
    active: dict[str, bool],
    maps: dict[str, torch.Tensor | None],
) -> dict[str, torch.Tensor]:
    """The PyTorch compositions (the reference of the fused pass, and its fallback)."""
    terms: dict[str, torch.Tensor] = {}
    rendered = normalize_normals(normals)
    if active["depth"]:
        target = maps["target_depth"]
        assert target is not None
        terms["depth"] = depth_l1(depth, target, _need(maps, "geometric"))
    if active["consistency"]:
        terms["consistency"] = normal_cosine_loss(rendered, depth_to_normals(depth, K), _need(maps, "consistency"))
    if active["normal"]:
        pseudo = maps["pseudo_normals"]
        assert pseudo is not None
        terms["normal"] = normal_cosine_loss(rendered, pseudo, _need(maps, "geometric"))
    if active["smoothness"]:
        terms["smoothness"] = normal_smoothness(rendered, _need(maps, "smoothness"))
    return terms


def _need(maps: dict[str, torch.Tensor | None], key: str) -> torch.Tensor:
    value = maps[key]
    assert value is not None, f"geometric_terms needs the {key!r} map"
    return value
