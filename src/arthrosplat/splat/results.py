"""What training leaves behind: held-out metrics and side-by-side renders, and the exported PLYs.

:func:`evaluate_views` (PSNR, SSIM inside the FOV; ``RUN/splat/renders/``), :func:`evaluate_model`
(the training, held-out keyframe and held-out frame sets together) and :func:`export_model`
(``RUN/splat.ply``, ``RUN/points.ply``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from arthrosplat.io import write_image
from arthrosplat.run import RunPaths
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.initialisation import PARAM_NAMES
from arthrosplat.splat.photometric import PhotometricModel
from arthrosplat.splat.render import render_view
from arthrosplat.splat.scene import Scene, View
from arthrosplat.splat.ssim import ssim


@torch.no_grad()
def evaluate_views(
    params: torch.nn.ParameterDict,
    views: list[View],
    conf: TrainConfig,
    flat_log: float | None,
    render_dir: Path | None = None,
    photometric: PhotometricModel | None = None,
) -> dict[str, Any]:
    """PSNR and SSIM inside the FOV mask for each view; optional side-by-side PNGs ``input | render``.

    PSNR uses the mean squared error over FOV pixels and channels (images in 0..1). SSIM is the
    mean of the SSIM map over FOV pixels, both images set to black outside the FOV first.
    """
    per_frame = []
    for view in views:
        channels, _, _ = render_view(
            params,
            view,
            sh_degree=conf.sh_degree,
            flat_log=flat_log,
            render_mode="RGB",
            backend=conf.backend,
            photometric=photometric,
        )
        render = channels[..., :3].clamp(0, 1) * view.mask[..., None]
        target = view.image * view.mask[..., None]
        inside = view.mask > 0.5
        mse = ((render - target) ** 2)[inside].mean().clamp_min(1e-12)
        psnr = float(-10.0 * torch.log10(mse))
        value = float(ssim(render.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None], view.mask[None, None]))
        per_frame.append({"frame": view.frame, "psnr": psnr, "ssim": value})
        if render_dir is not None:
            side = torch.cat([view.image, render], dim=1)
            write_image(render_dir / f"{view.frame:06d}.png", (side.cpu().numpy() * 255).round().astype(np.uint8))
    return {
        "frames": per_frame,
        "psnr": float(np.mean([f["psnr"] for f in per_frame])) if per_frame else None,
        "ssim": float(np.mean([f["ssim"] for f in per_frame])) if per_frame else None,
    }


def evaluate_model(
    params: torch.nn.ParameterDict,
    scene: Scene,
    conf: TrainConfig,
    flat_log: float | None,
    render_dir: Path,
    photometric: PhotometricModel | None = None,
) -> dict[str, Any]:
    """:func:`evaluate_views` of the training views, the held-out keyframes and the held-out frames
    (these two rendered into ``render_dir``), and ``heldout``: the mean of the held-out ones."""
    metrics = {
        "train": evaluate_views(params, scene.train, conf, flat_log, photometric=photometric),
        "heldout_keyframes": evaluate_views(params, scene.held_keyframes, conf, flat_log, render_dir, photometric),
        "heldout_frames": evaluate_views(params, scene.held_frames, conf, flat_log, render_dir, photometric),
    }
    held = metrics["heldout_keyframes"]["frames"] + metrics["heldout_frames"]["frames"]
    metrics["heldout"] = {
        "psnr": float(np.mean([f["psnr"] for f in held])) if held else None,
        "ssim": float(np.mean([f["ssim"] for f in held])) if held else None,
        "count": len(held),
    }
    return metrics


def export_model(paths: RunPaths, params: torch.nn.ParameterDict, flat_log: float | None) -> dict[str, Any]:
    """Write ``splat.ply`` and ``points.ply``; returns their counts."""
    from arthrosplat.splat.ply import dense_points, write_gaussian_ply, write_point_ply

    model = {name: params[name].detach().cpu().numpy().copy() for name in PARAM_NAMES}
    if flat_log is not None:
        model["scales"][:, 2] = flat_log
    write_gaussian_ply(paths.splat_ply, **model)
    points, colors, normals = dense_points(model)
    write_point_ply(paths.points_ply, points, colors, normals)
    return {"gaussians": int(len(model["means"])), "points": int(len(points))}
