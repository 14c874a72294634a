"""The SLAM loop: track → localise → keyframe → triangulate → local BA, then global BA.

The functional core of the stage (:func:`run_slam`) works on arrays in memory and knows
nothing of run folders. It processes frames in input order:

1. *Quality*: a frame too dark or far blurrier than its recent predecessors is skipped and
   reported lost; tracking resumes from the last good frame.
2. *Tracking*: points move by the :class:`~arthrosplat.slam.tracking.PointTracker` from the
   previous good frame, guided by a constant-velocity prediction.
3. *Initialisation*: until a map exists, the tracks since a reference frame are tested for a
   two-view initialisation with enough parallax.
4. *Localisation*: PnP-RANSAC on tracked map points. On failure, relocalisation tracks the
   recent keyframes' map points into the frame directly, then matches descriptors of the
   frame to all keyframes' map points (``slam.localise``, ``slam.relocalise``); after
   ``reinit_after`` consecutive failures a new map (segment, ``slam.segment``) is started.
5. *Keyframes* by point-set similarity (share of the last keyframe's tracks still tracked) and
   mean pixel motion of those shared tracks; at a keyframe new points are sampled, tracks seen
   in two keyframes triangulated, and a sliding window of keyframes bundle-adjusted.
6. *Finish* (``slam.finish``): the other segments that relocalise in the largest are merged
   into it by a similarity (``slam.merge``), then global BA over all its keyframes, point
   filtering, and every tracked frame re-localised against the final map.

This module is the loop and one function per phase of a frame; what the phases read and carry is
``slam.state`` (:class:`~arthrosplat.slam.state.SlamInputs`,
:class:`~arthrosplat.slam.state.TrackingState`), the map they build ``slam.segment``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Collection
from typing import Any

import cv2
import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.geometry import invert_pose
from arthrosplat.progress import progress_bar
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.finish import finish
from arthrosplat.slam.localise import (
    localise_pending,
    pnp_on_map,
    relocalise_from_descriptors,
    relocalise_from_keyframes,
)
from arthrosplat.slam.multiview import initialise_two_view, project
from arthrosplat.slam.segment import Segment
from arthrosplat.slam.state import Located, SlamInputs, SlamResult, TrackingState
from arthrosplat.slam.tracking import (
    LKTracker,
    PointTracker,
    excluded_pixels,
    inside_mask,
    normalise_illumination,
    sample_points,
    to_gray,
)

log = logging.getLogger(__name__)


def run_slam(
    indices: np.ndarray,
    images: np.ndarray,
    mask: np.ndarray,
    camera: Camera,
    conf: SlamConfig,
    tracker: PointTracker | None = None,
    progress: bool = True,
    bad_frames: Collection[int] = (),
    ignore: np.ndarray | None = None,
) -> SlamResult:
    """Run monocular SLAM on a frame sequence.

    Args:
        indices: ``[N]`` int64 input frame indices, increasing.
        images: ``[N, H, W, 3]`` uint8 RGB frames at the camera's resolution (undistorted).
        mask: ``[H, W]`` bool field of view.
        camera: working-resolution pinhole camera.
        conf: settings.
        tracker: point tracker (default :class:`LKTracker` from ``conf``).
        progress: show a progress bar.
        bad_frames: input indices of blurred or turbulent frames (``frames.json``): never keyframes.
        ignore: ``[N, H, W]`` bool, True where the user's masks say ignore; with
            ``conf.exclude_speculars`` tracks also avoid specular highlights (``tracking.excluded_pixels``).

    Raises:
        NoMapError: no frame pair gave a two-view initialisation.
    """
    if tracker is None:
        tracker = LKTracker(window=conf.lk_window, levels=conf.lk_levels, fb_threshold_px=conf.fb_threshold_px)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * conf.border_px + 1, 2 * conf.border_px + 1))
    fov_track_mask = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
    ctx = SlamInputs(
        indices, images, mask, fov_track_mask, camera, conf, tracker, frozenset(int(f) for f in bad_frames), ignore
    )
    timings = {
        "quality": 0.0,
        "tracking": 0.0,
        "pose": 0.0,
        "mapping": 0.0,
        "bundle_adjustment": 0.0,
        "relocalisation": 0.0,
        "global_ba": 0.0,
        "final_localisation": 0.0,
    }
    seg = Segment(conf, camera, timings)
    st = TrackingState(
        seg=seg, track_mask=fov_track_mask, segments=[seg], timings=timings, sharpness=deque(maxlen=conf.blur_history)
    )

    # Pass ``disable`` only to switch the bar off, so that TQDM_DISABLE (the CLI's -q) still applies.
    bar_options = {} if progress else {"disable": True}
    for i in progress_bar(range(len(indices)), desc="slam", unit="frame", **bar_options):
        frame = int(indices[i])
        ignore_i = None if ignore is None else ignore[i]
        if conf.exclude_speculars:
            st.track_mask = fov_track_mask & ~excluded_pixels(images[i], mask, ignore_i)
        elif ignore_i is not None:
            st.track_mask = fov_track_mask & ~ignore_i
        else:
            st.track_mask = fov_track_mask
        gray = _check_quality(ctx, st, frame, images[i])
        if gray is None:
            continue
        t0 = time.perf_counter()
        c0 = time.process_time()
        gray_n = normalise_illumination(gray, mask, conf.illumination)
        prepared = tracker.prepare(gray_n)
        if st.prev is None:
            _start_reference(ctx, st, frame, gray_n, prepared)
            st.add_time("tracking", t0, c0)
            continue
        ids, uv, T_pred = _track(ctx, st, frame, prepared)
        st.add_time("tracking", t0, c0)
        if not st.seg.initialised:
            _initialise(ctx, st, frame, ids, uv, gray_n, prepared)
            continue
        located = _localise(ctx, st, frame, ids, uv, T_pred, gray_n, prepared)
        if located is not None:
            _keyframe_decision(ctx, st, frame, located, images[i], gray_n, prepared)
    return finish(ctx, st)


def _check_quality(ctx: SlamInputs, st: TrackingState, frame: int, rgb: np.ndarray) -> np.ndarray | None:
    """The frame's grey image ``[H, W]``, or ``None`` (and the frame lost) when it is too dark or blurred."""
    conf = ctx.conf
    t0 = time.perf_counter()
    c0 = time.process_time()
    gray = to_gray(rgb)
    brightness, sharp = _frame_quality(gray, ctx.mask)
    st.add_time("quality", t0, c0)
    if brightness < conf.dark_threshold:
        st.lost[frame] = "dark"
        return None
    if len(st.sharpness) >= conf.blur_min_history and sharp < conf.blur_ratio * float(np.median(st.sharpness)):
        st.lost[frame] = "blurred"
        return None
    st.sharpness.append(sharp)
    return gray


def _frame_quality(gray: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Mean grey level and variance of the Laplacian inside the field of view."""
    inside = gray[mask]
    lap = cv2.Laplacian(gray, cv2.CV_32F)[mask]
    return float(inside.mean()) if inside.size else 0.0, float(lap.var()) if lap.size else 0.0


def _start_reference(ctx: SlamInputs, st: TrackingState, frame: int, gray_n: np.ndarray, prepared: Any) -> None:
    """Make ``frame`` the initialisation reference of the current segment, with fresh tracks."""
    conf = ctx.conf
    uv = sample_points(gray_n, st.track_mask, np.zeros((0, 2)), conf.max_points, conf.min_point_distance_px)
    ids = st.seg.new_tracks(len(uv))
    st.set_previous(prepared, ids, uv, frame)
    st.ref_frame, st.ref_ids, st.ref_uv = frame, ids, uv
    st.set_anchor(prepared, ids, uv)
    st.seg.frame_tracks[frame] = (ids, uv)


def _track(
    ctx: SlamInputs, st: TrackingState, frame: int, prepared: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Follow the previous frame's tracks into ``frame``.

    Returns the surviving track ids ``[n]``, their pixels ``[n, 2]`` and the constant-velocity
    prediction of the frame's ``T_cam_world [4, 4]`` (``None`` without two registered frames).
    """
    seg, conf = st.seg, ctx.conf
    prev_ids, prev_uv = st.prev_ids, st.prev_uv
    # Constant-velocity prediction from the last two registered consecutive frames.
    T_pred = None
    if st.prev_frame in seg.poses:
        T_pred = seg.poses[st.prev_frame]
        before = seg.poses.get(st.prev_frame - 1)
        if before is not None and frame == st.prev_frame + 1:
            T_pred = seg.poses[st.prev_frame] @ invert_pose(before) @ seg.poses[st.prev_frame]
    guess = None
    if T_pred is not None and len(prev_ids):
        sel, pts, _ = seg.map_correspondences(prev_ids, prev_uv)
        if len(sel) >= conf.prediction_min_points:
            proj, z = project(ctx.camera.K, T_pred, pts)
            flow = np.median(proj - prev_uv[sel], axis=0)
            guess = prev_uv + flow
            okz = (z > 0) & np.all(np.isfinite(proj), axis=1)
            guess[sel[okz]] = proj[okz]
    if guess is None:
        guess = prev_uv
    anchor_ids = st.anchor_ids
    pos = np.minimum(np.searchsorted(anchor_ids, prev_ids), max(len(anchor_ids) - 1, 0))
    if len(prev_ids) and np.array_equal(anchor_ids[pos], prev_ids):
        uv, ok = ctx.tracker.track(st.anchor, prepared, st.anchor_uv[pos], guess)
    else:  # tracks born after the anchor (not expected): follow them frame to frame
        uv, ok = ctx.tracker.track(st.prev, prepared, prev_uv, guess)
    ok &= inside_mask(st.track_mask, uv)
    return prev_ids[ok], uv[ok], T_pred


def _initialise(
    ctx: SlamInputs, st: TrackingState, frame: int, ids: np.ndarray, uv: np.ndarray, gray_n: np.ndarray, prepared: Any
) -> None:
    """Try a two-view initialisation between the reference and ``frame``; restart the reference
    when too few of its tracks survive."""
    conf, seg = ctx.conf, st.seg
    t0 = time.perf_counter()
    ref_pos = {int(t): j for j, t in enumerate(st.ref_ids)}
    ref_sel = np.array([ref_pos[int(t)] for t in ids], dtype=np.int64)
    seg.frame_tracks[frame] = (ids, uv)
    st.set_previous(prepared, ids, uv, frame)
    # Before the map exists keyframes are far apart (waiting for parallax), so tracks
    # are followed frame to frame: the view may rotate too much for the reference's patches.
    st.set_anchor(prepared, ids, uv)
    if len(ids) < max(conf.init_min_tracks, conf.init_min_track_share * len(st.ref_ids)):
        # Too few tracks survived since the reference: restart it here.
        seg.init_failed.extend(f for f in seg.frame_tracks if f != frame)
        seg.frame_tracks.clear()
        _start_reference(ctx, st, frame, gray_n, prepared)
        st.add_time("mapping", t0)
        return
    disp = np.median(np.linalg.norm(uv - st.ref_uv[ref_sel], axis=1)) if len(ids) else 0.0
    init = None
    if disp > conf.init_min_displacement_px and frame not in ctx.bad_frames:
        init = initialise_two_view(
            ctx.camera.K,
            st.ref_uv[ref_sel],
            uv,
            threshold_px=conf.init_threshold_px,
            min_parallax_deg=conf.min_parallax_deg,
            min_median_parallax_deg=conf.init_min_median_parallax_deg,
            min_points=conf.init_min_points,
            seed=conf.seed,
        )
    if init is not None:
        _initialise_map(
            seg,
            init,
            ids,
            st.ref_ids,
            st.ref_uv,
            ref_sel,
            uv,
            st.ref_frame,
            frame,
            ctx.images,
            ctx.indices,
            prepared,
            gray_n,
        )
        st.last_kf_frame = frame
        st.count_keyframes("init", 2)
        # Sample fresh tracks at the new keyframe so the map keeps growing.
        _resample(seg, conf, gray_n, st.track_mask, frame)
        st.prev_ids, st.prev_uv = seg.frame_tracks[frame]
        st.set_anchor(prepared, st.prev_ids, st.prev_uv)
        localise_pending(seg, conf)
    st.add_time("mapping", t0)


def _initialise_map(
    seg: Segment, init, ids, ref_ids, ref_uv, ref_sel, uv, ref_frame, frame, images, indices, prepared, gray_n
) -> None:
    """Turn a two-view initialisation into the first two keyframes and their points."""
    good = init.good
    T0 = np.eye(4)
    T1 = init.T_cam1_cam0
    rgb_ref = images[int(np.searchsorted(indices, ref_frame))]
    rgb_cur = images[int(np.searchsorted(indices, frame))]
    # Points for the good tracks, then the keyframes observe them.
    rows = seg.points.extend(init.points[good])
    seg.point_alive.extend(np.ones(len(rows), dtype=bool))
    h, w = rgb_cur.shape[:2]
    c = np.clip(uv[good, 0].astype(int), 0, w - 1)
    r = np.clip(uv[good, 1].astype(int), 0, h - 1)
    seg.colors.extend(rgb_cur[r, c])
    seg.track_point.data[ids[good]] = rows
    seg.initialised = True
    seg.poses[ref_frame] = T0
    seg.poses[frame] = T1
    seg.add_keyframe(ref_frame, T0, ref_ids[ref_sel], ref_uv[ref_sel], rgb_ref, None, "init")
    seg.add_keyframe(frame, T1, ids, uv, rgb_cur, prepared, "init", gray_n)
    seg.bundle(None, seg.conf.ba_iterations, tolerance=seg.conf.global_ba_tolerance)


def _resample(
    seg: Segment,
    conf: SlamConfig,
    gray_n: np.ndarray,
    track_mask: np.ndarray,
    frame: int,
    ids: np.ndarray | None = None,
    uv: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Top the frame's tracks up to ``max_points`` with new corners in empty regions."""
    if ids is None or uv is None:
        ids, uv = seg.frame_tracks[frame]
    missing = conf.max_points - len(ids)
    if missing > conf.resample_min_missing_share * conf.max_points:
        new_uv = sample_points(gray_n, track_mask, uv, missing, conf.min_point_distance_px)
        new_ids = seg.new_tracks(len(new_uv))
        ids = np.concatenate([ids, new_ids])
        uv = np.concatenate([uv, new_uv])
        if seg.kf_frames and seg.kf_frames[-1] == frame:
            # The keyframe already exists (initialisation): new tracks start their history here.
            k = len(seg.kf_frames) - 1
            seg.kf_tracks[k] = (ids.copy(), uv.copy())
            for tid, p in zip(new_ids, new_uv):
                seg.pending[int(tid)] = [(k, p)]
    seg.frame_tracks[frame] = (ids, uv)
    return ids, uv


def _localise(
    ctx: SlamInputs,
    st: TrackingState,
    frame: int,
    ids: np.ndarray,
    uv: np.ndarray,
    T_pred: np.ndarray | None,
    gray_n: np.ndarray,
    prepared: Any,
) -> Located | None:
    """PnP-RANSAC on the tracked map points, relocalisation when it fails; ``None`` when the frame
    is lost (after ``reinit_after`` lost frames in a row a new segment starts at it)."""
    conf, seg = ctx.conf, st.seg
    t0 = time.perf_counter()
    c0 = time.process_time()
    sel, pts, obs = seg.map_correspondences(ids, uv)
    est = pnp_on_map(ctx.camera.K, pts, obs, T_pred, conf)
    st.add_time("pose", t0, c0)
    relocalised = False
    if est is not None:
        outliers = sel[~est.inliers]
        keep = np.ones(len(ids), dtype=bool)
        keep[outliers] = False
        ids, uv = ids[keep], uv[keep]
    else:
        t0 = time.perf_counter()
        reloc = relocalise_from_keyframes(seg, conf, ctx.tracker, prepared, T_pred, st.track_mask)
        kind = "tracks"
        if reloc is None and conf.relocalise_descriptors:
            reloc = relocalise_from_descriptors(seg, conf, gray_n, st.track_mask)
            kind = "descriptors"
        st.add_time("relocalisation", t0)
        if reloc is not None:
            est, ids, uv = reloc
            relocalised = True
            st.relocalisations += 1
            st.relocalisation_kinds[kind] = st.relocalisation_kinds.get(kind, 0) + 1
            log.debug("frame %d relocalised by %s: %d inliers", frame, kind, len(ids))
        else:
            log.debug(
                "frame %d lost: %d tracks, %d with a map point; PnP and relocalisation failed",
                frame,
                len(ids),
                len(sel),
            )
    if est is None:
        st.consecutive_lost += 1
        st.lost[frame] = "tracking"
        if st.consecutive_lost >= conf.reinit_after:
            log.warning("tracking lost for %d frames at frame %d: starting a new map", st.consecutive_lost, frame)
            st.seg = Segment(conf, ctx.camera, st.timings)
            st.segments.append(st.seg)
            st.reinitialisations += 1
            st.consecutive_lost = 0
            _start_reference(ctx, st, frame, gray_n, prepared)
            del st.lost[frame]
        return None
    st.consecutive_lost = 0
    seg.poses[frame] = est.T_cam_world
    seg.frame_tracks[frame] = (ids, uv)
    return Located(est, ids, uv, len(ids) if relocalised else len(sel), relocalised)


def _keyframe_decision(
    ctx: SlamInputs, st: TrackingState, frame: int, located: Located, rgb: np.ndarray, gray_n: np.ndarray, prepared: Any
) -> None:
    """Make ``frame`` a keyframe when the criteria say so (new tracks, triangulation, local BA);
    it becomes the previous frame either way."""
    conf, seg = ctx.conf, st.seg
    ids, uv = located.ids, located.uv
    t0 = time.perf_counter()
    kf_ids, kf_uv = seg.kf_tracks[-1]
    shared_ids, kf_pos, cur_pos = np.intersect1d(kf_ids, ids, assume_unique=True, return_indices=True)
    similarity = len(shared_ids) / max(len(kf_ids), 1)
    motion = float(np.mean(np.linalg.norm(uv[cur_pos] - kf_uv[kf_pos], axis=1))) if len(shared_ids) else np.inf
    reason = None
    if located.relocalised:
        reason = "relocalised"
    elif frame - st.last_kf_frame >= conf.keyframe_min_gap and frame not in ctx.bad_frames:
        if located.n_map < conf.keyframe_min_map_points:
            reason = "few-points"
        elif similarity < conf.keyframe_similarity:
            reason = "similarity"
        elif motion > conf.keyframe_motion_px:
            reason = "motion"
    if reason is not None:
        ids, uv = _resample(seg, conf, gray_n, st.track_mask, frame, ids, uv)
        seg.add_keyframe(frame, located.est.T_cam_world, ids, uv, rgb, prepared, reason, gray_n)
        seg.bundle(conf.ba_window, conf.ba_iterations, tolerance=conf.ba_tolerance)
        st.set_anchor(prepared, ids, uv)
        st.last_kf_frame = frame
        st.count_keyframes(reason)
        pts_of = seg.points_of(ids)
        # Tracks whose point was culled keep going as candidates from this keyframe on.
        for tid, p, u in zip(ids, pts_of, uv):
            if p < 0 and seg.track_point.data[tid] >= 0:
                seg.track_point.data[tid] = -1
                seg.pending[int(tid)] = [(len(seg.kf_frames) - 1, u)]
    st.add_time("mapping", t0)
    st.set_previous(prepared, ids, uv, frame)
