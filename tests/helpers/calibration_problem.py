"""A bundle-adjustment problem with a known focal length and radial k1: points seen by seven cameras on
an arc, the start perturbed, and the SLAM result that holds it (test_slam_autocalib.py, test_slam_autok1.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from arthrosplat.geometry import invert_pose, look_at, make_pose
from arthrosplat.slam.bundle_intrinsics import project_radial

K_TRUE = np.array([[300.0, 0.0, 192.0], [0.0, 300.0, 160.0], [0.0, 0.0, 1.0]])


def calibration_problem(seed: int, k1: float = 0.0, noise_px: float = 0.3, n_points: int = 400):
    """Points in a 24 x 24 x 25 mm volume seen by 7 cameras on a ±30° arc (the viewing directions
    and depths vary, so the focal length is determined), observations with Gaussian pixel noise;
    returns the truth, the start (poses and points perturbed, focal 20 % too long) and the observations."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-12, -12, 20], [12, 12, 45], size=(n_points, 3))
    angles = np.radians(np.linspace(-30, 30, 7))
    eyes = [np.array([30 * np.sin(a), 6 * np.cos(3 * a), 30 - 30 * np.cos(a)]) for a in angles]
    T = np.stack([invert_pose(look_at(e, np.array([0, 0, 32.0]), np.array([0, -1, 0]))) for e in eyes])
    obs_kf = np.repeat(np.arange(len(T)), n_points)
    obs_pt = np.tile(np.arange(n_points), len(T))
    uv, _ = project_radial(K_TRUE, k1, T, points, obs_kf, obs_pt)
    obs_uv = uv + rng.normal(scale=noise_px, size=uv.shape)
    T_start = T.copy()
    for v in range(1, len(T)):
        dR = Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix()
        T_start[v] = make_pose(dR @ T[v][:3, :3], T[v][:3, 3] + rng.normal(scale=0.2, size=3))
    K_start = K_TRUE.copy()
    K_start[0, 0] = K_start[1, 1] = 1.2 * K_TRUE[0, 0]
    fixed = np.zeros(len(T), dtype=bool)
    fixed[0] = True
    points_start = points + rng.normal(scale=0.5, size=points.shape)
    return K_start, T_start, points_start, obs_kf, obs_pt, obs_uv, fixed


def slam_result_of(
    T_cam_world: np.ndarray, points: np.ndarray, obs_kf: np.ndarray, obs_pt: np.ndarray, obs_uv: np.ndarray
) -> SimpleNamespace:
    """What the self-calibration reads of a SLAM result (its ``sparse_map``), for a problem's poses
    ``[K, 4, 4]`` (world→camera), points ``[P, 3]`` and observations; keyframe ``k`` is frame ``k``."""
    from arthrosplat.slam.sparse_map import SparseMap

    return SimpleNamespace(
        sparse_map=SparseMap(
            keyframe_indices=np.arange(len(T_cam_world)),
            T_world_cam=invert_pose(T_cam_world),
            points=points,
            colors=np.zeros((len(points), 3), np.uint8),
            obs_point=obs_pt,
            obs_keyframe=obs_kf,
            obs_uv=obs_uv,
        )
    )
