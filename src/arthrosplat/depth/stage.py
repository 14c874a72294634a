"""The depth stage: keyframes → estimator → scale recovery → normals → ``RUN/depth/``."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.depth.config import DEFAULT_MODEL, ESTIMATORS, DepthConfig
from arthrosplat.depth.estimator import DepthEstimator, DepthPrediction, KeyframeViews, sample_bilinear
from arthrosplat.depth.fill import fill_depth
from arthrosplat.depth.normals import d2nt_normals, smooth_inverse_depth
from arthrosplat.depth.scale import ScaleFit, apply_scale, fit_scale, normalise_disparity
from arthrosplat.depth.stereo import StereoEstimator
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.io import atomic_dir, read_json, save_npy, write_json
from arthrosplat.options import ConfigError
from arthrosplat.run import DEPTH_KINDS, RunPaths, require_stage, run_stage

log = logging.getLogger(__name__)

#: A filled pixel's confidence is at most this share of ``min_confidence`` …
FILL_SHARE = 0.9
#: … reached with this much support (total bilateral weight, ≈ full-confidence pixels close by).
FULL_SUPPORT = 4.0


def make_estimator(conf: DepthConfig, model_flag: str = "--model") -> DepthEstimator:
    """The estimator ``conf`` asks for; ``auto`` falls back to stereo (one WARNING line) when Depth
    Anything does not load. ``model_flag``: the option of the running command that sets
    ``conf.model`` (``depth --model``, ``reconstruct --depth-model``), named in the messages."""
    if conf.estimator not in ESTIMATORS:
        raise ConfigError(f"unknown depth estimator {conf.estimator!r}; choose one of {', '.join(ESTIMATORS)}")
    if conf.estimator == "stereo":
        return StereoEstimator(conf.stereo)
    from arthrosplat.depth.anything import DepthAnythingEstimator

    try:
        return DepthAnythingEstimator(
            conf.model,
            device=conf.device,
            batch_size=conf.batch_size,
            allow_download=conf.allow_download,
            model_flag=model_flag,
        )
    except ArthrosplatError as exc:
        if conf.estimator == "depth-anything":
            raise
        log.debug("depth: Depth Anything did not load: %s", exc)
        log.warning(
            "depth: Depth Anything could not load %r, using the weight-free stereo estimator "
            "(weights: %s DIR or `hf download %s`; --debug says why; --estimator stereo skips the try)",
            conf.model,
            model_flag,
            DEFAULT_MODEL,
        )
        return StereoEstimator(conf.stereo)


def load_keyframe_views(paths: RunPaths) -> tuple[KeyframeViews, str]:
    """Gather the keyframes, their poses and the SLAM points each sees from a run folder.

    Returns the views and the SLAM unit (``"arbitrary"`` or ``"mm"``).
    """
    from arthrosplat.ingest import load_frames, load_mask
    from arthrosplat.ingest.user_masks import load_ignore_masks
    from arthrosplat.slam import load_sparse_map

    camera = Camera.load(paths.camera)
    mask = load_mask(paths)
    smap = load_sparse_map(paths)
    if len(smap.keyframe_indices) == 0:
        raise ArthrosplatError(f"the SLAM map in {paths.sparse_dir} has no keyframes; rerun `arthrosplat slam`")
    _, keyframe_images = load_frames(paths, smap.keyframe_indices)
    T_cam_world = invert_pose(smap.T_world_cam)
    sparse_uv, sparse_depth = [], []
    for k in range(len(smap.keyframe_indices)):
        rows = np.nonzero(smap.obs_keyframe == k)[0]
        X = smap.points[smap.obs_point[rows]] @ T_cam_world[k, :3, :3].T + T_cam_world[k, :3, 3]
        uv = smap.obs_uv[rows]
        keep = (
            (X[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        )
        sparse_uv.append(uv[keep].astype(np.float64))
        sparse_depth.append(X[keep, 2].astype(np.float64))
    views = KeyframeViews(
        frame_indices=np.asarray(smap.keyframe_indices, dtype=np.int64),
        images=keyframe_images,
        camera=camera,
        mask=mask.astype(bool),
        T_world_cam=np.asarray(smap.T_world_cam, dtype=np.float64),
        sparse_uv=sparse_uv,
        sparse_depth=sparse_depth,
        ignore=load_ignore_masks(paths, smap.keyframe_indices),
    )
    return views, smap.unit


@dataclass
class KeyframeDepth:
    """The stage's result for one keyframe: ``depth [H, W]`` float32 (SLAM units, 0 = invalid),
    ``confidence [H, W]`` float32, ``normals [H, W, 3]`` float32, the scale fit and what was applied,
    ``filled [H, W]`` bool: depth propagated into a hole (not measured)."""

    frame: int
    depth: np.ndarray
    confidence: np.ndarray
    normals: np.ndarray
    fit: ScaleFit
    applied: tuple[float, float]
    scale_from: int
    filled: np.ndarray


def fit_disparity(
    prediction: DepthPrediction, output: str, uv: np.ndarray, z: np.ndarray, mask: np.ndarray, conf: DepthConfig
) -> tuple[np.ndarray, ScaleFit]:
    """Prepare one keyframe's disparity (``[H, W]`` float64); fit its scale to SLAM depths ``z [n]`` at ``uv [n, 2]``.

    A depth estimator's output is turned into disparity ``1 / depth`` (where confident) so that the
    same fit reports how far its scale is from the SLAM scale (``A ≈ 1, B ≈ 0``).
    """
    values = np.asarray(prediction.values, dtype=np.float64)
    if output == "depth":
        usable = (values > 0) & np.isfinite(values) & (prediction.confidence >= conf.min_confidence) & mask
        disparity = np.where(usable, 1.0 / np.where(usable, values, 1.0), np.nan)
    else:
        disparity = np.where(mask & np.isfinite(values), values, np.nan)
        if conf.normalise_disparity:
            disparity = normalise_disparity(disparity, mask & np.isfinite(disparity)).astype(np.float64)
    d_points = sample_bilinear(disparity, uv) if len(uv) else np.zeros(0)
    fit = fit_scale(d_points, z, model=conf.scale_model, loss=conf.scale_loss, min_points=conf.min_points)
    return disparity, fit


def compute_depth(views: KeyframeViews, estimator: DepthEstimator, conf: DepthConfig) -> list[KeyframeDepth]:
    """Run ``estimator`` on every keyframe, recover scales, mask, and compute D2NT normals."""
    predictions = estimator.estimate(views)
    if len(predictions) != len(views):
        raise ValueError(f"estimator {estimator.name} returned {len(predictions)} maps for {len(views)} keyframes")
    prepared = [
        fit_disparity(p, estimator.output, uv, z, views.mask, conf)
        for p, uv, z in zip(predictions, views.sparse_uv, views.sparse_depth)
    ]
    fits = [fit for _, fit in prepared]
    own = [fit.points >= conf.min_points and np.isfinite(fit.A) and np.isfinite(fit.B) for fit in fits]
    if estimator.output == "disparity" and not any(own):
        raise ArthrosplatError(
            f"no keyframe sees {conf.min_points} or more SLAM points, so the depth scale cannot be recovered; "
            "lower --min-points or use --estimator stereo"
        )
    smoothing = conf.normals_smoothing
    if smoothing is None:
        smoothing = 3.0 if estimator.output == "depth" else 0.0
    results = []
    for k, ((disparity, fit), prediction) in enumerate(zip(prepared, predictions)):
        frame = int(views.frame_indices[k])
        if estimator.output == "depth":
            # already in SLAM units: the fit is reported, not applied
            depth = np.where(np.isfinite(prediction.values), prediction.values, 0.0).astype(np.float32)
            applied, source = (1.0, 0.0), k
        else:
            source = k if own[k] else min((j for j in range(len(fits)) if own[j]), key=lambda j: abs(j - k))
            applied = (fits[source].A, fits[source].B)
            if source != k:
                # this keyframe's own disparity under the nearest well-fitted keyframe's scale
                log.warning(
                    "depth: keyframe %d sees %d SLAM points (< %d); using keyframe %d's scale",
                    frame,
                    fit.points,
                    conf.min_points,
                    int(views.frame_indices[source]),
                )
            depth = apply_scale(disparity, *applied, model=conf.scale_model)
        # The user's ignored pixels (instruments) are no depth of the anatomy, whatever the estimator says.
        usable = views.mask if views.ignore is None else views.mask & ~views.ignore[k]
        confidence = np.where(usable, prediction.confidence, 0.0).astype(np.float32)
        depth = np.where(usable & (confidence >= conf.min_confidence) & (depth > 0), depth, 0.0).astype(np.float32)
        filled = np.zeros(depth.shape, bool)
        if conf.fill_radius > 0:
            depth, support = fill_depth(
                depth,
                confidence,
                depth > 0,
                usable,
                views.images[k],
                radius=max(1, round(conf.fill_radius * depth.shape[1])),
            )
            filled = support > 0
            # Filled pixels stay below min_confidence, so that the confidence map alone says which
            # depth was measured (≥ min_confidence) and which propagated (depth > 0, below it).
            confidence = np.where(
                filled, FILL_SHARE * conf.min_confidence * np.clip(support / FULL_SUPPORT, 0.0, 1.0), confidence
            ).astype(np.float32)
        normals = d2nt_normals(
            smooth_inverse_depth(depth, smoothing),
            views.camera,
            sharpness=conf.normals_sharpness,
            refine=conf.normals_refine,
        )
        results.append(
            KeyframeDepth(frame, depth, confidence, normals, fit, applied, int(views.frame_indices[source]), filled)
        )
    return results


def refine_results(
    paths: RunPaths, views: KeyframeViews, results: list[KeyframeDepth], conf: DepthConfig, output: str
) -> dict:
    """Refine the keyframes jointly with ``results``' depth (:func:`arthrosplat.depth.refine.refine_keyframes`)
    and replace each result's depth (and normals) by its corrected depth, in place; returns the
    refinement's summary. The refined poses and map points are reported, not written."""
    from arthrosplat.depth.refine import refine_keyframes
    from arthrosplat.slam import load_sparse_map

    smap = load_sparse_map(paths)
    depth = np.stack([r.depth for r in results])
    outcome = refine_keyframes(
        views.camera.K,
        smap.T_world_cam,
        depth,
        smap.points,
        smap.obs_keyframe,
        smap.obs_point,
        smap.obs_uv,
        confidence=np.stack([r.confidence for r in results]),
    )
    smoothing = conf.normals_smoothing
    if smoothing is None:
        smoothing = 3.0 if output == "depth" else 0.0  # as compute_depth
    for r, corrected in zip(results, outcome.apply(depth)):
        r.depth = corrected
        r.normals = d2nt_normals(
            smooth_inverse_depth(corrected, smoothing),
            views.camera,
            sharpness=conf.normals_sharpness,
            refine=conf.normals_refine,
        )
    moved = np.linalg.norm(outcome.T_world_cam[:, :3, 3] - smap.T_world_cam[:, :3, 3], axis=1)
    log.info(
        "depth: keyframes refined in %d iterations (dense RMS %.4f -> %.4f)", outcome.iterations, *outcome.dense_rms
    )
    return {**outcome.to_dict(), "keyframe_shift_max": float(moved.max()) if len(moved) else 0.0}


def main(
    conf: DepthConfig,
    paths: RunPaths,
    *,
    force: bool = False,
    estimator: DepthEstimator | None = None,
    model_flag: str = "--model",
) -> dict[str, Any]:
    """Run the depth stage on a run folder; returns the summary written to ``RUN/depth/summary.json``.

    A finished stage with the same configuration is kept unless ``force``. ``estimator``: any
    :class:`DepthEstimator` instead of the one ``conf.estimator`` names (its ``name`` goes into
    the stage record and the summary), e.g. a model of one's own. The estimator is built (its
    weights loaded) before any record is removed, so missing weights leave the run as it was.
    ``model_flag``: the calling command's option for ``conf.model``, named in the messages.
    """
    config = asdict(conf)
    if not conf.refine:
        del config["refine"]  # records of runs without the refinement stay as they were
    if estimator is not None:
        config["estimator"] = estimator.name
    return run_stage(
        "depth",
        conf,
        paths,
        force=force,
        record_config=config,
        prepare=lambda: estimator if estimator is not None else make_estimator(conf, model_flag),
        execute=lambda chosen: _depth(conf, paths, chosen),
    )


def _depth(conf: DepthConfig, paths: RunPaths, estimator: DepthEstimator) -> tuple[dict[str, Any], list[Path]]:
    """Estimate, scale and write every keyframe's depth; returns the summary and the folder written."""
    views, unit = load_keyframe_views(paths)
    log.info("depth: %d keyframes with the %s estimator", len(views), estimator.name)
    results = compute_depth(views, estimator, conf)
    refined = refine_results(paths, views, results, conf, estimator.output) if conf.refine else None
    summary: dict[str, Any] = {
        "estimator": estimator.name,
        "estimator_requested": conf.estimator,
        "model": conf.model if estimator.name == "depth-anything" else None,
        "output": estimator.output,
        "unit": unit,
        "scale_model": conf.scale_model,
        "scale_loss": conf.scale_loss,
        "normalise_disparity": conf.normalise_disparity if estimator.output == "disparity" else None,
        "scale_applied": estimator.output == "disparity",
        "min_confidence": conf.min_confidence,
        "fill_radius": conf.fill_radius,
        "keyframes": [
            {
                "frame": r.frame,
                **r.fit.to_dict(),
                "applied_A": r.applied[0],
                "applied_B": r.applied[1],
                "scale_from": r.scale_from,
                "valid_share": float((r.depth > 0).sum() / max(views.mask.sum(), 1)),
                "measured_share": float(((r.depth > 0) & ~r.filled).sum() / max(views.mask.sum(), 1)),
                "filled_share": float(r.filled.sum() / max(views.mask.sum(), 1)),
                "mean_confidence": float(r.confidence[views.mask].mean()) if views.mask.any() else 0.0,
            }
            for r in results
        ],
    }
    summary["flagged"] = [entry["frame"] for entry in summary["keyframes"] if entry["flags"]]
    if refined is not None:
        summary["refine"] = refined
    with atomic_dir(paths.depth_dir) as tmp:
        for r in results:
            save_npy(paths.depth_array("depth", r.frame, tmp), r.depth)
            save_npy(paths.depth_array("confidence", r.frame, tmp), r.confidence)
            save_npy(paths.depth_array("normals", r.frame, tmp), r.normals)
        write_json(tmp / paths.depth_summary.name, summary)
    log.info("depth: wrote %d keyframes to %s (%d flagged)", len(results), paths.depth_dir, len(summary["flagged"]))
    return summary, [paths.depth_dir]


def load_depth(paths: RunPaths) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read the depth stage's artefacts back (for the splat stage and the evaluation).

    Returns ``frames [K]`` int64 keyframe input indices, ``depth [K, H, W]`` float32 (SLAM units,
    0 = invalid), ``confidence [K, H, W]`` float32 0..1, ``normals [K, H, W, 3]`` float32 camera frame.
    """
    from arthrosplat.io import load_npy

    require_stage(paths, "depth")
    summary = read_json(paths.depth_summary, "depth summary")
    frames = np.array([entry["frame"] for entry in summary["keyframes"]], dtype=np.int64)
    arrays = (
        {
            name: np.stack([load_npy(paths.depth_array(name, int(f)), f"{name} of keyframe {f}") for f in frames])
            for name in DEPTH_KINDS
        }
        if len(frames)
        else {
            "depth": np.zeros((0, 0, 0), np.float32),
            "confidence": np.zeros((0, 0, 0), np.float32),
            "normals": np.zeros((0, 0, 0, 3), np.float32),
        }
    )
    return frames, arrays["depth"], arrays["confidence"], arrays["normals"]
