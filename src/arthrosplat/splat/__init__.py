"""Splat: the differentiable Gaussian rasterizer and the trainer of the 3D Gaussian model.

Reads the ingest, SLAM and depth artefacts; writes ``RUN/splat.ply`` (standard 3DGS PLY),
``RUN/points.ply`` and ``RUN/splat/`` (checkpoints, held-out renders). See
``docs/architecture.md``.
"""

from typing import Any

__all__ = ["rasterization"]


def __getattr__(name: str) -> Any:
    # Lazy: importing torch here would slow every `arthrosplat` call, `--help` included.
    if name == "rasterization":
        from arthrosplat.splat.rasterization import rasterization

        # Importing the submodule bound its name to the module; bind the function instead.
        globals()["rasterization"] = rasterization
        return rasterization
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
