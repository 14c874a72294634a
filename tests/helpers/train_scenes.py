"""A synthetic training scene rendered from known Gaussians and a small, fast trainer configuration
(test_train*.py, test_strategy_budget.py, test_dense_init.py, test_transient_robust.py, test_bench_curve.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from arthrosplat.camera import Camera
from arthrosplat.geometry import invert_pose, look_at
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.rasterizer import rasterization
from arthrosplat.splat.scene import Scene, View, split_keyframes
from arthrosplat.splat.strategy import DensifyStrategy

W, H = 40, 32


def synthetic_scene(n_views: int = 8, seed: int = 0) -> Scene:
    """A textured wavy sheet of opaque surfels 3 units in front of cameras on a small circle."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.linspace(-1.5, 1.5, 50), np.linspace(-1.2, 1.2, 40)), -1).reshape(-1, 2)
    means = np.c_[grid, 3 + 0.2 * np.sin(2 * grid[:, 0])]
    colors = 0.5 + 0.4 * np.sin(np.c_[3 * grid[:, 0], 5 * grid[:, 1], 2 * (grid[:, 0] + grid[:, 1])])
    n = len(means)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)
    scales = np.full((n, 3), 0.055)
    scales[:, 2] = 1e-4
    gt = (t(means), t(np.tile([1.0, 0, 0, 0], (n, 1))), t(scales), t(np.full(n, 0.95)), t(colors))
    camera = Camera(W, H, 45.0, 45.0, W / 2, H / 2)
    K = t(camera.K)
    yy, xx = np.mgrid[:H, :W]
    mask = t(((xx + 0.5 - W / 2) ** 2 + (yy + 0.5 - H / 2) ** 2) < (0.47 * W) ** 2)
    views = []
    for i in range(n_views):
        angle = 2 * math.pi * i / n_views
        T = look_at([0.4 * math.cos(angle), 0.3 * math.sin(angle), 0.0], [0, 0, 3], [0, -1, 0])
        viewmat = t(invert_pose(T))
        out, alpha, _ = rasterization(*gt, viewmat[None], K[None], W, H, render_mode="RGB+ED+N",
                                      backgrounds=torch.zeros(1, 3))
        normals = out[0, ..., 4:7] / out[0, ..., 4:7].norm(dim=-1, keepdim=True).clamp_min(1e-8)
        depth = out[0, ..., 3] * (1 + 0.01 * t(rng.normal(size=(H, W))))
        views.append(View(i, out[0, ..., :3].clamp(0, 1) * mask[..., None], mask, viewmat, K, depth,
                          (alpha[0, ..., 0] > 0.5).float(), normals))
    train_pos, held_pos = split_keyframes(np.arange(n_views), 4)
    held = [replace(views[p], depth=None, confidence=None, normals=None) for p in held_pos]
    return Scene(camera, [views[p] for p in train_pos], held, [], means[::20].copy(),
                 np.round(colors[::20] * 255).astype(np.uint8), 3.0, n_views, n_views)


def small_config(**changes) -> TrainConfig:
    """A trainer configuration that runs in seconds on :func:`synthetic_scene`, with ``changes`` applied."""
    base = TrainConfig(iterations=100, init_points=500, checkpoint_every=0, eval_frames=0, sh_every=30,
                       densify=DensifyStrategy(refine_start_iter=10, refine_every=10, reset_every=50,
                                               max_gaussians=2000))
    return replace(base, **changes)
