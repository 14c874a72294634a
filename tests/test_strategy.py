"""Adaptive density control: grows, splits, prunes and resets exactly as configured."""

from __future__ import annotations

import math

import numpy as np
import torch

from arthrosplat.splat.strategy import DensifyStrategy

from helpers.densify import densify_model, densify_step


def test_clone_split_and_prune_as_configured():
    n = 10
    small = np.array([1, 1, 1, 0, 0, 0, 1, 0, 1, 0], dtype=bool)
    high = np.array([1, 1, 0, 1, 1, 0, 0, 0, 0, 0], dtype=bool)
    low_opacity = np.array([0, 0, 0, 0, 0, 0, 1, 1, 0, 0], dtype=bool)
    params, optimizers = densify_model(n, small, np.where(low_opacity, 0.01, 0.6))
    strategy = DensifyStrategy(grow_grad2d=0.01, grow_scale3d=0.01, prune_opa=0.05, refine_start_iter=0,
                               refine_every=2, reset_every=1000, max_gaussians=1000)
    state = strategy.initialize_state(scene_scale=1.0)
    strategy.check_sanity(params, optimizers)
    grad = np.where(high[:, None], 0.05, 0.001) * np.ones((n, 2))
    first = densify_step(strategy, params, optimizers, state, 1, grad)
    assert first == {"cloned": 0, "split": 0, "pruned": 0, "reset": 0}
    report = densify_step(strategy, params, optimizers, state, 2, grad)
    n_clone = int((high & small).sum())
    n_split = int((high & ~small).sum())
    n_prune = int(low_opacity.sum())  # neither pruned Gaussian has a high gradient
    assert report == {"cloned": n_clone, "split": n_split, "pruned": n_prune, "reset": 0}
    expected = n + n_clone + n_split - n_prune
    assert len(params["means"]) == expected
    for name, param in params.items():
        assert optimizers[name].param_groups[0]["params"][0] is param
        moments = optimizers[name].state[param]
        assert moments["exp_avg"].shape == param.shape and moments["exp_avg_sq"].shape == param.shape
    # Split Gaussians have their scales divided by 1.6; none of the large ones is left unsplit.
    scales = torch.exp(params["scales"].detach()).amax(dim=1).numpy()
    assert np.isclose(scales, 0.05 / 1.6, rtol=1e-2).sum() == 2 * n_split  # Adam moved them by ~0.2 %
    assert len(state["grad2d"]) == expected and float(state["grad2d"].sum()) == 0.0
    densify_step(strategy, params, optimizers, state, 3, np.zeros((expected, 2)))  # the optimisers still work


def test_growth_is_capped_by_max_gaussians():
    n = 8
    params, optimizers = densify_model(n, np.ones(n, dtype=bool), np.full(n, 0.6))
    strategy = DensifyStrategy(grow_grad2d=0.01, refine_start_iter=0, refine_every=1, max_gaussians=11)
    state = strategy.initialize_state(1.0)
    grad = np.linspace(0.02, 0.1, n)[:, None] * np.ones((n, 2))
    report = densify_step(strategy, params, optimizers, state, 1, grad)
    assert report["cloned"] == 3 and len(params["means"]) == 11
    # The three strongest gradients won: the clones sit on Gaussians 5, 6, 7.
    np.testing.assert_array_equal(params["means"].detach()[8:].numpy(), params["means"].detach()[5:8].numpy())


def test_opacity_reset_and_split_noise_are_deterministic():
    def run():
        n = 6
        params, optimizers = densify_model(n, np.zeros(n, dtype=bool), np.full(n, 0.9))
        strategy = DensifyStrategy(grow_grad2d=0.01, refine_start_iter=0, refine_every=4, reset_every=4, seed=3)
        state = strategy.initialize_state(1.0)
        report = densify_step(strategy, params, optimizers, state, 4, np.full((n, 2), 0.05))
        return params, report

    a, report = run()
    b, _ = run()
    assert report["split"] == 6 and report["reset"] == 1
    for name in a.keys():
        assert torch.equal(a[name], b[name])
    opacity = torch.sigmoid(a["opacities"].detach())
    assert float(opacity.max()) <= 0.2 + 1e-6


def test_nothing_happens_after_refine_stop():
    n = 4
    params, optimizers = densify_model(n, np.ones(n, dtype=bool), np.full(n, 0.01))
    strategy = DensifyStrategy(refine_start_iter=0, refine_every=1, refine_stop_iter=5)
    state = strategy.initialize_state(1.0)
    report = densify_step(strategy, params, optimizers, state, 6, np.full((n, 2), 1.0))
    assert report == {"cloned": 0, "split": 0, "pruned": 0, "reset": 0}
    assert len(params["means"]) == n
    assert math.isclose(float(torch.sigmoid(params["opacities"].detach()[0])), 0.01, rel_tol=0.2)
