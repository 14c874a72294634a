"""The trainer on a synthetic scene rendered from known Gaussians: it learns, it resumes exactly,
its schedules and its initialisation do what they say."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat.checkpoints import load_checkpoint
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.gaussians import points_from_depth
from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters
from arthrosplat.splat.results import evaluate_views
from arthrosplat.splat.scene import Scene, resize_view, split_keyframes
from arthrosplat.splat.train import camera_for_step, means_learning_rate, resolution_factor, train

from helpers.train_scenes import H, W, small_config, synthetic_scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return synthetic_scene()


def test_training_beats_the_untrained_model_on_held_out_views(scene):
    conf = small_config()
    flat = flat_log_scale(scene, conf)
    before = evaluate_views(initial_parameters(scene, conf), scene.held_keyframes, conf, flat)
    params, history = train(scene, conf, torch.device("cpu"))
    after = evaluate_views(params, scene.held_keyframes, conf, flat)
    assert after["psnr"] > before["psnr"] + 5.0
    assert after["psnr"] > 24.0 and after["ssim"] > 0.7
    assert history["steps"][-1]["loss"] < history["steps"][0]["loss"]
    assert {d["step"] for d in history["densify"]} <= set(range(20, 71, 10))  # densify_until 0.7


def test_sparse_initialisation_trains_too(scene):
    conf = small_config(init="sparse", iterations=30)
    params, _ = train(scene, conf, torch.device("cpu"))
    assert len(params["means"]) >= len(scene.sparse_points) // 2
    assert torch.isfinite(params["means"]).all()


def test_resume_from_a_checkpoint_gives_the_identical_model(scene, tmp_path):
    # Densification at steps 20 and 30 runs on both sides of the interruption at 25.
    conf = small_config(iterations=40, checkpoint_every=5, densify_until=1.0)
    uninterrupted, full_history = train(scene, conf, torch.device("cpu"))
    assert {d["step"] for d in full_history["densify"]} >= {20, 30}
    folder = tmp_path / "checkpoints"
    train(scene, conf, torch.device("cpu"), checkpoints=folder, stop_after=25)
    assert sorted(p.name for p in folder.glob("*.pt")) == ["step_000025.pt"]
    step, params, _, _ = load_checkpoint(folder / "step_000025.pt", conf, torch.device("cpu"))
    assert step == 25
    resumed, history = train(scene, conf, torch.device("cpu"), checkpoints=folder)
    assert history["resumed_from"] == 25
    for name in uninterrupted.keys():
        assert torch.equal(uninterrupted[name], resumed[name]), name


def test_resume_with_the_photometric_model_gives_the_identical_model(scene, tmp_path):
    from arthrosplat.splat.photometric import model_for_scene

    conf = replace(small_config(iterations=30, checkpoint_every=5, densify_until=1.0), photometric=True)
    full_model = model_for_scene(scene, conf.photometric_config)
    uninterrupted, _ = train(scene, conf, torch.device("cpu"), photometric=full_model)
    folder = tmp_path / "checkpoints"
    train(scene, conf, torch.device("cpu"), checkpoints=folder, stop_after=15,
          photometric=model_for_scene(scene, conf.photometric_config))
    resumed_model = model_for_scene(scene, conf.photometric_config)
    resumed, history = train(scene, conf, torch.device("cpu"), checkpoints=folder, photometric=resumed_model)
    assert history["resumed_from"] == 15
    for name in uninterrupted.keys():
        assert torch.equal(uninterrupted[name], resumed[name]), name
    for (name, a), b in zip(full_model.state_dict().items(), resumed_model.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(ArthrosplatError, match="no photometric model"):
        train(scene, replace(conf, iterations=40), torch.device("cpu"), checkpoints=tmp_path / "plain",
              stop_after=5)
        train(scene, replace(conf, iterations=40), torch.device("cpu"), checkpoints=tmp_path / "plain",
              photometric=model_for_scene(scene, conf.photometric_config))


def test_corrupt_checkpoint_is_a_clear_error(scene, tmp_path):
    (tmp_path / "step_000010.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ArthrosplatError, match="--force"):
        train(scene, small_config(), torch.device("cpu"), checkpoints=tmp_path)


def test_plane_depth_training_option(scene):
    """``depth_render="plane"`` renders ``PD`` for the depth losses and trains; it needs surfels."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.splat.render import render_mode_for

    weights = small_config().losses.at(0.5)
    assert render_mode_for(weights) == "RGB+ED+N"
    assert render_mode_for(weights, "plane") == "RGB+PD+N"
    assert render_mode_for({**weights, "consistency": 0, "normal": 0, "smoothness": 0}, "plane") == "RGB+PD"
    conf = small_config(depth_render="plane", iterations=30)
    params, history = train(scene, conf, torch.device("cpu"))
    assert torch.isfinite(params["means"]).all() and history["steps"][-1]["depth"] < history["steps"][0]["depth"]
    with pytest.raises(ArthrosplatError, match="depth_render"):
        small_config(depth_render="median").validate()
    with pytest.raises(ArthrosplatError, match="flat"):
        small_config(depth_render="plane", flat=False).validate()


def test_schedules():
    conf = TrainConfig(iterations=1000)
    assert [resolution_factor(conf, s) for s in (0, 199, 200, 499, 500, 999)] == [4, 4, 2, 2, 1, 1]
    assert means_learning_rate(conf, 2.0, 0) == pytest.approx(2.0 * 1.6e-4)
    assert means_learning_rate(conf, 2.0, 1000) == pytest.approx(2.0 * 1.6e-6)
    assert means_learning_rate(conf, 1.0, 500) == pytest.approx(1.6e-5)
    order = [camera_for_step(7, s, 5) for s in range(15)]
    for epoch in range(3):
        assert sorted(order[5 * epoch:5 * epoch + 5]) == list(range(5))
    assert order == [camera_for_step(7, s, 5) for s in range(15)]
    assert order != [camera_for_step(8, s, 5) for s in range(15)]
    train_pos, held = split_keyframes(np.arange(20), 8)
    assert held.tolist() == [7, 15] and len(train_pos) == 18


def test_resize_view_scales_intrinsics_and_keeps_depth_valid(scene):
    view = scene.train[0]
    half = resize_view(view, 2)
    assert half.image.shape == (H // 2, W // 2, 3)
    np.testing.assert_allclose(half.K[:2].numpy(), view.K[:2].numpy() / 2)
    inside = half.depth > 0
    assert float(half.depth[inside].min()) >= float(view.depth[view.depth > 0].min()) - 1e-5
    np.testing.assert_allclose(half.normals.norm(dim=-1).numpy(), 1.0, atol=1e-5)


def test_points_from_depth_lie_on_the_surface_and_meet_the_budget():
    camera = Camera(64, 48, 50.0, 50.0, 32.0, 24.0)
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    normals = np.zeros((48, 64, 3), dtype=np.float32)
    normals[..., 2] = -1.0
    image = np.full((48, 64, 3), 200, dtype=np.uint8)
    T = np.eye(4)
    T2 = np.eye(4)
    T2[0, 3] = 0.1
    points, colors, world_normals = points_from_depth(
        [depth, depth], [np.ones_like(depth)] * 2, [normals] * 2, [image] * 2, np.ones((48, 64), bool),
        camera.K, np.stack([T, T2]), target_points=500)
    assert 250 < len(points) <= 500
    np.testing.assert_allclose(points[:, 2], 2.0, rtol=1e-6)
    np.testing.assert_allclose(colors, 200 / 255.0)
    np.testing.assert_allclose(world_normals, np.tile([0, 0, -1.0], (len(points), 1)), atol=1e-9)
