"""Toy Gaussian models and one fake training step with a chosen screen-space gradient, for the
densification strategies' tests (test_strategy.py, test_strategy_budget.py)."""

from __future__ import annotations

import numpy as np
import torch

from arthrosplat.splat.gaussians import make_parameters


def densify_model(n: int, small: np.ndarray, opacity: np.ndarray):
    """``n`` Gaussians (degree-1 SH) with tiny scales where ``small``, the given opacities, and one Adam each."""
    rng = np.random.default_rng(0)
    scales = np.where(small, 0.001, 0.05)
    params = make_parameters(rng.normal(size=(n, 3)), rng.random((n, 3)), scales,
                             np.tile([1.0, 0, 0, 0], (n, 1)), sh_degree=1, opacity=0.5)
    with torch.no_grad():
        params["opacities"].copy_(torch.logit(torch.tensor(opacity, dtype=torch.float32)))
    optimizers = {name: torch.optim.Adam([p], lr=1e-3) for name, p in params.items()}
    return params, optimizers


def densify_step(strategy, params, optimizers, state, step, pixel_grad: np.ndarray):
    """One fake training step whose screen-space gradient is ``pixel_grad [N, 2]``."""
    means2d = params["means"][:, :2][None] * 1.0
    info = {"means2d": means2d, "radii": torch.ones(1, len(pixel_grad), 2, dtype=torch.int32),
            "width": 2, "height": 2, "n_cameras": 1}
    strategy.step_pre_backward(params, optimizers, state, step, info)
    loss = (means2d * torch.tensor(pixel_grad, dtype=torch.float32)[None]).sum() + params["sh0"].sum() \
        + params["quats"].sum() + params["scales"].sum() + params["opacities"].sum() + params["shN"].sum()
    loss.backward()
    for optimizer in optimizers.values():
        optimizer.step()
        optimizer.zero_grad()
    return strategy.step_post_backward(params, optimizers, state, step, info)
