"""A frame's pose against a segment's map while it is built: PnP-RANSAC on the frame's tracked map
points, and the two relocalisations of a frame that tracking lost.

:func:`pnp_on_map` is PnP with the tracking thresholds of the settings; :func:`relocalise_from_keyframes`
tracks the recent keyframes' map points straight into the frame, :func:`relocalise_from_descriptors`
matches descriptors of the frame's grid pixels to every keyframe's map points (:func:`match_in_map`,
which the merge of segments uses too); :func:`localise_pending` places the frames tracked between
the initialisation's two keyframes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.multiview import PoseEstimate, estimate_pose, project
from arthrosplat.slam.relocalise import DescriptorMatch, grid_points, relocalise_by_descriptors
from arthrosplat.slam.segment import Segment
from arthrosplat.slam.tracking import PointTracker, inside_mask


def pnp_on_map(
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


def localise_pending(seg: Segment, conf: SlamConfig) -> None:
    """Give a pose to the frames tracked between the initialisation's two keyframes."""
    guess = None
    for f in sorted(seg.frame_tracks):
        if f in seg.poses:
            guess = seg.poses[f]
            continue
        ids, uv = seg.frame_tracks[f]
        _, pts, obs = seg.map_correspondences(ids, uv)
        est = pnp_on_map(seg.K, pts, obs, guess, conf)
        if est is not None:
            seg.poses[f] = est.T_cam_world
            guess = est.T_cam_world


def relocalise_from_keyframes(
    seg: Segment,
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
        est = pnp_on_map(seg.K, pts[ok], uv[ok], None, conf)
        if est is None:
            continue
        ids = kf_ids[sel][ok][est.inliers]
        return est, ids, uv[ok][est.inliers]
    return None


def match_in_map(
    seg: Segment,
    conf: SlamConfig,
    gray_n: np.ndarray,
    track_mask: np.ndarray,
    database: tuple[np.ndarray, np.ndarray],
    min_inliers: int,
) -> DescriptorMatch | None:
    """``gray_n [H, W]`` (a normalised frame) localised in ``seg``'s map by the descriptors of its
    grid pixels inside ``track_mask`` against ``database`` (:meth:`Segment.descriptor_database`)."""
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


def relocalise_from_descriptors(seg: Segment, conf: SlamConfig, gray_n: np.ndarray, track_mask: np.ndarray):
    """Match the frame's grid pixels to every keyframe's map-point descriptors and solve PnP-RANSAC.

    Returns ``(pose estimate, track ids [n], uv [n, 2])`` with one new track per matched inlier
    point (tracking restarts from them), or ``None``.
    """
    match = match_in_map(seg, conf, gray_n, track_mask, seg.descriptor_database(), conf.min_pnp_inliers)
    if match is None:
        return None
    inl = match.est.inliers
    ids = seg.new_tracks(int(inl.sum()))
    seg.track_point.data[ids] = match.points[inl]
    return match.est, ids, match.uv[inl]
