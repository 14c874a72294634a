"""Floaters by multi-view visibility: Gaussians that other keyframes see through.

A Gaussian on the tissue lies on the surface each keyframe's pseudo depth sees at its pixel;
a floater lies in front of it. Per training keyframe, the centre is projected (OpenCV axes,
pixel centres at +0.5) and, where it falls inside the FOV on valid pseudo depth, classified:

- **seen through**: its depth ``z`` is less than ``(1 − rel_tol)`` times the *smallest* pseudo
  depth of the 3×3 pixels around it (the min keeps a Gaussian on a foreground edge, whose
  neighbours see the background, from counting as seen through);
- **on the surface**: ``|z − d| ≤ rel_tol · d`` at its own pixel;
- otherwise behind the surface (occluded there: no evidence either way).

A Gaussian is a floater when at least ``min_views`` keyframes see through it and they
outnumber those that see it on the surface: it is opaque, if at all, from fewer views than
look past it. The pseudo depth is independent of the model, so a floater cannot vouch for itself
(the model's own rendered depth would stop at the floater). Its known bias (a few % too near
at depth, ``docs/training.md``) makes real far Gaussians look occluded, not seen through, so
the bias errs towards keeping them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class DepthView:
    """One training keyframe as the test needs it.

    ``viewmat [4, 4]`` world→camera, ``K [3, 3]`` (pixels), ``depth [H, W]`` pseudo z-depth in
    scene units (0 = invalid), ``mask [H, W]`` (1 inside the FOV).
    """

    viewmat: torch.Tensor
    K: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor


def floaters(means: torch.Tensor, views: list[DepthView], rel_tol: float = 0.1, min_views: int = 2) -> torch.Tensor:
    """Which Gaussians ``means [N, 3]`` (world, scene units) float; returns ``[N]`` bool. Rule: module docstring."""
    n = len(means)
    through = torch.zeros(n, dtype=torch.int32, device=means.device)
    surface = torch.zeros(n, dtype=torch.int32, device=means.device)
    for view in views:
        z, u, v, inside = project_centres(means, view.viewmat, view.K, view.depth.shape)
        depth = torch.where(view.mask > 0.5, view.depth, torch.zeros_like(view.depth))
        nearest = nearest_valid_3x3(depth)
        d = depth[v, u]
        valid = inside & (d > 0)
        through += (valid & torch.isfinite(nearest[v, u]) & (z < (1 - rel_tol) * nearest[v, u])).int()
        surface += (valid & ((z - d).abs() <= rel_tol * d)).int()
    return (through >= min_views) & (through > surface)


def project_centres(
    means: torch.Tensor, viewmat: torch.Tensor, K: torch.Tensor, shape: tuple[int, ...]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project centres ``means [N, 3]`` (world) through ``viewmat [4, 4]`` (world→camera) and
    ``K [3, 3]`` into an image of ``shape`` ``(H, W)`` (OpenCV axes, pixel centres at +0.5).

    Returns ``z [N]`` (camera depth), the pixel ``u [N]``, ``v [N]`` (int64, clamped into the
    image) and ``inside [N]`` bool (in front of the camera and on the image before clamping).
    """
    cam = means @ viewmat[:3, :3].T + viewmat[:3, 3]
    z = cam[:, 2]
    height, width = shape[0], shape[1]
    front = z > 1e-9
    zs = torch.where(front, z, torch.ones_like(z))
    u = torch.floor(K[0, 0] * cam[:, 0] / zs + K[0, 2]).long()
    v = torch.floor(K[1, 1] * cam[:, 1] / zs + K[1, 2]).long()
    inside = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return z, u.clamp(0, width - 1), v.clamp(0, height - 1), inside


def nearest_valid_3x3(depth: torch.Tensor) -> torch.Tensor:
    """``[H, W]``: the smallest valid (> 0) depth of the 3×3 pixels around each pixel of
    ``depth [H, W]`` (inf where none is valid)."""
    negated = torch.where(depth > 0, -depth, torch.full_like(depth, -torch.inf))
    return -F.max_pool2d(negated[None, None], 3, stride=1, padding=1)[0, 0]
