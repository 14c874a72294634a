"""Evaluation metrics, each against an independent computation on synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from arthrosplat.evaluate.align import (
    Similarity,
    global_initialisation,
    icp_with_scale,
    sim3_from_trajectories,
    umeyama,
)
from arthrosplat.evaluate.annotation import evaluate_masks, iou, propagate_by_flow, structure_label, summarise
from arthrosplat.evaluate.geometry import (
    hausdorff_one_sided,
    hausdorff_symmetric,
    point_to_mesh_distances,
    sample_surface,
    sample_surface_with_normals,
    seen_surface_samples,
    surface_errors,
)
from arthrosplat.evaluate.images import masked_psnr, masked_ssim
from arthrosplat.evaluate.measurement import (
    compare_pairs,
    gt_pair_points,
    measured_pair_points,
    sample_pixel_pairs,
)
from arthrosplat.geometry import look_at


def known_similarity() -> Similarity:
    return Similarity(2.7, Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix(),
                      np.array([12.0, -30.0, 7.5]))


def bumpy_surface(size: float = 60.0, n: int = 80) -> trimesh.Trimesh:
    """A height field with asymmetric bumps (mm): no symmetry ICP could slide along."""
    x, y = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    z = (6 * np.exp(-((x - 8) ** 2 + (y + 5) ** 2) / 80) - 4 * np.exp(-((x + 12) ** 2 + (y - 10) ** 2) / 40)
         + 0.05 * x * y / 10)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    return trimesh.Trimesh(vertices, faces, process=False)


def square_plane(size: float, z: float = 0.0) -> trimesh.Trimesh:
    h = size / 2
    return trimesh.Trimesh([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], [[0, 1, 2], [0, 2, 3]], process=False)


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


# --- alignment -------------------------------------------------------------------------------

def test_umeyama_recovers_a_known_sim3_from_a_trajectory():
    rng = np.random.default_rng(1)
    truth = known_similarity()
    T_run = np.tile(np.eye(4), (40, 1, 1))
    T_run[:, :3, :3] = Rotation.random(40, random_state=2).as_matrix()
    T_run[:, :3, 3] = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    T_gt = truth.apply_poses(T_run)
    # GT has extra frames and a different order; only common indices may be matched.
    run_idx = np.arange(40) * 2
    gt_order = rng.permutation(40)
    gt_idx = np.concatenate([run_idx[gt_order], [1001, 1003]])
    gt_T = np.concatenate([T_gt[gt_order], np.tile(np.eye(4), (2, 1, 1)) * 99])
    found, matched = sim3_from_trajectories(run_idx, T_run, gt_idx, gt_T)
    assert matched == 40
    assert found.scale == pytest.approx(truth.scale, rel=1e-10)
    np.testing.assert_allclose(found.rotation, truth.rotation, atol=1e-10)
    np.testing.assert_allclose(found.translation, truth.translation, atol=1e-8)
    # apply_poses keeps rotations orthonormal and moves the camera centre like a point
    np.testing.assert_allclose(found.apply_poses(T_run)[:, :3, :3], T_gt[:, :3, :3], atol=1e-10)


def test_weighted_umeyama_ignores_zero_weight_outliers_and_rigid_mode_keeps_scale_one():
    truth = known_similarity()
    source = np.random.default_rng(5).normal(size=(50, 3)) * 5
    target = truth.apply(source)
    target[:5] += 40.0
    weights = np.r_[np.zeros(5), np.ones(45)]
    found = umeyama(source, target, weights=weights)
    np.testing.assert_allclose(found.matrix, truth.matrix, atol=1e-9)
    rigid = umeyama(source, source @ truth.rotation.T + 3.0, with_scale=False)
    assert rigid.scale == 1.0
    np.testing.assert_allclose(rigid.rotation, truth.rotation, atol=1e-10)


def test_similarity_algebra():
    a, b = known_similarity(), Similarity(0.4, Rotation.from_euler("z", 33, degrees=True).as_matrix(), np.ones(3))
    p = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(Similarity.from_dict(a.to_dict()).matrix, a.matrix)
    homogeneous = np.c_[p, np.ones(10)] @ a.matrix.T
    np.testing.assert_allclose(homogeneous[:, :3], a.apply(p), atol=1e-12)


@pytest.mark.parametrize("point_to_plane", [True, False])
def test_icp_with_scale_recovers_a_known_sim3_from_a_perturbed_start(point_to_plane):
    mesh = bumpy_surface()
    target, normals = sample_surface_with_normals(mesh, 200_000, seed=1)
    # the "reconstruction": part of the surface, in a frame 2.7× smaller, rotated and shifted
    patch = sample_surface(mesh, 20_000, seed=2)
    patch = patch[(np.abs(patch[:, 0]) < 22) & (np.abs(patch[:, 1]) < 18)]
    truth = known_similarity().inverse()   # run → GT
    source = truth.inverse().apply(patch)
    rotation = Rotation.from_euler("xyz", [6, -4, 5], degrees=True).as_matrix()
    error = Similarity(1.12, rotation, np.array([2.0, -1.5, 1.0]))
    start = error.compose(truth)
    if point_to_plane:      # converges in a few iterations, to the sampling noise
        result = icp_with_scale(source, target, start, target_normals=normals, trim_fraction=0.95)
        tolerance = 1e-4
    else:                   # point-to-point slides slowly along the surface
        source, patch = source[::4], patch[::4]
        result = icp_with_scale(source, target, start, trim_fraction=0.95, max_iterations=400)
        tolerance = 5e-3
    assert result.converged
    assert result.transform.scale == pytest.approx(truth.scale, rel=tolerance)
    assert rotation_angle_deg(result.transform.rotation @ truth.rotation.T) < 200 * tolerance
    moved = np.linalg.norm(result.transform.apply(source) - patch, axis=1)
    assert moved.max() < 40 * tolerance * 45      # mm, on a ~45 mm patch
    # and the start really was off
    assert np.linalg.norm(start.apply(source) - patch, axis=1).mean() > 3.0


def test_global_initialisation_then_icp_without_any_start():
    mesh = bumpy_surface()
    target, normals = sample_surface_with_normals(mesh, 100_000, seed=3)
    truth = known_similarity().inverse()
    source = truth.inverse().apply(sample_surface(mesh, 8_000, seed=4))
    init, records = global_initialisation(source, target, target_normals=normals, seed=0)
    assert len(records) == 24 * 3
    result = icp_with_scale(source, target, init, target_normals=normals, trim_fraction=0.95)
    assert result.transform.scale == pytest.approx(truth.scale, rel=5e-3)
    assert rotation_angle_deg(result.transform.rotation @ truth.rotation.T) < 0.5


# --- geometry --------------------------------------------------------------------------------

def test_surface_distance_of_a_mesh_to_itself_is_zero_and_to_a_shifted_copy_is_the_shift():
    plane = square_plane(200.0)
    top = sample_surface(plane, 5000, seed=0)
    own = point_to_mesh_distances(top, plane)
    assert np.sqrt(np.mean(own ** 2)) < 1e-9
    shifted = plane.copy()
    shifted.apply_translation([0, 0, 1.75])
    stats = surface_errors(top, shifted).summary()
    assert stats["rmse_mm"] == pytest.approx(1.75, abs=1e-6)
    assert stats["hausdorff_mm"] == pytest.approx(1.75, abs=1e-6)

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=100.0)
    points = sample_surface(sphere, 4000, seed=1)
    assert np.abs(point_to_mesh_distances(points, sphere)).max() < 1e-9
    outward = points * (1 + 0.8 / np.linalg.norm(points, axis=1, keepdims=True))
    # the facets sit inside the true sphere by < 0.05 mm at this subdivision; distances are to facets
    d = point_to_mesh_distances(outward, sphere)
    np.testing.assert_allclose(d, 0.8, atol=2e-3)


def test_hausdorff_definitions_on_toy_sets():
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 0], [5, 0, 0], [0, 2, 0]])
    assert hausdorff_one_sided(a, b) == pytest.approx(1.0)
    assert hausdorff_one_sided(b, a) == pytest.approx(4.0)
    assert hausdorff_symmetric(a, b) == pytest.approx(4.0)
    assert hausdorff_symmetric(b, a) == pytest.approx(4.0)


def test_symmetric_hausdorff_and_completeness_use_the_seen_gt_surface():
    plane = square_plane(100.0)
    recon = np.array([[x, y, 0.0] for x in np.linspace(-10, 10, 21) for y in np.linspace(-10, 10, 21)])
    seen = np.array([[15.0, 0.0, 0.0], [0.0, 0.0, 0.0]])   # a seen spot 5 mm beyond the reconstruction
    stats = surface_errors(recon, plane, seen).summary(completeness_mm=2.0)
    assert stats["hausdorff_mm"] < 1e-6
    assert stats["hausdorff_sym_mm"] == pytest.approx(5.0)
    assert stats["completeness_pct_2mm"] == pytest.approx(50.0)


def test_seen_surface_samples_lie_on_the_viewed_plane():
    K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])
    T = look_at(np.array([5.0, -3.0, -40.0]), np.array([0.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]))
    # z-depth of the plane z = 0 seen from T, analytically per pixel
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    rays = np.stack([(u - 32) / 80, (v - 24) / 80, np.ones_like(u)], -1) @ T[:3, :3].T
    depth = -T[2, 3] / rays[..., 2]
    points = seen_surface_samples([depth, np.zeros_like(depth)], K, np.stack([T, T]), count=500, seed=0)
    assert points.shape == (500, 3)
    assert np.abs(points[:, 2]).max() < 1e-9


# --- images ----------------------------------------------------------------------------------

def noisy_pair(seed: int = 0, shape=(40, 52, 3)):
    rng = np.random.default_rng(seed)
    gt = rng.integers(0, 256, shape, dtype=np.uint8)
    pred = np.clip(gt + rng.normal(0, 25, shape), 0, 255).astype(np.uint8)
    return pred, gt


def test_psnr_and_ssim_match_scikit_image_on_a_full_mask():
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    pred, gt = noisy_pair()
    assert masked_psnr(pred, gt, np.ones(gt.shape[:2], bool)) == pytest.approx(
        peak_signal_noise_ratio(gt, pred, data_range=255), rel=1e-12)
    assert masked_ssim(pred, gt) == pytest.approx(structural_similarity(
        pred, gt, data_range=255, channel_axis=-1, gaussian_weights=True, use_sample_covariance=False), rel=1e-10)
    assert masked_ssim(pred, gt, gaussian_weights=False, use_sample_covariance=True) == pytest.approx(
        structural_similarity(pred, gt, data_range=255, channel_axis=-1), rel=1e-10)


def test_masked_psnr_and_ssim_by_hand_on_a_partial_mask():
    pred, gt = noisy_pair(seed=3, shape=(14, 16))
    mask = np.zeros(gt.shape, bool)
    mask[3:12, 4:15] = True
    mask[5, 6] = False
    squared = [(float(pred[r, c]) - float(gt[r, c])) ** 2 for r in range(14) for c in range(16) if mask[r, c]]
    assert masked_psnr(pred, gt, mask) == pytest.approx(10 * np.log10(255.0 ** 2 / np.mean(squared)), rel=1e-12)

    # SSIM with a 3×3 uniform window, population covariance, written out window by window
    x = np.where(mask, pred, 0).astype(float)
    y = np.where(mask, gt, 0).astype(float)
    xp, yp = np.pad(x, 1, mode="symmetric"), np.pad(y, 1, mode="symmetric")
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    values = []
    for r in range(1, 13):
        for c in range(1, 15):
            if not mask[r, c]:
                continue
            wx, wy = xp[r:r + 3, c:c + 3].ravel(), yp[r:r + 3, c:c + 3].ravel()
            mx, my = wx.mean(), wy.mean()
            vx, vy, vxy = ((wx - mx) ** 2).mean(), ((wy - my) ** 2).mean(), ((wx - mx) * (wy - my)).mean()
            values.append((2 * mx * my + c1) * (2 * vxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2)))
    assert masked_ssim(pred, gt, mask, gaussian_weights=False, win_size=3) == pytest.approx(np.mean(values), rel=1e-10)


def test_identical_images_score_perfectly_and_outside_the_mask_does_not_count():
    pred, gt = noisy_pair(seed=5)
    mask = np.zeros(gt.shape[:2], bool)
    mask[10:30, 10:40] = True
    garbage = pred.copy()
    garbage[mask] = gt[mask]
    assert masked_psnr(garbage, gt, mask) == float("inf")
    assert masked_ssim(garbage, gt, mask) == pytest.approx(1.0)


# --- annotation ------------------------------------------------------------------------------

def test_iou_and_miou_on_known_masks():
    a = np.zeros((20, 20), bool)
    b = np.zeros((20, 20), bool)
    a[0:10, 0:10] = True        # 100 px
    b[5:15, 0:10] = True        # 100 px, 50 shared
    assert iou(a, b) == pytest.approx(50 / 150)
    assert np.isnan(iou(np.zeros_like(a), np.zeros_like(a)))
    gt = {0: a, 1: b, 2: np.zeros_like(a)}
    scores = evaluate_masks({0: a, 1: a}, gt, min_pixels=1)
    assert set(scores) == {0, 1}            # the empty GT frame is not scored
    assert scores[0] == 1.0 and scores[1] == pytest.approx(1 / 3)
    assert summarise(scores, "x")["x_miou"] == pytest.approx((1 + 1 / 3) / 2)
    assert evaluate_masks({}, gt, min_pixels=1)[0] == 0.0   # a missing prediction scores 0


def test_structure_names_and_aliases():
    names = {7: "acl", 8: "pcl", 9: "synovium"}
    assert structure_label(names, "ACL") == 7
    assert structure_label(names, "anterior_cruciate_ligament") == 7
    assert structure_label({3: "anterior_cruciate_ligament"}, "acl") == 3
    from arthrosplat.errors import ArthrosplatError
    with pytest.raises(ArthrosplatError, match="meniscus"):
        structure_label(names, "meniscus")


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_flow_baseline_propagates_a_translating_square(method):
    import cv2

    # the camera pans over a textured scene: every frame is a window moved by (3, 2) px
    rng = np.random.default_rng(0)
    scene = cv2.GaussianBlur(rng.integers(0, 256, (160, 160), dtype=np.uint8), (0, 0), 1.5)
    images, truth = [], []
    for k in range(8):
        r, c = 40 - 2 * k, 40 - 3 * k
        images.append(np.repeat(scene[r:r + 96, c:c + 96, None], 3, axis=-1))
        mask = np.zeros((96, 96), bool)
        mask[70 - r:100 - r, 65 - c:95 - c] = True        # a square fixed in the scene
        truth.append(mask)
    masks = propagate_by_flow(images, 0, truth[0], method=method)
    assert len(masks) == 8
    assert iou(masks[-1], truth[-1]) > 0.9
    assert iou(truth[0], truth[-1]) < 0.4          # the mask really had to move
    backwards = propagate_by_flow(images, 7, truth[7], method=method)
    assert iou(backwards[0], truth[0]) > 0.9


# --- measurement -----------------------------------------------------------------------------

def plane_scene():
    plane = trimesh.creation.box(extents=(400.0, 400.0, 2.0))       # top face at z = 1
    K = np.array([[90.0, 0, 40], [0, 90.0, 32], [0, 0, 1]])
    poses = {3: look_at(np.array([4.0, 2.0, 45.0]), np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])),
             9: look_at(np.array([-10.0, 5.0, 30.0]), np.array([3.0, -2.0, 0.0]), np.array([1.0, 0.0, 0.0]))}
    return plane, K, poses


def analytic_plane_hit(K, T, uv, z_plane=1.0):
    d = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1) @ T[:3, :3].T
    lam = (z_plane - T[2, 3]) / d[:, 2]
    return T[:3, 3] + lam[:, None] * d


def test_gt_pair_distances_on_an_analytic_plane_are_exact():
    plane, K, poses = plane_scene()
    fov = np.zeros((64, 80), bool)
    rr, cc = np.ogrid[:64, :80]
    fov[(rr - 32) ** 2 + (cc - 40) ** 2 < 30 ** 2] = True
    pairs = sample_pixel_pairs(np.array([3, 9]), fov, 500, seed=4)
    assert len(pairs) == 500 and set(np.unique(pairs.frame)) == {3, 9}
    assert fov[(pairs.uv1[:, 1] - 0.5).astype(int), (pairs.uv1[:, 0] - 0.5).astype(int)].all()
    g1, g2 = gt_pair_points(plane, K, poses, pairs)
    expected = np.zeros(500)
    for frame, T in poses.items():
        rows = pairs.frame == frame
        expected[rows] = np.linalg.norm(analytic_plane_hit(K, T, pairs.uv1[rows]) -
                                        analytic_plane_hit(K, T, pairs.uv2[rows]), axis=1)
    np.testing.assert_allclose(np.linalg.norm(g1 - g2, axis=1), expected, atol=1e-4)
    np.testing.assert_allclose(g1[:, 2], 1.0, atol=1e-5)


def test_measurement_errors_after_the_sim3():
    plane, K, poses = plane_scene()
    fov = np.ones((64, 80), bool)
    pairs = sample_pixel_pairs(np.array([3, 9]), fov, 200, seed=1)
    g1, g2 = gt_pair_points(plane, K, poses, pairs)
    run_from_gt = known_similarity()          # the run lives in another frame at another scale
    alignment = run_from_gt.inverse()

    def oracle(frame, uv1, uv2, stretch=1.0):
        T = poses[frame]
        a, b = analytic_plane_hit(K, T, uv1), analytic_plane_hit(K, T, uv2)
        centre = T[:3, 3]
        return run_from_gt.apply(centre + stretch * (a - centre)), run_from_gt.apply(centre + stretch * (b - centre))

    exact = compare_pairs(g1, g2, *measured_pair_points(oracle, pairs), alignment)
    assert exact.summary()["measure_err_mm_mean"] < 1e-4
    # a tool that sees everything 10 % too far away measures 10 % too long
    long = compare_pairs(g1, g2, *measured_pair_points(lambda f, a, b: oracle(f, a, b, 1.1), pairs), alignment)
    np.testing.assert_allclose(long.error, 0.1 * long.gt, rtol=1e-4, atol=1e-6)
    summary = long.summary()
    assert summary["measure_err_mm_median"] == pytest.approx(np.median(0.1 * long.gt), rel=1e-3)
    assert summary["measure_pairs"] == 200

    def blind(frame, uv1, uv2):
        a, b = oracle(frame, uv1, uv2)
        a[::2] = np.nan
        return a, b

    partial = compare_pairs(g1, g2, *measured_pair_points(blind, pairs), alignment)
    assert partial.summary()["measure_pairs"] < 200 and partial.summary()["measure_pairs_requested"] == 200


def test_trajectory_alignment_of_a_straight_forward_motion_uses_the_orientations():
    """Collinear camera centres leave the roll about the line free; the orientations fix it."""
    truth = known_similarity()
    rng = np.random.default_rng(3)
    T_run = np.tile(np.eye(4), (30, 1, 1))
    T_run[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.05, size=(30, 3))).as_matrix()
    T_run[:, :3, 3] = np.linspace(0, 1, 30)[:, None] * np.array([0.3, -0.2, 1.0])
    found, _ = sim3_from_trajectories(np.arange(30), T_run, np.arange(30), truth.apply_poses(T_run))
    assert found.scale == pytest.approx(truth.scale, rel=1e-9)
    np.testing.assert_allclose(found.rotation, truth.rotation, atol=1e-9)
    np.testing.assert_allclose(found.translation, truth.translation, atol=1e-8)


def test_icp_scale_from_a_noisy_cloud_is_biased_low_and_rigid_icp_at_the_trajectory_scale_is_not():
    """Why evaluate keeps the trajectory's scale: shrinking a noisy cloud shrinks its residuals."""
    mesh = bumpy_surface()
    target, normals = sample_surface_with_normals(mesh, 200_000, seed=1)
    patch = sample_surface(mesh, 12_000, seed=2)
    patch = patch[(np.abs(patch[:, 0]) < 22) & (np.abs(patch[:, 1]) < 18)]
    noisy = patch + np.random.default_rng(0).normal(scale=0.6, size=patch.shape)
    truth = known_similarity().inverse()
    source = truth.inverse().apply(noisy)
    one_way = icp_with_scale(source, target, truth, target_normals=normals, trim_fraction=1.0, max_iterations=100)
    assert one_way.transform.scale < 0.97 * truth.scale          # starts at the truth, drifts smaller
    seen = sample_surface(mesh, 40_000, seed=7)
    seen = seen[(np.abs(seen[:, 0]) < 22) & (np.abs(seen[:, 1]) < 18)]
    symmetric = icp_with_scale(source, target, truth, target_normals=normals, seen=seen, trim_fraction=1.0,
                               max_iterations=100)
    assert abs(symmetric.transform.scale / truth.scale - 1) < abs(one_way.transform.scale / truth.scale - 1)
    # rigid ICP at the known scale from a rotated, shifted start recovers the pose despite the noise
    off = Similarity(1.0, Rotation.from_euler("xyz", [4, -3, 5], degrees=True).as_matrix(), np.array([1.5, -1.0, 0.8]))
    rigid = icp_with_scale(source, target, off.compose(truth), target_normals=normals, estimate_scale=False)
    assert rigid.transform.scale == pytest.approx(truth.scale, rel=1e-12)
    assert rotation_angle_deg(rigid.transform.rotation @ truth.rotation.T) < 0.5     # start: 7.5°
    assert np.linalg.norm(rigid.transform.apply(source) - noisy, axis=1).max() < 0.4
