"""Detection of the endoscope's field of view: the lit part of the image, black (or dark) outside.

The field stop is fixed in the image while the scene moves and the exposure changes, so it is
found on a per-pixel statistic over many frames rather than on one frame:

1. brightness = the largest of R, G, B (tissue is red: luminance would darken it);
2. dark frames are set aside (mean brightness under a quarter of one of the brightest frames'):
   they carry no rim, and leaving them out lets a handful of lit frames decide even in a mostly
   dark sequence;
3. per-pixel high percentile (90th) over the lit frames: noise averages out, and a few blown-out
   frames cannot lift the black outside the stop (a per-pixel maximum would); should they still
   hide it, the median is tried next, then all frames;
4. a median filter then a Gaussian (JPEG blocks, sensor noise, thin overlay strokes), a low
   threshold between the black level and the lit level (vignetting and soft rims darken the
   edge), largest connected component, holes filled, a morphological opening (cuts text or logos
   that touch it), and its convex hull: the rough field of view. A hull covering the whole image,
   or a surround that is not dark, means there is no field stop (the mask is the whole image);
5. a circle, when one fits: RANSAC, then a soft-L1 least-squares fit to the component's outline,
   leaving out the stretches where the image border cuts the disc (orientation notches and dark
   tissue touching the rim are outliers), refined to sub-pixel accuracy along rays from the
   centre (``ingest/rim.py``) (the crossing of the midpoint between the levels just inside, extrapolated to the rim
   for the vignetting, and just outside; for a soft rim those levels are read beyond its tail);
6. otherwise, on the region re-thresholded at the edge's midpoint: a convex polygon of a few
   sides (rectangular crops, octagonal stops of video processors), else an ellipse (a round stop
   seen through non-square pixels), refined along rays like the circle, else the hull itself.

Everything is at the native resolution; ingest then warps the mask exactly as it warps frames.
``field_of_view_changes`` fits each stretch of the sequence on its own and reports where the field
of view differs from the whole sequence's (the scope turned or zoomed).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from arthrosplat.ingest.rim import rim_crossings, ring_samples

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
# A fit is accepted when this fraction of the band just outside a circle, or of everything outside
# a polygon, is dark.
_MIN_DARK_SURROUND = 0.9
# Up to this many values from the top, the percentile is taken by a running top list.
_MAX_RUNNING_TOP = 32
# A lit region whose convex hull covers more than this fraction of the image is no field stop.
_MAX_COVERAGE = 0.985
# A circle is the field of view when this share of the outline lies on it and it matches the hull.
_MIN_ON_CIRCLE = 0.6
_MIN_CIRCLE_IOU = 0.9
# An ellipse has two more degrees of freedom: it must hold more of the outline; rounds of dropping
# points well inside it (dim tissue at the rim).
_MIN_ON_ELLIPSE = 0.6
_ELLIPSE_ROUNDS = 4
# A convex hull that simplifies to at most this many sides is a polygonal stop (rectangle, octagon).
_MAX_POLYGON_SIDES = 10
# The per-stretch check: number of stretches, the fewest frames in one, and the IoU below which a
# stretch's own field of view counts as moved.
SEGMENTS = 6
MIN_SEGMENT_FRAMES = 4
MIN_SEGMENT_IOU = 0.97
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

    def radius_along(self, theta: np.ndarray) -> np.ndarray:
        """Distance from the centre to the rim along directions ``theta`` ``[K]`` (radians)."""
        return np.full(np.shape(theta), self.radius)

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


@dataclass(frozen=True)
class FieldEllipse:
    """An elliptic field stop (a round stop seen through non-square pixels, e.g. PAL 720x576).

    Centre ``cx, cy`` in continuous pixel coordinates (pixel centres at +0.5), semi-axes ``a, b``
    in pixels, ``a`` along the direction ``angle_deg`` (degrees from +x towards +y).
    """

    cx: float
    cy: float
    a: float
    b: float
    angle_deg: float

    def normalised_radius(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """1 on the ellipse, < 1 inside, for points ``x, y`` (any equal shapes)."""
        c, s = math.cos(math.radians(self.angle_deg)), math.sin(math.radians(self.angle_deg))
        dx, dy = x - self.cx, y - self.cy
        return np.hypot((c * dx + s * dy) / self.a, (-s * dx + c * dy) / self.b)

    @property
    def radius(self) -> float:
        """Mean semi-axis (sets how many rays sample the rim)."""
        return 0.5 * (self.a + self.b)

    def radius_along(self, theta: np.ndarray) -> np.ndarray:
        """Distance from the centre to the rim along directions ``theta`` ``[K]`` (radians)."""
        phi = np.asarray(theta) - math.radians(self.angle_deg)
        return 1.0 / np.hypot(np.cos(phi) / self.a, np.sin(phi) / self.b)

    def mask(self, width: int, height: int) -> np.ndarray:
        """``[height, width]`` bool: pixels whose centre lies strictly inside the ellipse."""
        u = np.arange(width) + 0.5
        v = np.arange(height) + 0.5
        return self.normalised_radius(u[None, :], v[:, None]) < 1.0

    def to_dict(self) -> dict[str, float]:
        return {"cx": self.cx, "cy": self.cy, "a": self.a, "b": self.b, "angle_deg": self.angle_deg}


@dataclass(frozen=True)
class FieldOfView:
    """The field of view of a sequence at native resolution.

    ``kind`` is ``"circle"`` (``circle`` set), ``"ellipse"`` (``ellipse`` set), ``"polygon"``
    (``polygon`` set: convex, vertices
    ``[K, 2]`` x, y in continuous pixel coordinates, on the centres of the outermost inside
    pixels) or ``"none"`` (no field stop: every pixel is inside).
    """

    kind: str
    width: int
    height: int
    circle: FieldStop | None = None
    ellipse: FieldEllipse | None = None
    polygon: tuple[tuple[float, float], ...] | None = None

    def mask(self) -> np.ndarray:
        """``[height, width]`` bool, True inside the field of view."""
        if self.kind == "circle" and self.circle is not None:
            return self.circle.mask(self.width, self.height)
        if self.kind == "ellipse" and self.ellipse is not None:
            return self.ellipse.mask(self.width, self.height)
        if self.kind == "polygon" and self.polygon is not None:
            import cv2

            canvas = np.zeros((self.height, self.width), dtype=np.uint8)
            vertices = np.round(np.asarray(self.polygon) - 0.5).astype(np.int32)
            cv2.fillPoly(canvas, [vertices], 1)
            return canvas.astype(bool)
        return np.ones((self.height, self.width), dtype=bool)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind}
        if self.circle is not None:
            out["circle_native_px"] = self.circle.to_dict()
        if self.ellipse is not None:
            out["ellipse_native_px"] = self.ellipse.to_dict()
        if self.polygon is not None:
            out["polygon_native_px"] = [[round(x, 2), round(y, 2)] for x, y in self.polygon]
        return out


def detect_field_of_view(frames: np.ndarray) -> FieldOfView:
    """The field of view of a sequence: a circle, a convex polygon, or the whole image.

    Args:
        frames: ``[N, H, W, 3]`` uint8 RGB (or ``[N, H, W]`` brightness), native resolution; a few
            dozen frames spread over the sequence are plenty, one frame works. Dark frames may
            be mixed in; the field stop may be off-centre or cut by the image border, its rim soft
            or its surround dark grey, noisy, with text or logos on it.
    """
    brightness = channel_max(np.asarray(frames))
    height, width = brightness.shape[1:3]
    lit = brightness[_lit_frames(brightness)]
    # The high percentile of the lit frames first; should blown-out frames among few lit ones hide
    # the black surround, their median; should the lit/dark split have failed, every frame.
    for subset, percentile in ((lit, PERCENTILE), (lit, 50.0), (brightness, PERCENTILE)):
        found = _fit_field_of_view(brightness_statistic(subset, percentile))
        if found is not None:
            return found
    return FieldOfView("none", width, height)


def detect_field_stop(frames: np.ndarray) -> FieldStop | None:
    """The field-stop circle of a sequence; ``None`` when the field of view is not a circle.

    Args:
        frames: as for ``detect_field_of_view``.

    Returns:
        The circle (it may extend beyond the image where the border cuts the disc), or ``None``.
    """
    return detect_field_of_view(frames).circle


def detect_fov_mask(frames: np.ndarray) -> np.ndarray:
    """Field-of-view mask of a sequence: ``[H, W]`` bool, True inside; all True without a field stop.

    Args:
        frames: as for ``detect_field_of_view``.
    """
    return detect_field_of_view(frames).mask()


def field_of_view_changes(
    brightness: np.ndarray,
    indices: np.ndarray,
    reference: FieldOfView,
    segments: int = SEGMENTS,
) -> list[dict[str, Any]]:
    """Fit each stretch of the sequence on its own and compare it with the whole sequence's fit.

    The scope may be turned in its coupler or zoomed during a recording; then one mask is wrong for
    part of it. A stretch whose own field of view has IoU under ``MIN_SEGMENT_IOU`` with
    ``reference`` (or a different kind) is marked ``"moved": true``; one that shows no field stop
    (dark frames) is not.

    Args:
        brightness: ``[N, H, W]`` uint8 (or ``[N, H, W, 3]``), native resolution, in time order.
        indices: ``[N]`` input frame index of each.
        reference: the field of view fitted on all of them.
        segments: number of consecutive stretches (each gets at least ``MIN_SEGMENT_FRAMES`` frames).

    Returns:
        Per stretch ``{"first": index, "last": index, "frames": n, "kind": ..., "iou": ..., "moved": bool}``.
    """
    brightness = channel_max(np.asarray(brightness))
    count = min(segments, len(brightness) // MIN_SEGMENT_FRAMES)
    if count < 2:
        return []
    reference_mask = reference.mask()
    out = []
    for part in np.array_split(np.arange(len(brightness)), count):
        own = detect_field_of_view(brightness[part])
        overlap = _iou(own.mask(), reference_mask)
        # A stretch that shows no field stop at all (dark, scope against tissue) has not moved it.
        unseen = own.kind == "none" and reference.kind != "none"
        out.append(
            {
                "first": int(indices[part[0]]),
                "last": int(indices[part[-1]]),
                "frames": len(part),
                "kind": own.kind,
                "iou": round(overlap, 4),
                "moved": bool(not unseen and (overlap < MIN_SEGMENT_IOU or own.kind != reference.kind)),
            }
        )
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def _lit_frames(brightness: np.ndarray) -> np.ndarray:
    """Which frames of ``[N, H, W]`` are lit: mean brightness at least a quarter of a reference.

    The reference is the ``1 + N // 20``-th brightest frame's mean, so that a few blown-out
    frames do not set it, while a sequence that is dark but for a few frames keeps those.
    """
    means = brightness.reshape(len(brightness), -1).mean(axis=1)
    reference = np.sort(means)[::-1][min(len(means) - 1, len(means) // 20)]
    keep = means >= 0.25 * reference
    return keep if keep.any() else np.ones(len(brightness), dtype=bool)


def _fit_field_of_view(stat: np.ndarray) -> FieldOfView | None:
    """The field of view on a statistic image ``[H, W]`` float32; ``None`` when no field stop shows."""
    import cv2

    height, width = stat.shape
    short = min(height, width)
    # The median takes out JPEG blocks, impulse noise and strokes of burned-in text; the Gaussian
    # then smooths what is left for the sub-pixel rim search.
    median_size = max(3, (short // 150) | 1)
    sigma = max(1.0, short / 400.0)
    filtered = cv2.medianBlur(np.clip(stat, 0, 255).astype(np.uint8), median_size).astype(np.float32)
    smooth = cv2.GaussianBlur(filtered, (0, 0), sigma)
    black, lit = (float(v) for v in np.percentile(smooth, [100 * _MIN_OUTSIDE_FRACTION, 95.0]))
    if lit - black < _MIN_CONTRAST or black > _BLACK_RATIO * lit:
        log.debug("no field stop on this statistic: darkest %.1f, lit %.1f (no black surround)", black, lit)
        return None
    level = black + _LEVEL_FRACTION * (lit - black)
    region, hull, hull_mask = _lit_region(smooth > level, short)
    if region is None:
        return None
    if hull_mask.mean() > _MAX_COVERAGE:
        log.debug(
            "no field stop on this statistic: the lit region's hull covers %.1f%% of the image", 100 * hull_mask.mean()
        )
        return None
    dark_outside = float((smooth[~hull_mask] < level).mean())
    if dark_outside < _MIN_DARK_SURROUND:
        log.debug("no field stop on this statistic: only %.0f%% outside the lit region is dark", 100 * dark_outside)
        return None
    circle = _fit_circle(smooth, region, hull_mask, level, sigma)
    if circle is not None:
        return FieldOfView("circle", width, height, circle=circle)
    # Other shapes are read off a region thresholded at the edge's midpoint: the low threshold
    # lies beyond it, by about the blur.
    midpoint = _edge_midpoint(smooth, hull_mask, sigma)
    if midpoint > level:
        refined, refined_hull, refined_mask = _lit_region((smooth > midpoint) & _dilate(hull_mask, 2), short)
        if refined is not None:
            region, hull, hull_mask = refined, refined_hull, refined_mask
    # Straight-edged stops before ellipses: an ellipse has the freedom to pass near an octagon's edges.
    polygon = _few_sided(hull, width, height)
    if polygon is not None:
        return FieldOfView("polygon", width, height, polygon=polygon)
    ellipse = _fit_ellipse(region, hull_mask, smooth, sigma)
    if ellipse is not None:
        return FieldOfView("ellipse", width, height, ellipse=ellipse)
    return FieldOfView("polygon", width, height, polygon=_hull_polygon(hull))


def _lit_region(bright: np.ndarray, short: int) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """The field of view's region in ``bright`` ``[H, W]`` bool, its convex hull ``[K, 2]`` (pixel
    indices) and the hull's mask; ``(None, ...)`` when nothing is lit.

    Largest component, then a morphological opening (it cuts overlays — text, logos, a bright
    instrument shaft on the border — that touch the field of view), holes filled; the hull then
    fills notches and dark tissue at the rim.
    """
    import cv2
    from scipy import ndimage

    empty = np.zeros(bright.shape, dtype=bool)
    region = _largest_component(bright)
    if region is None:
        return None, np.empty((0, 2)), empty
    radius = max(2, short // 100)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    opened = _largest_component(cv2.morphologyEx(region.astype(np.uint8), cv2.MORPH_OPEN, kernel) > 0)
    if opened is None:
        return None, np.empty((0, 2)), empty
    region = ndimage.binary_fill_holes(opened)
    contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    hull = cv2.convexHull(np.concatenate(contours)).reshape(-1, 2)
    hull_mask = np.zeros(bright.shape, dtype=np.uint8)
    cv2.fillPoly(hull_mask, [hull.astype(np.int32)], 1)
    return region, hull, hull_mask.astype(bool)


def _dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    import cv2

    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pixels + 1, 2 * pixels + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def _edge_midpoint(smooth: np.ndarray, hull_mask: np.ndarray, sigma: float) -> float:
    """Midpoint between the level in a band just inside the hull's edge and just outside it.

    The bands start beyond the blur; distances are to the hull's edge inside the image (OpenCV's
    distance transform does not count the image border as an edge). Medians: dark tissue at the rim
    and overlays on the surround are a minority.
    """
    import cv2

    near, far = 1.0 + 3.0 * sigma, 4.0 + 6.0 * sigma
    inside = cv2.distanceTransform(hull_mask.astype(np.uint8), cv2.DIST_L2, 5)
    outside = cv2.distanceTransform((~hull_mask).astype(np.uint8), cv2.DIST_L2, 5)
    inner = smooth[(inside >= near) & (inside <= far)]
    outer = smooth[(outside >= near) & (outside <= far)]
    if inner.size == 0 or outer.size == 0:
        return -math.inf
    return 0.5 * (float(np.median(inner)) + float(np.median(outer)))


def _few_sided(hull: np.ndarray, width: int, height: int) -> tuple[tuple[float, float], ...] | None:
    """The hull ``[K, 2]`` (pixel indices) as a polygon of at most ``_MAX_POLYGON_SIDES`` sides, or ``None``.

    A rectangular crop or an octagonal stop keeps a handful of vertices when simplified to within
    0.5 % of the image diagonal; a circle or ellipse needs twenty or more.
    """
    import cv2

    epsilon = 0.005 * math.hypot(width, height)
    simplified = cv2.approxPolyDP(hull.reshape(-1, 1, 2).astype(np.int32), epsilon, True).reshape(-1, 2)
    if len(simplified) > _MAX_POLYGON_SIDES:
        return None
    return _hull_polygon(hull)  # the hull itself is the mask: the simplification only counted the sides


def _hull_polygon(hull: np.ndarray) -> tuple[tuple[float, float], ...]:
    """Hull vertices ``[K, 2]`` (pixel indices) as continuous coordinates, collinear ones merged."""
    import cv2

    exact = cv2.approxPolyDP(hull.reshape(-1, 1, 2).astype(np.int32), 0.5, True).reshape(-1, 2)
    return tuple((float(x) + 0.5, float(y) + 0.5) for x, y in exact)


def _fit_ellipse(region: np.ndarray, hull_mask: np.ndarray, smooth: np.ndarray, sigma: float) -> FieldEllipse | None:
    """An ellipse through the lit region's outline when one fits it, else ``None``.

    Dim tissue at the rim pulls the outline inward, never outward (the opening has cut what
    sticks out), so points well inside the current fit are dropped and the fit repeated. An
    accepted ellipse is then refined like the circle: rim crossings along rays from its centre
    in the statistic ``smooth`` (low-contrast rays, i.e. dim tissue, dropped), fitted again.
    """
    height, width = region.shape
    points = _outline_points(region)
    if len(points) < 20:
        return None
    fitted = _trimmed_ellipse(points, sigma)
    if fitted is None:
        return None
    ellipse, on_ellipse = fitted
    if max(ellipse.a, ellipse.b) > 1.5 * min(ellipse.a, ellipse.b):
        return None  # no round stop seen through any real pixel aspect ratio
    mask = ellipse.mask(width, height)
    if on_ellipse.mean() < _MIN_ON_ELLIPSE or _iou(mask, hull_mask) < _MIN_CIRCLE_IOU or mask.all():
        return None
    for _ in range(2):
        rim = rim_crossings(smooth, ellipse, sigma=sigma)
        refined = _trimmed_ellipse(rim, sigma) if len(rim) >= 20 else None
        if refined is None:
            break
        ellipse = refined[0]
    return ellipse


def _trimmed_ellipse(points: np.ndarray, sigma: float) -> tuple[FieldEllipse, np.ndarray] | None:
    """``cv2.fitEllipseDirect`` on ``points`` ``[M, 2]``, dropping points well inside the fit and
    refitting; the ellipse and which points lie on it ``[M]`` bool, or ``None``."""
    import cv2

    keep = np.ones(len(points), dtype=bool)
    for _ in range(_ELLIPSE_ROUNDS):
        if keep.sum() < 20:
            return None
        (cx, cy), (d1, d2), angle = cv2.fitEllipseDirect(points[keep].astype(np.float32))
        if not (np.isfinite([cx, cy, d1, d2, angle]).all() and min(d1, d2) > 0):
            return None
        ellipse = FieldEllipse(float(cx), float(cy), float(d1) / 2, float(d2) / 2, float(angle))
        distance = (ellipse.normalised_radius(points[:, 0], points[:, 1]) - 1.0) * ellipse.radius
        tolerance = max(2.0 * sigma, 0.01 * ellipse.radius)
        keep = distance > -tolerance
    return ellipse, np.abs(distance) < tolerance


def _largest_component(binary: np.ndarray) -> np.ndarray | None:
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    if count < 2:
        return None
    return labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _fit_circle(
    smooth: np.ndarray,
    region: np.ndarray,
    hull_mask: np.ndarray,
    level: float,
    sigma: float,
) -> FieldStop | None:
    """The field-stop circle when the lit region is a (possibly clipped) disc, else ``None``."""
    height, width = smooth.shape
    points = _outline_points(region)
    if len(points) < 12:
        return None
    circle = _robust_circle(points, inlier_px=max(1.5, 2 * sigma))
    if circle is None:
        return None
    # A polygon (an octagonal stop, a rectangular crop) also has a best circle: it is the field
    # of view only if most of the outline lies on it and it matches the hull (both judged on the
    # thresholded region, before the rim refinement moves the circle to the edge's midpoint).
    on_circle = np.abs(np.hypot(points[:, 0] - circle.cx, points[:, 1] - circle.cy) - circle.radius)
    tolerance = max(2.0 * sigma, 0.01 * circle.radius)
    if (on_circle < tolerance).mean() < _MIN_ON_CIRCLE or _iou(circle.mask(width, height), hull_mask) < _MIN_CIRCLE_IOU:
        return None
    # The low threshold sits about one rim-sigma beyond the rim's midpoint, a soft rim's tail some
    # three times as far: the levels either side of the rim, and the surround, are read beyond it.
    rough_radius = circle.radius
    rim_tail = 0.0
    for _ in range(3):
        rim = rim_crossings(smooth, circle, sigma=sigma, spread=rim_tail)
        if len(rim) < 12:
            break
        refined = _robust_circle(rim, inlier_px=1.0)
        if refined is None:
            break
        circle = refined
        rim_tail = min(3.0 * max(0.0, rough_radius - circle.radius - 2.0 * sigma), 0.05 * circle.radius)
    if _covers_image(circle, width, height):
        return None
    if _dark_surround_fraction(smooth, circle, level, sigma, rim_tail) < _MIN_DARK_SURROUND:
        return None
    return circle


def _dark_surround_fraction(
    image: np.ndarray,
    circle: FieldStop,
    level: float,
    sigma: float,
    rim_tail: float = 0.0,
) -> float:
    """Fraction of the in-image band just outside the circle (beyond the blur ``sigma`` and the
    rim's tail, px) darker than ``level``."""
    near = 1.0 + 2.0 * sigma + rim_tail
    band = near + np.array([0.0, 1.0, 2.5])
    _, _, profiles, inside_image = ring_samples(image, circle, band)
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
        lambda p: np.hypot(x - p[0], y - p[1]) - p[2],
        start,
        loss="soft_l1",
        f_scale=inlier_px / 3,
    )
    cx, cy, r = (float(v) for v in fit.x)
    if not (np.isfinite([cx, cy, r]).all() and r > 0):
        return None
    return FieldStop(cx, cy, abs(r))


def _covers_image(circle: FieldStop, width: int, height: int) -> bool:
    corners = np.array([[0, 0], [width, 0], [0, height], [width, height]], dtype=np.float64)
    return bool((np.hypot(corners[:, 0] - circle.cx, corners[:, 1] - circle.cy) <= circle.radius).all())
