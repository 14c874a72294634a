"""Splat: the differentiable Gaussian rasterizer and the trainer of the 3D Gaussian model.

Reads the ingest, SLAM and depth artefacts; writes ``RUN/splat.ply`` (standard 3DGS PLY),
``RUN/points.ply`` and ``RUN/splat/`` (checkpoints, held-out renders). See
``docs/architecture.md``.
"""

from arthrosplat._lazy import lazy_exports

_EXPORTS = {"rasterization": "rasterizer"}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
