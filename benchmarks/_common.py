"""Helpers the benchmark scripts share: phantom folders and the geometry of trained parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def phantom(work: Path, motion: str, frames: int, width: int, height: int) -> Path:
    """Render (or reuse) the phantom of one motion in ``work``; returns its folder."""
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    out = work / f"phantom-{motion}-{frames}-{width}x{height}"
    generate_or_reuse(out, PhantomConfig(frames=frames, width=width, height=height, motion=motion))
    return out


def geometry_of(params, flat_log: float | None, run: Path, gt, work: Path) -> dict:
    """Surface errors (mm) of trained ``params``' opaque centres after ``arthrosplat evaluate``'s alignment.

    ``gt``: ``arthrosplat.evaluate.pipeline.GroundTruth``; ``work``: folder for the evaluation's files.
    """
    from arthrosplat.evaluate.pipeline import EvaluateConfig, evaluate_cloud
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_trajectory
    from arthrosplat.splat.ply import dense_points

    model = {name: params[name].detach().cpu().numpy().copy() for name in params.keys()}
    if flat_log is not None:
        model["scales"][:, 2] = flat_log
    cloud = dense_points(model)[0].astype(np.float64)
    _, metrics, _ = evaluate_cloud(cloud, load_trajectory(RunPaths(run)), gt, EvaluateConfig(gt_dir=str(gt.root)), work)
    return {k: metrics[k] for k in ("rmse_mm", "median_mm", "p90_mm", "scale") if k in metrics}
