"""Per-frame localisation of a new recording in RUN's world (``Localiser``).

Each frame (working size, RUN's camera) goes through:

1. **Dark check.** A frame whose field of view is black (the scope against tissue, the light off,
   a blackout) is ``lost`` at once: there is nothing to localise, and nothing is guessed.
2. **Tracking.** The map points tracked in the previous frame move by pyramidal LK
   (``slam.tracking.LKTracker``, forward–backward checked) from their positions predicted by a
   constant-velocity motion prior; PnP-RANSAC started at that prior (``slam.multiview.estimate_pose``)
   gives the pose and throws out the tracks that disagree.
3. **Re-acquisition.** When fewer than ``target_tracks`` remain, the map points of the keyframe
   nearest the new pose that are not tracked are found in the frame by LK from that keyframe (its
   normalised grey image, where the point was observed) started at their projection, kept when
   LK lands within ``reacquire_gate_px`` of it: drift-free measurements of the map itself, so
   the pose does not wander as frame-to-frame tracks would. Levenberg–Marquardt then refines the
   pose on every track.
4. **Relocalisation** when tracking fails (or at the start): first by re-acquisition from the last
   good pose (a short interruption), then by SIFT descriptors of a grid of the frame's pixels
   matched to the map points' descriptors and PnP-RANSAC (``slam.relocalise``), as SLAM does.
   A frame that neither localises is ``lost``.
5. **Confidence.** A pose whose camera centre is not determined by its inliers to within
   ``max_position_sigma`` × the map's keyframe spacing (1-σ along the worst direction,
   ``track.confidence.position_sigma``) is ``lost``, not guessed: many inliers do not make a
   pose when the points are far away relative to the camera's motion or span a narrow cone.

Pixels are RUN's working pixels (centres at +0.5); poses ``T_cam_world`` internally,
``T_world_cam`` in :class:`FrameResult`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from arthrosplat.geometry import invert_pose, project_points
from arthrosplat.slam.multiview import estimate_pose
from arthrosplat.slam.relocalise import grid_points, relocalise_by_descriptors
from arthrosplat.slam.tracking import LKTracker, inside_mask, normalise_illumination, to_gray
from arthrosplat.track.confidence import position_sigma
from arthrosplat.track.model import TrackModel

log = logging.getLogger(__name__)

TRACKED, RELOCALISED, LOST = "tracked", "relocalised", "lost"


@dataclass(frozen=True)
class LocaliseSettings:
    """How frames are localised (pixels at RUN's working size).

    Attributes:
        target_tracks: re-acquire map points when fewer than ``reacquire_below`` × this are tracked.
        min_inliers: PnP inliers a pose needs (tracking and relocalisation).
        threshold_px: PnP-RANSAC inlier threshold.
        reacquire_gate_px: how far from its projection LK may find a re-acquired point.
        dark_threshold: a frame whose mean grey level in the field of view is below this is dark.
        grid_px: spacing of the relocalisation grid.
        descriptor_size_px, descriptor_ratio: as SLAM's (``SlamConfig``).
        reloc_iterations: PnP-RANSAC iterations over descriptor matches.
        confirm_factor: a descriptor relocalisation stands when its pose, topped up from the nearest
            keyframe, has this many times ``min_inliers`` agreeing points.
        max_position_sigma: a pose whose camera centre is uncertain (1-σ, worst direction) by more
            than this times the map's median keyframe spacing is refused: where in the map the
            camera is cannot be told.
        max_step: a pose that moves the camera by more than this times the map's median keyframe
            spacing in one frame is refused (a wrong PnP solution, not motion).
        seed: RANSAC seed.
    """

    target_tracks: int = 160
    reacquire_below: float = 0.75
    min_inliers: int = 15
    threshold_px: float = 2.0
    reacquire_gate_px: float = 4.0
    dark_threshold: float = 12.0
    grid_px: int = 6
    descriptor_size_px: float = 8.0
    descriptor_ratio: float = 0.8
    reloc_iterations: int = 500
    max_step: float = 4.0
    max_position_sigma: float = 1.0
    confirm_factor: float = 2.0
    seed: int = 0


class FrameResult(NamedTuple):
    """One frame's answer: ``status`` (tracked | relocalised | lost), ``T_world_cam [4, 4]`` (``None``
    when lost), the number of inlier correspondences, the frame's normalised grey image and the
    pose's ``position_sigma`` (world units; ``nan`` for a dark frame, ``inf`` when undetermined)."""

    status: str
    T_world_cam: np.ndarray | None
    inliers: int
    gray: np.ndarray
    position_sigma: float = float("nan")


class Localiser:
    """Localises the frames of one recording, in order, against a :class:`TrackModel`."""

    def __init__(self, model: TrackModel, settings: LocaliseSettings = LocaliseSettings()) -> None:
        self.model = model
        self.settings = settings
        self.K = model.camera.K
        self.lk = LKTracker(window=15, levels=3)
        self.reacquire_lk = LKTracker(window=21, levels=2, fb_threshold_px=1.0, max_patch_error=40.0)
        centres = model.kf_T_world_cam[:, :3, 3]
        self.kf_centres = centres
        self.kf_axes = model.kf_T_world_cam[:, :3, 2]
        gaps = np.linalg.norm(np.diff(centres, axis=0), axis=1) if len(centres) > 1 else np.ones(1)
        self.step_scale = float(np.median(gaps[gaps > 0])) if np.any(gaps > 0) else 1.0
        self.grid = grid_points(model.fov, settings.grid_px)
        self.fov_small = model.fov
        self.T_cw: np.ndarray | None = None  # last good pose (cam←world)
        self.velocity = np.eye(4)  # T_cw(t) @ inv(T_cw(t-1))
        self.last_ok = False
        self.track_ids = np.zeros(0, np.int64)
        self.track_uv = np.zeros((0, 2))
        self.prev_gray: np.ndarray | None = None

    # --- the frame -------------------------------------------------------------------------
    def process(self, image: np.ndarray) -> FrameResult:
        """Localise the working-size RGB frame ``image [h, w, 3]`` uint8."""
        gray_raw = to_gray(image)
        gray = normalise_illumination(gray_raw, self.model.fov)
        if float(gray_raw[self.model.fov].mean()) < self.settings.dark_threshold:
            self._lose(gray)
            return FrameResult(LOST, None, 0, gray)
        status, T, inliers = LOST, None, 0
        if self.last_ok and self.T_cw is not None and self.prev_gray is not None:
            T, inliers = self._track(gray)
            status = TRACKED if T is not None else LOST
        if T is None:
            T, inliers = self._relocalise(gray)
            status = RELOCALISED if T is not None else LOST
        if T is None:
            self._lose(gray)
            return FrameResult(LOST, None, 0, gray)
        sigma = position_sigma(self.K, T, self.model.points[self.track_ids], self.track_uv)
        if not sigma <= self.settings.max_position_sigma * self.step_scale:
            log.debug("track: pose refused, centre 1-sigma %.3g > %.3g", sigma, self.step_scale)
            self._lose(gray)
            return FrameResult(LOST, None, 0, gray, sigma)
        if self.T_cw is not None and self.last_ok:
            self.velocity = T @ invert_pose(self.T_cw)
        else:
            self.velocity = np.eye(4)
        self.T_cw, self.last_ok, self.prev_gray = T, True, gray
        return FrameResult(status, invert_pose(T), inliers, gray, sigma)

    def _lose(self, gray: np.ndarray) -> None:
        self.last_ok = False
        self.track_ids = np.zeros(0, np.int64)
        self.track_uv = np.zeros((0, 2))
        self.prev_gray = gray
        self.velocity = np.eye(4)

    def correct(self, T_world_cam: np.ndarray) -> None:
        """Replace the last frame's pose (a refinement after :meth:`process`); the velocity follows."""
        if self.T_cw is None:
            return
        T = invert_pose(T_world_cam)
        self.velocity = T @ invert_pose(self.T_cw) @ self.velocity
        self.T_cw = T

    # --- tracking --------------------------------------------------------------------------
    def _project(self, T_cw: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return project_points(self.K, T_cw, self.model.points[ids])

    def _plausible(self, T_cw: np.ndarray) -> bool:
        """A pose near enough to the last one (a wrong PnP branch jumps far)."""
        if self.T_cw is None:
            return True
        step = np.linalg.norm(invert_pose(T_cw)[:3, 3] - invert_pose(self.T_cw)[:3, 3])
        return bool(step <= self.settings.max_step * self.step_scale)

    def _track(self, gray: np.ndarray) -> tuple[np.ndarray | None, int]:
        assert self.T_cw is not None and self.prev_gray is not None
        prior = self.velocity @ self.T_cw
        ids, uv = self.track_ids, self.track_uv
        if len(ids):
            guess, z = self._project(prior, ids)
            guess = np.where((z > 0)[:, None] & np.isfinite(guess), guess, uv)
            moved, ok = self.lk.track(self.prev_gray, gray, uv, guess)
            ok &= inside_mask(self.model.fov, np.where(ok[:, None], moved, 0.0))
            ids, uv = ids[ok], moved[ok]
        T = None
        if len(ids) >= self.settings.min_inliers:
            est = estimate_pose(
                self.K,
                self.model.points[ids],
                uv,
                guess=prior,
                threshold_px=self.settings.threshold_px,
                min_inliers=self.settings.min_inliers,
                iterations=30,
                seed=self.settings.seed,
            )
            if est is not None and self._plausible(est.T_cam_world):
                T = est.T_cam_world
                ids, uv = ids[est.inliers], uv[est.inliers]
        if T is None:
            # Too few tracks survived (a fast sweep): the prior may still find the map's points.
            T, ids, uv = self._reacquire_pose(gray, prior)
            if T is None:
                return None, 0
        return self._finish(gray, T, ids, uv)

    def _finish(self, gray: np.ndarray, T: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, int]:
        """Top up the tracks from the nearest keyframe, refine the pose on all of them, keep the agreeing ones."""
        if len(ids) < self.settings.reacquire_below * self.settings.target_tracks:
            new_ids, new_uv = self._reacquire(gray, T, exclude=ids)
            ids, uv = np.concatenate([ids, new_ids]), np.concatenate([uv, new_uv])
        T = self._refine_lm(T, ids, uv)
        proj, z = self._project(T, ids)
        keep = (z > 0) & (np.linalg.norm(proj - uv, axis=1) < self.settings.threshold_px * 1.5)
        self.track_ids, self.track_uv = ids[keep], uv[keep]
        return T, int(keep.sum())

    def _refine_lm(self, T: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
        if len(ids) < 6:
            return T
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        tvec = T[:3, 3].reshape(3, 1).copy()
        obj = np.ascontiguousarray(self.model.points[ids], dtype=np.float64).reshape(-1, 1, 3)
        img = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, self.K, None, rvec, tvec)
        out = np.eye(4)
        out[:3, :3] = cv2.Rodrigues(rvec)[0]
        out[:3, 3] = tvec.ravel()
        return out

    def nearest_keyframe(self, T_cw: np.ndarray) -> int:
        """The keyframe whose camera is nearest (position, then viewing direction) to pose ``T_cw``."""
        T_wc = invert_pose(T_cw)
        distance = np.linalg.norm(self.kf_centres - T_wc[:3, 3], axis=1) / self.step_scale
        angle = np.degrees(np.arccos(np.clip(self.kf_axes @ T_wc[:3, 2], -1.0, 1.0)))
        return int(np.argmin(distance + angle / 10.0))

    def _reacquire(self, gray: np.ndarray, T_cw: np.ndarray, exclude: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map points of the nearest keyframe found in ``gray`` by LK from the keyframe: ``(ids [n], uv [n, 2])``."""
        k = self.nearest_keyframe(T_cw)
        ids, kf_uv = self.model.kf_obs[k]
        fresh = ~np.isin(ids, exclude)
        ids, kf_uv = ids[fresh], kf_uv[fresh]
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        guess, z = self._project(T_cw, ids)
        ok = (z > 0) & np.isfinite(guess).all(axis=1)
        ok[ok] = inside_mask(self.model.fov, guess[ok])
        ids, kf_uv, guess = ids[ok], kf_uv[ok], guess[ok]
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        found, good = self.reacquire_lk.track(self.model.kf_gray[k], gray, kf_uv, guess)
        good &= np.linalg.norm(found - guess, axis=1) < self.settings.reacquire_gate_px
        return ids[good], found[good]

    def _reacquire_pose(self, gray: np.ndarray, T_cw: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """A pose from points re-acquired around pose ``T_cw`` (a prior or the last good pose)."""
        empty = np.zeros(0, np.int64)
        ids, uv = self._reacquire(gray, T_cw, exclude=empty)
        if len(ids) < self.settings.min_inliers:
            return None, ids, uv
        est = estimate_pose(
            self.K,
            self.model.points[ids],
            uv,
            guess=T_cw,
            threshold_px=self.settings.threshold_px,
            min_inliers=self.settings.min_inliers,
            iterations=50,
            seed=self.settings.seed,
        )
        if est is None or not self._plausible(est.T_cam_world):
            return None, ids, uv
        return est.T_cam_world, ids[est.inliers], uv[est.inliers]

    # --- relocalisation --------------------------------------------------------------------
    def _relocalise(self, gray: np.ndarray) -> tuple[np.ndarray | None, int]:
        if self.T_cw is not None:
            T, ids, uv = self._reacquire_pose(gray, self.T_cw)
            if T is not None:
                return self._finish(gray, T, ids, uv)
        s = self.settings
        match = relocalise_by_descriptors(
            self.K,
            gray,
            self.grid,
            self.model.database,
            self.model.database_points,
            self.model.points,
            size_px=s.descriptor_size_px,
            ratio=s.descriptor_ratio,
            threshold_px=s.threshold_px * 2,
            min_inliers=s.min_inliers,
            iterations=s.reloc_iterations,
            seed=s.seed,
        )
        if match is None:
            return None, 0
        inl = match.est.inliers
        self.T_cw = None  # a jump: no plausibility against the pose before the loss
        T, inliers = self._finish(gray, match.est.T_cam_world, match.points[inl], match.uv[inl])
        if inliers < s.confirm_factor * s.min_inliers:
            # The map around that pose does not confirm it (re-acquisition found too little): lost.
            self.track_ids, self.track_uv = np.zeros(0, np.int64), np.zeros((0, 2))
            return None, 0
        return T, inliers
