"""The final pruning: Gaussians that no training view supports, by multi-view depth consistency.

Run once when training ends (``TrainConfig.prune_unsupported``), after the densification's own
floater test (``splat/visibility.py``), which needs two keyframes that see through a Gaussian and
so keeps whatever only one keyframe contradicts, and everything hidden behind the surface.

Per training keyframe the trained model's depth is rendered (plane depth ``PD`` for flat
Gaussians, else the expected depth ``ED``: camera z, scene units) and every Gaussian centre is
projected (OpenCV axes, pixel centres at +0.5). Where it falls inside the field of view on a pixel
the model covers (alpha ≥ ``min_alpha``), the keyframe **observes** it, and **supports** it unless

- it is **hidden** there: well behind the model's surface, ``z > (1 + hidden_tol) · D`` (a
  Gaussian in front of or on the surface passes, so a thin structure, whose rendered depth blends
  with the background behind it, is not hidden by that blend; and so does one a little behind it,
  whose footprint may still show beside the centre pixel: with ``hidden_tol`` = ``rel_tol`` = 0.1
  the test removed 10 % of a model's Gaussians for −1.2 dB held-out, with 0.3 1 %), or
- it is **seen through** there: the keyframe's pseudo depth (independent of the model, so a
  floater cannot vouch for itself) is valid and ``z < (1 − rel_tol) · min₃ₓ₃ d`` (the minimum of
  the 3×3 pixels around keeps a thin foreground structure, whose neighbours see the background,
  from counting as seen through).

A Gaussian that keyframes observe but none supports is pruned: it is hidden well behind the
model's surface in every view that looks its way (it shows in no training image), or floats in
front of it where every such view's pseudo depth looks past it (a floater, even one that only one
keyframe sees). One that no keyframe observes (outside every training view, or on pixels the
model barely covers) is kept: the held-out frames see such Gaussians (on the far trial's 60-frame
run, pruning its 93 cost 0.26 dB held-out PSNR, the 158 hidden ones 0.04 dB). Far tissue, whose pseudo depth errs
too near (``docs/depth.md``), stays: a pseudo depth nearer than the centre never sees through it.
A thin structure stays as long as one keyframe's pseudo depth has it within a pixel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from arthrosplat.splat.visibility import nearest_valid_3x3, project_centres


@dataclass(frozen=True)
class SupportView:
    """One training keyframe for the test.

    ``viewmat [4, 4]`` world→camera; ``K [3, 3]`` (pixels); ``rendered [H, W]`` the model's depth
    (camera z, scene units); ``alpha [H, W]`` the model's accumulated opacity; ``pseudo [H, W]``
    the keyframe's pseudo depth (scene units, 0 = invalid); ``mask [H, W]`` (1 inside the FOV).
    """

    viewmat: torch.Tensor
    K: torch.Tensor
    rendered: torch.Tensor
    alpha: torch.Tensor
    pseudo: torch.Tensor
    mask: torch.Tensor


@dataclass(frozen=True)
class Support:
    """Per Gaussian ``[N]`` int32: keyframes that ``observed`` it, that ``supported`` it, those that
    had it ``hidden`` behind the model's surface and those whose pseudo depth saw ``through`` it."""

    observed: torch.Tensor
    supported: torch.Tensor
    hidden: torch.Tensor
    through: torch.Tensor

    @property
    def unsupported(self) -> torch.Tensor:
        """``[N]`` bool: no keyframe supports the Gaussian."""
        return self.supported == 0

    @property
    def prunable(self) -> torch.Tensor:
        """``[N]`` bool: keyframes observe the Gaussian and none supports it (the prune rule)."""
        return (self.supported == 0) & (self.observed > 0)


def support(
    means: torch.Tensor,
    views: list[SupportView],
    rel_tol: float = 0.1,
    min_alpha: float = 0.5,
    hidden_tol: float = 0.3,
) -> Support:
    """Which keyframes observe and support each Gaussian centre ``means [N, 3]`` (world, scene units).

    Rule: module docstring. ``rel_tol``: relative depth margin of "seen through"; ``hidden_tol``:
    of "hidden"; ``min_alpha``: a pixel the model covers less than this observes nothing.
    """
    n = len(means)
    observed = torch.zeros(n, dtype=torch.int32, device=means.device)
    supported = torch.zeros_like(observed)
    hidden = torch.zeros_like(observed)
    through = torch.zeros_like(observed)
    for view in views:
        z, u, v, inside = project_centres(means, view.viewmat, view.K, view.rendered.shape)
        rendered = view.rendered[v, u]
        looks = inside & (view.mask[v, u] > 0.5) & (view.alpha[v, u] >= min_alpha) & (rendered > 0)
        pseudo = torch.where(view.mask > 0.5, view.pseudo, torch.zeros_like(view.pseudo))
        nearest = nearest_valid_3x3(pseudo)[v, u]
        seen_through = looks & (pseudo[v, u] > 0) & torch.isfinite(nearest) & (z < (1 - rel_tol) * nearest)
        behind = looks & (z > (1 + hidden_tol) * rendered)
        observed += looks.int()
        hidden += behind.int()
        through += seen_through.int()
        supported += (looks & ~behind & ~seen_through).int()
    return Support(observed, supported, hidden, through)


#: ``render_depth(view) -> (depth [H, W], alpha [H, W])``: the trained model's depth of a training view.
RenderDepth = Callable[[Any], tuple[torch.Tensor, torch.Tensor]]


def _select(params: torch.nn.ParameterDict, keep: torch.Tensor) -> None:
    for name in list(params.keys()):
        old = params[name]
        params[name] = torch.nn.Parameter(old.detach()[keep].contiguous(), requires_grad=old.requires_grad)


def prune_unsupported(
    params: torch.nn.ParameterDict,
    views: Sequence[Any],
    render_depth: RenderDepth,
    rel_tol: float = 0.1,
    min_alpha: float = 0.5,
) -> dict[str, int]:
    """Remove from ``params`` (in place, ``means [N, 3]`` and every other per-Gaussian entry) the
    Gaussians that no view of ``views`` (``splat.scene.View``s with pseudo depth) supports.

    Two passes: the first removes the prunable Gaussians that are not merely hidden (the
    floaters), the second renders the model again and removes every prunable one, so
    tissue that only a floater hid is judged without it. ``render_depth`` renders the model as it
    is. Returns the counts ``before``, ``pruned`` and, of the pruned ones, ``seen_through`` (by at
    least one keyframe's pseudo depth) and ``hidden`` (behind the model's surface in every keyframe
    that observes them); and ``unobserved``, the Gaussians no keyframe observes (kept). A test that
    would remove every Gaussian (no usable data) removes none.
    """
    report = {"before": len(params["means"]), "pruned": 0, "unobserved": 0, "seen_through": 0, "hidden": 0}
    with torch.no_grad():
        for only_visible in (True, False):
            support_views = []
            for view in views:
                rendered, alpha = render_depth(view)
                support_views.append(SupportView(view.viewmat, view.K, rendered, alpha, view.depth, view.mask))
            found = support(params["means"].detach(), support_views, rel_tol, min_alpha)
            hidden = (found.observed > 0) & (found.hidden == found.observed)
            drop = found.prunable & ~hidden if only_visible else found.prunable
            report["unobserved"] = int((found.observed == 0).sum())
            if not drop.any() or drop.all():
                continue
            report["pruned"] += int(drop.sum())
            report["seen_through"] += int((drop & (found.through > 0)).sum())
            report["hidden"] += int((drop & hidden).sum())
            _select(params, ~drop)
    return report


def prune_trained(
    params: torch.nn.ParameterDict,
    views: Sequence[Any],
    render_view: Callable[..., Any],
    flat_log: float | None,
    backend: str,
) -> dict[str, int]:
    """:func:`prune_unsupported` on a trained model, its depth rendered by ``splat.render.render_view``
    (passed in: this module does not import the trainer): plane depth ``PD`` for flat Gaussians
    (``flat_log`` set), else the expected depth ``ED`` (the channel after the three colours)."""
    mode = "RGB+PD" if flat_log is not None else "RGB+ED"  # the trainer's render gives colours too

    def render_depth(view: Any) -> tuple[torch.Tensor, torch.Tensor]:
        channels, alpha, _ = render_view(
            params, view, sh_degree=0, flat_log=flat_log, render_mode=mode, backend=backend
        )
        return channels[..., 3], alpha

    return prune_unsupported(params, views, render_depth)
