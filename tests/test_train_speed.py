"""The cheaper training step computes what the plain one did: SSIM with the target's statistics
blurred apart, fused Adam, and a trainer that stays deterministic."""

from __future__ import annotations

import numpy as np
import torch

from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.initialisation import make_optimizers
from arthrosplat.splat.ssim import _filter, gaussian_window, ssim_map


def _ssim_map_single_pass(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Wang et al.'s SSIM with all five statistics blurred in one stacked pass ("same" borders)."""
    taps = gaussian_window(11, 1.5, dtype=a.dtype)
    c = a.shape[1]
    mu_a, mu_b, e_aa, e_bb, e_ab = torch.split(_filter(torch.cat([a, b, a * a, b * b, a * b], 1), taps, "same"), c, 1)
    c1, c2 = 0.01**2, 0.03**2
    return ((2 * mu_a * mu_b + c1) * (2 * (e_ab - mu_a * mu_b) + c2)
            / ((mu_a**2 + mu_b**2 + c1) * (e_aa - mu_a**2 + e_bb - mu_b**2 + c2)))


def test_ssim_with_a_constant_target_matches_the_single_pass_values_and_gradient():
    g = torch.Generator().manual_seed(3)
    target = torch.rand(1, 3, 40, 52, generator=g, dtype=torch.float64)
    render = (target + 0.2 * torch.rand(1, 3, 40, 52, generator=g, dtype=torch.float64)).clamp(0, 1)
    a = render.clone().requires_grad_()
    b = render.clone().requires_grad_()
    new = ssim_map(a, target, padding="same")
    ref = _ssim_map_single_pass(b, target)
    assert torch.allclose(new, ref, atol=1e-12)
    weights = torch.rand(new.shape, generator=g, dtype=torch.float64)
    (new * weights).sum().backward()
    (ref * weights).sum().backward()
    assert torch.allclose(a.grad, b.grad, atol=1e-12)
    assert new.grad_fn is not None and float(a.grad.abs().sum()) > 0


def test_fused_adam_is_adam():
    """Three steps of the trainer's optimizers against Adam written out in numpy."""
    rng = np.random.default_rng(0)
    n = 50
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32)),
        "quats": torch.nn.Parameter(torch.tensor(rng.normal(size=(n, 4)), dtype=torch.float32)),
        "scales": torch.nn.Parameter(torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32)),
        "opacities": torch.nn.Parameter(torch.tensor(rng.normal(size=n), dtype=torch.float32)),
        "sh0": torch.nn.Parameter(torch.tensor(rng.normal(size=(n, 1, 3)), dtype=torch.float32)),
        "shN": torch.nn.Parameter(torch.tensor(rng.normal(size=(n, 3, 3)), dtype=torch.float32)),
    })
    conf = TrainConfig()
    optimizers = make_optimizers(params, conf, scene_scale=2.0)
    lr = conf.lr_opacities
    x = params["opacities"].detach().numpy().astype(np.float64)
    m = np.zeros(n)
    v = np.zeros(n)
    for t in range(1, 4):
        grads = {name: torch.tensor(rng.normal(size=p.shape), dtype=torch.float32) for name, p in params.items()}
        for name, p in params.items():
            p.grad = grads[name].clone()
            optimizers[name].step()
        g = grads["opacities"].numpy().astype(np.float64)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        x = x - lr * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-15)
        assert np.allclose(params["opacities"].detach().numpy(), x, atol=1e-5)
    assert all(o.param_groups[0]["fused"] for o in optimizers.values())


def test_training_is_deterministic():
    from arthrosplat.splat.train import train

    from helpers.train_scenes import small_config, synthetic_scene

    scene = synthetic_scene()
    conf = small_config(iterations=30)
    first, _ = train(scene, conf, torch.device("cpu"))
    second, _ = train(scene, conf, torch.device("cpu"))
    for name in first:
        assert torch.equal(first[name], second[name]), name
