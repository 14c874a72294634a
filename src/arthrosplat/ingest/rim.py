"""The rim of a field stop to sub-pixel accuracy, along rays from its centre.

A rough circle or ellipse (``ingest/mask.py``) is refined by sampling the blurred brightness on
rays across it (:func:`ring_samples`) and finding, on each ray, where the profile falls through
the midpoint between the level just inside the rim and just outside it (:func:`rim_crossings`).
Vignetting tilts the inside level, so each level is a line read off beside the edge and carried
to the crossing.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np


class RimShape(Protocol):
    """A closed rim around a centre: ``ingest.mask.FieldStop`` (a circle) or ``FieldEllipse``."""

    @property
    def cx(self) -> float:
        """Centre, x (continuous pixel coordinates: pixel centres at +0.5)."""
        ...

    @property
    def cy(self) -> float:
        """Centre, y."""
        ...

    @property
    def radius(self) -> float:
        """The (mean) radius in pixels: sets how many rays sample the rim."""
        ...

    def radius_along(self, theta: np.ndarray) -> np.ndarray:
        """The rim's distance from the centre along the ray at each angle ``theta`` (radians)."""
        ...


def ring_samples(
    image: np.ndarray, rim: RimShape, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear samples of ``image`` on rays from the centre, at ``offsets`` (px) from the rim.

    Returns ray angles ``[K]``, the rim's distance along each ``[K]``, samples ``[K, len(offsets)]``
    and whether each ray stays in the image ``[K]``.
    """
    from scipy import ndimage

    height, width = image.shape
    count = int(np.clip(2 * math.pi * rim.radius / 1.5, 90, 2880))
    theta = np.arange(count) * (2 * math.pi / count)
    base = rim.radius_along(theta)
    radii = base[:, None] + offsets[None, :]
    xs = rim.cx + np.cos(theta)[:, None] * radii
    ys = rim.cy + np.sin(theta)[:, None] * radii
    inside_image = ((xs >= 0.5) & (xs <= width - 0.5) & (ys >= 0.5) & (ys <= height - 0.5)).all(axis=1)
    # map_coordinates addresses pixel centres by integer index: undo the +0.5 convention.
    profiles = ndimage.map_coordinates(image, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    return theta, base, profiles, inside_image


def rim_crossings(
    image: np.ndarray,
    circle: RimShape,
    sigma: float,
    spread: float = 0.0,
) -> np.ndarray:
    """Sub-pixel rim points ``[M, 2]`` (continuous coordinates) along rays from the centre of ``circle``
    (a circle or an ellipse).

    ``image`` is blurred by ``sigma`` px. Each ray is sampled across the rim, within a few pixels
    of ``circle`` (the rough fit is that close). The rim is where the profile falls through
    the midpoint between the level just inside and just outside it; those levels are read next to
    a first estimate of the crossing, because vignetting makes the inside brighter further in.
    Rays that leave the image or have low contrast (dark tissue at the rim) give no point.
    ``spread`` (px) moves those levels' bands further out on both sides, beyond a soft rim.
    """
    near = 1.0 + 2.0 * sigma + spread  # beyond the blur of the edge (and the soft rim)
    far = near + 3.0
    window = far + 3.0  # room for the levels' bands around a crossing up to 3 px from the rough rim
    step = 0.25
    offsets = np.arange(-window, window + step / 2, step)
    theta, base, profiles, inside_image = ring_samples(image, circle, offsets)
    if not inside_image.any():
        return np.empty((0, 2))
    inner = np.median(profiles[:, offsets <= -window + 1.5], axis=1)
    outer = np.median(profiles[:, offsets >= window - 1.5], axis=1)
    for _ in range(2):
        crossing = _last_crossing(profiles, offsets, 0.5 * (inner + outer))
        centred = offsets[None, :] - np.nan_to_num(crossing)[:, None]
        new_inner = _extrapolate_level(profiles, centred, -far, -near)
        new_outer = _extrapolate_level(profiles, centred, near, far)
        inner = np.where(np.isfinite(new_inner), new_inner, inner)
        outer = np.where(np.isfinite(new_outer), new_outer, outer)
    contrast = inner - outer
    usable = inside_image & np.isfinite(crossing)
    if not usable.any():
        return np.empty((0, 2))
    usable &= contrast > 0.5 * np.median(contrast[usable])
    r = base[usable] + crossing[usable]
    return np.stack([circle.cx + np.cos(theta[usable]) * r, circle.cy + np.sin(theta[usable]) * r], axis=1)


def _last_crossing(profiles: np.ndarray, offsets: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Per row, the offset where the profile last falls below ``half`` (linear interpolation); nan if none.

    The last one: texture inside the disc cannot fool it, the black outside is flat.
    """
    above = profiles >= half[:, None]
    n = profiles.shape[1]
    last_above = n - 1 - np.argmax(above[:, ::-1], axis=1)
    valid = above.any(axis=1) & (last_above < n - 1)
    j = np.minimum(last_above, n - 2)
    rows = np.arange(len(profiles))
    a, b = profiles[rows, j], profiles[rows, j + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip((a - half) / (a - b), 0.0, 1.0)
    return np.where(valid, offsets[j] + t * (offsets[1] - offsets[0]), np.nan)


def _extrapolate_level(profiles: np.ndarray, centred: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Per row, the straight line through the samples with ``lo <= centred <= hi``, evaluated at 0.

    Vignetting tilts the level inside the rim; a line read off beside the edge and carried to the
    crossing removes that bias (a flat band is the degenerate case). Rows without samples: nan.
    """
    band = (centred >= lo) & (centred <= hi)
    n = band.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_x = (centred * band).sum(axis=1) / n
        mean_y = (profiles * band).sum(axis=1) / n
        dx = (centred - mean_x[:, None]) * band
        slope = (dx * (profiles - mean_y[:, None])).sum(axis=1) / (dx * dx).sum(axis=1)
    return mean_y - np.nan_to_num(slope) * mean_x
