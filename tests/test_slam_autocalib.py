"""``--camera auto``: focal self-calibration in bundle adjustment, and its refusals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.geometry import invert_pose, look_at, make_pose
from arthrosplat.slam.bundle import bundle_adjust_intrinsics, project_radial

K_TRUE = np.array([[300.0, 0.0, 192.0], [0.0, 300.0, 160.0], [0.0, 0.0, 1.0]])


def _calibration_problem(seed: int, k1: float = 0.0, noise_px: float = 0.3, n_points: int = 400):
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


def test_focal_refinement_recovers_the_focal_from_20_percent_off_with_an_honest_sigma():
    errors, sigmas = [], []
    for seed in range(6):
        K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = _calibration_problem(seed)
        result = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
        assert abs(result.fx / K_TRUE[0, 0] - 1) < 0.005
        assert result.fy == pytest.approx(result.fx)  # square pixels stay square
        assert result.bundle.final_rms_px < 0.3 * np.sqrt(2) * 1.05  # at the noise floor
        assert result.residual_sigma_px == pytest.approx(0.3, rel=0.1)
        errors.append(result.fx - K_TRUE[0, 0])
        sigmas.append(result.sigma_fx)
    # σ is what the estimates scatter by: their RMS error within a factor of two of the mean σ.
    spread = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.5 < spread / np.mean(sigmas) < 2.0


def test_focal_and_k1_refinement_recovers_both():
    K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = _calibration_problem(11, k1=-0.1)
    held = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
    freed = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0, refine_k1=True)
    assert freed.sigma_k1 is not None and held.sigma_k1 is None
    assert abs(freed.k1 + 0.1) < 3 * freed.sigma_k1
    assert abs(freed.fx - K_TRUE[0, 0]) < 3 * freed.sigma_fx
    assert freed.bundle.final_rms_px < held.bundle.final_rms_px  # the lens model explains what a pinhole cannot
