"""The arguments of one rasterization call, declared once: the tensors and the settings.

``arthrosplat.splat.rasterizer.rasterization`` takes gsplat's flat argument list and packs it into a
:class:`RasterInputs` (the tensors) and a :class:`RasterSettings` (everything else), which the input
checks, the plane-depth pass and both backends (``rasterizer``'s CPU one, ``_gsplat_backend``) take
as they are. The render mode's channels are parsed here (:meth:`RasterSettings.channels`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

RENDER_MODES = ("RGB", "D", "ED", "PD", "RGB+D", "RGB+ED", "RGB+PD", "RGB+N", "RGB+D+N", "RGB+ED+N", "RGB+PD+N")


class RasterInputs(NamedTuple):
    """The tensors of a call (shapes and meanings: ``rasterization``'s docstring)."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    viewmats: torch.Tensor
    Ks: torch.Tensor
    backgrounds: torch.Tensor | None


class Channels(NamedTuple):
    """What a render mode renders: colours, which depth (``"D"``, ``"ED"``, ``"PD"`` or ``None``), normals."""

    rgb: bool
    depth: str | None
    normals: bool


@dataclass(frozen=True)
class RasterSettings:
    """Everything of a call but the tensors: image size, culling, SH degree, channels, tiles, backend."""

    width: int
    height: int
    near_plane: float = 0.01
    far_plane: float = 1e10
    eps2d: float = 0.3
    sh_degree: int | None = None
    render_mode: str = "RGB"
    tile_size: int = 16
    backend: str = "auto"

    def channels(self) -> Channels:
        """The channels of ``render_mode``; ``ValueError`` for a mode not in ``RENDER_MODES``."""
        if self.render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode {self.render_mode!r} is not supported; choose one of {', '.join(RENDER_MODES)}"
            )
        parts = self.render_mode.split("+")
        depth_kind = next((kind for kind in ("ED", "PD", "D") if kind in parts), None)
        return Channels("RGB" in parts, depth_kind, "N" in parts)
