"""One view rendered from the Gaussians, and the training loss of a rendered training view.

:func:`render_view` (the rasterizer, with the scope's photometric model when there is one),
:func:`render_mode_for` (the cheapest channels the active losses need) and :func:`training_loss`
(photometric, geometric and opacity terms with their weights).
"""

from __future__ import annotations

from typing import Any

import torch

from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.gaussians import activated
from arthrosplat.splat.geometry_loss import geometric_terms
from arthrosplat.splat.losses import RobustMask, opacity_regulariser, photometric_loss
from arthrosplat.splat.photometric import PhotometricModel
from arthrosplat.splat.scene import View


def render_view(
    params: torch.nn.ParameterDict,
    view: View,
    *,
    sh_degree: int,
    flat_log: float | None,
    render_mode: str,
    backend: str,
    photometric: PhotometricModel | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Render one view: ``(channels [H, W, X], alpha [H, W], meta)`` (black background).

    With ``photometric`` the SH colour is the albedo, lit by the scope's light and exposed as
    frame ``view.frame`` per Gaussian before rasterization; without, the SH colour is rendered."""
    from arthrosplat.splat.rasterizer import rasterization

    means, quats, scales, opacities, sh = activated(params, flat_log)
    features = sh
    degree: int | None = sh_degree
    if photometric is not None:
        features = photometric.colors_from_sh(
            means, quats, scales, sh, sh_degree, view.viewmat[None], view.K[None], view.width, view.height, [view.frame]
        )
        degree = None
    colors, alphas, meta = rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        view.viewmat[None],
        view.K[None],
        view.width,
        view.height,
        sh_degree=degree,
        render_mode=render_mode,
        backend=backend,
        backgrounds=torch.zeros(1, 3, device=means.device, dtype=means.dtype),
    )
    meta["activated_opacities"] = opacities
    return colors.squeeze(0), alphas[0, ..., 0], meta  # squeeze: a view, no zero-filled buffer in backward


def training_loss(
    conf: TrainConfig,
    weights: dict[str, float],
    view: View,
    channels: torch.Tensor,
    alpha: torch.Tensor,
    meta: dict[str, Any],
    robust: RobustMask | None = None,
    progress: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The total loss of one rendered training view and its terms (for logging).

    ``robust`` (with the training ``progress``) weights out the pixels the static model cannot
    explain, in the photometric and the geometric terms; ``view.keep`` the photometric ones only.
    """
    rgb = channels[..., :3]
    photometric_weight = view.mask if view.keep is None else view.mask * view.keep
    inlier = torch.ones_like(view.mask)
    if robust is not None:
        inlier = robust((rgb.detach() - view.image).abs().mean(dim=-1), photometric_weight, progress)
    terms: dict[str, torch.Tensor] = {
        "photometric": photometric_loss(rgb, view.image, photometric_weight * inlier, conf.losses.ssim_lambda)
    }
    assert view.confidence is not None, f"training view {view.frame} has no depth confidence"
    geometric_weight = view.mask * view.confidence * inlier
    if weights["depth"] > 0:
        assert view.depth is not None, f"the depth term needs pseudo depth in view {view.frame}"
    if weights["normal"] > 0:
        assert view.normals is not None, f"the normal term needs pseudo normals in view {view.frame}"
    # One fused numba pass forward and backward on CPU (splat/geometry_loss.py), losses.py's terms elsewhere.
    maps = {
        "target_depth": view.depth,
        "pseudo_normals": view.normals,
        "geometric": geometric_weight,
        "consistency": view.mask * alpha.detach(),
        "smoothness": view.mask,
    }
    terms.update(geometric_terms(channels, view.K, weights, maps))
    if weights["opacity"] > 0:
        visible = (meta["radii"][0] > 0).any(dim=-1) if meta["radii"].dim() == 3 else meta["radii"][0] > 0
        terms["opacity"] = opacity_regulariser(meta["activated_opacities"][visible])
    total = terms["photometric"]
    for name, value in terms.items():
        if name != "photometric":
            total = total + weights[name] * value
    return total, {name: float(value.detach()) for name, value in terms.items()}


def render_mode_for(weights: dict[str, float], depth_render: str = "expected") -> str:
    """The cheapest render mode that gives every channel the active losses need.

    ``depth_render``: ``"expected"`` → ``ED``, ``"plane"`` → ``PD`` (``TrainConfig.depth_render``).
    """
    depth = "PD" if depth_render == "plane" else "ED"
    if weights["consistency"] > 0 or weights["normal"] > 0 or weights["smoothness"] > 0:
        return f"RGB+{depth}+N"
    if weights["depth"] > 0:
        return f"RGB+{depth}"
    return "RGB"
