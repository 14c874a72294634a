"""The optional parts of ``arthrosplat evaluate``, in report order (no heavy imports: the CLI reads it)."""

from __future__ import annotations

PARTS = ("geometry", "images", "trajectory", "measurement", "annotation", "baseline")
