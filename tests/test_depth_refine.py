"""Pose-and-depth refinement (issue 26): a compressed synthetic relief is restored, a correct
scene is left as it is, and the interface checks its inputs."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.depth.refine import RefineConfig, refine_keyframes

W, H, F = 96, 80, 80.0
K_CAM = np.array([[F, 0.0, W / 2], [0.0, F, H / 2], [0.0, 0.0, 1.0]])
# the scene (mm): a tilted back wall and three spheres before it
WALL_N = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0])
WALL_D = 50.0
SPHERES = [(np.array([-6.0, -3.0, 30.0]), 7.0), (np.array([7.0, 4.0, 36.0]), 8.0), (np.array([1.0, 8.0, 24.0]), 4.0)]


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def render_depth(T: np.ndarray) -> np.ndarray:
    """Z-depth ``[H, W]`` of the scene from camera→world pose ``T`` (analytic ray casting)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays_cam = np.stack([(u - K_CAM[0, 2]) / F, (v - K_CAM[1, 2]) / F, np.ones_like(u)], -1)
    d = rays_cam @ T[:3, :3].T  # world directions, cam z = 1
    o = T[:3, 3]
    s_best = (WALL_D - o @ WALL_N) / (d @ WALL_N)
    for c, r in SPHERES:
        oc = o - c
        b = d @ oc
        a = np.sum(d * d, -1)
        disc = b**2 - a * (oc @ oc - r**2)
        s = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        s_best = np.where((s > 0) & (s < s_best), s, s_best)
    return s_best  # the ray has z = 1 in the camera, so the ray parameter is the z-depth


def scene(n_kf: int = 8, seed: int = 0, pixel_noise: float = 0.2):
    """True poses ``[K, 4, 4]``, depth ``[K, H, W]``, map points and their observations (with
    ``pixel_noise`` px of noise)."""
    rng = np.random.default_rng(seed)
    T = np.zeros((n_kf, 4, 4))
    for k in range(n_kf):
        s = k / (n_kf - 1) - 0.5
        T[k] = np.eye(4)
        T[k, :3, :3] = rotation(0.08 * np.sin(3 * s), -0.25 * s, 0.05 * s)
        T[k, :3, 3] = [8.0 * s, 1.5 * np.sin(4 * s), 2.0 * s**2]
    depth = np.stack([render_depth(t) for t in T])
    points, obs_kf, obs_pt, obs_uv = [], [], [], []
    for k in range(n_kf):
        rows, cols = rng.integers(4, H - 4, 25), rng.integers(4, W - 4, 25)
        z = depth[k, rows, cols]
        Pc = np.stack([(cols + 0.5 - K_CAM[0, 2]) / F * z, (rows + 0.5 - K_CAM[1, 2]) / F * z, z], 1)
        points.append(Pc @ T[k, :3, :3].T + T[k, :3, 3])
    X = np.concatenate(points)
    for k in range(n_kf):
        Y = (X - T[k, :3, 3]) @ T[k, :3, :3]
        uv = Y[:, :2] / Y[:, 2:] * F + K_CAM[:2, 2]
        inside = (uv[:, 0] > 1) & (uv[:, 0] < W - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1) & (Y[:, 2] > 0)
        seen = np.zeros(len(X), bool)
        ui, vi = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
        seen[inside] = np.abs(depth[k, vi, ui] - Y[inside, 2]) < 0.02 * Y[inside, 2]  # not occluded
        idx = np.nonzero(seen)[0]
        obs_kf.append(np.full(len(idx), k))
        obs_pt.append(idx)
        obs_uv.append(uv[idx] + pixel_noise * rng.standard_normal((len(idx), 2)))
    return T, depth, X, np.concatenate(obs_kf), np.concatenate(obs_pt), np.concatenate(obs_uv)


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_mm: float) -> np.ndarray:
    out = T.copy()
    for k in range(1, len(T)):  # the first keyframe holds the world
        out[k, :3, :3] = rotation(*np.deg2rad(rot_deg) * rng.standard_normal(3)) @ T[k, :3, :3]
        out[k, :3, 3] = T[k, :3, 3] + trans_mm * rng.standard_normal(3)
    return out


def compress(depth: np.ndarray, rng: np.random.Generator, offset: float) -> np.ndarray:
    """The relief compressed per keyframe as a SLAM map does: ``1 / D = a / Z + b`` with ``b > 0``
    (far tissue pulled nearer more than near tissue) and a scale error ``a`` (mean log a = 0)."""
    log_a = 0.05 * rng.standard_normal(len(depth))
    log_a -= log_a.mean()
    inv = 1.0 / depth
    b = offset * np.median(inv) * (1.0 + 0.3 * rng.standard_normal(len(depth)))
    return 1.0 / (np.exp(log_a)[:, None, None] * inv + b[:, None, None])


def world_scale(T: np.ndarray, truth: np.ndarray) -> float:
    """The refined world's scale against the true one (least squares over the keyframe offsets
    from the first keyframe), as the evaluation's Sim(3) would find it."""
    est = np.linalg.norm(T[:, :3, 3] - T[0, :3, 3], axis=1)
    true = np.linalg.norm(truth[:, :3, 3] - truth[0, :3, 3], axis=1)
    return float(est @ true / (true @ true))


def depth_error(depth: np.ndarray, truth: np.ndarray) -> float:
    ok = (depth > 0) & np.isfinite(truth)
    return float(np.mean(np.abs(depth[ok] / truth[ok] - 1.0)))


def far_band_signed(depth: np.ndarray, truth: np.ndarray) -> float:
    ok = (depth > 0) & (truth > 40)
    return float(np.median(depth[ok] / truth[ok] - 1.0))


def pose_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Mean rotation error (degrees) and mean position error (mm) over the keyframes."""
    R = np.einsum("kba,kbc->kac", T[:, :3, :3], truth[:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return float(angle.mean()), float(np.linalg.norm(T[:, :3, 3] - truth[:, :3, 3], axis=1).mean())


def test_a_compressed_synthetic_relief_is_restored() -> None:
    T, depth, X, obs_kf, obs_pt, obs_uv = scene()
    rng = np.random.default_rng(1)
    T0 = perturb(T, rng, rot_deg=0.3, trans_mm=0.15)
    D0 = compress(depth, rng, offset=0.15)
    before_depth, before_far = depth_error(D0, depth), far_band_signed(D0, depth)
    D0_scaled = D0 / world_scale(T0, T)
    assert depth_error(D0_scaled, depth) > 0.04
    before_rot, before_pos = pose_error(T0, T)
    assert before_depth > 0.04 and before_far < -0.07 and before_rot > 0.2  # the set-up is compressed

    result = refine_keyframes(K_CAM, T0, D0, X, obs_kf, obs_pt, obs_uv)
    D1 = result.apply(D0) / world_scale(result.T_world_cam, T)
    after_depth, after_far = depth_error(D1, depth), far_band_signed(D1, depth)
    after_rot, after_pos = pose_error(result.T_world_cam, T)

    assert len(result.pairs) >= 2 * (len(T) - 1)
    assert result.cost[-1] < 0.5 * result.cost[0]
    assert after_depth < before_depth / 4  # relative depth error shrinks ≥ 4×
    assert abs(after_far) < abs(before_far) / 4  # and the far band's signed error with it
    assert after_rot < before_rot / 3 and after_pos < before_pos / 2
    assert result.dense_rms[1] < result.dense_rms[0] / 3
    np.testing.assert_allclose(result.T_world_cam[0], T0[0])  # the gauge keyframe stays


def test_a_correct_scene_is_left_unchanged() -> None:
    # exact observations: what moves is the bilinear sampling of curved depth only
    T, depth, X, obs_kf, obs_pt, obs_uv = scene(seed=2, pixel_noise=0.0)
    result = refine_keyframes(K_CAM, T, depth, X, obs_kf, obs_pt, obs_uv)
    rot, pos = pose_error(result.T_world_cam, T)
    assert rot < 0.01 and pos < 0.01
    np.testing.assert_allclose(result.a, 1.0, atol=3e-3)
    assert np.all(np.abs(result.b) < 3e-3 * np.median(1.0 / depth))
    assert depth_error(result.apply(depth), depth) < 5e-3
    assert result.dense_rms[1] <= result.dense_rms[0] + 1e-4


def test_poses_only_mode_keeps_the_depth() -> None:
    T, depth, X, obs_kf, obs_pt, obs_uv = scene(seed=3)
    T0 = perturb(T, np.random.default_rng(4), rot_deg=0.3, trans_mm=0.15)
    result = refine_keyframes(K_CAM, T0, depth, X, obs_kf, obs_pt, obs_uv, conf=RefineConfig(refine_depth=False))
    np.testing.assert_array_equal(result.a, 1.0)
    np.testing.assert_array_equal(result.b, 0.0)
    assert pose_error(result.T_world_cam, T)[0] < pose_error(T0, T)[0] / 3


def test_inputs_are_checked() -> None:
    T, depth, X, obs_kf, obs_pt, obs_uv = scene(n_kf=3)
    with pytest.raises(ValueError, match="depth"):
        refine_keyframes(K_CAM, T, depth[:2], X, obs_kf, obs_pt, obs_uv)
    with pytest.raises(ValueError, match="same length"):
        refine_keyframes(K_CAM, T, depth, X, obs_kf[:-1], obs_pt, obs_uv)
    with pytest.raises(ValueError, match="does not exist"):
        refine_keyframes(K_CAM, T, depth, X[:3], obs_kf, obs_pt, obs_uv)
    with pytest.raises(ValueError):
        RefineConfig(depth_sigma=0)


def test_the_depth_stage_applies_the_refinement_only_when_asked(tmp_path) -> None:
    import json

    from arthrosplat.depth.config import DepthConfig, StereoConfig
    from arthrosplat.depth.stage import load_depth, main

    from helpers.depth_runs import build_run

    conf = DepthConfig(estimator="stereo", stereo=StereoConfig(planes=48, sources=3))
    plain, _, truth, _ = build_run(tmp_path / "plain")
    refined, _, _, _ = build_run(tmp_path / "refined")
    summary_off = main(conf, plain)
    summary_on = main(DepthConfig(estimator="stereo", stereo=conf.stereo, refine=True), refined)
    assert "refine" not in summary_off and "refine" not in json.loads(plain.stage_record("depth").read_text())["config"]
    assert summary_on["refine"]["iterations"] >= 1 and len(summary_on["refine"]["a"]) == len(truth)
    _, depth_off, _, _ = load_depth(plain)
    _, depth_on, _, _ = load_depth(refined)
    valid = (depth_off > 0) & (depth_on > 0)
    assert valid.sum() > 0.5 * (depth_off > 0).sum()
    # the plane seen by correct poses: the refinement stays where the stereo already was (within 1 %)
    err_off = np.mean(np.abs(depth_off[valid] / truth[valid] - 1))
    err_on = np.mean(np.abs(depth_on[valid] / truth[valid] - 1))
    assert err_on < err_off + 0.01
