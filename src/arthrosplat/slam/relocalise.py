"""Relocalisation by descriptors: a frame that tracking lost is matched to the map's points.

Tracks carry no appearance, so after a fast sweep (the view turns by tens of degrees between
two frames, or jumps away and back) nothing links the new frame to the map. Every keyframe
therefore stores a SIFT descriptor of each map point it observes, computed at the point's
tracked pixel on the normalised grey frame, with an orientation from the patch's intensity
centroid (so a view rolled by any angle still matches). A lost frame is described the same way
on a dense grid of pixels (:func:`grid_points`), matched to the descriptors with Lowe's ratio
test, and localised by PnP-RANSAC. A dense grid rather than re-detected corners: on the weakly
textured tissue a corner detector fires at the same place in two distant views for only about a
third of the map's points (measured on the orbit phantom, docs/slam.md), while every map point
has a grid pixel within a pixel or two.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import cv2
import numpy as np

from arthrosplat.slam.multiview import PoseEstimate, estimate_pose

log = logging.getLogger(__name__)

#: Radius (px) of the disc whose intensity centroid orients a descriptor.
ORIENTATION_RADIUS_PX = 7


def keypoint_orientations(image: np.ndarray, uv: np.ndarray, radius: int = ORIENTATION_RADIUS_PX) -> np.ndarray:
    """``[N]`` float degrees in [0, 360): the direction from each pixel ``uv [N, 2]`` (centres at
    +0.5) to the intensity centroid of the disc of ``radius`` around it in ``image [H, W]`` uint8.

    Rotating the image rotates this direction with it (ORB's oriented FAST uses the same moment),
    so descriptors computed along it are invariant to the scope's roll.
    """
    if len(uv) == 0:
        return np.zeros(0)
    h, w = image.shape
    dy, dx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disc = dx**2 + dy**2 <= radius**2
    dx, dy = dx[disc].astype(np.float64), dy[disc].astype(np.float64)
    c = np.floor(uv[:, 0]).astype(np.int64)
    r = np.floor(uv[:, 1]).astype(np.int64)
    cols = np.clip(c[:, None] + dx.astype(np.int64)[None], 0, w - 1)
    rows = np.clip(r[:, None] + dy.astype(np.int64)[None], 0, h - 1)
    values = image[rows, cols].astype(np.float64)
    m10 = values @ dx
    m01 = values @ dy
    return np.degrees(np.arctan2(m01, m10)) % 360.0


def grid_points(mask: np.ndarray, step: int) -> np.ndarray:
    """Pixel centres ``[n, 2]`` (+0.5) every ``step`` pixels inside ``mask [H, W]`` bool."""
    h, w = mask.shape
    rows, cols = np.mgrid[step // 2 : h : step, step // 2 : w : step]
    rows, cols = rows.ravel(), cols.ravel()
    inside = mask[rows, cols]
    return np.column_stack([cols[inside], rows[inside]]).astype(np.float64) + 0.5


def describe(image: np.ndarray, uv: np.ndarray, size_px: float) -> np.ndarray:
    """SIFT descriptors ``[N, 128]`` float32 at the pixels ``uv [N, 2]`` of ``image [H, W]`` uint8.

    ``size_px``: the keypoint diameter handed to SIFT (its window is a few times larger); the
    orientation comes from :func:`keypoint_orientations`. Every input point gets a row.
    """
    if len(uv) == 0:
        return np.zeros((0, 128), dtype=np.float32)
    angles = keypoint_orientations(image, uv)
    keypoints = [
        cv2.KeyPoint(float(u - 0.5), float(v - 0.5), float(size_px), float(a)) for (u, v), a in zip(uv, angles)
    ]
    sift = cv2.SIFT_create()  # type: ignore[attr-defined]  # (missing from the OpenCV stubs)
    out_kp, desc = sift.compute(image, keypoints)
    if desc is None or len(out_kp) != len(uv):
        # SIFT keeps every provided keypoint; anything else would misalign the rows.
        raise RuntimeError(f"SIFT described {0 if desc is None else len(out_kp)} of {len(uv)} keypoints")
    return desc.astype(np.float32)


def match_descriptors(query: np.ndarray, database: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matches that pass Lowe's ratio test: ``(query rows [M], database rows [M])``.

    ``query [Q, D]``, ``database [B, D]`` float32. A database row matched by several query rows
    keeps only its closest one (one pixel per map point).
    """
    if len(query) == 0 or len(database) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(query, database, k=2)
    q, d, dist = [], [], []
    for pair in pairs:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            q.append(pair[0].queryIdx)
            d.append(pair[0].trainIdx)
            dist.append(pair[0].distance)
    if not q:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    q_arr, d_arr, dist_arr = np.array(q), np.array(d), np.array(dist)
    order = np.lexsort((dist_arr, d_arr))
    first = np.ones(len(order), dtype=bool)
    first[1:] = d_arr[order][1:] != d_arr[order][:-1]
    keep = order[first]
    return q_arr[keep].astype(np.int64), d_arr[keep].astype(np.int64)


class DescriptorMatch(NamedTuple):
    """A frame localised by descriptor matches to map points."""

    est: PoseEstimate  # pose and inliers over the matches
    uv: np.ndarray  # [M, 2] pixels of the matches in the frame
    points: np.ndarray  # [M] int64 map point ids of the matches (caller's numbering)


def relocalise_by_descriptors(
    K: np.ndarray,
    image: np.ndarray,
    query_uv: np.ndarray,
    database: np.ndarray,
    database_points: np.ndarray,
    point_xyz: np.ndarray,
    *,
    size_px: float,
    ratio: float,
    threshold_px: float,
    min_inliers: int,
    iterations: int,
    seed: int,
) -> DescriptorMatch | None:
    """Localise ``image [H, W]`` uint8 (normalised grey) against map points by their descriptors.

    Args:
        K: ``[3, 3]`` intrinsics.
        query_uv: ``[Q, 2]`` pixels of the frame to describe (:func:`grid_points`).
        database: ``[B, 128]`` float32 descriptors of map points (several rows may share a point).
        database_points: ``[B]`` int64 the map point of each row.
        point_xyz: ``[P, 3]`` world positions indexed by the ids of ``database_points``.
        size_px, ratio: :func:`describe` size and :func:`match_descriptors` ratio.
        threshold_px, min_inliers, iterations, seed: PnP-RANSAC settings.

    Returns the pose with its matches, or ``None`` when fewer than ``min_inliers`` agree. Each map
    point is matched at most once.
    """
    if len(query_uv) < min_inliers or len(database) < min_inliers:
        return None
    q_desc = describe(image, query_uv, size_px)
    qi, di = match_descriptors(q_desc, database, ratio)
    points = database_points[di]
    # Several descriptor rows of one point may have won different query pixels: keep the first.
    _, first = np.unique(points, return_index=True)
    qi, points = qi[first], points[first]
    log.debug("descriptor relocalisation: %d pixels, %d descriptors, %d matches", len(query_uv), len(database), len(qi))
    if len(qi) < min_inliers:
        return None
    uv = query_uv[qi]
    est = estimate_pose(
        K,
        point_xyz[points],
        uv,
        guess=None,
        threshold_px=threshold_px,
        min_inliers=min_inliers,
        iterations=iterations,
        seed=seed,
    )
    if est is None:
        return None
    return DescriptorMatch(est, uv, points)


class Similarity(NamedTuple):
    """``y = scale · R @ x + t``: a map's points ``x`` in another map's world ``y``."""

    scale: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]
    inliers: np.ndarray  # [N] bool over the correspondences it was fitted to

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Points ``[N, 3]`` mapped into the other world."""
        return self.scale * x @ self.R.T + self.t

    def apply_to_pose(self, T_cam_world: np.ndarray) -> np.ndarray:
        """A camera's ``T_cam_world [4, 4]`` in this map → in the other (its units: the other's)."""
        out = np.eye(4)
        out[:3, :3] = T_cam_world[:3, :3] @ self.R.T
        out[:3, 3] = self.scale * T_cam_world[:3, 3] - out[:3, :3] @ self.t
        return out
