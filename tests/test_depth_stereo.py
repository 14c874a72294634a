"""Plane-sweep stereo on rendered textured planes lit by a light that moves with the camera."""

import numpy as np
import pytest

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

from helpers.stereo_scenes import STEREO_CAMERA as CAMERA
from helpers.stereo_scenes import plane_sequence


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
