"""The training loop: optimise the Gaussians on a scene's training views, checkpointing as it goes.

:func:`train` renders one training keyframe per step (coarse-to-fine, SH bands switched on over
time), steps one Adam per parameter and lets the strategy (``splat/strategy.py``, ``splat/budget.py``)
change the set of Gaussians. :func:`resolve_schedule` sizes a ``schedule == "scene"`` run for its scene.

Determinism: all randomness comes from generators seeded by ``(seed, step)`` — the training
camera of step ``s`` is ``permutation(seed, s // n)[s % n]``, split noise is seeded by the
step — so continuing from a checkpoint gives the same model as an uninterrupted run.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.splat.budget import BudgetStrategy, image_detail
from arthrosplat.splat.checkpoints import latest_checkpoint, load_checkpoint, write_checkpoint
from arthrosplat.splat.config import TrainConfig
from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters, make_optimizers
from arthrosplat.splat.losses import RobustMask
from arthrosplat.splat.photometric import PhotometricModel
from arthrosplat.splat.render import render_mode_for, render_view, training_loss
from arthrosplat.splat.scene import Scene, View, resize_view
from arthrosplat.splat.strategy import DensifyStrategy

log = logging.getLogger(__name__)

#: ``train``'s per-step hook: ``(steps_done, params, scene, photometric)``.
StepHook = Callable[[int, torch.nn.ParameterDict, Scene, PhotometricModel | None], None]


def resolve_schedule(conf: TrainConfig, scene: Scene) -> TrainConfig:
    """With ``schedule == "scene"``: the config with its step count and Gaussian count set for ``scene``.

    Views: the training keyframes; FOV pixels: of the first one's mask; detail: the mean squared
    luminance gradient of the training images (:func:`arthrosplat.splat.budget.image_detail`).
    The count is ``budget.budget`` with the budget strategy, ``densify.max_gaussians`` otherwise.
    """
    if conf.schedule != "scene":
        return conf
    views = len(scene.train)
    mask = scene.train[0].mask
    detail = image_detail([v.image for v in scene.train], mask)
    fov_pixels = int((mask > 0.5).sum())
    count = conf.scene_schedule.budget(views, fov_pixels, detail)
    log.info(
        "splat: %d views, %d FOV pixels, detail %.3g: %d steps, %d Gaussians",
        views,
        fov_pixels,
        detail,
        conf.scene_schedule.steps(views, detail),
        count,
    )
    return replace(
        conf,
        schedule="fixed",
        iterations=conf.scene_schedule.steps(views, detail),
        densify=replace(conf.densify, max_gaussians=count),
        budget=replace(conf.budget, budget=count),
    )


def means_learning_rate(conf: TrainConfig, scene_scale: float, step: int) -> float:
    """Exponential decay from ``lr_means`` to ``lr_means_final`` over the iterations, times the scene scale."""
    t = min(max(step / max(conf.iterations, 1), 0.0), 1.0)
    return scene_scale * math.exp((1 - t) * math.log(conf.lr_means) + t * math.log(conf.lr_means_final))


def resolution_factor(conf: TrainConfig, step: int) -> int:
    """Coarse-to-fine: 4 until ``coarse_until``, 2 until ``medium_until``, then 1."""
    progress = step / max(conf.iterations, 1)
    if progress < conf.coarse_until:
        return 4
    if progress < conf.medium_until:
        return 2
    return 1


def camera_for_step(seed: int, step: int, n_views: int) -> int:
    """Index of the training view of ``step``: a seeded permutation per epoch, so it depends only on the step."""
    epoch, position = divmod(step, n_views)
    return int(np.random.default_rng([seed, epoch]).permutation(n_views)[position])


def _announce_cpu_kernels() -> None:
    """One line before the CPU rasterizer's kernels compile on a cold cache (``arthrosplat.kernels``)."""
    from arthrosplat.kernels import announce_compilation
    from arthrosplat.splat import _cpu_kernels, _cpu_projection, _geometry_kernels, _photometric_kernels, _ssim_kernels

    kernels = (_cpu_kernels, _cpu_projection, _geometry_kernels, _photometric_kernels, _ssim_kernels)
    announce_compilation("the rasterizer's CPU kernels", kernels, seconds=40)


def train(
    scene: Scene,
    conf: TrainConfig,
    device: torch.device,
    *,
    checkpoints: Path | None = None,
    resume: bool = True,
    stop_after: int | None = None,
    photometric: PhotometricModel | None = None,
    on_step: StepHook | None = None,
) -> tuple[torch.nn.ParameterDict, dict[str, Any]]:
    """Optimise the Gaussians on ``scene.train``.

    Args:
        checkpoints: folder for ``step_%06d.pt`` checkpoints (``None``: none are written or read).
        resume: continue from the newest checkpoint in ``checkpoints`` if there is one.
        stop_after: stop (after checkpointing) once this step count is reached — simulates an
            interrupted run in tests.
        photometric: the scope's photometric model, optimised in place with the Gaussians
            (``None``: plain SH colours); its state and Adam moments go into the same checkpoint file.
        on_step: called as ``on_step(steps_done, params, scene, photometric)`` once before the
            first step and after every step (benchmarks sample a quality curve with it). It must
            not change what it is given; the hook picks its own steps, so it should return at once
            on the others.

    Returns:
        The parameters and a history ``{"steps": [...], "densify": [...], "resumed_from": int}``.
    """
    from arthrosplat.progress import progress_bar

    if not scene.train:
        raise ArthrosplatError("no training keyframes (all held out?); lower --hold-every or add frames")
    conf = resolve_schedule(conf, scene)
    if device.type == "cpu":
        _announce_cpu_kernels()
    flat_log = flat_log_scale(scene, conf)
    strategy = strategy_for(conf)
    photometric_optimizer = photometric.optimizer() if photometric is not None else None
    latest = latest_checkpoint(checkpoints) if resume else None
    if latest is not None:
        start, params, optimizers, state = load_checkpoint(latest, conf, device, photometric, photometric_optimizer)
        log.info("splat: resuming from %s (step %d)", latest, start)
    else:
        start = 0
        torch.manual_seed(conf.seed)
        params = initial_parameters(scene, conf).to(device)
        optimizers = make_optimizers(params, conf, scene.scene_scale)
        state = strategy.initialize_state(scene.scene_scale)
    strategy.check_sanity(params, optimizers)
    if conf.prune_floaters:
        state["floater_views"] = _floater_views(scene)
    levels: dict[int, list[View]] = {}
    history: dict[str, Any] = {
        "steps": [],
        "densify": [],
        "resumed_from": start,
        "initial_gaussians": len(params["means"]),
    }
    end = conf.iterations if stop_after is None else min(conf.iterations, stop_after)
    robust = _robust_mask(conf, state)
    progress = progress_bar(range(start, end), desc="splat", unit="it", initial=start, total=conf.iterations)
    if on_step is not None:
        on_step(start, params, scene, photometric)
    for step in progress:
        factor = resolution_factor(conf, step)
        if factor not in levels:
            levels[factor] = [resize_view(v, factor) for v in scene.train]
        view = levels[factor][camera_for_step(conf.seed, step, len(scene.train))]
        weights = conf.losses.at(step / conf.iterations)
        optimizers["means"].param_groups[0]["lr"] = means_learning_rate(conf, state["scene_scale"], step)
        sh_degree = min(conf.sh_degree, step // max(conf.sh_every, 1))
        channels, alpha, meta = render_view(
            params,
            view,
            sh_degree=sh_degree,
            flat_log=flat_log,
            render_mode=render_mode_for(weights, conf.depth_render),
            backend=conf.backend,
            photometric=photometric,
        )
        loss, terms = training_loss(conf, weights, view, channels, alpha, meta, robust, step / conf.iterations)
        if photometric is not None:
            loss = loss + photometric.regulariser()
        strategy.step_pre_backward(params, optimizers, state, step, meta)
        loss.backward()
        for optimizer in [
            *optimizers.values(),
            *([photometric_optimizer] if photometric_optimizer is not None else []),
        ]:
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        report = strategy.step_post_backward(params, optimizers, state, step, meta)
        if any(report.values()):
            history["densify"].append({"step": step, **report, "gaussians": len(params["means"])})
        if step % 25 == 0 or step == end - 1:
            history["steps"].append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    **terms,
                    "gaussians": len(params["means"]),
                    "resolution": factor,
                }
            )
            progress.set_postfix(loss=f"{float(loss.detach()):.4f}", n=len(params["means"]))
        done = step + 1
        if on_step is not None:
            on_step(done, params, scene, photometric)
        if checkpoints is not None and ((conf.checkpoint_every and done % conf.checkpoint_every == 0) or done == end):
            if robust is not None:
                state["robust_threshold"] = robust.threshold
            write_checkpoint(checkpoints, done, params, optimizers, state, photometric, photometric_optimizer)
    progress.close()
    if robust is not None and robust.outlier_share:
        history["robust_outlier_share"] = float(np.mean(robust.outlier_share))
    return params, history


def strategy_for(conf: TrainConfig) -> DensifyStrategy | BudgetStrategy:
    """The strategy of ``conf.strategy`` with its options, refining until ``densify_until`` at the latest."""
    kind, policy = (BudgetStrategy, conf.budget) if conf.strategy == "budget" else (DensifyStrategy, conf.densify)
    stop = min(policy.refine_stop_iter, int(conf.densify_until * conf.iterations))
    return kind(**{**asdict(policy), "refine_stop_iter": stop})


def _robust_mask(conf: TrainConfig, state: dict[str, Any]) -> RobustMask | None:
    """The robust pixel mask when ``--robust-percentile`` is on, with a resumed run's threshold."""
    if conf.losses.robust_percentile <= 0:
        return None
    robust = RobustMask(conf.losses.robust_percentile, conf.losses.robust_warmup)
    robust.threshold = state.get("robust_threshold")
    return robust


def _floater_views(scene: Scene) -> list:
    """The training keyframes' pseudo depth, which floater pruning tests Gaussians against."""
    from arthrosplat.splat.visibility import DepthView

    return [DepthView(v.viewmat, v.K, v.pseudo_depth()[0], v.mask) for v in scene.train]
