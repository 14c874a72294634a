"""The 3D Gaussian model's parameters and their two initialisations.

Parameters live in a ``torch.nn.ParameterDict`` with gsplat's names and raw (pre-activation)
values, which are also the values of the 3DGS PLY:

- ``means [N, 3]``: centres, world frame, SLAM units.
- ``quats [N, 4]``: rotations, wxyz, not necessarily normalised.
- ``scales [N, 3]``: log standard deviations along the rotation's axes.
- ``opacities [N]``: logits of the opacity.
- ``sh0 [N, 1, 3]``, ``shN [N, K - 1, 3]``: spherical-harmonic colour coefficients,
  ``K = (degree + 1)²``; colour = SH · dirs + 0.5 (gsplat, 3DGS).

With ``flat=True`` (Gaussian surfels) the scale along the rotation's z axis is a constant
``flat_log_scale`` and not optimised, so each Gaussian is a disc whose normal is that z axis —
the normal the paper renders.

Initialisation: from the SLAM map points (the paper) or from the scale-recovered pseudo-depth
maps of the training keyframes (denser; see ``docs/training.md`` for which converges better).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from arthrosplat.geometry import rotmat_to_quat_wxyz
from arthrosplat.splat._projection import quats_to_rotmats

SH_C0 = 0.28209479177387814


def rgb_to_sh0(rgb: np.ndarray) -> np.ndarray:
    """RGB in 0..1 ``[N, 3]`` → degree-0 SH coefficients ``[N, 3]`` (inverse of SH_C0·c + 0.5)."""
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh0_to_rgb(sh0: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients ``[N, 3]`` → RGB ``[N, 3]`` clamped to 0..1."""
    return np.clip(np.asarray(sh0, dtype=np.float64) * SH_C0 + 0.5, 0.0, 1.0)


def quats_from_normals(normals: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[N, 4]`` (wxyz) of rotations whose z axis is each unit normal ``[N, 3]``."""
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.clip(np.linalg.norm(n, axis=1, keepdims=True), 1e-12, None)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(n, x)
    return rotmat_to_quat_wxyz(np.stack([x, y, n], axis=2))


def estimate_point_normals(points: np.ndarray, viewpoints: np.ndarray, neighbours: int = 10) -> np.ndarray:
    """PCA normals ``[M, 3]`` of a point cloud ``[M, 3]``, oriented towards the mean of ``viewpoints [V, 3]``."""
    points = np.asarray(points, dtype=np.float64)
    k = int(min(neighbours, len(points)))
    if k < 3:
        normals = np.zeros_like(points)
        normals[:, 2] = -1.0
        return normals
    _, idx = cKDTree(points).query(points, k=k)
    local = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("mki,mkj->mij", local, local))
    normals = vectors[:, :, 0]
    towards = np.asarray(viewpoints, dtype=np.float64).mean(axis=0) - points
    normals[(normals * towards).sum(axis=1) < 0] *= -1.0
    return normals


def neighbour_scales(points: np.ndarray, neighbours: int = 3) -> np.ndarray:
    """Mean distance ``[M]`` from each point to its ``neighbours`` nearest others (3DGS's initial scale)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return np.full(len(points), 1e-2)
    k = int(min(neighbours + 1, len(points)))
    distances, _ = cKDTree(points).query(points, k=k)
    scales = distances[:, 1:].mean(axis=1)
    positive = scales[scales > 0]
    floor = float(np.median(positive)) * 0.1 if len(positive) else 1e-3
    return np.maximum(scales, floor)


def points_from_depth(
    depths: list[np.ndarray],
    confidences: list[np.ndarray],
    normals_cam: list[np.ndarray],
    images: list[np.ndarray],
    mask: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    *,
    target_points: int,
    min_confidence: float = 0.3,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project the pseudo-depth maps of keyframes into one deduplicated coloured point cloud.

    Args:
        depths: per keyframe ``[H, W]`` float32 z-depth (SLAM units, 0 = invalid).
        confidences: per keyframe ``[H, W]`` float32 0..1.
        normals_cam: per keyframe ``[H, W, 3]`` camera-frame unit normals facing the camera.
        images: per keyframe ``[H, W, 3]`` uint8 RGB.
        mask: ``[H, W]`` bool FOV mask.
        K: ``[3, 3]`` intrinsics of these maps.
        T_world_cam: ``[F, 4, 4]`` camera→world pose of each keyframe.
        target_points: at most this many points are returned: pixels are taken on a regular
            grid whose stride makes the candidates about that many, merged per voxel, and a
            seeded random subset is kept if there are still too many.
        min_confidence: pixels with lower confidence are not used.
        seed: seeds the subset.

    Returns:
        ``points [M, 3]`` world, ``colors [M, 3]`` float 0..1, ``normals [M, 3]`` world unit.
    """
    usable = [(d > 0) & (c >= min_confidence) & mask for d, c in zip(depths, confidences)]
    candidates = sum(int(u.sum()) for u in usable)
    if candidates == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
    stride = max(1, int(math.floor(math.sqrt(candidates / float(target_points)))))
    focal = 0.5 * (K[0, 0] + K[1, 1])
    all_points, all_colors, all_normals, all_footprints = [], [], [], []
    for depth, use, normals, image, T in zip(depths, usable, normals_cam, images, T_world_cam):
        grid = np.zeros_like(use)
        grid[stride // 2 :: stride, stride // 2 :: stride] = True
        rows, cols = np.nonzero(use & grid)
        z = depth[rows, cols].astype(np.float64)
        x = (cols + 0.5 - K[0, 2]) / K[0, 0] * z
        y = (rows + 0.5 - K[1, 2]) / K[1, 1] * z
        cam = np.stack([x, y, z], axis=1)
        all_points.append(cam @ T[:3, :3].T + T[:3, 3])
        all_normals.append(normals[rows, cols].astype(np.float64) @ T[:3, :3].T)
        all_colors.append(image[rows, cols].astype(np.float64) / 255.0)
        all_footprints.append(z / focal * stride)
    points = np.concatenate(all_points)
    colors = np.concatenate(all_colors)
    normals = np.concatenate(all_normals)
    footprints = np.concatenate(all_footprints)
    # Keyframes overlap: merge the points that share a voxel of the median pixel footprint.
    voxel = float(np.median(footprints))
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)

    def merge(values: np.ndarray) -> np.ndarray:
        out = np.zeros((len(counts),) + values.shape[1:])
        np.add.at(out, inverse, values)
        return out / counts.reshape((-1,) + (1,) * (values.ndim - 1))

    merged_normals = merge(normals)
    merged_normals /= np.clip(np.linalg.norm(merged_normals, axis=1, keepdims=True), 1e-12, None)
    result = (merge(points), merge(colors), merged_normals)
    if len(counts) > target_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(counts), size=target_points, replace=False))
        result = (result[0][keep], result[1][keep], result[2][keep])
    return result


def make_parameters(
    means: np.ndarray,
    colors: np.ndarray,
    scales: np.ndarray,
    quats: np.ndarray,
    *,
    sh_degree: int,
    opacity: float,
    flat_log_scale: float | None = None,
) -> torch.nn.ParameterDict:
    """Build the raw parameters from initial values.

    Args:
        means: ``[N, 3]`` world centres.
        colors: ``[N, 3]`` RGB 0..1 (become the DC SH coefficient; higher bands start at 0).
        scales: ``[N]`` isotropic standard deviation (world units) or ``[N, 3]`` per axis.
        quats: ``[N, 4]`` wxyz.
        sh_degree: highest SH degree the model carries (0..3).
        opacity: initial opacity of every Gaussian (0..1, exclusive).
        flat_log_scale: for flat Gaussians, the constant log z scale (stored in the z column).
    """
    n = len(means)
    scales = np.asarray(scales, dtype=np.float64)
    if scales.ndim == 1:
        scales = np.repeat(scales[:, None], 3, axis=1)
    log_scales = np.log(np.clip(scales, 1e-12, None))
    if flat_log_scale is not None:
        log_scales[:, 2] = flat_log_scale
    rest = (sh_degree + 1) ** 2 - 1
    as_param = lambda array: torch.nn.Parameter(torch.as_tensor(np.asarray(array), dtype=torch.float32).contiguous())
    return torch.nn.ParameterDict(
        {
            "means": as_param(means),
            "quats": as_param(quats),
            "scales": as_param(log_scales),
            "opacities": as_param(np.full(n, math.log(opacity / (1.0 - opacity)))),
            "sh0": as_param(rgb_to_sh0(colors)[:, None, :]),
            "shN": as_param(np.zeros((n, rest, 3))),
        }
    )


def activated(
    params: torch.nn.ParameterDict, flat_log_scale: float | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rasterizer inputs from raw parameters.

    Returns ``means [N, 3]``, ``quats [N, 4]`` (unnormalised; the rasterizer normalises),
    ``scales [N, 3]`` (exp; constant z with ``flat_log_scale``), ``opacities [N]`` (sigmoid),
    ``sh [N, K, 3]``.
    """
    log_scales = params["scales"]
    if flat_log_scale is not None:
        log_scales = torch.cat([log_scales[:, :2], torch.full_like(log_scales[:, 2:], flat_log_scale)], dim=1)
    sh = torch.cat([params["sh0"], params["shN"]], dim=1)
    return params["means"], params["quats"], torch.exp(log_scales), torch.sigmoid(params["opacities"]), sh


def gaussian_normals(quats: torch.Tensor) -> torch.Tensor:
    """World-frame z axis ``[N, 3]`` of each rotation ``quats [N, 4]`` (wxyz, any norm)."""
    return quats_to_rotmats(quats)[..., :, 2]
