"""The SLAM loop end to end on a synthetic cavity (fast) and the stage on the phantom (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.evaluate.trajectory import evaluate_trajectory
from arthrosplat.geometry import look_at
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.state import NoMapError
from arthrosplat.slam.system import run_slam


def _cavity(n_frames: int = 60, width: int = 192, height: int = 160, seed: int = 0):
    """A camera moving inside a textured sphere (radius 30 mm) lit by a light at the camera.

    The texture is a sum of random 3D sinusoids evaluated on the surface, so it is fixed to the
    world; brightness falls with the squared distance, as under an arthroscope's light.
    Returns the camera, ``T_world_cam [N, 4, 4]`` (mm), images ``[N, H, W, 3]`` and the FOV mask.
    """
    rng = np.random.default_rng(seed)
    camera = Camera(width, height, 0.9 * width, 0.9 * width, width / 2, height / 2)
    n_waves = 24
    k = rng.normal(size=(n_waves, 3))
    k *= rng.uniform(0.3, 2.5, size=(n_waves, 1)) / np.linalg.norm(k, axis=1, keepdims=True)
    phase, amp = rng.uniform(0, 2 * np.pi, n_waves), rng.uniform(0.5, 1, n_waves)
    rays = camera.pixel_rays().reshape(-1, 3)
    poses = []
    for i in range(n_frames):
        s = i / max(n_frames - 1, 1)
        eye = np.array([8 * np.sin(np.pi * s), 4 * np.sin(2 * np.pi * s), -10 + 6 * s])
        poses.append(look_at(eye, np.array([3 * np.cos(2 * np.pi * s), 0, 25.0]), np.array([0, -1, 0])))
    poses = np.stack(poses)
    images = np.zeros((n_frames, height, width, 3), dtype=np.uint8)
    for i, T in enumerate(poses):
        d = rays @ T[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = T[:3, 3]
        b = d @ o
        t = -b + np.sqrt(b * b - (o @ o - 30.0 ** 2))
        p = o + t[:, None] * d
        texture = 0.5 + 0.5 * np.tanh((np.sin(p @ k.T + phase) * amp).sum(1) / 3)
        shade = np.clip(np.clip(np.einsum("ij,ij->i", d, p) / 30.0, 0, 1) * (30.0 / t) ** 2 * 0.8, 0, 1.5)
        images[i] = np.clip(texture * shade * 230, 0, 255).reshape(height, width, 1).astype(np.uint8)
    yy, xx = np.mgrid[0:height, 0:width] + 0.5
    mask = (xx - width / 2) ** 2 + (yy - height / 2) ** 2 < (0.48 * width) ** 2
    images[:, ~mask] = 0
    return camera, poses, images, mask


@pytest.fixture(scope="module")
def cavity():
    return _cavity()


def _ate(result, poses):
    frames = np.array(sorted(result.registered))
    est = np.stack([result.registered[int(f)] for f in frames])
    return evaluate_trajectory(frames / 25.0, est, frames / 25.0, poses[frames])


def test_every_frame_registered_and_accurate(cavity):
    camera, poses, images, mask = cavity
    result = run_slam(np.arange(len(images)), images, mask, camera, SlamConfig(), progress=False)
    assert sorted(result.registered) == list(range(len(images)))
    assert result.lost == {}
    metrics = _ate(result, poses)
    path = metrics["gt_path_length"]
    # The goal is 0.3 mm on a phantom path of a few mm at 384x320; this clip is at half the
    # resolution (twice the pixel size) over a 25 mm path: 1 mm is 4 % of the path.
    assert metrics["ate_rmse"] < 1.0, metrics
    assert path > 20
    smap = result.sparse_map
    assert len(smap.keyframe_indices) >= 3 and len(smap.points) > 100
    assert np.median(smap.reprojection_errors(camera.K)) < 1.0
    # Tracks refer to the kept map's points.
    points = result.tracks["point"]
    assert points.max() < len(smap.points) and (points >= 0).any()
    assert set(result.keyframe_reasons) <= {"init", "similarity", "motion", "few-points", "relocalised"}


def test_black_frames_are_reported_and_tracking_recovers(cavity):
    camera, poses, images, mask = cavity
    images = images.copy()
    black = [30, 31, 32, 33]
    images[black] = 0
    result = run_slam(np.arange(len(images)), images, mask, camera, SlamConfig(), progress=False)
    assert result.lost == {f: "dark" for f in black}
    assert sorted(result.registered) == sorted(set(range(len(images))) - set(black))
    assert result.stats["segments"] == 1
    assert _ate(result, poses)["ate_rmse"] < 1.0


def test_foreign_frame_is_lost_not_registered(cavity):
    """A frame of something else (bright noise) fails PnP: reported lost, the map carries on."""
    camera, poses, images, mask = cavity
    images = images.copy()
    rng = np.random.default_rng(3)
    images[40] = rng.integers(60, 255, size=images[40].shape, dtype=np.uint8)
    images[40][~mask] = 0
    result = run_slam(np.arange(len(images)), images, mask, camera, SlamConfig(), progress=False)
    assert result.lost == {40: "tracking"}
    assert len(result.registered) == len(images) - 1
    assert result.stats["segments"] == 1
    assert _ate(result, poses)["ate_rmse"] < 1.0


def test_long_loss_starts_a_new_map_and_accounts_for_every_frame(cavity):
    """Twelve frames of noise exceed ``reinit_after``: a new map is tried; no frame goes unreported."""
    camera, poses, images, mask = cavity
    images = images.copy()
    rng = np.random.default_rng(4)
    noisy = list(range(36, 48))
    for f in noisy:
        images[f] = rng.integers(60, 255, size=images[f].shape, dtype=np.uint8)
        images[f][~mask] = 0
    result = run_slam(np.arange(len(images)), images, mask, camera, SlamConfig(), progress=False)
    assert result.stats["reinitialisations"] >= 1
    assert set(result.registered) | set(result.lost) == set(range(len(images)))
    assert not set(result.registered) & set(result.lost)
    assert all(result.lost.get(f) in ("tracking", "initialising", "other-segment") for f in noisy)
    assert set(range(36)) <= set(result.registered)  # the first map is the larger one and is kept
    assert _ate(result, poses)["ate_rmse"] < 1.0


def test_no_texture_raises_no_map(cavity):
    camera, _, images, mask = cavity
    flat = np.full_like(images[:8], 120)
    flat[:, ~mask] = 0
    with pytest.raises(NoMapError):
        run_slam(np.arange(len(flat)), flat, mask, camera, SlamConfig(), progress=False)


def test_stage_refuses_bad_settings_and_missing_ingest(tmp_path):
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.stage import main

    with pytest.raises(ArthrosplatError, match="keyframe_similarity"):
        main(SlamConfig(keyframe_similarity=1.5), RunPaths(tmp_path))
    with pytest.raises(ArthrosplatError, match="no finished ingest"):
        main(SlamConfig(), RunPaths(tmp_path))


def test_slam_config_is_frozen_and_validates_every_threshold():
    import dataclasses

    from arthrosplat.errors import ArthrosplatError

    conf = SlamConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        conf.max_points = 100  # type: ignore[misc]
    assert dataclasses.replace(conf, init_min_tracks=80).init_min_tracks == 80
    cases = [({"init_min_track_share": 1.5}, "init_min_track_share"),
             ({"init_min_displacement_px": -1.0}, "init_min_displacement_px"),
             ({"ba_tolerance": 0.0}, "ba_tolerance"), ({"keyframe_min_gap": 0}, "keyframe_min_gap"),
             ({"blur_min_history": 40, "blur_history": 30}, "blur_min_history"),
             ({"illumination": "flash"}, "illumination")]
    for settings, name in cases:
        with pytest.raises(ArthrosplatError, match=name):
            SlamConfig(**settings)
    with pytest.raises(ValueError, match="max_points"):  # a ConfigError: a ValueError for library callers
        SlamConfig(max_points=3)


def test_slam_options_come_from_the_config_fields():
    import argparse

    from arthrosplat.options import flagged_fields
    from arthrosplat.slam.cli import SLAM_OPTIONS, add_slam_arguments, slam_config_from_args

    assert sorted(SLAM_OPTIONS) == sorted(f.name for f, _ in flagged_fields(SlamConfig))
    parser = argparse.ArgumentParser()
    add_slam_arguments(parser)
    assert slam_config_from_args(parser.parse_args([])) == SlamConfig()
    given = parser.parse_args(["--max-points", "300", "--illumination", "clahe", "--exclude-speculars", "--seed", "4"])
    expected = SlamConfig(max_points=300, illumination="clahe", exclude_speculars=True, seed=4)
    assert slam_config_from_args(given) == expected
