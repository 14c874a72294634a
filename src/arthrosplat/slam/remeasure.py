"""Affine re-measurement of a map's observations for the focal self-calibration (``--camera auto``).

The tracker (``tracking.LKTracker``) moves a translation-only window: right for following points
from frame to frame, but between two keyframes far apart the window's content is also scaled,
sheared and turned by the change of viewpoint, which a translation cannot follow. What remains is
an error of a few tenths of a pixel that grows with the baseline and is shared by the points of a
keyframe, so it does not average out: on the phantom it moved the refined focal length by more
than 1 % (docs/slam.md, "Where the focal bias came from"). Re-measuring each observation by
aligning the point's window in its first keyframe with an *affine* warp (forward-additive
Gauss–Newton, as Lucas–Kanade's affine variant) halves that error there.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from arthrosplat.slam.sparse_map import SparseMap

#: Gauss–Newton iterations of each affine alignment (converges in 5–10 from the tracker's position).
AFFINE_ITERATIONS = 15
#: A re-measured position farther than this (px) from the tracker's is a failed alignment (another
#: texture matched): the tracker's position is kept.
AFFINE_MAX_SHIFT_PX = 2.0


def _sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image [H, W]`` float32 at positions ``x, y [N, P]`` (centres at +0.5)."""
    xs, ys = (x - 0.5).astype(np.float32), (y - 0.5).astype(np.float32)
    return cv2.remap(image, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def first_observations(smap: SparseMap) -> np.ndarray:
    """``[M]`` row into the observations of each point's observation in its earliest keyframe (−1: none)."""
    first = np.full(len(smap.points), -1, dtype=np.int64)
    order = np.lexsort((np.arange(len(smap.obs_point)), smap.obs_keyframe))[::-1]
    first[smap.obs_point[order]] = order  # the last write per point is its earliest keyframe's
    return first


def affine_remeasure(smap: SparseMap, gray: Mapping[int, np.ndarray], window: int) -> np.ndarray:
    """``smap.obs_uv`` re-measured ``[O, 2]`` (px, centres at +0.5) by affine window alignment.

    Args:
        smap: the map; each point's observation in its earliest keyframe is its template and is
            returned unchanged.
        gray: input frame index → the keyframe's grey image ``[H, W]`` as the tracker saw it
            (illumination-normalised), for every keyframe of ``smap``.
        window: side of the square window (px), odd (the tracker's ``lk_window``).
    """
    half = window // 2
    grid = np.arange(-half, half + 1, dtype=np.float64)
    dx, dy = (a.ravel() for a in np.meshgrid(grid, grid))
    images = {k: np.asarray(g, dtype=np.float32) for k, g in gray.items()}
    first = first_observations(smap)
    anchor_of = first[smap.obs_point]
    out = smap.obs_uv.astype(np.float64).copy()
    for kf in np.unique(smap.obs_keyframe):
        rows = np.flatnonzero((smap.obs_keyframe == kf) & (anchor_of != np.arange(len(anchor_of))))
        if len(rows) == 0:
            continue
        anchors = anchor_of[rows]
        template = np.empty((len(rows), len(dx)), np.float32)
        for akf in np.unique(smap.obs_keyframe[anchors]):
            pick = smap.obs_keyframe[anchors] == akf
            uv = smap.obs_uv[anchors[pick]]
            template[pick] = _sample(images[int(smap.keyframe_indices[akf])], uv[:, :1] + dx, uv[:, 1:] + dy)
        image = images[int(smap.keyframe_indices[kf])]
        gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0  # intensity per pixel
        gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        # warp: x' = t + (I + [[a, b], [c, d]]) · (dx, dy); parameters (a, b, c, d, tx, ty)
        p = np.zeros((len(rows), 6))
        p[:, 4:] = smap.obs_uv[rows]
        for _ in range(AFFINE_ITERATIONS):
            x = p[:, 4:5] + (1 + p[:, 0:1]) * dx + p[:, 1:2] * dy
            y = p[:, 5:6] + p[:, 2:3] * dx + (1 + p[:, 3:4]) * dy
            residual = _sample(image, x, y) - template
            sx, sy = _sample(gx, x, y), _sample(gy, x, y)
            J = np.stack([sx * dx, sx * dy, sy * dx, sy * dy, sx, sy], axis=-1)  # [N, P, 6]
            H = np.einsum("npi,npj->nij", J, J) + 1e-6 * np.eye(6)
            g = np.einsum("npi,np->ni", J, residual)
            p -= np.linalg.solve(H, g[..., None])[..., 0]
        shift = np.linalg.norm(p[:, 4:] - smap.obs_uv[rows], axis=1)
        good = np.isfinite(shift) & (shift < AFFINE_MAX_SHIFT_PX)
        out[rows[good]] = p[good, 4:]
    return out
