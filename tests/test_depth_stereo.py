"""Plane-sweep stereo on rendered textured planes lit by a light that moves with the camera."""

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.depth.estimator import KeyframeViews
from arthrosplat.depth.stereo import (
    StereoConfig,
    StereoEstimator,
    consistency_share,
    plane_sweep,
    select_sources,
    to_gray,
)
from arthrosplat.geometry import invert_pose, look_at

CAMERA = Camera(192, 160, 150.0, 150.0, 96.0, 80.0)


def make_texture(seed: int = 0, size: int = 512) -> np.ndarray:
    """A multi-scale random texture, float32 0..1 ``[size, size]``."""
    rng = np.random.default_rng(seed)
    texture = np.zeros((size, size), np.float32)
    for cell in (4, 16, 64):
        noise = rng.random((size // cell + 2, size // cell + 2)).astype(np.float32)
        texture += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)[:size, :size] / 3
    return texture


def render_plane(camera, T_world_cam, point, normal, texture, extent=80.0):
    """Ray-cast a textured plane; light at the camera with inverse-square fall-off.

    Returns RGB uint8 ``[H, W, 3]`` and z-depth ``[H, W]`` float32.
    """
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    R, centre = T_world_cam[:3, :3], T_world_cam[:3, 3]
    directions = camera.pixel_rays() @ R.T
    t = ((point - centre) @ normal) / (directions @ normal)
    X = centre + directions * t[..., None]
    a = np.cross(normal, [0.0, 1.0, 0.1])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    size = texture.shape[0]
    map_x = (((X - point) @ a / extent + 0.5) * size - 0.5).astype(np.float32)
    map_y = (((X - point) @ b / extent + 0.5) * size - 0.5).astype(np.float32)
    albedo = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    shading = (30.0 / np.linalg.norm(X - centre, axis=-1)) ** 2
    image = np.clip(albedo * shading * 255, 0, 255).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=-1), (t * 1.0).astype(np.float32)


def plane_sequence(normal, count=5, point=(0.0, 0.0, 30.0), step=1.2):
    """Camera positions along x (small pivot), the rendered views and their GT depth."""
    texture = make_texture()
    poses = np.array([look_at([step * (i - count // 2), 0.3 * step * (i - count // 2), 0.0],
                              [0.0, 0.0, 30.0], [0.0, -1.0, 0.0]) for i in range(count)])
    renders = [render_plane(CAMERA, T, np.asarray(point), np.asarray(normal), texture) for T in poses]
    images = np.stack([r[0] for r in renders])
    depths = np.stack([r[1] for r in renders])
    return poses, images, depths


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.45, 0.25, -1.0)], ids=["fronto-parallel", "slanted"])
def test_plane_sweep_recovers_plane(normal):
    poses, images, depths = plane_sequence(normal)
    ref = len(poses) // 2
    others = [i for i in range(len(poses)) if i != ref]
    T_cam_world = invert_pose(poses)
    result = plane_sweep(to_gray(images[ref]), [to_gray(images[i]) for i in others],
                         [T_cam_world[i] @ poses[ref] for i in others], CAMERA, (15.0, 80.0), planes=64)
    valid = result.depth > 0
    assert valid.mean() > 0.85
    rel = np.abs(result.depth[valid] - depths[ref][valid]) / depths[ref][valid]
    assert np.median(rel) < 0.005
    assert np.mean(rel < 0.02) > 0.98
    assert np.median(result.ncc[valid]) > 0.9


def test_stereo_estimator_confident_and_accurate_on_a_sequence():
    poses, images, depths = plane_sequence((0.3, -0.2, -1.0), count=6)
    mask = np.ones((CAMERA.height, CAMERA.width), bool)
    T_cam_world = invert_pose(poses)
    # sparse depths bounding the sweep, as SLAM points would
    rng = np.random.default_rng(0)
    uv = rng.uniform([10, 10], [CAMERA.width - 10, CAMERA.height - 10], (60, 2))
    sparse_depth = [d[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64) for d in depths]
    views = KeyframeViews(np.arange(6), images, CAMERA, mask, poses, [uv] * 6, sparse_depth)
    predictions = StereoEstimator(StereoConfig(planes=48, sources=3)).estimate(views)
    assert len(predictions) == 6
    for prediction, truth in zip(predictions, depths):
        confident = prediction.confidence >= 0.5
        assert confident.mean() > 0.7
        rel = np.abs(prediction.values[confident] - truth[confident]) / truth[confident]
        assert np.mean(rel) < 0.01
        assert prediction.confidence.min() >= 0 and prediction.confidence.max() <= 1


def test_select_sources_prefers_near_keyframes_with_baseline():
    poses = np.array([look_at([0.01 * i if i < 3 else 1.0 * i, 0, 0], [0, 0, 30], [0, -1, 0]) for i in range(8)])
    medians = np.full(8, 30.0)
    chosen = select_sources(2, poses, medians, count=2, min_baseline_ratio=0.02)
    assert len(chosen) == 2 and 2 not in chosen
    # keyframes 0 and 1 lie within 0.02 of keyframe 2: below 0.02 x median depth 30 = 0.6 of baseline
    assert all(j >= 3 for j in chosen)
    assert chosen == [3, 4]


def test_consistency_share_agrees_on_true_depth_and_rejects_wrong_depth():
    poses, _, depths = plane_sequence((0.2, 0.1, -1.0), count=3)
    sources = [[1, 2], [0, 2], [0, 1]]
    share = consistency_share(list(depths), poses, CAMERA, sources, 0.03)
    assert np.mean(share[1][depths[1] > 0] == 1.0) > 0.95
    wrong = [depths[0], depths[1] * 1.2, depths[2]]
    share = consistency_share(wrong, poses, CAMERA, sources, 0.03)
    assert np.mean(share[1] > 0) < 0.05
