"""PnP, triangulation, two-view initialisation and bundle adjustment on projected points."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from arthrosplat.geometry import invert_pose, look_at, make_pose
from arthrosplat.slam.bundle import bundle_adjust, bundle_adjust_scipy, reprojection_errors
from arthrosplat.slam.multiview import estimate_pose, initialise_two_view, project, triangulate_tracks

K = np.array([[300.0, 0.0, 192.0], [0.0, 300.0, 160.0], [0.0, 0.0, 1.0]])


def _scene(rng, n=300):
    """Points on a bumpy surface 20–40 mm ahead of cameras moving a few mm sideways."""
    xy = rng.uniform(-15, 15, size=(n, 2))
    z = 30 + 5 * np.sin(xy[:, 0] / 4) * np.cos(xy[:, 1] / 5)
    points = np.column_stack([xy, z])
    eyes = [np.array([-3.0 + 1.5 * k, 0.5 * np.sin(k), 0.3 * k]) for k in range(5)]
    T_cam_world = np.stack([invert_pose(look_at(e, np.array([0, 0, 30.0]), np.array([0, -1, 0]))) for e in eyes])
    return points, T_cam_world


def _rotation_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(Ra @ Rb.T).as_rotvec()))


def test_pnp_recovers_pose_with_noise_and_outliers():
    rng = np.random.default_rng(1)
    points, T = _scene(rng)
    uv, _ = project(K, T[2], points)
    noisy = uv + rng.normal(scale=0.5, size=uv.shape)
    outliers = rng.choice(len(uv), size=30, replace=False)
    noisy[outliers] += rng.uniform(20, 60, size=(30, 2))
    est = estimate_pose(K, points, noisy, threshold_px=2.0)
    assert est is not None
    # Error bound: 0.5 px noise over ~270 points gives ~0.02 mm / 0.02° here; outliers must be rejected.
    assert np.linalg.norm(est.T_cam_world[:3, 3] - T[2][:3, 3]) < 0.1
    assert _rotation_deg(est.T_cam_world[:3, :3], T[2][:3, :3]) < 0.1
    assert not est.inliers[outliers].any()
    assert 0.3 < est.rms_px < 0.8  # the inlier RMS is the noise (0.5·√2 ≈ 0.71 px per 2D point)


def test_pnp_refuses_too_few_points():
    rng = np.random.default_rng(2)
    points, T = _scene(rng, n=10)
    uv, _ = project(K, T[0], points)
    assert estimate_pose(K, points, uv, min_inliers=20) is None


def test_triangulation_with_noise():
    rng = np.random.default_rng(3)
    points, T = _scene(rng)
    obs_point, obs_view, obs_uv = [], [], []
    for v in range(len(T)):
        uv, _ = project(K, T[v], points)
        obs_point.append(np.arange(len(points)))
        obs_view.append(np.full(len(points), v))
        obs_uv.append(uv + rng.normal(scale=0.3, size=uv.shape))
    tri = triangulate_tracks(K, T, np.concatenate(obs_point), np.concatenate(obs_view), np.concatenate(obs_uv),
                             len(points))
    err = np.linalg.norm(tri.points - points, axis=1)
    # Depth error ≈ z² σ / (f b) = 30² · 0.3 / (300 · 6) ≈ 0.15 mm for the 6 mm baseline.
    assert np.median(err) < 0.15
    assert tri.good(min_parallax_deg=1.0, max_error_px=2.0).mean() > 0.95
    assert np.all(tri.parallax_deg > 5) and np.all(tri.parallax_deg < 20)


def test_triangulation_flags_points_behind_and_low_parallax():
    T = np.stack([np.eye(4), make_pose(np.eye(3), [-1.0, 0, 0])])
    behind = np.array([[0.0, 0.0, -10.0]])
    far = np.array([[0.0, 0.0, 1e5]])
    pts = np.concatenate([behind, far])
    uv = np.concatenate([project(K, T[v], pts)[0] for v in range(2)])
    tri = triangulate_tracks(K, T, np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]), uv, 2)
    assert tri.min_depth[0] < 0
    assert tri.parallax_deg[1] < 0.01
    assert not tri.good(1.0, 2.0).any()


def test_two_view_initialisation():
    rng = np.random.default_rng(4)
    points, T = _scene(rng)
    uv0, _ = project(K, T[0], points)
    uv1, _ = project(K, T[4], points)
    init = initialise_two_view(K, uv0 + rng.normal(scale=0.3, size=uv0.shape),
                               uv1 + rng.normal(scale=0.3, size=uv1.shape), seed=0)
    assert init is not None
    T10 = T[4] @ invert_pose(T[0])
    t_true = T10[:3, 3] / np.linalg.norm(T10[:3, 3])
    assert _rotation_deg(init.T_cam1_cam0[:3, :3], T10[:3, :3]) < 0.3
    assert np.degrees(np.arccos(np.clip(init.T_cam1_cam0[:3, 3] @ t_true, -1, 1))) < 2.0
    # The structure matches the truth up to the unknown scale.
    cam0 = points @ T[0][:3, :3].T + T[0][:3, 3]
    good = init.good
    scale = np.linalg.norm(T10[:3, 3])
    rel = np.linalg.norm(init.points[good] * scale - cam0[good], axis=1) / cam0[good, 2]
    assert np.median(rel) < 0.02


def test_two_view_refuses_pure_rotation():
    rng = np.random.default_rng(5)
    points, _ = _scene(rng)
    T1 = make_pose(Rotation.from_rotvec([0.0, 0.05, 0.0]).as_matrix(), np.zeros(3))
    uv0, _ = project(K, np.eye(4), points)
    uv1, _ = project(K, T1, points)
    assert initialise_two_view(K, uv0 + rng.normal(scale=0.2, size=uv0.shape), uv1, seed=0) is None


def test_bundle_adjustment_reaches_noise_floor():
    rng = np.random.default_rng(6)
    points, T = _scene(rng, n=200)
    sigma = 0.5
    obs_kf, obs_pt, obs_uv = [], [], []
    for v in range(len(T)):
        uv, _ = project(K, T[v], points)
        obs_kf.append(np.full(len(points), v))
        obs_pt.append(np.arange(len(points)))
        obs_uv.append(uv + rng.normal(scale=sigma, size=uv.shape))
    obs_kf, obs_pt, obs_uv = np.concatenate(obs_kf), np.concatenate(obs_pt), np.concatenate(obs_uv)
    # Perturb every pose but the first and every point.
    T_noisy = T.copy()
    for v in range(1, len(T)):
        dR = Rotation.from_rotvec(rng.normal(scale=0.01, size=3)).as_matrix()
        T_noisy[v] = make_pose(dR @ T[v][:3, :3], T[v][:3, 3] + rng.normal(scale=0.2, size=3))
    pts_noisy = points + rng.normal(scale=0.5, size=points.shape)
    fixed = np.zeros(len(T), dtype=bool)
    fixed[0] = True
    before = reprojection_errors(K, T_noisy, pts_noisy, obs_kf, obs_pt, obs_uv)
    result = bundle_adjust(K, T_noisy, pts_noisy, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0, max_iterations=30)
    assert np.sqrt(np.mean(before ** 2)) > 5.0
    # Noise floor: residual RMS of a 2D error with σ per axis is σ·√2·√(1 − params/measurements).
    dof = 1 - (6 * 4 + 3 * len(points) - 1) / (2 * len(obs_kf))
    floor = sigma * np.sqrt(2 * dof)
    assert abs(result.final_rms_px - floor) < 0.1 * floor
    # And the poses are close to the truth: the first keyframe and the 0–1 distance fix the gauge.
    for v in range(1, len(T)):
        assert np.linalg.norm(invert_pose(result.T_cam_world[v])[:3, 3] - invert_pose(T[v])[:3, 3]) < 0.25
    # SciPy's trust-region solver on the same residuals lands on the same minimum.
    reference = bundle_adjust_scipy(K, T_noisy, pts_noisy, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0,
                                    max_iterations=300)
    assert abs(reference.final_rms_px - result.final_rms_px) < 1e-3 * floor


def test_bundle_adjustment_downweights_outliers():
    rng = np.random.default_rng(7)
    points, T = _scene(rng, n=150)
    obs = [(v, p, uv) for v in range(len(T)) for p, uv in enumerate(project(K, T[v], points)[0])]
    obs_kf = np.array([o[0] for o in obs])
    obs_pt = np.array([o[1] for o in obs])
    obs_uv = np.array([o[2] for o in obs]) + rng.normal(scale=0.3, size=(len(obs), 2))
    bad = rng.choice(len(obs), size=40, replace=False)
    obs_uv[bad] += rng.uniform(15, 30, size=(40, 2))
    fixed = np.array([True, True, False, False, False])
    result = bundle_adjust(K, T, points + rng.normal(scale=0.3, size=points.shape), obs_kf, obs_pt, obs_uv, fixed,
                           huber_px=2.0)
    good = np.setdiff1d(np.arange(len(obs)), bad)
    assert np.median(result.errors_px[good]) < 0.5
    assert np.all(result.errors_px[bad] > 10)
