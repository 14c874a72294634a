"""Matplotlib (headless Agg) figures written atomically as PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from arthrosplat.extras import optional_imports


def new_figure(ncols: int = 1, width: float = 6.4, height: float = 4.0) -> tuple[Any, Any]:
    """A figure with ``ncols`` axes on the Agg canvas (no display needed); returns ``(fig, axes)``."""
    with optional_imports("plotting"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols)
    return fig, axes


def save_figure(fig: Any, path: str | Path) -> None:
    """Save ``fig`` as PNG at ``path`` atomically."""
    from arthrosplat.io import atomic_path

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
