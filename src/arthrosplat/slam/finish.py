"""The end of a SLAM run: keep the segment that registered most frames, merge the others into it,
bundle-adjust it globally, localise every tracked frame against the final map, place the frames
before its first keyframe by tracking backwards, and assemble the :class:`SlamResult`.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from arthrosplat.geometry import invert_pose
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.localise import pnp_on_map
from arthrosplat.slam.merge import merge_segments
from arthrosplat.slam.segment import Segment
from arthrosplat.slam.sparse_map import SparseMap
from arthrosplat.slam.state import NoMapError, SlamInputs, SlamResult, TrackingState
from arthrosplat.slam.tracking import inside_mask, normalise_illumination, to_gray

log = logging.getLogger(__name__)


def finish(ctx: SlamInputs, st: TrackingState) -> SlamResult:
    """Keep the segment that registered the most frames, merge into it the segments that
    relocalise there, bundle-adjust it globally and localise every tracked frame against the final map."""
    conf, indices, lost = ctx.conf, ctx.indices, st.lost
    best = max(st.segments, key=lambda s: len(s.poses) if s.initialised else -1)
    others = [s for s in st.segments if s is not best and s.initialised]
    merged = merge_segments(best, others, conf, ctx.fov_track_mask)
    for s in st.segments:
        frames = set(s.frame_tracks) | set(s.poses) | set(s.init_failed)
        for f in frames:
            if s is not best and s not in merged and f not in lost:
                lost[f] = "other-segment"
    for f in best.init_failed:
        if f not in best.poses:
            lost.setdefault(f, "initialising")
    if not best.initialised:
        for f in indices:
            lost.setdefault(int(f), "initialising")
        raise NoMapError(len(indices), lost)

    best.bundle(None, conf.global_ba_iterations, timing="global_ba", tolerance=conf.global_ba_tolerance)
    # Again after the outlier filter of the first pass.
    best.bundle(None, conf.global_ba_refine_iterations, timing="global_ba", tolerance=conf.global_ba_tolerance)

    t0 = time.perf_counter()
    smap, new_row = best.sparse_map()
    registered = final_localisation(best, conf, smap, new_row)
    registered.update(track_backwards(ctx, smap, lost, registered))
    st.add_time("final_localisation", t0)
    for f in indices:
        f = int(f)
        if f not in registered and f not in lost:
            lost[f] = "tracking"
    for f in registered:
        lost.pop(f, None)

    errors = smap.reprojection_errors(ctx.camera.K)
    stats = {
        "frames_total": int(len(indices)),
        "frames_registered": len(registered),
        "frames_lost": len(lost),
        "keyframes": int(len(smap.keyframe_indices)),
        "points": int(len(smap.points)),
        "observations": int(len(smap.obs_point)),
        "mean_reprojection_error_px": float(errors.mean()) if len(errors) else None,
        "median_reprojection_error_px": float(np.median(errors)) if len(errors) else None,
        "segments": len([s for s in st.segments if s.initialised]),
        "segments_merged": len(merged),
        "relocalisations": st.relocalisations,
        "relocalisations_by": dict(st.relocalisation_kinds),
        "reinitialisations": st.reinitialisations,
        "keyframe_reasons": st.keyframe_reasons,
        "timings_s": {k: round(v, 3) for k, v in st.timings.items()},
        "tracking_pose_cpu_s": round(st.cpu_front_end, 3),
    }
    return SlamResult(
        registered={f: invert_pose(T) for f, T in sorted(registered.items())},
        lost=dict(sorted(lost.items())),
        sparse_map=smap,
        keyframe_reasons=list(best.kf_reasons),
        tracks=track_arrays(best, new_row),
        stats=stats,
    )


def final_localisation(seg: Segment, conf: SlamConfig, smap: SparseMap, new_row: np.ndarray) -> dict[int, np.ndarray]:
    """Every tracked frame's pose against the final map (keyframes keep their BA pose)."""
    registered: dict[int, np.ndarray] = {}
    kf_pose = {int(f): invert_pose(T) for f, T in zip(smap.keyframe_indices, smap.T_world_cam)}
    points = smap.points
    for f, (ids, uv) in sorted(seg.frame_tracks.items()):
        if f in kf_pose:
            registered[f] = kf_pose[f]
            continue
        p = seg.track_point.view[ids]
        rows = np.where(p >= 0, new_row[np.maximum(p, 0)], -1)
        sel = rows >= 0
        est = pnp_on_map(seg.K, points[rows[sel]], uv[sel], seg.poses.get(f), conf)
        if est is not None:
            registered[f] = est.T_cam_world
    return registered


def track_backwards(
    ctx: SlamInputs, smap: SparseMap, lost: dict[int, str], registered: dict[int, np.ndarray]
) -> dict[int, np.ndarray]:
    """Poses ``T_cam_world [4, 4]`` of the frames before the map's first keyframe, which tracking
    passed while it was still looking for an initial pair (``initialising``).

    The first keyframe's map points are tracked backwards frame by frame from it, and each frame is
    localised by PnP-RANSAC on them, as forward tracking does, until a frame cannot be placed. The
    anchor moves to the current frame when fewer than half of its tracks survive.
    """
    conf = ctx.conf
    if not len(smap.keyframe_indices):
        return {}
    first = int(np.argmin(smap.keyframe_indices))
    first_frame = int(smap.keyframe_indices[first])
    position = {int(f): i for i, f in enumerate(ctx.indices)}
    before = [f for f in sorted(position, reverse=True) if f < first_frame and lost.get(f) == "initialising"]
    if not before:
        return {}
    seen = smap.obs_keyframe == first
    points, uv = smap.points[smap.obs_point[seen]], smap.obs_uv[seen].astype(np.float64)

    def prepared(frame: int) -> Any:
        i = position[frame]
        gray_n = normalise_illumination(to_gray(ctx.images[i]), ctx.mask, conf.illumination)
        return ctx.tracker.prepare(gray_n)

    def trackable(frame: int) -> np.ndarray:
        ignore = None if ctx.ignore is None else ctx.ignore[position[frame]]
        return ctx.fov_track_mask if ignore is None else ctx.fov_track_mask & ~ignore

    anchor, anchor_uv, anchor_points = prepared(first_frame), uv, points
    last_uv, last_pose = uv, registered.get(first_frame)
    placed: dict[int, np.ndarray] = {}
    for frame in before:
        if frame != first_frame - len(placed) - 1:
            break  # a gap (a dark or blurred frame): tracking cannot bridge it
        current = prepared(frame)
        moved, ok = ctx.tracker.track(anchor, current, anchor_uv, last_uv)
        ok &= inside_mask(trackable(frame), moved)
        est = pnp_on_map(ctx.camera.K, anchor_points[ok], moved[ok], last_pose, conf)
        if est is None:
            break
        placed[frame] = last_pose = est.T_cam_world
        log.debug(
            "slam: frame %d placed backwards, %d of %d tracks inliers",
            frame,
            int(np.count_nonzero(est.inliers)),
            int(ok.sum()),
        )
        keep = np.flatnonzero(ok)[est.inliers]
        if len(keep) < 0.5 * len(anchor_uv):
            anchor, anchor_uv, anchor_points, last_uv = current, moved[keep], anchor_points[keep], moved[keep]
        else:
            last_uv = np.where(ok[:, None], moved, last_uv)
    if placed:
        log.info("slam: %d frames before the first keyframe placed by tracking backwards", len(placed))
    return placed


def track_arrays(seg: Segment, new_row: np.ndarray) -> dict[str, np.ndarray]:
    """``frame``, ``track``, ``uv`` and ``point`` (row in the final map, −1 without) of every tracked
    position of ``seg`` (see :class:`SlamResult`)."""
    frames, tracks, uvs, points = [], [], [], []
    for f, (ids, uv) in sorted(seg.frame_tracks.items()):
        frames.append(np.full(len(ids), f, dtype=np.int64))
        tracks.append(ids)
        uvs.append(uv.astype(np.float32))
        p = seg.track_point.view[ids]
        points.append(np.where(p >= 0, new_row[np.maximum(p, 0)], -1))
    return {
        "frame": np.concatenate(frames) if frames else np.zeros(0, np.int64),
        "track": np.concatenate(tracks).astype(np.int64) if tracks else np.zeros(0, np.int64),
        "uv": np.concatenate(uvs) if uvs else np.zeros((0, 2), np.float32),
        "point": np.concatenate(points).astype(np.int64) if points else np.zeros(0, np.int64),
    }
