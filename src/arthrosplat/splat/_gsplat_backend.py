"""``backend="gsplat"``: gsplat's CUDA rasterizer behind our API (optional extra ``gpu``).

gsplat has no normal channel; for the ``+N`` render modes the per-camera colours (SH evaluated
here, as gsplat would) and the camera-frame normals are passed to gsplat as extra colour
channels, and the outputs are reordered to our channel order (colour, depth, normals).
"""

from __future__ import annotations

from typing import Any

import torch

from arthrosplat.extras import optional_imports
from arthrosplat.splat import _projection as proj
from arthrosplat.splat._raster_args import Channels, RasterInputs, RasterSettings


def rasterize_with_gsplat(
    inputs: RasterInputs, settings: RasterSettings, channels: Channels
) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Same inputs and outputs as ``arthrosplat.splat.rasterization`` (see there), packed."""
    means, quats, scales, opacities, colors, viewmats, Ks, backgrounds = inputs
    width, height, tile_size, render_mode = settings.width, settings.height, settings.tile_size, settings.render_mode
    sh_degree, depth_kind, has_normals = settings.sh_degree, channels.depth, channels.normals
    with optional_imports("backend='gsplat'"):
        import gsplat

    common = dict(
        near_plane=settings.near_plane,
        far_plane=settings.far_plane,
        eps2d=settings.eps2d,
        packed=False,
        tile_size=tile_size,
        rasterize_mode="classic",
    )
    if not has_normals:
        render, alphas, meta = gsplat.rasterization(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmats,
            Ks,
            width,
            height,
            sh_degree=sh_degree,
            backgrounds=backgrounds,
            render_mode=render_mode,
            **common,
        )
        return render, alphas, _our_meta(meta, width, height, viewmats.shape[0], tile_size, render_mode)

    rgb = proj.gaussian_colors(means, colors, viewmats, sh_degree)  # [C, N, D]
    n_color = rgb.shape[-1]
    rot_w2c = viewmats[:, :3, :3]
    means_cam = torch.matmul(means[None], rot_w2c.transpose(1, 2)) + viewmats[:, None, :3, 3]
    normals = proj.camera_normals(proj.quats_to_rotmats(quats), viewmats, means_cam)
    features = torch.cat((rgb, normals), dim=-1)
    if backgrounds is not None:
        backgrounds = torch.cat((backgrounds, torch.zeros_like(backgrounds[:, :1]).expand(-1, 3)), dim=-1)
    gsplat_mode = "RGB" if depth_kind is None else f"RGB+{depth_kind}"
    render, alphas, meta = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        viewmats,
        Ks,
        width,
        height,
        sh_degree=None,
        backgrounds=backgrounds,
        render_mode=gsplat_mode,
        **common,
    )
    # gsplat order: colour, normals, [depth]; ours: colour, [depth], normals.
    parts = [render[..., :n_color]]
    if depth_kind is not None:
        parts.append(render[..., n_color + 3 :])
    parts.append(render[..., n_color : n_color + 3])
    return (torch.cat(parts, dim=-1), alphas, _our_meta(meta, width, height, viewmats.shape[0], tile_size, render_mode))


def _our_meta(
    meta: dict[str, Any], width: int, height: int, n_cams: int, tile_size: int, render_mode: str
) -> dict[str, Any]:
    out = dict(meta)
    out.update(
        width=width, height=height, n_cameras=n_cams, tile_size=tile_size, render_mode=render_mode, backend="gsplat"
    )
    out.setdefault("gaussian_ids", None)
    out.setdefault("camera_ids", None)
    return out
