"""Dense initialisation: pixel-aligned Gaussians from the keyframes' pseudo depth (``--init dense``).

The ``depth`` initialisation (``gaussians.points_from_depth``) takes a fixed number of points on a
grid whose stride follows that number, so the Gaussians are as far apart as the count allows and
training must grow the detail. Here the grid is fixed in *pixels* (``DenseInit.stride``, 2 by
default: one Gaussian per 2×2 pixels), every Gaussian is sized to the footprint of its grid cell
at its depth (``z · stride / f``), and keyframes are visited in order with a ray test so that a
surface already covered by an earlier keyframe (or by a SLAM map point) is not covered again:

1. The SLAM map points that agree with a keyframe's pseudo depth (``|z_point − z_depth| ≤
   depth_tolerance · z_depth`` at the pixel they project to) are kept first: they are the
   best-localised surface points; where the sparse map is dense, nothing is added.
2. For each keyframe, every Gaussian kept so far is projected into it; a grid cell is *covered*
   when one lands in it at the depth the keyframe sees there (within the tolerance, so a
   surface behind or in front does not count). Each confident (``confidence ≥
   min_confidence``), in-FOV, uncovered cell gets one Gaussian at its centre pixel's
   back-projected depth: colour the cell's mean, averaged over every keyframe that sees the
   Gaussian at its depth (:func:`seen_colours`), rotation from the pseudo normal, in-plane scale
   ``scale_factor`` × the cell's footprint.
3. When the result would exceed ``max_points`` the pass is repeated with a stride one pixel
   larger (the cover of a coarser grid), so the count is bounded without holes.

Training then refines these Gaussians instead of growing them from a thin start. Measured
(``docs/training.md``, "Fidelity (issue 27)"): higher held-out SSIM, lower PSNR than ``depth`` at
1000 steps, so it is the start of the ``fast``, ``high`` and ``gpu`` presets, not the default.
Everything is deterministic (no random choice).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.splat.config import DenseInit

log = logging.getLogger(__name__)


class KeyframeView(Protocol):
    """What the dense initialisation reads of a training keyframe (``splat.scene.View``): image
    ``[H, W, 3]`` float 0..1, mask ``[H, W]`` (1 inside the FOV), ``K [3, 3]``, viewmat ``[4, 4]``
    world→camera, and its pseudo ``(depth, confidence, normals)``."""

    image: torch.Tensor
    mask: torch.Tensor
    K: torch.Tensor
    viewmat: torch.Tensor

    def pseudo_depth(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...


@dataclass
class DensePoints:
    """The dense initialisation's Gaussians (world frame, SLAM units).

    ``points [M, 3]`` centres; ``colors [M, 3]`` RGB 0..1; ``normals [M, 3]`` unit, facing the
    keyframe that added them; ``scales [M]`` in-plane standard deviation; ``source [M]`` int,
    the keyframe index that added each one (``-1``: a SLAM map point); ``stride`` the grid step used.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    scales: np.ndarray
    source: np.ndarray
    stride: int

    def __len__(self) -> int:
        return len(self.points)


def _project(points: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel column, row (integer, floor of the continuous coordinate) and z of world ``points [N, 3]``."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    cam = (points - t) @ R  # world → camera: Rᵀ (p − t)
    z = cam[:, 2]
    safe = np.where(z > 1e-12, z, 1.0)
    u = K[0, 0] * cam[:, 0] / safe + K[0, 2]
    v = K[1, 1] * cam[:, 1] / safe + K[1, 2]
    return np.floor(u).astype(np.int64), np.floor(v).astype(np.int64), z


def cell_colours(image: np.ndarray, stride: int) -> np.ndarray:
    """``[H, W, 3]`` float 0..1: each pixel's colour averaged over the ``stride × stride`` box around it.

    A Gaussian stands for its whole cell, so it takes the cell's mean colour, not one pixel's
    (sampling one pixel in ``stride`` aliases 1–3 px texture)."""
    from scipy.ndimage import uniform_filter

    rgb = np.asarray(image, dtype=np.float64) / 255.0
    return uniform_filter(rgb, size=(stride, stride, 1), mode="nearest") if stride > 1 else rgb


def seen_colours(
    points: np.ndarray,
    colours: np.ndarray,
    images: list[np.ndarray],
    depths: list[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    stride: int,
    tolerance: float,
) -> np.ndarray:
    """``[N, 3]`` colour of each point averaged over every keyframe that sees it (the ray test), its own included.

    The scope's light moves with the camera, so one keyframe's colour carries that frame's
    vignetting and fall-off; the mean over the keyframes that see a point is closer to the
    evenly lit colour the photometric model starts from. ``colours [N, 3]`` are the fallback
    (a point no keyframe sees at its depth keeps its own)."""
    total = np.zeros((len(points), 3))
    count = np.zeros(len(points))
    for image, depth, T in zip(images, depths, T_world_cam):
        H, W = depth.shape
        col, row, z = _project(points, T, K)
        inside = np.nonzero((z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H))[0]
        surface = depth[row[inside], col[inside]].astype(np.float64)
        same = inside[(surface > 0) & (np.abs(z[inside] - surface) <= tolerance * surface)]
        total[same] += cell_colours(image, stride)[row[same], col[same]]
        count[same] += 1
    return np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], colours)


def covered_cells(
    points: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, depth: np.ndarray, stride: int, tolerance: float
) -> np.ndarray:
    """Grid cells ``[H // stride + 1, W // stride + 1]`` bool that a projected point covers at the surface depth.

    A point covers the cell of the pixel it projects to when the keyframe's depth there is valid
    and within ``tolerance`` (relative) of the point's z — points on another surface along the ray
    (behind it, or a floater in front) do not count.
    """
    H, W = depth.shape
    cells = np.zeros((H // stride + 1, W // stride + 1), dtype=bool)
    if len(points) == 0:
        return cells
    col, row, z = _project(points, T_world_cam, K)
    inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    col, row, z = col[inside], row[inside], z[inside]
    surface = depth[row, col].astype(np.float64)
    same = (surface > 0) & (np.abs(z - surface) <= tolerance * surface)
    cells[row[same] // stride, col[same] // stride] = True
    return cells


def _sparse_seed(
    sparse_points: np.ndarray,
    sparse_colors: np.ndarray,
    depths: list[np.ndarray],
    usable: list[np.ndarray],
    normals_cam: list[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    stride: int,
    conf: DenseInit,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The map points that some keyframe's confident pseudo depth agrees with, one per grid cell.

    Returns points, colours (0..1), world normals and footprint scales of the kept map points.
    """
    n = len(sparse_points)
    kept = np.zeros(n, dtype=bool)
    normals = np.zeros((n, 3))
    scales = np.zeros(n)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    for depth, use, normal_map, T in zip(depths, usable, normals_cam, T_world_cam):
        H, W = depth.shape
        todo = np.nonzero(~kept)[0]
        if len(todo) == 0:
            break
        col, row, z = _project(sparse_points[todo], T, K)
        inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
        todo, col, row, z = todo[inside], col[inside], row[inside], z[inside]
        surface = depth[row, col].astype(np.float64)
        agree = use[row, col] & (np.abs(z - surface) <= conf.depth_tolerance * surface)
        # One map point per grid cell: the first in index order.
        cell = (row // stride) * (W // stride + 1) + col // stride
        _, first = np.unique(cell[agree], return_index=True)
        chosen = todo[agree][first]
        kept[chosen] = True
        normals[chosen] = normal_map[row[agree][first], col[agree][first]].astype(np.float64) @ T[:3, :3].T
        scales[chosen] = conf.scale_factor * z[agree][first] * stride / focal
    colors = np.asarray(sparse_colors, dtype=np.float64)[kept] / 255.0
    return sparse_points[kept], colors, normals[kept], scales[kept]


def _dense_pass(
    depths: list[np.ndarray],
    usable: list[np.ndarray],
    normals_cam: list[np.ndarray],
    images: list[np.ndarray],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    stride: int,
    conf: DenseInit,
    sparse: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None,
) -> DensePoints:
    """One pass over the keyframes at grid step ``stride`` (steps 1–2 of the module docstring)."""
    focal = 0.5 * (K[0, 0] + K[1, 1])
    parts_p, parts_c, parts_n, parts_s, parts_src = [], [], [], [], []
    if sparse is not None and len(sparse[0]):
        parts_p.append(sparse[0])
        parts_c.append(sparse[1])
        parts_n.append(sparse[2])
        parts_s.append(sparse[3])
        parts_src.append(np.full(len(sparse[0]), -1, dtype=np.int64))
    for k, (depth, use, normal_map, image, T) in enumerate(zip(depths, usable, normals_cam, images, T_world_cam)):
        H, W = depth.shape
        so_far = np.concatenate(parts_p) if parts_p else np.zeros((0, 3))
        covered = covered_cells(so_far, T, K, depth, stride, conf.depth_tolerance)
        grid = np.zeros((H, W), dtype=bool)
        grid[stride // 2 :: stride, stride // 2 :: stride] = True
        rows, cols = np.nonzero(use & grid)
        fresh = ~covered[rows // stride, cols // stride]
        rows, cols = rows[fresh], cols[fresh]
        z = depth[rows, cols].astype(np.float64)
        cam = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0] * z, (rows + 0.5 - K[1, 2]) / K[1, 1] * z, z], axis=1)
        parts_p.append(cam @ T[:3, :3].T + T[:3, 3])
        parts_n.append(normal_map[rows, cols].astype(np.float64) @ T[:3, :3].T)
        parts_c.append(cell_colours(image, stride)[rows, cols])
        parts_s.append(conf.scale_factor * z * stride / focal)
        parts_src.append(np.full(len(rows), k, dtype=np.int64))
    if not parts_p:
        empty = np.zeros((0, 3))
        return DensePoints(empty, empty, empty, np.zeros(0), np.zeros(0, dtype=np.int64), stride)
    normals = np.concatenate(parts_n)
    normals /= np.clip(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12, None)
    return DensePoints(
        np.concatenate(parts_p),
        np.concatenate(parts_c),
        normals,
        np.concatenate(parts_s),
        np.concatenate(parts_src),
        stride,
    )


def dense_points(
    depths: list[np.ndarray],
    confidences: list[np.ndarray],
    normals_cam: list[np.ndarray],
    images: list[np.ndarray],
    mask: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    conf: DenseInit,
    *,
    min_confidence: float = 0.3,
    sparse_points: np.ndarray | None = None,
    sparse_colors: np.ndarray | None = None,
) -> DensePoints:
    """Pixel-aligned, deduplicated Gaussians from the keyframes' pseudo depth (module docstring).

    Args:
        depths: per keyframe ``[H, W]`` float32 z-depth (SLAM units, 0 = invalid).
        confidences: per keyframe ``[H, W]`` float32 0..1.
        normals_cam: per keyframe ``[H, W, 3]`` camera-frame unit normals facing the camera.
        images: per keyframe ``[H, W, 3]`` uint8 RGB.
        mask: ``[H, W]`` bool FOV mask.
        K: ``[3, 3]`` intrinsics of these maps (pixel centres at integer + 0.5).
        T_world_cam: ``[F, 4, 4]`` camera→world pose of each keyframe.
        conf: the options (stride, count bound, ray-test tolerance, size).
        min_confidence: pixels with lower confidence get no Gaussian.
        sparse_points: ``[P, 3]`` SLAM map points (world) kept first where the depth agrees, or ``None``.
        sparse_colors: ``[P, 3]`` uint8 their colours.

    Returns:
        The Gaussians (:class:`DensePoints`); at most ``conf.max_points`` of them.
    """
    conf.validate()
    usable = [(d > 0) & (c >= min_confidence) & mask for d, c in zip(depths, confidences)]
    if not any(u.any() for u in usable):
        raise ArthrosplatError("no confident pseudo-depth pixel to initialise from; use --init sparse")
    K = np.asarray(K, dtype=np.float64)
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    stride = conf.stride
    limit = max(depths[0].shape)
    while True:
        sparse = None
        if conf.use_sparse and sparse_points is not None and len(sparse_points) and sparse_colors is not None:
            sparse = _sparse_seed(
                np.asarray(sparse_points, dtype=np.float64),
                np.asarray(sparse_colors),
                depths,
                usable,
                normals_cam,
                K,
                T_world_cam,
                stride,
                conf,
            )
        result = _dense_pass(depths, usable, normals_cam, images, K, T_world_cam, stride, conf, sparse)
        if conf.average_colours:
            result.colors = seen_colours(
                result.points, result.colors, images, depths, K, T_world_cam, stride, conf.depth_tolerance
            )
        if len(result) <= conf.max_points or stride >= limit:
            break
        log.info(
            "dense init: %d Gaussians at stride %d > %d, trying stride %d",
            len(result),
            stride,
            conf.max_points,
            stride + 1,
        )
        stride += 1
    if len(result) > conf.max_points:  # only with a bound below one Gaussian per keyframe
        n = conf.max_points
        result = DensePoints(
            result.points[:n], result.colors[:n], result.normals[:n], result.scales[:n], result.source[:n], stride
        )
    log.info(
        "dense init: %d Gaussians (%d from the SLAM map) at a %d-pixel stride over %d keyframes",
        len(result),
        int((result.source < 0).sum()),
        result.stride,
        len(depths),
    )
    return result


def dense_parameters(
    views: Sequence[KeyframeView],
    sparse_points: np.ndarray,
    sparse_colors: np.ndarray,
    conf: DenseInit,
    *,
    min_confidence: float,
    sh_degree: int,
    opacity: float,
    flat_log_scale: float | None,
) -> torch.nn.ParameterDict:
    """The raw Gaussian parameters of ``--init dense`` for the training keyframes ``views``
    (``sparse_points [P, 3]`` world, ``sparse_colors [P, 3]`` uint8: the SLAM map).

    Scales: ``DensePoints.scales`` in-plane (x, y); z the same, or the flat constant with surfels.
    """
    from arthrosplat.splat.gaussians import make_parameters, quats_from_normals

    depth_maps = [v.pseudo_depth() for v in views]
    result = dense_points(
        [d.cpu().numpy() for d, _, _ in depth_maps],
        [c.cpu().numpy() for _, c, _ in depth_maps],
        [n.cpu().numpy() for _, _, n in depth_maps],
        [np.round(v.image.cpu().numpy() * 255).astype(np.uint8) for v in views],
        views[0].mask.cpu().numpy() > 0.5,
        views[0].K.cpu().numpy().astype(np.float64),
        np.stack([invert_pose(v.viewmat.cpu().numpy().astype(np.float64)) for v in views]),
        conf,
        min_confidence=min_confidence,
        sparse_points=sparse_points,
        sparse_colors=sparse_colors,
    )
    return make_parameters(
        result.points,
        result.colors,
        result.scales,
        quats_from_normals(result.normals),
        sh_degree=sh_degree,
        opacity=opacity,
        flat_log_scale=flat_log_scale,
    )
