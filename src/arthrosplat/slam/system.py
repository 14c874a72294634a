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
   frame to all keyframes' map points (``slam.relocalise``); after ``reinit_after`` consecutive
   failures a new map (segment) is started.
5. *Keyframes* by point-set similarity (share of the last keyframe's tracks still tracked) and
   mean pixel motion of those shared tracks; at a keyframe new points are sampled, tracks seen
   in two keyframes triangulated, and a sliding window of keyframes bundle-adjusted.
6. *Finish*: the other segments that relocalise in the largest are merged into it by a
   similarity, then global BA over all its keyframes, point filtering, and every tracked frame
   re-localised against the final map.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.geometry import invert_pose
from arthrosplat.progress import progress_bar
from arthrosplat.slam.bundle import bundle_adjust
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.multiview import PoseEstimate, estimate_pose, initialise_two_view, project, triangulate_tracks
from arthrosplat.slam.relocalise import (
    DescriptorMatch,
    Similarity,
    describe,
    grid_points,
    relocalise_by_descriptors,
)
from arthrosplat.slam.sparse_map import SparseMap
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


@dataclass
class SlamResult:
    """What :func:`run_slam` found.

    Attributes:
        registered: frame index → ``T_world_cam [4, 4]`` for every frame with a pose.
        lost: frame index → reason (``dark``, ``blurred``, ``tracking``, ``initialising``,
            ``other-segment``) for every input frame without one.
        sparse_map: the keyframes, points and observations of the kept segment.
        keyframe_reasons: per keyframe, the criterion that made it (``init``, ``similarity``,
            ``motion``, ``few-points``, ``relocalised``).
        tracks: ``frame [T]``, ``track [T]``, ``uv [T, 2]`` float32, ``point [T]`` (row of the map
            point or −1) for every tracked position in the kept segment.
        stats: counts and timings (seconds) for ``slam.json``.
    """

    registered: dict[int, np.ndarray]
    lost: dict[int, str]
    sparse_map: SparseMap
    keyframe_reasons: list[str]
    tracks: dict[str, np.ndarray]
    stats: dict[str, Any] = field(default_factory=dict)


class _Grow:
    """An append-only numpy array (amortised doubling)."""

    def __init__(self, shape: tuple[int, ...], dtype: Any, fill: Any = 0) -> None:
        self.data = np.full((64,) + shape, fill, dtype=dtype)
        self.fill = fill
        self.n = 0

    def extend(self, values: np.ndarray) -> np.ndarray:
        values = np.asarray(values)
        need = self.n + len(values)
        if need > len(self.data):
            bigger = np.full((max(need, 2 * len(self.data)),) + self.data.shape[1:], self.fill, dtype=self.data.dtype)
            bigger[: self.n] = self.data[: self.n]
            self.data = bigger
        rows = np.arange(self.n, need)
        self.data[rows] = values
        self.n = need
        return rows

    @property
    def view(self) -> np.ndarray:
        return self.data[: self.n]


class _Segment:
    """One connected map: keyframes, points, observations, tracks and frame poses."""

    def __init__(self, conf: SlamConfig, camera: Camera, timings: dict[str, float]) -> None:
        self.conf = conf
        self.K = camera.K
        self.timings = timings
        self.initialised = False
        self.kf_frames: list[int] = []
        self.kf_T: list[np.ndarray] = []  # T_cam_world
        self.kf_reasons: list[str] = []
        self.kf_tracks: list[tuple[np.ndarray, np.ndarray]] = []  # (track ids, uv) at each keyframe
        self.kf_images: deque = deque(maxlen=max(conf.relocalise_keyframes, 1))  # (kf row, prepared)
        # Per keyframe: the map points it observed, their pixels and descriptors there (relocalisation).
        self.kf_descriptors: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.kf_gray: list[np.ndarray | None] = []  # normalised keyframe images: corners for merging
        self.points = _Grow((3,), np.float64)
        self.colors = _Grow((3,), np.uint8)
        self.point_alive = _Grow((), bool, False)
        self.obs_pt = _Grow((), np.int64)
        self.obs_kf = _Grow((), np.int64)
        self.obs_uv = _Grow((2,), np.float64)
        self.obs_valid = _Grow((), bool, False)
        self.track_point = _Grow((), np.int64, -1)
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}  # track → keyframe views, no point yet
        self.frame_tracks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.poses: dict[int, np.ndarray] = {}  # T_cam_world of registered frames
        self.init_failed: list[int] = []  # frames tracked from a reference that was given up

    # -- tracks -------------------------------------------------------------------------------
    def new_tracks(self, count: int) -> np.ndarray:
        return self.track_point.extend(np.full(count, -1, dtype=np.int64))

    def points_of(self, ids: np.ndarray) -> np.ndarray:
        """Row of the live map point of each track, −1 when it has none."""
        pts = self.track_point.view[ids]
        live = pts >= 0
        live[live] = self.point_alive.view[pts[live]]
        return np.where(live, pts, -1)

    # -- map building ---------------------------------------------------------------------------
    def add_keyframe(
        self,
        frame: int,
        T: np.ndarray,
        ids: np.ndarray,
        uv: np.ndarray,
        rgb: np.ndarray,
        prepared: Any,
        reason: str,
        gray_n: np.ndarray | None = None,
    ) -> int:
        """Add a keyframe observing tracks ``ids [n]`` at ``uv [n, 2]``; triangulate what it completes.

        ``gray_n [H, W]`` uint8: the normalised frame, where the descriptors of its map points are
        computed for relocalisation (none stored when ``None`` or when that is switched off).
        """
        k = len(self.kf_frames)
        self.kf_frames.append(frame)
        self.kf_T.append(T.copy())
        self.kf_reasons.append(reason)
        self.kf_tracks.append((ids.copy(), uv.copy()))
        self.kf_images.append((k, prepared))
        pts = self.points_of(ids)
        has = pts >= 0
        self._add_obs(pts[has], np.full(int(has.sum()), k), uv[has])
        for tid, p in zip(ids[~has], uv[~has]):
            self.pending.setdefault(int(tid), []).append((k, p))
        self._triangulate_pending(ids[~has], rgb)
        self.kf_descriptors.append(self._describe(ids, uv, gray_n))
        self.kf_gray.append(gray_n if self.conf.merge_segments else None)
        return k

    def _describe(
        self, ids: np.ndarray, uv: np.ndarray, gray_n: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(point rows [m], uv [m, 2], descriptors [m, 128])`` of the tracks with a map point."""
        pts = self.points_of(ids)
        has = pts >= 0
        if gray_n is None or not self.conf.relocalise_descriptors or not has.any():
            return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 128), dtype=np.float32)
        return pts[has], uv[has], describe(gray_n, uv[has], self.conf.descriptor_size_px)

    def descriptor_database(self) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors ``[B, 128]`` of live map points over all keyframes, and their point rows ``[B]``."""
        if not self.kf_descriptors:
            return np.zeros((0, 128), dtype=np.float32), np.zeros(0, dtype=np.int64)
        pts = np.concatenate([p for p, _, _ in self.kf_descriptors])
        desc = np.concatenate([d for _, _, d in self.kf_descriptors])
        live = self.point_alive.view[pts] if len(pts) else np.zeros(0, dtype=bool)
        return desc[live], pts[live]

    def _add_obs(self, pts: np.ndarray, kfs: np.ndarray, uv: np.ndarray) -> None:
        self.obs_pt.extend(pts)
        self.obs_kf.extend(kfs)
        self.obs_uv.extend(uv)
        self.obs_valid.extend(np.ones(len(pts), dtype=bool))

    def _triangulate_pending(self, candidate_ids: np.ndarray, rgb: np.ndarray) -> int:
        conf = self.conf
        cands = [int(t) for t in candidate_ids if len(self.pending.get(int(t), ())) >= 2]
        if not cands:
            return 0
        point_list: list[int] = []
        view_list: list[int] = []
        uv_list: list[np.ndarray] = []
        for j, tid in enumerate(cands):
            for k, p in self.pending[tid]:
                point_list.append(j)
                view_list.append(k)
                uv_list.append(p)
        obs_point = np.array(point_list)
        obs_view = np.array(view_list)
        obs_uv = np.array(uv_list)
        T = np.stack(self.kf_T)
        tri = triangulate_tracks(self.K, T, obs_point, obs_view, obs_uv, len(cands))
        good = tri.good(conf.min_parallax_deg, conf.max_reprojection_px)
        if not good.any():
            return 0
        good_idx = np.flatnonzero(good)
        rows = self.points.extend(tri.points[good_idx])
        self.point_alive.extend(np.ones(len(rows), dtype=bool))
        # Colour from the newest view (the current keyframe's image).
        last_uv = np.zeros((len(cands), 2))
        last_uv[obs_point] = obs_uv  # later observations overwrite earlier ones
        h, w = rgb.shape[:2]
        c = np.clip(last_uv[good_idx, 0].astype(int), 0, w - 1)
        r = np.clip(last_uv[good_idx, 1].astype(int), 0, h - 1)
        self.colors.extend(rgb[r, c])
        new_row = np.full(len(cands), -1)
        new_row[good_idx] = rows
        sel = good[obs_point]
        self._add_obs(new_row[obs_point[sel]], obs_view[sel], obs_uv[sel])
        for g in good_idx:
            track = cands[g]
            self.track_point.data[track] = new_row[g]
            del self.pending[track]
        return len(good_idx)

    def bundle(
        self, window: int | None, iterations: int, *, tolerance: float, timing: str = "bundle_adjustment"
    ) -> None:
        """BA over the last ``window`` keyframes (all when ``None``); others observing its points fixed.

        ``tolerance``: stop once an accepted step lowers the robust cost by less than this share.
        """
        t0 = time.perf_counter()
        n_kf = len(self.kf_frames)
        free_from = 0 if window is None else max(0, n_kf - window)
        valid = self.obs_valid.view.copy()
        obs_kf = self.obs_kf.view
        obs_pt = self.obs_pt.view
        valid &= self.point_alive.view[obs_pt]
        in_window = valid & (obs_kf >= free_from)
        pts = np.unique(obs_pt[in_window])
        if len(pts) == 0:
            return
        sel = valid & np.isin(obs_pt, pts)
        obs_rows = np.flatnonzero(sel)
        kfs = np.unique(obs_kf[obs_rows])
        kf_slot = np.full(n_kf, -1)
        kf_slot[kfs] = np.arange(len(kfs))
        pt_slot = np.full(self.points.n, -1)
        pt_slot[pts] = np.arange(len(pts))
        fixed = kfs < free_from
        if not fixed.any():
            fixed[0] = True  # the first keyframe anchors the world
        T = np.stack([self.kf_T[k] for k in kfs])
        result = bundle_adjust(
            self.K,
            T,
            self.points.view[pts],
            kf_slot[obs_kf[obs_rows]],
            pt_slot[obs_pt[obs_rows]],
            self.obs_uv.view[obs_rows],
            fixed,
            huber_px=self.conf.huber_px,
            max_iterations=iterations,
            tolerance=tolerance,
        )
        log.debug(
            "BA over %d keyframes (%d fixed), %d points, %d observations: %.3f -> %.3f px RMS in %d iterations",
            len(kfs),
            int(fixed.sum()),
            len(pts),
            len(obs_rows),
            result.initial_rms_px,
            result.final_rms_px,
            result.iterations,
        )
        for slot, k in enumerate(kfs):
            if not fixed[slot]:
                self.kf_T[k] = result.T_cam_world[slot]
                if self.kf_frames[k] in self.poses:
                    self.poses[self.kf_frames[k]] = result.T_cam_world[slot]
        self.points.data[pts] = result.points
        bad = result.errors_px > self.conf.max_reprojection_px
        self.obs_valid.data[obs_rows[bad]] = False
        self._cull_points(pts)
        self.timings[timing] += time.perf_counter() - t0

    def _cull_points(self, pts: np.ndarray) -> None:
        """Drop points with fewer than two valid observations from distinct keyframes."""
        valid = self.obs_valid.view
        obs_pt = self.obs_pt.view
        counts = np.bincount(obs_pt[valid], minlength=self.points.n)
        dead = pts[counts[pts] < 2]
        if len(dead):
            self.point_alive.data[dead] = False
            self.obs_valid.data[np.flatnonzero(np.isin(obs_pt, dead))] = False

    def map_correspondences(self, ids: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tracks with live points: ``(positions in ids, points [n, 3], uv [n, 2])``."""
        pts = self.points_of(ids)
        sel = np.flatnonzero(pts >= 0)
        return sel, self.points.view[pts[sel]], uv[sel]

    def absorb(self, other: _Segment, sim: Similarity, fused_other: np.ndarray, fused_self: np.ndarray) -> None:
        """Append ``other`` mapped into this world by ``sim``; its points ``fused_other [m]`` become
        this map's ``fused_self [m]`` (their observations then tie the two maps in BA)."""
        pt_off, kf_off, tr_off = self.points.n, len(self.kf_frames), self.track_point.n
        pt_map = np.arange(other.points.n, dtype=np.int64) + pt_off
        pt_map[fused_other] = fused_self
        self.points.extend(sim.apply(other.points.view))
        self.colors.extend(other.colors.view)
        alive = other.point_alive.view.copy()
        alive[fused_other] = False
        self.point_alive.extend(alive)
        self.obs_pt.extend(pt_map[other.obs_pt.view])
        self.obs_kf.extend(other.obs_kf.view + kf_off)
        self.obs_uv.extend(other.obs_uv.view)
        self.obs_valid.extend(other.obs_valid.view)
        tp = other.track_point.view
        self.track_point.extend(np.where(tp >= 0, pt_map[np.maximum(tp, 0)], -1))
        self.kf_frames.extend(other.kf_frames)
        self.kf_T.extend(sim.apply_to_pose(T) for T in other.kf_T)
        self.kf_reasons.extend(other.kf_reasons)
        self.kf_tracks.extend((ids + tr_off, uv) for ids, uv in other.kf_tracks)
        self.kf_descriptors.extend((pt_map[p], uv, d) for p, uv, d in other.kf_descriptors)
        for f, (ids, uv) in other.frame_tracks.items():
            self.frame_tracks.setdefault(f, (ids + tr_off, uv))
        for f, T in other.poses.items():
            self.poses.setdefault(f, sim.apply_to_pose(T))
        self.init_failed.extend(other.init_failed)
        # Keyframes in frame order again (the sparse model's images, the anchor of global BA).
        order = np.argsort(self.kf_frames, kind="stable")
        new_of_old = np.empty(len(order), dtype=np.int64)
        new_of_old[order] = np.arange(len(order))
        self.kf_gray.extend(other.kf_gray)
        for name in ("kf_frames", "kf_T", "kf_reasons", "kf_tracks", "kf_descriptors", "kf_gray"):
            values = getattr(self, name)
            setattr(self, name, [values[k] for k in order])
        self.obs_kf.data[: self.obs_kf.n] = new_of_old[self.obs_kf.view]
        self.kf_images.clear()
        self.pending.clear()

    def sparse_map(self) -> tuple[SparseMap, np.ndarray]:
        """The map with live points renumbered; also the new row of every old point (−1 if dropped)."""
        alive = self.point_alive.view.copy()
        valid = self.obs_valid.view & alive[self.obs_pt.view]
        # A point must keep ≥ 2 valid views after the final filter.
        counts = np.bincount(self.obs_pt.view[valid], minlength=self.points.n)
        alive &= counts >= 2
        valid &= alive[self.obs_pt.view]
        new_row = np.full(self.points.n, -1, dtype=np.int64)
        new_row[alive] = np.arange(int(alive.sum()))
        smap = SparseMap(
            keyframe_indices=np.array(self.kf_frames, dtype=np.int64),
            T_world_cam=invert_pose(np.stack(self.kf_T)),
            points=self.points.view[alive].copy(),
            colors=self.colors.view[alive].copy(),
            obs_point=new_row[self.obs_pt.view[valid]],
            obs_keyframe=self.obs_kf.view[valid].astype(np.int64),
            obs_uv=self.obs_uv.view[valid].copy(),
        )
        return smap, new_row


def _frame_quality(gray: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Mean grey level and variance of the Laplacian inside the field of view."""
    inside = gray[mask]
    lap = cv2.Laplacian(gray, cv2.CV_32F)[mask]
    return float(inside.mean()) if inside.size else 0.0, float(lap.var()) if lap.size else 0.0


@dataclass
class _Inputs:
    """What every phase reads and none changes: the sequence, the camera, the tracker, the settings."""

    indices: np.ndarray  # [N] int64 input frame indices
    images: np.ndarray  # [N, H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool field of view
    fov_track_mask: np.ndarray  # [H, W] bool field of view less its border: tracks end outside it
    camera: Camera
    conf: SlamConfig
    tracker: PointTracker
    bad_frames: frozenset[int]  # input indices of blurred or turbulent frames: never keyframes
    ignore: np.ndarray | None  # [N, H, W] bool, True where the user's masks say ignore


@dataclass
class _TrackingState:
    """What the SLAM loop carries from one frame to the next.

    Tracks are followed from their *anchor*, the last keyframe (or the initialisation
    reference), with the previous frame's position as the starting guess: tracking error then
    does not accumulate frame by frame between keyframes.
    """

    seg: _Segment  # the segment (map) being built
    track_mask: np.ndarray  # [H, W] bool this frame's trackable pixels: fov_track_mask less masks (and speculars)
    segments: list[_Segment]
    timings: dict[str, float]  # wall seconds per phase
    lost: dict[int, str] = field(default_factory=dict)
    prev: Any = None  # prepared previous good frame
    prev_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    prev_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    prev_frame: int = -1
    ref_frame: int = -1  # initialisation reference of the current segment
    ref_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    ref_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    anchor: Any = None
    anchor_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    anchor_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    sharpness: deque = field(default_factory=deque)  # Laplacian variance of recent good frames
    consecutive_lost: int = 0
    last_kf_frame: int = -1
    relocalisations: int = 0
    relocalisation_kinds: dict[str, int] = field(default_factory=dict)  # "tracks" / "descriptors" → count
    reinitialisations: int = 0
    keyframe_reasons: dict[str, int] = field(default_factory=dict)
    cpu_front_end: float = 0.0  # process CPU seconds of quality check, tracking and PnP (all threads)

    def set_previous(self, prepared: Any, ids: np.ndarray, uv: np.ndarray, frame: int) -> None:
        self.prev, self.prev_ids, self.prev_uv, self.prev_frame = prepared, ids, uv, frame

    def set_anchor(self, prepared: Any, ids: np.ndarray, uv: np.ndarray) -> None:
        self.anchor, self.anchor_ids, self.anchor_uv = prepared, ids, uv

    def count_keyframes(self, reason: str, count: int = 1) -> None:
        self.keyframe_reasons[reason] = self.keyframe_reasons.get(reason, 0) + count

    def add_time(self, phase: str, wall_start: float, cpu_start: float | None = None) -> None:
        """Add the wall time since ``wall_start`` to ``phase``, and the CPU time since ``cpu_start``
        (front-end phases only) to :attr:`cpu_front_end`."""
        self.timings[phase] += time.perf_counter() - wall_start
        if cpu_start is not None:
            self.cpu_front_end += time.process_time() - cpu_start


class _Located(NamedTuple):
    """A frame localised against the map: its pose, its surviving tracks and how it was found."""

    est: Any  # multiview.PoseEstimate
    ids: np.ndarray  # [n] track ids (PnP outliers removed)
    uv: np.ndarray  # [n, 2] their pixels
    n_map: int  # tracks with a map point used for the pose
    relocalised: bool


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
    ctx = _Inputs(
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
    seg = _Segment(conf, camera, timings)
    st = _TrackingState(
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
    return _finish(ctx, st)


def _check_quality(ctx: _Inputs, st: _TrackingState, frame: int, rgb: np.ndarray) -> np.ndarray | None:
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


def _start_reference(ctx: _Inputs, st: _TrackingState, frame: int, gray_n: np.ndarray, prepared: Any) -> None:
    """Make ``frame`` the initialisation reference of the current segment, with fresh tracks."""
    conf = ctx.conf
    uv = sample_points(gray_n, st.track_mask, np.zeros((0, 2)), conf.max_points, conf.min_point_distance_px)
    ids = st.seg.new_tracks(len(uv))
    st.set_previous(prepared, ids, uv, frame)
    st.ref_frame, st.ref_ids, st.ref_uv = frame, ids, uv
    st.set_anchor(prepared, ids, uv)
    st.seg.frame_tracks[frame] = (ids, uv)


def _track(
    ctx: _Inputs, st: _TrackingState, frame: int, prepared: Any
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
    ctx: _Inputs, st: _TrackingState, frame: int, ids: np.ndarray, uv: np.ndarray, gray_n: np.ndarray, prepared: Any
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
        _localise_pending(seg, conf)
    st.add_time("mapping", t0)


def _pnp_on_map(
    K: np.ndarray, points: np.ndarray, uv: np.ndarray, guess: np.ndarray | None, conf: SlamConfig
) -> PoseEstimate | None:
    """A frame's pose from its tracks' map points ``points [N, 3]`` at pixels ``uv [N, 2]``:
    PnP-RANSAC with the tracking thresholds of ``conf`` (``guess``: a predicted ``T_cam_world``)."""
    return estimate_pose(
        K,
        points,
        uv,
        guess=guess,
        threshold_px=conf.pnp_threshold_px,
        min_inliers=conf.min_pnp_inliers,
        seed=conf.seed,
    )


def _localise(
    ctx: _Inputs,
    st: _TrackingState,
    frame: int,
    ids: np.ndarray,
    uv: np.ndarray,
    T_pred: np.ndarray | None,
    gray_n: np.ndarray,
    prepared: Any,
) -> _Located | None:
    """PnP-RANSAC on the tracked map points, relocalisation when it fails; ``None`` when the frame
    is lost (after ``reinit_after`` lost frames in a row a new segment starts at it)."""
    conf, seg = ctx.conf, st.seg
    t0 = time.perf_counter()
    c0 = time.process_time()
    sel, pts, obs = seg.map_correspondences(ids, uv)
    est = _pnp_on_map(ctx.camera.K, pts, obs, T_pred, conf)
    st.add_time("pose", t0, c0)
    relocalised = False
    if est is not None:
        outliers = sel[~est.inliers]
        keep = np.ones(len(ids), dtype=bool)
        keep[outliers] = False
        ids, uv = ids[keep], uv[keep]
    else:
        t0 = time.perf_counter()
        reloc = _relocalise(seg, conf, ctx.tracker, prepared, T_pred, st.track_mask)
        kind = "tracks"
        if reloc is None and conf.relocalise_descriptors:
            reloc = _relocalise_descriptors(seg, conf, gray_n, st.track_mask)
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
            st.seg = _Segment(conf, ctx.camera, st.timings)
            st.segments.append(st.seg)
            st.reinitialisations += 1
            st.consecutive_lost = 0
            _start_reference(ctx, st, frame, gray_n, prepared)
            del st.lost[frame]
        return None
    st.consecutive_lost = 0
    seg.poses[frame] = est.T_cam_world
    seg.frame_tracks[frame] = (ids, uv)
    return _Located(est, ids, uv, len(ids) if relocalised else len(sel), relocalised)


def _keyframe_decision(
    ctx: _Inputs, st: _TrackingState, frame: int, located: _Located, rgb: np.ndarray, gray_n: np.ndarray, prepared: Any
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


def _finish(ctx: _Inputs, st: _TrackingState) -> SlamResult:
    """Keep the segment that registered the most frames, merge into it the segments that
    relocalise there, bundle-adjust it globally and localise every tracked frame against the final map."""
    conf, indices, lost = ctx.conf, ctx.indices, st.lost
    best = max(st.segments, key=lambda s: len(s.poses) if s.initialised else -1)
    others = [s for s in st.segments if s is not best and s.initialised]
    merged = _merge_segments(best, others, conf, ctx.fov_track_mask)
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
    registered = _final_localisation(best, conf, smap, new_row)
    registered.update(_track_backwards(ctx, smap, lost, registered))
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
        tracks=_track_arrays(best, new_row),
        stats=stats,
    )


def _merge_segments(best: _Segment, others: list[_Segment], conf: SlamConfig, track_mask: np.ndarray) -> list[_Segment]:
    """Merge into ``best`` every segment one of whose keyframes relocalises in ``best``'s map;
    returns the merged segments (see :func:`_similarity_between`). A merge grows ``best``'s
    descriptors, so the segments left over are tried again until none merges."""
    merged: list[_Segment] = []
    if not conf.merge_segments:
        return merged
    pending = sorted(others, key=lambda s: len(s.poses), reverse=True)
    progress = True
    while pending and progress:
        progress = False
        for other in list(pending):
            sim, pairs = _similarity_between(other, best, conf, track_mask)
            if sim is None:
                continue
            log.info(
                "merged a segment of %d frames (%d fused points, scale %.3f)", len(other.poses), len(pairs), sim.scale
            )
            best.absorb(other, sim, pairs[:, 0], pairs[:, 1])
            merged.append(other)
            pending.remove(other)
            progress = True
    return merged


def _similarity_between(
    other: _Segment, best: _Segment, conf: SlamConfig, track_mask: np.ndarray
) -> tuple[Similarity | None, np.ndarray]:
    """The similarity taking ``other``'s world into ``best``'s and the point pairs to fuse
    ``[m, 2]`` (other's row, best's row), or ``(None, empty)``.

    Each keyframe of ``other`` is relocalised in ``best``'s map as a lost frame would be (its
    grid pixels' descriptors matched to ``best``'s map points, PnP-RANSAC); the keyframe with most
    inliers gives the rotation and translation. The scale is the median ratio of depths in that
    keyframe: of each inlier's ``best`` point, over that of ``other``'s nearest map point seen
    there within ``merge_scale_radius_px``. Pairs closer than ``merge_fuse_px``, or whose depth
    ratio agrees with the scale to ``merge_fuse_depth``, are fused.
    """
    none = (None, np.zeros((0, 2), dtype=np.int64))
    database = best.descriptor_database()
    found = None
    for k, gray in enumerate(other.kf_gray):
        if gray is None:
            continue
        match = _match_in_map(best, conf, gray, track_mask, database, conf.merge_min_points)
        if match is not None and (found is None or match.est.inliers.sum() > found[1].est.inliers.sum()):
            found = (k, match)
    if found is None:
        log.debug("segment of %d frames: no keyframe relocalises in the main map", len(other.poses))
        return none
    k, match = found
    inl = match.est.inliers
    corner_uv, targets = match.uv[inl], match.points[inl]
    own_pts, own_uv, _ = other.kf_descriptors[k]
    live = other.point_alive.view[own_pts] if len(own_pts) else np.zeros(0, dtype=bool)
    own_pts, own_uv = own_pts[live], own_uv[live]
    if len(own_pts) == 0:
        return none
    dist = np.linalg.norm(corner_uv[:, None] - own_uv[None], axis=2)
    nearest = np.argmin(dist, axis=1)
    near = dist[np.arange(len(corner_uv)), nearest]
    T_other, T_best = other.kf_T[k], match.est.T_cam_world
    z_other = (other.points.view[own_pts[nearest]] @ T_other[:3, :3].T + T_other[:3, 3])[:, 2]
    z_best = (best.points.view[targets] @ T_best[:3, :3].T + T_best[:3, 3])[:, 2]
    usable = (near < conf.merge_scale_radius_px) & (z_other > 0) & (z_best > 0)
    if usable.sum() < conf.merge_min_points // 2:
        log.debug("segment of %d frames: relocalised, but too few points for the scale", len(other.poses))
        return none
    ratios = z_best[usable] / z_other[usable]
    scale = float(np.median(ratios))
    deviation = np.abs(np.log(ratios / scale))
    log.debug(
        "segment of %d frames: scale %.3f from %d depth ratios (median |log deviation| %.3f), %d PnP inliers",
        len(other.poses),
        scale,
        len(ratios),
        float(np.median(deviation)),
        int(inl.sum()),
    )
    # x (other's world) → keyframe k's camera → scaled → best's world through the PnP pose.
    T_world_cam = invert_pose(T_best)
    R = T_world_cam[:3, :3] @ T_other[:3, :3]
    t = T_world_cam[:3, :3] @ (scale * T_other[:3, 3]) + T_world_cam[:3, 3]
    # Fuse the pairs that agree with the similarity, not only the nearest in the image: with a
    # couple of fused points the global bundle adjustment cannot correct a scale from one keyframe.
    agree = usable.copy()
    agree[usable] = deviation < np.log1p(conf.merge_fuse_depth)
    fuse = (near < conf.merge_fuse_px) | agree
    pairs = np.column_stack([own_pts[nearest[fuse]], targets[fuse]])
    # One partner per point on either side.
    pairs = pairs[np.unique(pairs[:, 0], return_index=True)[1]]
    pairs = pairs[np.unique(pairs[:, 1], return_index=True)[1]]
    return Similarity(scale, R, t, usable), pairs


def _track_arrays(seg: _Segment, new_row: np.ndarray) -> dict[str, np.ndarray]:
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


class NoMapError(Exception):
    """No map could be initialised from any frame pair (the stage turns it into an ``ArthrosplatError``)."""

    def __init__(self, total: int, lost: dict[int, str]) -> None:
        super().__init__(f"no map could be initialised from {total} frames")
        self.lost = lost


def _initialise_map(
    seg: _Segment, init, ids, ref_ids, ref_uv, ref_sel, uv, ref_frame, frame, images, indices, prepared, gray_n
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
    seg: _Segment,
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


def _localise_pending(seg: _Segment, conf: SlamConfig) -> None:
    """Give a pose to the frames tracked between the initialisation's two keyframes."""
    guess = None
    for f in sorted(seg.frame_tracks):
        if f in seg.poses:
            guess = seg.poses[f]
            continue
        ids, uv = seg.frame_tracks[f]
        _, pts, obs = seg.map_correspondences(ids, uv)
        est = _pnp_on_map(seg.K, pts, obs, guess, conf)
        if est is not None:
            seg.poses[f] = est.T_cam_world
            guess = est.T_cam_world


def _relocalise(
    seg: _Segment,
    conf: SlamConfig,
    tracker: PointTracker,
    prepared: Any,
    T_pred: np.ndarray | None,
    track_mask: np.ndarray,
):
    """Track recent keyframes' map points straight into the frame and solve PnP; newest first."""
    for k, kf_prepared in reversed(seg.kf_images):
        if kf_prepared is None:
            continue
        kf_ids, kf_uv = seg.kf_tracks[k]
        sel, pts, obs = seg.map_correspondences(kf_ids, kf_uv)
        if len(sel) < conf.min_pnp_inliers:
            continue
        guess_T = T_pred if T_pred is not None else seg.kf_T[k]
        proj, z = project(seg.K, guess_T, pts)
        guess = np.where(((z > 0) & np.all(np.isfinite(proj), axis=1))[:, None], proj, obs)
        uv, ok = tracker.track(kf_prepared, prepared, obs, guess)
        ok &= inside_mask(track_mask, uv)
        if ok.sum() < conf.min_pnp_inliers:
            continue
        est = _pnp_on_map(seg.K, pts[ok], uv[ok], None, conf)
        if est is None:
            continue
        ids = kf_ids[sel][ok][est.inliers]
        return est, ids, uv[ok][est.inliers]
    return None


def _match_in_map(
    seg: _Segment,
    conf: SlamConfig,
    gray_n: np.ndarray,
    track_mask: np.ndarray,
    database: tuple[np.ndarray, np.ndarray],
    min_inliers: int,
) -> DescriptorMatch | None:
    """``gray_n [H, W]`` (a normalised frame) localised in ``seg``'s map by the descriptors of its
    grid pixels inside ``track_mask`` against ``database`` (:meth:`_Segment.descriptor_database`)."""
    descriptors, points = database
    return relocalise_by_descriptors(
        seg.K,
        gray_n,
        grid_points(track_mask, conf.relocalise_grid_px),
        descriptors,
        points,
        seg.points.view,
        size_px=conf.descriptor_size_px,
        ratio=conf.descriptor_ratio,
        threshold_px=conf.pnp_threshold_px,
        min_inliers=min_inliers,
        iterations=conf.relocalise_ransac_iterations,
        seed=conf.seed,
    )


def _relocalise_descriptors(seg: _Segment, conf: SlamConfig, gray_n: np.ndarray, track_mask: np.ndarray):
    """Match the frame's grid pixels to every keyframe's map-point descriptors and solve PnP-RANSAC.

    Returns ``(pose estimate, track ids [n], uv [n, 2])`` with one new track per matched inlier
    point (tracking restarts from them), or ``None``.
    """
    match = _match_in_map(seg, conf, gray_n, track_mask, seg.descriptor_database(), conf.min_pnp_inliers)
    if match is None:
        return None
    inl = match.est.inliers
    ids = seg.new_tracks(int(inl.sum()))
    seg.track_point.data[ids] = match.points[inl]
    return match.est, ids, match.uv[inl]


def _track_backwards(
    ctx: _Inputs, smap: SparseMap, lost: dict[int, str], registered: dict[int, np.ndarray]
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
        est = _pnp_on_map(ctx.camera.K, anchor_points[ok], moved[ok], last_pose, conf)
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


def _final_localisation(seg: _Segment, conf: SlamConfig, smap: SparseMap, new_row: np.ndarray) -> dict[int, np.ndarray]:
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
        est = _pnp_on_map(seg.K, points[rows[sel]], uv[sel], seg.poses.get(f), conf)
        if est is not None:
            registered[f] = est.T_cam_world
    return registered
