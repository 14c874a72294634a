"""The ``slam`` stage entry: ingest artefacts in the run folder → sparse map, trajectory, tracks."""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import AUTO_CAMERA, Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import write_tum
from arthrosplat.io import save_npz, write_json
from arthrosplat.run import RunPaths, run_stage
from arthrosplat.slam.autocalib import AutoIntrinsics, self_calibrate
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.sparse_map import save_sparse_map
from arthrosplat.slam.state import NoMapError
from arthrosplat.slam.system import run_slam

log = logging.getLogger(__name__)

STAGE = "slam"


def main(conf: SlamConfig, paths: RunPaths, *, force: bool = False) -> dict[str, Any]:
    """Run SLAM on the ingested frames of ``paths``; return the summary written to ``slam.json``.

    Writes ``sparse/`` (COLMAP binary model of the keyframes), ``trajectory.tum`` (every
    registered frame, camera→world, timestamp = input index / fps), ``keyframes.json``,
    ``tracks.npz``, ``slam.json`` and the stage record. A finished slam stage with the same
    configuration is kept (``force`` reruns it).

    Raises:
        ArthrosplatError: an unusable setting, no finished ingest, or no frame pair from which a map could be
            initialised (the summary then names the lost frames and why).
    """
    return run_stage(
        STAGE,
        conf,
        paths,
        force=force,
        record_config=record_config(conf),
        prepare=lambda: _prepare(conf, paths),
        execute=lambda p: _slam(conf, paths, p),
    )


def record_config(conf: SlamConfig) -> dict[str, Any]:
    """The configuration a finished slam stage is recognised by: ``conf``'s fields, ``auto_k1``
    only when set (so the records of runs made before the option still count as finished)."""
    config = dataclasses.asdict(conf)
    if not conf.auto_k1:
        del config["auto_k1"]
    return config


@dataclass
class _Prepared:
    """What :func:`_prepare` loaded (and, for ``--camera auto``, estimated) before any record is removed."""

    camera: Camera
    frames_index: dict[str, Any]
    indices: np.ndarray  # [N] input frame indices
    images: np.ndarray  # [N, H, W, 3] uint8
    mask: np.ndarray  # [H, W] bool
    ignore: np.ndarray | None  # [N, H, W] bool
    load_seconds: float
    calibrate_seconds: float  # the self-calibration's (its SLAM runs), 0 without --camera auto
    auto: AutoIntrinsics | None  # the self-calibration of --camera auto (its SLAM result included)
    held: dict[str, Any] | None = None  # --auto-k1's second pass: the first pass's estimate, held


def _prepare(conf: SlamConfig, paths: RunPaths) -> _Prepared:
    """Load the ingested frames; with ``--camera auto`` self-calibrate the focal length here, so
    that a motion which cannot determine it is refused before any finished record is removed."""
    from arthrosplat.ingest import load_frames, load_mask, read_frames_index
    from arthrosplat.ingest.user_masks import load_ignore_masks

    frames_index = read_frames_index(paths)
    intrinsics = frames_index.get("intrinsics", {})
    held = intrinsics.get("estimate")  # ingest undistorted with the first pass's estimate
    auto = intrinsics.get("source") == AUTO_CAMERA and held is None
    if conf.auto_k1 and intrinsics.get("source") != AUTO_CAMERA:
        raise ArthrosplatError("--auto-k1 needs --camera auto (it self-calibrates k1 with the focal length)")
    if auto:
        camera = Camera.from_dict(intrinsics.get("provisional"), source=f"{paths.frames_index} intrinsics.provisional")
    else:
        camera = Camera.load(paths.camera)
    if camera.has_distortion:
        raise ArthrosplatError(f"{paths.camera} has distortion; rerun ingest without --no-undistort")
    t_load = time.perf_counter()
    indices, images = load_frames(paths)
    mask = load_mask(paths)
    ignore = load_ignore_masks(paths, indices)
    load_seconds = time.perf_counter() - t_load
    if len(indices) < 2:
        raise ArthrosplatError(f"slam needs at least 2 frames, {paths.root} has {len(indices)}")
    if images.shape[1:3] != (camera.height, camera.width) or mask.shape != images.shape[1:3]:
        raise ArthrosplatError(f"frames, mask and {paths.camera} disagree in size; rerun ingest with --force")
    estimate = None
    t_calibrate = time.perf_counter()
    if auto:
        bad = frames_index.get("bad_frames", ())
        estimate = self_calibrate(
            indices, images, mask, camera, conf, bad_frames=bad, ignore=ignore, refine_k1=conf.auto_k1
        )
        camera = estimate.camera
    calibrate_seconds = time.perf_counter() - t_calibrate
    return _Prepared(
        camera, frames_index, indices, images, mask, ignore, load_seconds, calibrate_seconds, estimate, held
    )


def _slam(conf: SlamConfig, paths: RunPaths, prepared: _Prepared) -> tuple[dict[str, Any], list[Path]]:
    """Run SLAM and write its artefacts; returns ``slam.json``'s summary and the paths written."""
    camera, frames_index, indices = prepared.camera, prepared.frames_index, prepared.indices
    fps = float(frames_index["fps"])
    load_seconds = prepared.load_seconds
    t_run = time.perf_counter()
    try:
        if prepared.auto is not None:
            result = prepared.auto.result  # the self-calibration's last SLAM ran with this camera
        else:
            result = run_slam(
                indices,
                prepared.images,
                prepared.mask,
                camera,
                conf,
                bad_frames=frames_index.get("bad_frames", ()),
                ignore=prepared.ignore,
            )
    except NoMapError as exc:
        reasons: dict[str, int] = {}
        for reason in exc.lost.values():
            reasons[reason] = reasons.get(reason, 0) + 1
        raise ArthrosplatError(
            f"slam could not initialise a map from the {len(indices)} frames of {paths.root} "
            f"(lost: {reasons or 'none'}); the camera needs to translate, not only rotate, and the "
            f"frames need texture"
        ) from None
    slam_seconds = time.perf_counter() - t_run + prepared.calibrate_seconds

    registered = np.array(sorted(result.registered), dtype=np.int64)
    T = np.stack([result.registered[int(f)] for f in registered])
    smap = result.sparse_map
    save_sparse_map(paths, smap, camera.without_distortion())  # --auto-k1: the map is in the undistorted frames
    write_tum(paths.trajectory, registered / fps, T)
    write_json(
        paths.keyframes,
        {
            "keyframes": smap.keyframe_indices.tolist(),
            "reasons": result.keyframe_reasons,
            "criteria": {
                "similarity": conf.keyframe_similarity,
                "motion_px": conf.keyframe_motion_px,
                "min_gap": conf.keyframe_min_gap,
            },
        },
    )
    save_npz(paths.tracks, **result.tracks)
    lost_by_reason: dict[str, list[int]] = {}
    for frame, reason in result.lost.items():
        lost_by_reason.setdefault(reason, []).append(frame)
    summary = {
        **result.stats,
        "unit": smap.unit,
        "registered_fraction": round(len(registered) / len(indices), 6),
        "lost": [{"index": f, "reason": r} for f, r in result.lost.items()],
        "lost_by_reason": {r: len(v) for r, v in lost_by_reason.items()},
        "frames_per_second": round(len(indices) / slam_seconds, 3),
        "tracking_pose_frames_per_second": round(
            len(indices)
            / max(
                result.stats["timings_s"]["tracking"]
                + result.stats["timings_s"]["pose"]
                + result.stats["timings_s"]["quality"],
                1e-9,
            ),
            3,
        ),
        "tracking_pose_frames_per_cpu_second": round(len(indices) / max(result.stats["tracking_pose_cpu_s"], 1e-9), 3),
        "seconds": {"load": round(load_seconds, 3), "slam": round(slam_seconds, 3)},
        "intrinsics": _intrinsics_record(prepared, camera),
    }
    if result.lost:
        log.warning(
            "slam: %d of %d frames not registered (%s)",
            len(result.lost),
            len(indices),
            ", ".join(f"{r}: {len(v)}" for r, v in lost_by_reason.items()),
        )
    outputs = [paths.sparse_dir, paths.trajectory, paths.keyframes, paths.tracks, paths.slam_summary]
    if prepared.auto is not None:
        camera.save(paths.camera)  # the working camera of every later stage: the self-calibrated one
        outputs.append(paths.camera)
    if prepared.held is not None:  # --auto-k1's second pass: the input's camera, for other videos
        Camera.from_dict(prepared.held.get("native_camera"), source="the estimate").save(paths.native_camera)
        outputs.append(paths.native_camera)
    write_json(paths.slam_summary, summary)
    return summary, outputs


def _intrinsics_record(prepared: _Prepared, camera: Camera) -> dict[str, Any]:
    """``slam.json``'s ``intrinsics``: the self-calibration (with the input's ``native_camera``, the
    lens included), the first pass's estimate held in ``--auto-k1``'s second, or the given camera."""
    if prepared.held is not None:
        return {**prepared.held, "held": True}
    if prepared.auto is None:
        return {"source": "given", **camera.to_dict()}
    native = Camera.from_dict(prepared.frames_index["native_camera"], source="frames.json native_camera")
    return {**prepared.auto.record(), "native_camera": camera.resized(native.width, native.height).to_dict()}
