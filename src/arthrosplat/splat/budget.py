"""A fixed Gaussian budget: score-guided growth to an exact count, dead Gaussians relocated.

Same interface as :class:`arthrosplat.splat.strategy.DensifyStrategy` (gsplat's strategy shape),
selected by ``TrainConfig.strategy = "budget"`` (``--strategy budget``).

Rule, every ``refine_every`` steps between ``refine_start_iter`` and ``refine_stop_iter``:

1. **Relocate** (3DGS-MCMC, Kheradmand et al. 2024): Gaussians whose opacity fell below
   ``dead_opa`` or whose largest scale exceeds ``prune_scale3d`` × scene scale (3DGS's rule
   against blobs that smear over the view; a relocated copy is drawn inside its source, so a
   huge source would throw copies far off the surface) (and, with ``TrainConfig.prune_floaters``, the floaters that
   :func:`arthrosplat.splat.visibility.floaters` finds) are not deleted but moved onto live
   Gaussians drawn with probability ∝ score (below), so the count never drops. A source drawn
   ``n`` times is shared by ``N = n + 1`` copies: each gets opacity ``1 − (1 − o)^(1/N)`` and its
   scales times ``o / Σ_{i=1..N} Σ_{k=0..i−1} C(i−1, k) (−1)^k o'^(k+1) / √(k+1)``, which keeps
   the composited peak opacity and the integrated profile of the source (the paper's Eq. 9).
   MCMC separates identical copies with its Langevin noise, which this trainer has not: the
   moved copies are placed at a point drawn from the source's Gaussian instead (as a split
   does), or identical copies would receive identical gradients for ever. Adam moments of the
   copies and of their sources are zeroed (their parameters jumped).
2. **Grow** (Taming 3DGS, Mallick et al. 2024): the count follows a linear schedule from the
   initial count to exactly ``budget`` at the last refinement step — each refinement adds an
   equal share of what is left. The Gaussians to densify are the highest-scoring ones; small
   ones are cloned, large ones split in two (as in ``DensifyStrategy``); either adds one net.
   When the initial count exceeds the budget, the lowest-opacity Gaussians are removed instead.

Score: the mean norm of the screen-space position gradient over the steps the Gaussian was
visible (3DGS's densification signal; the error it would reduce by moving), times its opacity.
Taming's score also weighs per-pixel blending weights, which this CPU rasterizer does not
return per Gaussian. No opacity reset: it would declare most of the model dead at once.
All random draws come from generators seeded by ``(seed, step)``, so resuming reproduces them.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from arthrosplat.splat.config import BudgetConfig
from arthrosplat.splat.strategy import (
    GradientStatistics,
    Optimizers,
    Params,
    _append_copies,
    _replace,
    _select,
    _split,
    accumulate_screen_gradients,
)

MAX_COPIES = 51  # MCMC's cap on the copies of one source (its binomial sum grows with N)


class BudgetStrategy(GradientStatistics, BudgetConfig):
    """The fixed-budget policy with the options of :class:`~arthrosplat.splat.config.BudgetConfig`
    (its fields, defaults and constructor); see the module docstring for the rule."""

    def step_post_backward(
        self, params: Params, optimizers: Optimizers, state: dict[str, Any], step: int, info: dict[str, Any]
    ) -> dict[str, int]:
        """Accumulate gradient statistics; at refinement steps relocate, then grow or trim to the schedule.

        Returns the counts ``{"relocated", "floaters", "cloned", "split", "pruned"}`` of this step.
        """
        report = {"relocated": 0, "floaters": 0, "cloned": 0, "split": 0, "pruned": 0}
        if step >= self.refine_stop_iter:
            return report
        accumulate_screen_gradients(params, state, info)
        if step > self.refine_start_iter and step % self.refine_every == 0:
            generator = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + int(step))
            score = self._score(params, state)
            dead = torch.sigmoid(params["opacities"].detach()) < self.dead_opa
            dead |= torch.exp(params["scales"].detach()).amax(dim=-1) > self.prune_scale3d * state["scene_scale"]
            views = state.get("floater_views")
            if views:
                from arthrosplat.splat.visibility import floaters

                floating = floaters(params["means"].detach(), views) & ~dead
                report["floaters"] = int(floating.sum())
                dead |= floating
            report["relocated"] = relocate(params, optimizers, dead, score, generator, state["scene_scale"])
            target = self._target(len(params["means"]), step)
            report["cloned"], report["split"], report["pruned"] = self._to_count(
                params, optimizers, state, target, score, generator
            )
            n = len(params["means"])
            state["grad2d"] = torch.zeros(n, device=params["means"].device)
            state["count"] = torch.zeros(n, device=params["means"].device)
        return report

    def _score(self, params: Params, state: dict[str, Any]) -> torch.Tensor:
        count = state["count"]
        mean_grad = state["grad2d"] / count.clamp_min(1.0)
        return mean_grad * torch.sigmoid(params["opacities"].detach())

    def _target(self, n: int, step: int) -> int:
        """The count after this refinement: an equal share of the way to ``budget`` per remaining one."""
        last = (self.refine_stop_iter - 1) // self.refine_every
        remaining = max(last - step // self.refine_every + 1, 1)
        return n + int(round((self.budget - n) / remaining))

    def _to_count(
        self,
        params: Params,
        optimizers: Optimizers,
        state: dict[str, Any],
        target: int,
        score: torch.Tensor,
        generator: torch.Generator,
    ) -> tuple[int, int, int]:
        n = len(params["means"])
        if target < n:
            opacity = torch.sigmoid(params["opacities"].detach())
            keep = torch.zeros(n, dtype=torch.bool, device=opacity.device)
            keep[torch.argsort(opacity, descending=True, stable=True)[:target]] = True
            _select(params, optimizers, keep)
            return 0, 0, n - target
        grow = target - n
        if grow == 0:
            return 0, 0, 0
        chosen = torch.zeros(n, dtype=torch.bool, device=score.device)
        chosen[torch.argsort(score, descending=True, stable=True)[:grow]] = True
        largest = torch.exp(params["scales"].detach()).amax(dim=-1)
        small = largest <= self.grow_scale3d * state["scene_scale"]
        clone, split = chosen & small, chosen & ~small
        n_clone, n_split = int(clone.sum()), int(split.sum())
        if n_clone:
            _append_copies(params, optimizers, clone)
        if n_split:
            split = torch.cat([split, torch.zeros(n_clone, dtype=torch.bool, device=split.device)])
            _split(params, optimizers, split, generator)
        return n_clone, n_split, 0


def relocation_opacity_scale(opacity: torch.Tensor, copies: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MCMC's Eq. 9: per source, the opacity ``[M]`` and scale factor ``[M]`` of each of its ``copies [M]``.

    ``opacity [M]`` in (0, 1); ``copies [M]`` ≥ 1 (integers, the source included). ``N`` copies with
    the new opacity and the scales times the factor have the source's peak composited opacity
    ``1 − (1 − o')^N = o`` and its integrated profile.
    """
    n = copies.clamp(1, MAX_COPIES).to(opacity.dtype)
    new_opacity = 1.0 - (1.0 - opacity) ** (1.0 / n)
    denominator = torch.zeros_like(opacity)
    for i in range(1, int(n.max()) + 1):
        active = n >= i
        for k in range(i):
            term = math.comb(i - 1, k) * (-1) ** k / math.sqrt(k + 1) * new_opacity ** (k + 1)
            denominator = denominator + torch.where(active, term, torch.zeros_like(term))
    return new_opacity, opacity / denominator


def relocate(
    params: Params,
    optimizers: Optimizers,
    dead: torch.Tensor,
    score: torch.Tensor,
    generator: torch.Generator,
    scene_scale: float,
) -> int:
    """Move the ``dead [N]`` (bool) Gaussians onto live ones drawn ∝ ``score [N]``; returns how many moved.

    The moved copy takes every parameter of its source (the shared opacity and scales of
    :func:`relocation_opacity_scale`), with its centre drawn from the source's Gaussian; Adam
    moments of both are zeroed. With no score (nothing visible yet) the draw is ∝ opacity.
    """
    from arthrosplat.splat._projection import quats_to_rotmats

    n_dead = int(dead.sum())
    alive = ~dead
    if n_dead == 0 or not bool(alive.any()):
        return 0
    opacity = torch.sigmoid(params["opacities"].detach())
    weights = torch.where(alive, score.clamp_min(0), torch.zeros_like(score))
    if not bool(weights.sum() > 0):
        weights = torch.where(alive, opacity, torch.zeros_like(opacity))
    sources = torch.multinomial(weights.cpu().double(), n_dead, replacement=True, generator=generator)
    sources = sources.to(dead.device)
    dead_idx = dead.nonzero()[:, 0]
    copies = torch.bincount(sources, minlength=len(dead)) + 1
    touched = copies > 1
    new_opacity, factor = relocation_opacity_scale(opacity[touched].double(), copies[touched])
    opacity_logit = torch.logit(new_opacity.clamp(1e-6, 1 - 1e-6)).to(params["opacities"].dtype)
    log_factor = torch.log(factor).to(params["scales"].dtype)
    scales = torch.exp(params["scales"].detach()[sources] + _log_factor_of(touched, log_factor, sources))
    rotations = quats_to_rotmats(params["quats"].detach()[sources])
    noise = torch.randn(scales.shape, generator=generator, dtype=scales.dtype).to(scales.device)
    offsets = torch.einsum("nij,nj->ni", rotations, noise * scales)
    reset = dead | touched

    def new_param(name: str, p: torch.Tensor) -> torch.Tensor:
        out = p.clone()
        if name == "opacities":
            out[touched] = opacity_logit.reshape(out[touched].shape)
        elif name == "scales":
            out[touched] = out[touched] + log_factor[:, None]
        out[dead_idx] = out[sources]
        if name == "means":
            out[dead_idx] = out[dead_idx] + offsets
        return out

    _replace(params, optimizers, new_param, lambda name, key, s: torch.where(_rows(reset, s), 0.0, s))
    return n_dead


def _log_factor_of(touched: torch.Tensor, log_factor: torch.Tensor, sources: torch.Tensor) -> torch.Tensor:
    """The log scale factor ``[M, 1]`` of each drawn source (``sources [M]`` index the touched rows)."""
    per_row = torch.zeros(len(touched), dtype=log_factor.dtype, device=log_factor.device)
    per_row[touched] = log_factor
    return per_row[sources][:, None]


def _rows(rows: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return rows.reshape(-1, *([1] * (like.dim() - 1)))


def image_detail(images: list[torch.Tensor], mask: torch.Tensor) -> float:
    """Mean squared luminance gradient inside the FOV, averaged over ``images`` (``[H, W, 3]``, 0..1).

    Forward differences at the working resolution, both directions, pixels whose difference
    pair lies inside ``mask [H, W]`` only; no unit (0..1 intensities per pixel, squared).
    """
    weights = torch.tensor([0.299, 0.587, 0.114], dtype=images[0].dtype, device=images[0].device)
    inside = mask > 0.5
    dx_in = inside[:, 1:] & inside[:, :-1]
    dy_in = inside[1:] & inside[:-1]
    energies = []
    for image in images:
        gray = image @ weights
        dx = (gray[:, 1:] - gray[:, :-1])[dx_in]
        dy = (gray[1:] - gray[:-1])[dy_in]
        energies.append(float(torch.cat([dx, dy]).pow(2).mean()))
    return float(sum(energies) / max(len(energies), 1))
