"""D2NT normals against analytic surfaces, and against finite differences at a depth edge."""

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.depth.normals import angular_error_degrees, d2nt_normals, finite_difference_normals

CAMERA = Camera(160, 128, 120.0, 125.0, 82.0, 63.0)


def _plane(normal, offset):
    """Depth of the plane n·X = offset and its camera-facing unit normal."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    rays = CAMERA.pixel_rays()
    depth = offset / (rays @ n)
    facing = n if offset < 0 else -n  # n·X < 0 for X on the plane means n faces the camera
    return depth, np.broadcast_to(facing, rays.shape)


def _sphere(centre, radius):
    rays = CAMERA.pixel_rays()
    c = np.asarray(centre, float)
    a = np.sum(rays * rays, axis=-1)
    b = -2 * rays @ c
    disc = b * b - 4 * a * (c @ c - radius**2)
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a), 0.0)
    points = rays * t[..., None]
    normals = (points - c) / radius
    return np.where(hit, t, 0.0), np.where(hit[..., None], normals, 0.0), hit


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.4, -0.3, -1.0), (-0.7, 0.2, -0.6)])
def test_d2nt_matches_plane_normal(normal):
    depth, truth = _plane(normal, -30.0)
    assert np.all(depth > 0)
    for refine in (False, True):
        estimate = d2nt_normals(depth, CAMERA, refine=refine)
        assert estimate.shape == (CAMERA.height, CAMERA.width, 3) and estimate.dtype == np.float32
        error = angular_error_degrees(estimate, truth)
        assert error.size == depth.size
        assert np.max(error) < 0.3
        # facing the camera: n · (pixel ray) < 0
        assert np.all(np.sum(estimate * CAMERA.pixel_rays(), axis=-1) < 0)


def test_d2nt_matches_sphere_normal():
    depth, truth, hit = _sphere((3.0, -2.0, 60.0), 25.0)
    estimate = d2nt_normals(depth.astype(np.float32), CAMERA)
    # away from the silhouette, where the analytic normal turns edge-on
    inner = hit & (np.abs(np.sum(truth * CAMERA.pixel_rays() / np.linalg.norm(CAMERA.pixel_rays(), axis=-1,
                                                                           keepdims=True), -1)) > 0.5)
    error = angular_error_degrees(estimate, truth, inner)
    assert np.median(error) < 0.3
    assert np.percentile(error, 99) < 1.5
    assert np.all(np.linalg.norm(estimate[~hit], axis=-1) == 0)  # depth 0 → no normal


def test_discontinuity_aware_gradients_beat_finite_differences_at_a_depth_edge():
    near, truth_near = _plane((0.3, 0.0, -1.0), -20.0)
    far, truth_far = _plane((-0.2, 0.3, -1.0), -45.0)
    left = np.arange(CAMERA.width)[None, :] < CAMERA.width // 2
    depth = np.where(left, near, far)
    truth = np.where(left[..., None], truth_near, truth_far)
    edge = np.zeros_like(left)
    edge[:, CAMERA.width // 2 - 1: CAMERA.width // 2 + 1] = True
    d2nt = angular_error_degrees(d2nt_normals(depth, CAMERA), truth, edge)
    finite = angular_error_degrees(finite_difference_normals(depth, CAMERA), truth, edge)
    assert np.mean(d2nt) < 1.0
    assert np.mean(finite) > 20.0


def test_invalid_neighbours_are_discontinuities():
    depth, truth = _plane((0.2, 0.1, -1.0), -25.0)
    depth = depth.copy()
    depth[40:60, 50:90] = 0.0
    estimate = d2nt_normals(depth, CAMERA)
    assert np.all(estimate[40:60, 50:90] == 0)
    valid = depth > 0
    assert np.max(angular_error_degrees(estimate, truth, valid)) < 0.3


def test_smoothing_inverse_depth_keeps_planes_and_holes():
    from arthrosplat.depth.normals import smooth_inverse_depth

    depth, truth = _plane((0.4, -0.3, -1.0), -30.0)
    depth = depth.astype(np.float32)
    depth[50:60, 70:80] = 0.0
    smoothed = smooth_inverse_depth(depth, 3.0)
    assert np.all(smoothed[50:60, 70:80] == 0)
    inner = np.zeros_like(depth, bool)
    inner[12:-12, 12:-12] = True
    inner[50 - 12:60 + 12, 70 - 12:80 + 12] = False  # next to the hole the weights are one-sided
    np.testing.assert_allclose(smoothed[inner], depth[inner], rtol=1e-4)  # 1/Z is linear on a plane
    assert np.max(angular_error_degrees(d2nt_normals(smoothed, CAMERA), truth, inner)) < 0.3
