"""A frame with one bright disc and its true mask, for the edge refinement and the label check
(test_annotate.py, test_label_check.py)."""

from __future__ import annotations

import numpy as np


def disc_image(shift: float = 0.0):
    """A bright disc (radius 12 px) on a dark textured background, 64×64, and its true mask."""
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    inside = (u - 32 - shift) ** 2 + (v - 32) ** 2 <= 12**2
    image = np.where(inside[..., None], [200, 120, 110], [60, 70, 90]).astype(np.float64)
    image += rng.normal(0, 6, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8), inside
