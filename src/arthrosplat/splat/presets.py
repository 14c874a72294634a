"""Quality presets of the splat stage: ``--quality fast|default|high|gpu`` (``splat``, ``reconstruct``).

A preset is a :class:`~arthrosplat.splat.config.TrainConfig` built from the defaults with a few
fields changed; the individual options (``--iterations``, ``--init``, ``--max-gaussians`` …)
still override it (``splat/cli.py: train_config_from_args`` starts from the preset). Measured
time and held-out PSNR of each are in ``docs/training.md`` ("Quality presets"); ``gpu`` needs a
CUDA device with gsplat and was not measured (no GPU was lent when it was written).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from arthrosplat.errors import ArthrosplatError

QUALITY_PRESETS = ("fast", "default", "high", "gpu")


def preset_changes(name: str) -> dict[str, Any]:
    """The ``TrainConfig`` fields a preset sets (nested dataclasses as field → changes), ``{}`` for ``default``.

    - ``fast``: half the steps (the same schedule fractions: coarse-to-fine, densification),
      starting from the dense initialisation at one Gaussian per 3×3 pixels (≤ 30 000): with
      few steps densification has no time to grow a thin start (measured, ``docs/training.md``).
    - ``default``: ``TrainConfig()`` as it is.
    - ``high``: three times the steps, the dense initialisation (one Gaussian per 2×2 pixels up to
      120 000, ``splat/dense_init.py``), growth to 150 000.
    - ``gpu``: gsplat on CUDA, 30 000 steps (3DGS's schedule), SH degree 3, the dense
      initialisation at one Gaussian per pixel up to 500 000, growth to 1 000 000.
    """
    if name == "default":
        return {}
    if name == "fast":
        return {"iterations": 500, "init": "dense", "dense_init": {"stride": 3, "max_points": 30_000}}
    if name == "high":
        return {
            "init": "dense",
            "iterations": 3000,
            "dense_init": {"stride": 2, "max_points": 120_000},
            "densify": {"max_gaussians": 150_000},
        }
    if name == "gpu":
        return {
            "init": "dense",
            "iterations": 30_000,
            "device": "cuda",
            "backend": "gsplat",
            "sh_degree": 3,
            "sh_every": 1000,
            "dense_init": {"stride": 1, "max_points": 500_000},
            "densify": {"max_gaussians": 1_000_000},
        }
    raise ArthrosplatError(f"--quality must be one of {', '.join(QUALITY_PRESETS)}, got {name!r}")


def preset_config(name: str) -> Any:
    """The :class:`~arthrosplat.splat.config.TrainConfig` of quality preset ``name`` (its values checked,
    not yet the machine's memory and device: ``TrainConfig.validate``)."""
    from arthrosplat.splat.config import TrainConfig

    conf = TrainConfig()
    changes: dict[str, Any] = {}
    for field_name, value in preset_changes(name).items():
        changes[field_name] = replace(getattr(conf, field_name), **value) if isinstance(value, dict) else value
    return replace(conf, **changes)
