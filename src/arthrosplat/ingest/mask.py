"""Detection of the arthroscope's field stop: the bright disc of the image, black outside.

The disc is fixed in the image while the scene moves and the exposure changes, so it is found
on a per-pixel statistic over many frames rather than on one frame:

1. brightness = the largest of R, G, B (tissue is red: luminance would darken it);
2. dark frames are set aside (mean brightness under a quarter of one of the brightest frames'):
   they carry no rim, and leaving them out lets a handful of lit frames decide even in a mostly
   dark sequence;
3. per-pixel high percentile (90th) over the lit frames: noise averages out, and a few blown-out
   frames cannot lift the black outside the stop (a per-pixel maximum would); should they still
   hide it, the median is tried next, then all frames;
4. a low threshold between the black level and the lit level (vignetting darkens the rim),
   largest connected component, holes filled: the rough disc;
5. a robust circle fit (RANSAC, then a soft-L1 least-squares fit) to the component's outline,
   leaving out the stretches where the image border cuts the disc; orientation notches and dark
   tissue touching the rim are outliers;
6. refinement to sub-pixel accuracy: along rays from the centre, the crossing of the midpoint
   between the levels just inside (extrapolated to the rim, for the vignetting) and just outside,
   then the same robust fit again;
7. checks: a black band must surround the circle where it is inside the image, and the circle
   must not cover the whole image; otherwise there is no field stop (the mask is the whole image).

Everything is at the native resolution; ingest then warps the mask exactly as it warps frames.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

PERCENTILE = 90.0
# Levels are taken on the statistic image: "black" is its 0.5th percentile (the field stop's
# surround when at least that much of the image is outside the disc), "lit" its 95th percentile
# (so a disc covering only a twentieth of the image is still found).
_MIN_OUTSIDE_FRACTION = 0.005
# Black must be darker than this fraction of lit, with at least this many grey levels between
# (loose: sensor noise lifts black, and the surround and coverage checks below are strict).
_BLACK_RATIO = 0.25
_MIN_CONTRAST = 10.0
# The rough disc is everything brighter than black + this fraction of (lit - black): low, because
# vignetting darkens the rim; the rim is then located locally.
_LEVEL_FRACTION = 0.15
# A fitted circle is accepted when this fraction of the band just outside it (in the image) is dark.
_MIN_DARK_SURROUND = 0.9
# Up to this many values from the top, the percentile is taken by a running top list.
_MAX_RUNNING_TOP = 32
_RANSAC_ITERATIONS = 300
_SEED = 0


@dataclass(frozen=True)
class FieldStop:
    """The field-stop circle in continuous pixel coordinates (pixel centres at +0.5), pixels."""

    cx: float
    cy: float
    radius: float

    def mask(self, width: int, height: int) -> np.ndarray:
        """``[height, width]`` bool: pixels whose centre lies strictly inside the circle."""
        u = np.arange(width) + 0.5 - self.cx
        v = np.arange(height) + 0.5 - self.cy
        return (u[None, :] ** 2 + v[:, None] ** 2) < self.radius**2

    def to_dict(self) -> dict[str, float]:
        return {"cx": self.cx, "cy": self.cy, "radius": self.radius}


def channel_max(images: np.ndarray) -> np.ndarray:
    """Brightness ``[..., H, W]``: the largest of R, G, B of ``[..., H, W, 3]``; other shapes unchanged."""
    images = np.asarray(images)
    if images.ndim < 3 or images.shape[-1] != 3:
        return images
    # Element-wise maxima: ``max(axis=-1)`` over a length-3 axis is ~20x slower in NumPy.
    return np.maximum(np.maximum(images[..., 0], images[..., 1]), images[..., 2])


def brightness_statistic(frames: np.ndarray, percentile: float = PERCENTILE) -> np.ndarray:
    """Per-pixel ``percentile`` over frames of the channel maximum.

    Args:
        frames: ``[N, H, W, 3]`` (or ``[N, H, W]``) uint8, native resolution.

    Returns:
        ``[H, W]`` float32 in 0..255.
    """
    frames = channel_max(frames)
    if frames.ndim != 3 or frames.shape[0] == 0:
        raise ValueError(f"frames must be [N, H, W, 3] or [N, H, W] with N > 0, got shape {frames.shape}")
    rank = int(math.ceil(percentile / 100.0 * (frames.shape[0] - 1)))
    from_top = frames.shape[0] - rank
    if from_top > _MAX_RUNNING_TOP:
        return np.partition(frames, rank, axis=0)[rank].astype(np.float32)
    # The from_top-th largest value by a running, sorted top list: element-wise maxima on whole
    # images, ~20x faster than np.partition along the frame axis (strided) at 1280x1024.
    top = np.zeros((from_top, *frames.shape[1:]), dtype=frames.dtype)
    for frame in frames:
        carry = frame.copy()
        for slot in top:
            larger = np.maximum(slot, carry)
            np.minimum(slot, carry, out=carry)
            slot[...] = larger
    return top[-1].astype(np.float32)


def detect_field_stop(frames: np.ndarray) -> FieldStop | None:
    """Find the field-stop circle of a sequence; ``None`` when the frames show no field stop.

    Args:
        frames: ``[N, H, W, 3]`` uint8 RGB (or ``[N, H, W]``), native resolution; a few dozen
            frames spread over the sequence are plenty.

    Returns:
        The circle (it may extend beyond the image where the border cuts the disc), or ``None``
        when there is no black surround or no usable rim.
    """
    brightness = channel_max(frames)
    lit = brightness[_lit_frames(brightness)]
    # The high percentile of the lit frames first; should blown-out frames among few lit ones hide
    # the black surround, their median; should the lit/dark split have failed, every frame.
    for subset, percentile in ((lit, PERCENTILE), (lit, 50.0), (brightness, PERCENTILE)):
        circle = _fit_field_stop(brightness_statistic(subset, percentile))
        if circle is not None:
            return circle
    return None


def _lit_frames(brightness: np.ndarray) -> np.ndarray:
    """Which frames of ``[N, H, W]`` are lit: mean brightness at least a quarter of a reference.

    The reference is the ``1 + N // 20``-th brightest frame's mean, so that a few blown-out
    frames do not set it, while a sequence that is dark but for a few frames keeps those.
    """
    means = brightness.reshape(len(brightness), -1).mean(axis=1)
    reference = np.sort(means)[::-1][min(len(means) - 1, len(means) // 20)]
    keep = means >= 0.25 * reference
    return keep if keep.any() else np.ones(len(brightness), dtype=bool)


def _fit_field_stop(stat: np.ndarray) -> FieldStop | None:
    """The field-stop circle on a statistic image ``[H, W]`` float32, or ``None``."""
    import cv2
    from scipy import ndimage

    height, width = stat.shape
    sigma = max(1.0, min(height, width) / 400.0)
    smooth = cv2.GaussianBlur(stat, (0, 0), sigma)
    black, lit = (float(v) for v in np.percentile(smooth, [100 * _MIN_OUTSIDE_FRACTION, 95.0]))
    if lit - black < _MIN_CONTRAST or black > _BLACK_RATIO * lit:
        log.debug("no field stop on this statistic: darkest %.1f, lit %.1f (no black surround)", black, lit)
        return None
    level = black + _LEVEL_FRACTION * (lit - black)
    bright = smooth > level
    _, labels, stats, _ = cv2.connectedComponentsWithStats(bright.astype(np.uint8), connectivity=8)
    largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    disc = ndimage.binary_fill_holes(labels == largest)
    points = _outline_points(disc)
    if len(points) < 12:
        log.debug("no field stop on this statistic: no rim visible (%d outline points)", len(points))
        return None
    circle = _robust_circle(points, inlier_px=max(1.5, 2 * sigma))
    if circle is None:
        return None
    for _ in range(2):
        rim = _rim_crossings(smooth, circle, sigma=sigma)
        if len(rim) < 12:
            break
        refined = _robust_circle(rim, inlier_px=1.0)
        if refined is None:
            break
        circle = refined
    if _covers_image(circle, width, height):
        return None
    dark_surround = _dark_surround_fraction(smooth, circle, level, sigma)
    if dark_surround < _MIN_DARK_SURROUND:
        log.debug("no field stop on this statistic: only %.0f%% of the band outside the circle is dark",
                  100 * dark_surround)
        return None
    return circle


def detect_fov_mask(frames: np.ndarray) -> np.ndarray:
    """Field-of-view mask of a sequence: ``[H, W]`` bool, True inside the field stop.

    Args:
        frames: ``[N, H, W, 3]`` uint8 RGB (or ``[N, H, W]``), native resolution. Dark or black
            frames may be mixed in; the disc may be cut by the image border.

    Returns:
        The disc rasterised at pixel centres; all True when the frames show no field stop.
    """
    frames = np.asarray(frames)
    height, width = frames.shape[1:3]
    circle = detect_field_stop(frames)
    if circle is None:
        return np.ones((height, width), dtype=bool)
    return circle.mask(width, height)


def _ring_samples(
    image: np.ndarray, circle: FieldStop, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear samples of ``image`` on rays from the centre.

    Returns ray angles ``[K]``, samples ``[K, len(radii)]`` and whether each ray stays in the image ``[K]``.
    """
    from scipy import ndimage

    height, width = image.shape
    count = int(np.clip(2 * math.pi * circle.radius / 1.5, 90, 2880))
    theta = np.arange(count) * (2 * math.pi / count)
    xs = circle.cx + np.cos(theta)[:, None] * radii[None, :]
    ys = circle.cy + np.sin(theta)[:, None] * radii[None, :]
    inside_image = ((xs >= 0.5) & (xs <= width - 0.5) & (ys >= 0.5) & (ys <= height - 0.5)).all(axis=1)
    # map_coordinates addresses pixel centres by integer index: undo the +0.5 convention.
    profiles = ndimage.map_coordinates(image, [ys - 0.5, xs - 0.5], order=1, mode="nearest")
    return theta, profiles, inside_image


def _dark_surround_fraction(image: np.ndarray, circle: FieldStop, level: float, sigma: float) -> float:
    """Fraction of the in-image band just outside the circle (beyond the blur ``sigma``) darker than ``level``."""
    near = 1.0 + 2.0 * sigma
    band = circle.radius + near + np.array([0.0, 1.0, 2.5])
    _, profiles, inside_image = _ring_samples(image, circle, band)
    if inside_image.sum() < 8:
        return 0.0
    return float((profiles[inside_image] < level).mean())


def _outline_points(disc: np.ndarray) -> np.ndarray:
    """Outline pixels of ``disc`` ``[M, 2]`` (x, y, continuous coordinates), minus image-border stretches."""
    import cv2

    contours, _ = cv2.findContours(disc.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    points = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    height, width = disc.shape
    # Where the border cuts the disc the outline runs along the border: not the rim.
    keep = (points[:, 0] > 1) & (points[:, 0] < width - 2) & (points[:, 1] > 1) & (points[:, 1] < height - 2)
    # Outline pixels are the disc's outermost pixels; the rim lies half a pixel further out.
    return points[keep] + 0.5


def _circle_through(p: np.ndarray) -> tuple[float, float, float] | None:
    """Circle through three points ``[3, 2]``; ``None`` when they are (nearly) collinear."""
    (x1, y1), (x2, y2), (x3, y3) = p
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if abs(d) < 1e-9:
        return None
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / d
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / d
    return cx, cy, math.hypot(x1 - cx, y1 - cy)


def _robust_circle(points: np.ndarray, inlier_px: float) -> FieldStop | None:
    """RANSAC for the inliers, then a soft-L1 geometric least-squares fit on them."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(_SEED)
    best_inliers: np.ndarray | None = None
    for _ in range(_RANSAC_ITERATIONS):
        candidate = _circle_through(points[rng.choice(len(points), 3, replace=False)])
        if candidate is None:
            continue
        cx, cy, r = candidate
        inliers = np.abs(np.hypot(points[:, 0] - cx, points[:, 1] - cy) - r) < inlier_px
        if best_inliers is None or inliers.sum() > best_inliers.sum():
            best_inliers = inliers
    if best_inliers is None or best_inliers.sum() < 6:
        return None
    x, y = points[best_inliers, 0], points[best_inliers, 1]
    # Algebraic (Kåsa) fit as the start of the geometric fit.
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    (D, E, F), *_ = np.linalg.lstsq(A, -(x * x + y * y), rcond=None)
    start = np.array([-D / 2, -E / 2, math.sqrt(max(D * D / 4 + E * E / 4 - F, 1e-12))])
    fit = least_squares(
        lambda p: np.hypot(x - p[0], y - p[1]) - p[2], start, loss="soft_l1", f_scale=inlier_px / 3,
    )
    cx, cy, r = (float(v) for v in fit.x)
    if not (np.isfinite([cx, cy, r]).all() and r > 0):
        return None
    return FieldStop(cx, cy, abs(r))


def _rim_crossings(image: np.ndarray, circle: FieldStop, sigma: float) -> np.ndarray:
    """Sub-pixel rim points ``[M, 2]`` (continuous coordinates) along rays from the circle's centre.

    ``image`` is blurred by ``sigma`` px. Each ray is sampled across the rim, within a few pixels
    of ``circle`` (the rough fit is that close). The rim is where the profile falls through
    the midpoint between the level just inside and just outside it; those levels are read next to
    a first estimate of the crossing, because vignetting makes the inside brighter further in.
    Rays that leave the image or have low contrast (dark tissue at the rim) give no point.
    """
    near = 1.0 + 2.0 * sigma  # beyond the blur of the edge
    far = near + 3.0
    window = far + 3.0  # room for the levels' bands around a crossing up to 3 px from the rough rim
    step = 0.25
    offsets = np.arange(-window, window + step / 2, step)
    theta, profiles, inside_image = _ring_samples(image, circle, circle.radius + offsets)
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
    r = circle.radius + crossing[usable]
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


def _covers_image(circle: FieldStop, width: int, height: int) -> bool:
    corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    return bool((np.hypot(corners[:, 0] - circle.cx, corners[:, 1] - circle.cy) <= circle.radius).all())
