"""Adaptive density control (clone, split, prune, opacity reset) as a strategy object.

The object has the shape of gsplat's ``DefaultStrategy`` so that the trainer does not care who
changes the set of Gaussians::

    state = strategy.initialize_state(scene_scale)
    ... render → info (the rasterizer's meta) ...
    strategy.step_pre_backward(params, optimizers, state, step, info)
    loss.backward()
    for optimizer in optimizers.values(): optimizer.step(); optimizer.zero_grad(set_to_none=True)
    strategy.step_post_backward(params, optimizers, state, step, info)

The optimisers step before ``step_post_backward`` (``splat/train.py``):
the screen-space gradient it accumulates is the one ``retain_grad`` kept on ``info["means2d"]``,
which the optimisers' ``zero_grad`` does not clear; the Gaussians it adds or removes then swap
their parameters and Adam moments in place (``_replace``), so the next step starts from the new set.

Rule (3DGS): between ``refine_start_iter`` and ``refine_stop_iter`` the norm of each visible
Gaussian's screen-space position gradient is accumulated (in normalised device units: the
pixel gradient times width/2 and height/2, times the number of cameras). Every
``refine_every`` steps, Gaussians whose mean gradient exceeds ``grow_grad2d`` are cloned when
small (largest scale ≤ ``grow_scale3d`` × scene scale) and split in two when large (new
centres drawn from the Gaussian, scales / 1.6); then Gaussians with opacity below
``prune_opa`` (and, after the first opacity reset, larger than ``prune_scale3d`` × scene
scale) are removed. Every ``reset_every`` steps all opacities are clamped to 2 × ``prune_opa``.
``max_gaussians`` caps growth (the strongest gradients win), which bounds the CPU time per step.
With ``state["floater_views"]`` (``TrainConfig.prune_floaters``) the prune step also removes the
floaters of :func:`arthrosplat.splat.visibility.floaters`. The fixed-budget alternative is
:class:`arthrosplat.splat.budget.BudgetStrategy`.
Split noise comes from a generator seeded by ``(seed, step)``, so resuming reproduces it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch

from arthrosplat.splat.config import DensifyConfig

Params = torch.nn.ParameterDict
Optimizers = Mapping[str, torch.optim.Optimizer]


class GradientStatistics:
    """What both strategies share: they accumulate the screen-space position gradient of the
    visible Gaussians until ``refine_stop_iter`` and refine from it (a mixin: the fields come from
    each strategy's configuration in ``splat/config.py``)."""

    refine_stop_iter: int

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        """Fresh bookkeeping: per-Gaussian ``grad2d`` (sum of norms), ``count`` (visible steps)."""
        return {"grad2d": None, "count": None, "scene_scale": float(scene_scale)}

    def check_sanity(self, params: Params, optimizers: Optimizers) -> None:
        check_sanity(params, optimizers)

    def step_pre_backward(
        self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int, info: dict[str, Any]
    ) -> None:
        """Keep the gradient of the screen-space means (``info["means2d"]``) for the post step."""
        if step < self.refine_stop_iter and info["means2d"].requires_grad:
            info["means2d"].retain_grad()


class DensifyStrategy(GradientStatistics, DensifyConfig):
    """Adaptive density control with the options of :class:`~arthrosplat.splat.config.DensifyConfig`
    (its fields, defaults and constructor); see the module docstring for the rule."""

    def step_post_backward(
        self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int, info: dict[str, Any]
    ) -> dict[str, int]:
        """Accumulate gradient statistics; at refinement steps grow and prune; reset opacities.

        Returns the counts ``{"cloned", "split", "pruned", "reset"}`` of what happened this step.
        """
        report = {"cloned": 0, "split": 0, "pruned": 0, "reset": 0}
        if step >= self.refine_stop_iter:
            return report
        accumulate_screen_gradients(params, state, info)
        if step > self.refine_start_iter and step % self.refine_every == 0:
            report["cloned"], report["split"] = self._grow(params, optimizers, state, step)
            report["pruned"] = self._prune(params, optimizers, state, step)
            n = len(params["means"])
            state["grad2d"] = torch.zeros(n, device=params["means"].device)
            state["count"] = torch.zeros(n, device=params["means"].device)
        if step > 0 and step % self.reset_every == 0:
            self._reset_opacity(params, optimizers)
            report["reset"] = 1
        return report

    # --- growth ------------------------------------------------------------------------------
    def _grow(self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int) -> tuple[int, int]:
        count = state["count"]
        mean_grad = state["grad2d"] / count.clamp_min(1.0)
        candidates = (mean_grad > self.grow_grad2d) & (count > 0)
        n = len(params["means"])
        room = max(self.max_gaussians - n, 0)
        largest = torch.exp(params["scales"].detach()).amax(dim=-1)
        small = largest <= self.grow_scale3d * state["scene_scale"]
        # A clone adds one Gaussian, a split adds one net (two replace one).
        if int(candidates.sum()) > room:
            order = torch.argsort(torch.where(candidates, mean_grad, torch.full_like(mean_grad, -1.0)), descending=True)
            keep = torch.zeros_like(candidates)
            keep[order[:room]] = True
            candidates &= keep
        clone = candidates & small
        split = candidates & ~small
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if n_clone:
            _append_copies(params, optimizers, clone)
        if n_split:
            split = torch.cat([split, torch.zeros(n_clone, dtype=torch.bool, device=split.device)])
            generator = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + int(step))
            _split(params, optimizers, split, generator)
        return n_clone, n_split

    def _prune(self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int) -> int:
        opacity = torch.sigmoid(params["opacities"].detach())
        remove = opacity < self.prune_opa
        if state.get("floater_views"):
            from arthrosplat.splat.visibility import floaters

            remove |= floaters(params["means"].detach(), state["floater_views"])
        if step > self.reset_every:
            remove |= torch.exp(params["scales"].detach()).amax(dim=-1) > self.prune_scale3d * state["scene_scale"]
        n_remove = int(remove.sum())
        if n_remove == 0 or n_remove == len(remove):
            return 0
        _select(params, optimizers, ~remove)
        return n_remove

    def _reset_opacity(self, params: Params, optimizers: Optimizers) -> None:
        ceiling = math.log(2 * self.prune_opa / (1 - 2 * self.prune_opa))
        _replace(
            params,
            optimizers,
            lambda name, p: torch.clamp_max(p, ceiling),
            lambda name, key, s: torch.zeros_like(s),
            names=["opacities"],
        )


def check_sanity(params: Params, optimizers: Optimizers) -> None:
    """Every parameter needs its own optimizer holding exactly that tensor."""
    for name in ("means", "quats", "scales", "opacities"):
        if name not in params:
            raise ValueError(f"strategy needs parameter {name!r}")
    for name, param in params.items():
        if name not in optimizers or optimizers[name].param_groups[0]["params"][0] is not param:
            raise ValueError(f"parameter {name!r} has no optimizer of its own")


def accumulate_screen_gradients(params: Params, state: dict[str, Any], info: dict[str, Any]) -> None:
    """Add each visible Gaussian's screen-space gradient norm to ``state["grad2d"]`` and one to ``state["count"]``."""
    n = len(params["means"])
    if state["grad2d"] is None or len(state["grad2d"]) != n:
        state["grad2d"] = torch.zeros(n, device=params["means"].device)
        state["count"] = torch.zeros(n, device=params["means"].device)
    grad = info["means2d"].grad
    if grad is None:
        return
    grad = grad.detach().clone()
    grad[..., 0] *= info["width"] / 2.0 * info["n_cameras"]
    grad[..., 1] *= info["height"] / 2.0 * info["n_cameras"]
    radii = info["radii"]
    if radii.dim() == grad.dim():  # gsplat ≥ 1.5 gives [.., 2] radii
        radii = radii.amax(dim=-1)
    norms = grad.norm(dim=-1)
    if "gaussian_ids" in info and info["gaussian_ids"] is not None and grad.dim() == 2:
        ids = info["gaussian_ids"].long()  # packed layout: one row per visible (camera, Gaussian)
    else:
        visible = radii > 0  # [C, N]
        ids = visible.nonzero()[:, -1]
        norms = norms[visible]
    state["grad2d"].index_add_(0, ids, norms.float())
    state["count"].index_add_(0, ids, torch.ones_like(norms, dtype=torch.float32))


def _replace(
    params: Params,
    optimizers: Optimizers,
    param_fn: Callable[[str, torch.Tensor], torch.Tensor],
    state_fn: Callable[[str, str, torch.Tensor], torch.Tensor],
    names: list[str] | None = None,
) -> None:
    """Swap each named parameter for ``param_fn(name, old)``, mapping its Adam moments by ``state_fn``."""
    for name in list(names or params.keys()):
        old = params[name]
        new = torch.nn.Parameter(param_fn(name, old.detach()).contiguous(), requires_grad=old.requires_grad)
        optimizer = optimizers[name]
        moments = optimizer.state.pop(old, {})
        for key, value in list(moments.items()):
            if key != "step" and torch.is_tensor(value) and value.shape == old.shape:
                moments[key] = state_fn(name, key, value).contiguous()
        optimizer.param_groups[0]["params"] = [new]
        if moments:
            optimizer.state[new] = moments
        params[name] = new


def _select(params: Params, optimizers: Optimizers, keep: torch.Tensor) -> None:
    _replace(params, optimizers, lambda name, p: p[keep], lambda name, key, s: s[keep])


def _append_copies(params: Params, optimizers: Optimizers, chosen: torch.Tensor) -> None:
    _replace(
        params,
        optimizers,
        lambda name, p: torch.cat([p, p[chosen]]),
        lambda name, key, s: torch.cat([s, torch.zeros_like(s[chosen])]),
    )


def _split(params: Params, optimizers: Optimizers, chosen: torch.Tensor, generator: torch.Generator) -> None:
    """Replace each chosen Gaussian by two drawn from it, each with its scales divided by 1.6."""
    from arthrosplat.splat._projection import quats_to_rotmats

    scales = torch.exp(params["scales"].detach()[chosen])
    rotations = quats_to_rotmats(params["quats"].detach()[chosen])
    noise = torch.randn((2,) + scales.shape, generator=generator, dtype=scales.dtype).to(scales.device)
    offsets = torch.einsum("nij,snj->sni", rotations, noise * scales[None])
    new_means = (params["means"].detach()[chosen][None] + offsets).reshape(-1, 3)
    keep = ~chosen

    def new_param(name: str, p: torch.Tensor) -> torch.Tensor:
        if name == "means":
            added = new_means
        elif name == "scales":
            added = (p[chosen] - math.log(1.6)).repeat(2, *([1] * (p.dim() - 1)))
        else:
            added = p[chosen].repeat(2, *([1] * (p.dim() - 1)))
        return torch.cat([p[keep], added])

    def new_state(name: str, key: str, s: torch.Tensor) -> torch.Tensor:
        return torch.cat([s[keep], torch.zeros_like(s[chosen]).repeat(2, *([1] * (s.dim() - 1)))])

    _replace(params, optimizers, new_param, new_state)
