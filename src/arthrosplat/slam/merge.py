"""The merge of map segments: every other segment that relocalises in the largest joins it by a
similarity (Sim(3)), with the point pairs that tie the two maps together in the global BA.

:func:`merge_segments` tries the segments until none merges; :func:`similarity_between` finds the
similarity and the pairs to fuse from the keyframe of the other segment that relocalises best;
:func:`absorb` appends a segment mapped by that similarity.
"""

from __future__ import annotations

import logging

import numpy as np

from arthrosplat.geometry import invert_pose
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.localise import match_in_map
from arthrosplat.slam.relocalise import Similarity
from arthrosplat.slam.segment import Segment

log = logging.getLogger(__name__)


def merge_segments(best: Segment, others: list[Segment], conf: SlamConfig, track_mask: np.ndarray) -> list[Segment]:
    """Merge into ``best`` every segment one of whose keyframes relocalises in ``best``'s map;
    returns the merged segments (see :func:`similarity_between`). A merge grows ``best``'s
    descriptors, so the segments left over are tried again until none merges."""
    merged: list[Segment] = []
    if not conf.merge_segments:
        return merged
    pending = sorted(others, key=lambda s: len(s.poses), reverse=True)
    progress = True
    while pending and progress:
        progress = False
        for other in list(pending):
            sim, pairs = similarity_between(other, best, conf, track_mask)
            if sim is None:
                continue
            log.info(
                "merged a segment of %d frames (%d fused points, scale %.3f)", len(other.poses), len(pairs), sim.scale
            )
            absorb(best, other, sim, pairs[:, 0], pairs[:, 1])
            merged.append(other)
            pending.remove(other)
            progress = True
    return merged


def similarity_between(
    other: Segment, best: Segment, conf: SlamConfig, track_mask: np.ndarray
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
        match = match_in_map(best, conf, gray, track_mask, database, conf.merge_min_points)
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


def absorb(into: Segment, other: Segment, sim: Similarity, fused_other: np.ndarray, fused_into: np.ndarray) -> None:
    """Append ``other`` to ``into``, mapped into its world by ``sim``; ``other``'s points
    ``fused_other [m]`` become ``into``'s ``fused_into [m]`` (their observations then tie the two
    maps in BA). ``other`` is left as it was; ``into``'s keyframes are in frame order again."""
    pt_off, kf_off, tr_off = into.points.n, len(into.kf_frames), into.track_point.n
    pt_map = np.arange(other.points.n, dtype=np.int64) + pt_off
    pt_map[fused_other] = fused_into
    into.points.extend(sim.apply(other.points.view))
    into.colors.extend(other.colors.view)
    alive = other.point_alive.view.copy()
    alive[fused_other] = False
    into.point_alive.extend(alive)
    into.obs_pt.extend(pt_map[other.obs_pt.view])
    into.obs_kf.extend(other.obs_kf.view + kf_off)
    into.obs_uv.extend(other.obs_uv.view)
    into.obs_valid.extend(other.obs_valid.view)
    tp = other.track_point.view
    into.track_point.extend(np.where(tp >= 0, pt_map[np.maximum(tp, 0)], -1))
    into.kf_frames.extend(other.kf_frames)
    into.kf_T.extend(sim.apply_to_pose(T) for T in other.kf_T)
    into.kf_reasons.extend(other.kf_reasons)
    into.kf_tracks.extend((ids + tr_off, uv) for ids, uv in other.kf_tracks)
    into.kf_descriptors.extend((pt_map[p], uv, d) for p, uv, d in other.kf_descriptors)
    for f, (ids, uv) in other.frame_tracks.items():
        into.frame_tracks.setdefault(f, (ids + tr_off, uv))
    for f, T in other.poses.items():
        into.poses.setdefault(f, sim.apply_to_pose(T))
    into.init_failed.extend(other.init_failed)
    # Keyframes in frame order again (the sparse model's images, the anchor of global BA).
    order = np.argsort(into.kf_frames, kind="stable")
    new_of_old = np.empty(len(order), dtype=np.int64)
    new_of_old[order] = np.arange(len(order))
    into.kf_gray.extend(other.kf_gray)
    for name in ("kf_frames", "kf_T", "kf_reasons", "kf_tracks", "kf_descriptors", "kf_gray"):
        values = getattr(into, name)
        setattr(into, name, [values[k] for k in order])
    into.obs_kf.data[: into.obs_kf.n] = new_of_old[into.obs_kf.view]
    into.kf_images.clear()
    into.pending.clear()
