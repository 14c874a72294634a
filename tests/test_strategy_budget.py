"""The fixed-budget policy, floater detection and the scene-scaled schedule, on toy tensors."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from arthrosplat.geometry import invert_pose, look_at
from arthrosplat.splat.budget import BudgetStrategy, image_detail, relocation_opacity_scale
from arthrosplat.splat.config import SceneSchedule
from arthrosplat.splat.visibility import DepthView, floaters

from helpers.densify import densify_model, densify_step
from helpers.train_scenes import small_config, synthetic_scene


def test_growth_follows_the_schedule_to_the_exact_budget():
    n = 10
    params, optimizers = densify_model(n, np.array([1, 0] * 5, dtype=bool), np.full(n, 0.6))
    strategy = BudgetStrategy(budget=20, refine_start_iter=0, refine_every=2, refine_stop_iter=7)
    state = strategy.initialize_state(1.0)
    counts = []
    for step in range(1, 9):
        grad = np.linspace(0.01, 0.1, len(params["means"]))[:, None] * np.ones((1, 2))
        report = densify_step(strategy, params, optimizers, state, step, grad)
        if step % 2 == 0 and step < 7:
            assert report["cloned"] + report["split"] == len(params["means"]) - (counts[-1] if counts else n)
            counts.append(len(params["means"]))
        for name, param in params.items():
            assert optimizers[name].param_groups[0]["params"][0] is param
    # Refinements at 2, 4, 6: a third, a half, then all of what is left.
    assert counts == [10 + round(10 / 3), 13 + round(7 / 2), 20]
    assert len(params["means"]) == 20


def test_budget_below_the_initial_count_keeps_the_most_opaque():
    n = 8
    opacity = np.linspace(0.1, 0.9, n)
    params, optimizers = densify_model(n, np.ones(n, dtype=bool), opacity)
    strategy = BudgetStrategy(budget=5, refine_start_iter=0, refine_every=1, refine_stop_iter=2)
    state = strategy.initialize_state(1.0)
    report = densify_step(strategy, params, optimizers, state, 1, np.zeros((n, 2)))
    assert report["pruned"] == 3 and len(params["means"]) == 5
    kept = torch.sigmoid(params["opacities"].detach()).numpy()
    assert np.all(kept > opacity[2] + 0.01)


def test_dead_gaussians_move_onto_their_source_as_mcmc_describes():
    n = 6
    opacity = np.array([0.8, 0.6, 0.001, 0.7, 0.001, 0.5])
    params, optimizers = densify_model(n, np.ones(n, dtype=bool), opacity)
    for optimizer in optimizers.values():  # moments accumulate, parameters stay: only the strategy moves them
        optimizer.param_groups[0]["lr"] = 0.0
    strategy = BudgetStrategy(budget=n, dead_opa=0.005, refine_start_iter=0, refine_every=2, seed=1)
    state = strategy.initialize_state(1.0)
    densify_step(strategy, params, optimizers, state, 1, np.zeros((n, 2)))
    grad = np.zeros((n, 2))
    grad[3] = 0.05  # the only error: both dead Gaussians must land on Gaussian 3
    before = {name: p.detach().clone() for name, p in params.items()}
    report = densify_step(strategy, params, optimizers, state, 2, grad)
    assert report["relocated"] == 2 and len(params["means"]) == n
    after = {name: p.detach() for name, p in params.items()}
    o_src = float(torch.sigmoid(before["opacities"][3]))
    # Three copies share the source: composited peak opacity 1 - (1 - o')^3 equals the source's.
    o_new = torch.sigmoid(after["opacities"][[2, 3, 4]]).numpy()
    np.testing.assert_allclose(1 - (1 - o_new) ** 3, o_src, rtol=1e-5)
    # Independent check of the scale factor: the composited 1D profile integrates to the source's.
    s_ratio = float(torch.exp(after["scales"][3, 0] - before["scales"][3, 0]))
    x = np.linspace(-10, 10, 20001)
    composite = 1 - (1 - o_new[1] * np.exp(-0.5 * (x / s_ratio) ** 2)) ** 3
    assert math.isclose(composite.sum(), (o_src * np.exp(-0.5 * x**2)).sum(), rel_tol=5e-3)
    for dead in (2, 4):
        for name in ("quats", "sh0", "shN", "scales", "opacities"):
            torch.testing.assert_close(after[name][dead], after[name][3])
        sigma = float(torch.exp(after["scales"][3]).max())
        assert 0 < float((after["means"][dead] - after["means"][3]).norm()) < 6 * sigma
    for name, p in params.items():
        exp_avg = optimizers[name].state[p]["exp_avg"]
        assert float(exp_avg[[2, 3, 4]].abs().max()) == 0.0, name
        assert name == "means" or bool((exp_avg[[0, 1, 5]] != 0).all()), name  # no screen gradient on means
        for untouched in (0, 1, 5):
            torch.testing.assert_close(after[name][untouched], before[name][untouched])


def test_oversized_gaussians_are_relocated_too():
    n = 5
    params, optimizers = densify_model(n, np.ones(n, dtype=bool), np.full(n, 0.6))
    with torch.no_grad():
        params["scales"][1] = math.log(0.5)  # > prune_scale3d (0.1) × scene scale 1
    strategy = BudgetStrategy(budget=n, refine_start_iter=0, refine_every=1)
    state = strategy.initialize_state(1.0)
    report = densify_step(strategy, params, optimizers, state, 1, np.full((n, 2), 0.01))
    assert report["relocated"] == 1 and len(params["means"]) == n
    assert float(torch.exp(params["scales"].detach()).max()) < 0.1


def test_relocation_formula_is_the_identity_for_one_copy():
    o = torch.tensor([0.2, 0.7, 0.99], dtype=torch.float64)
    new_opacity, factor = relocation_opacity_scale(o, torch.ones(3, dtype=torch.long))
    torch.testing.assert_close(new_opacity, o)
    torch.testing.assert_close(factor, torch.ones(3, dtype=torch.float64))


def _plane_views(count: int = 3, size: int = 32, plane_z: float = 10.0) -> list[DepthView]:
    K = torch.tensor([[30.0, 0, size / 2], [0, 30.0, size / 2], [0, 0, 1]])
    views = []
    for i in range(count):
        eye = np.array([1.0 * (i - (count - 1) / 2), 0.0, 0.0])
        T = look_at(eye, eye + [0, 0, 1], [0, -1, 0])
        viewmat = torch.tensor(invert_pose(T), dtype=torch.float32)
        views.append(DepthView(viewmat, K, torch.full((size, size), plane_z), torch.ones(size, size)))
    return views


def test_floaters_are_the_gaussians_the_other_views_see_through():
    views = _plane_views()
    means = torch.tensor([
        [0.0, 0.0, 10.0],   # on the plane
        [0.5, 0.3, 10.3],   # on it within the tolerance
        [0.0, 0.0, 5.0],    # in front of it in every view
        [0.0, 0.0, 14.0],   # behind it: occluded, no evidence
        [-3.5, 0.0, 5.0],   # in front, but inside only one view's frustum
    ])
    np.testing.assert_array_equal(floaters(means, views).numpy(), [False, False, True, False, False])
    np.testing.assert_array_equal(floaters(means, views, min_views=4).numpy(), [False] * 5)


def test_a_foreground_edge_is_not_a_floater():
    # Left half of each view sees a near ledge at z=6, the right half the floor at z=10; a Gaussian on
    # the ledge's edge projects onto floor pixels in some views, but next to ledge pixels.
    views = []
    for view in _plane_views():
        depth = view.depth.clone()
        cam_x = -view.viewmat[0, 3]
        columns = torch.arange(32, dtype=torch.float32) + 0.5
        world_x_at_6 = (columns - 16) / 30.0 * 6 + cam_x
        depth[:, world_x_at_6 < 0.0] = 6.0
        views.append(replace(view, depth=depth))
    edge = torch.tensor([[-0.01, 0.0, 6.0]])
    assert not bool(floaters(edge, views)[0])


def test_image_detail_matches_numpy():
    rng = np.random.default_rng(0)
    images = [torch.tensor(rng.random((12, 10, 3)), dtype=torch.float32) for _ in range(2)]
    mask = torch.ones(12, 10)
    mask[:3, :3] = 0
    expected = []
    for image in images:
        gray = image.numpy() @ np.array([0.299, 0.587, 0.114])
        inside = mask.numpy() > 0.5
        dx = np.diff(gray, axis=1)[inside[:, 1:] & inside[:, :-1]]
        dy = np.diff(gray, axis=0)[inside[1:] & inside[:-1]]
        expected.append(np.mean(np.r_[dx, dy] ** 2))
    assert math.isclose(image_detail(images, mask), float(np.mean(expected)), rel_tol=1e-5)


def test_scene_schedule_scales_and_clips():
    s = SceneSchedule()
    flat = s.reference_detail / 4
    assert s.steps(30, flat) == round(30 * s.steps_per_view)
    assert s.steps(30, 4 * s.reference_detail) == round(30 * s.steps_per_view * 2)
    assert s.steps(1, flat) == s.min_steps and s.steps(10_000, flat) == s.max_steps
    assert s.budget(16, 40_000, flat) == round(s.gaussians_per_kpx * 40 * 4)
    assert s.budget(16, 40_000, 100 * s.reference_detail) == round(s.gaussians_per_kpx * 40 * 4 * s.max_detail_factor)
    assert s.budget(1, 10, flat) == s.min_budget


def test_cli_selects_the_budget_strategy():
    from arthrosplat.splat.cli import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    conf = train_config_from_args(parser.parse_args(
        ["--strategy", "budget", "--budget", "1234", "--schedule", "scene", "--prune-floaters", "--train-seed", "4"]))
    assert (conf.strategy, conf.budget.budget, conf.schedule, conf.prune_floaters) == ("budget", 1234, "scene", True)
    assert conf.budget.seed == 4
    default = train_config_from_args(parser.parse_args([]))
    assert (default.strategy, default.schedule, default.prune_floaters) == ("default", "fixed", True)


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene()


@pytest.mark.slow
def test_training_with_the_budget_ends_at_the_budget_and_learns(scene):
    from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.train import train

    conf = replace(small_config(), strategy="budget", prune_floaters=True,
                   budget=BudgetStrategy(budget=900, refine_start_iter=10, refine_every=10))
    flat = flat_log_scale(scene, conf)
    before = evaluate_views(initial_parameters(scene, conf), scene.held_keyframes, conf, flat)
    params, history = train(scene, conf, torch.device("cpu"))
    assert len(params["means"]) == 900
    assert {d["step"] for d in history["densify"]} <= set(range(20, 71, 10))
    after = evaluate_views(params, scene.held_keyframes, conf, flat)
    assert after["psnr"] > before["psnr"] + 5.0


@pytest.mark.slow
def test_resume_with_the_budget_strategy_gives_the_identical_model(scene, tmp_path):
    from arthrosplat.splat.train import train

    # Relocation and growth at steps 20 and 30 run on both sides of the interruption at 25.
    conf = replace(small_config(iterations=40, checkpoint_every=5, densify_until=1.0), strategy="budget",
                   prune_floaters=True, budget=BudgetStrategy(budget=800, refine_start_iter=10, refine_every=10))
    uninterrupted, _ = train(scene, conf, torch.device("cpu"))
    folder = tmp_path / "checkpoints"
    train(scene, conf, torch.device("cpu"), checkpoints=folder, stop_after=25)
    resumed, history = train(scene, conf, torch.device("cpu"), checkpoints=folder)
    assert history["resumed_from"] == 25 and len(resumed["means"]) == 800
    for name in uninterrupted.keys():
        assert torch.equal(uninterrupted[name], resumed[name]), name
