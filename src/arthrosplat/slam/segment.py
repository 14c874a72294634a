"""The map segment: one connected map that the SLAM loop builds and bundle-adjusts.

A :class:`Segment` holds a map's keyframes (poses, tracks, descriptors of their map points), its
points and their observations, the tracks with the map point each one found, and the pose of every
frame registered against it. It grows by :meth:`Segment.add_keyframe` (which triangulates the tracks
a keyframe completes) and is refined by :meth:`Segment.bundle`; :meth:`Segment.sparse_map` exports
it. The loop (``slam/system.py``) starts a new segment when tracking is lost for good; the merge of
segments is ``slam/merge.py``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.geometry import invert_pose
from arthrosplat.slam.bundle import bundle_adjust
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.multiview import triangulate_tracks
from arthrosplat.slam.relocalise import describe
from arthrosplat.slam.sparse_map import SparseMap

log = logging.getLogger(__name__)


class GrowingArray:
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


class Segment:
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
        self.points = GrowingArray((3,), np.float64)
        self.colors = GrowingArray((3,), np.uint8)
        self.point_alive = GrowingArray((), bool, False)
        self.obs_pt = GrowingArray((), np.int64)
        self.obs_kf = GrowingArray((), np.int64)
        self.obs_uv = GrowingArray((2,), np.float64)
        self.obs_valid = GrowingArray((), bool, False)
        self.track_point = GrowingArray((), np.int64, -1)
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
