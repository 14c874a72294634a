"""The pure parts of the scope-view canvas: numbers for people, labels that do not overlap, and
the mapping between the browser canvas and the frame shown letterboxed on it.

Everything here works on plain numbers and arrays (no viser, no model), so it is unit tested
on its own; :mod:`arthrosplat.viewer.compose` composes it into the frame the browser shows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

LABEL_FONT_SCALE = 0.4
"""``cv2.FONT_HERSHEY_SIMPLEX`` scale of an overlay label at a frame 400 px on its long side
(scaled with the frame, as ``arthrosplat.ar.annotate.overlay`` scales its lines)."""
MEASUREMENT_COLOUR = (0, 255, 120)
"""RGB of a measurement's line and text, on the frame and in the free 3D view."""


def format_length(value: float | None, sigma: float | None = None, unit: str = "mm") -> str:
    """A length for people: ``35.4 ± 2.1 mm``, never scientific notation.

    σ is shown to two significant figures and the value to the same decimal place (the digits
    beyond σ's are noise); without a σ (``None``, 0 or non-finite) the value has three
    significant figures. ``unit``: ``mm``, or anything else for a run without a scale (``units``).
    A missing or non-finite value is ``—``.
    """
    unit_text = "mm" if unit == "mm" else "units"
    if value is None or not math.isfinite(value):
        return f"— {unit_text}"
    if sigma is not None and math.isfinite(sigma) and sigma > 0:
        decimals = _decimals_for(sigma, significant=2)
        return f"{value:.{decimals}f} ± {sigma:.{decimals}f} {unit_text}"
    return f"{value:.{_decimals_for(value, significant=3)}f} {unit_text}"


def measurement_text(record: dict[str, Any]) -> str:
    """A measurement for people: ``35.4 ± 2.1 mm (surface 38.1 ± 2.3 mm)``, or why it was refused."""
    if record.get("euclidean") is None:
        return f"refused ({record['reason']})" if record.get("reason") else "no surface"
    unit = str(record.get("unit"))
    value = float(record["euclidean"])
    sigma = float(record.get("euclidean_sigma") or 0.0)
    sigma = sigma if sigma > 1e-6 * abs(value) else 0.0  # round-off, not uncertainty
    text = format_length(value, sigma, unit)
    if record.get("geodesic") is not None:
        surface_sigma = float(record.get("geodesic_sigma") or 0.0)
        surface_sigma = surface_sigma if surface_sigma > 1e-6 * abs(float(record["geodesic"])) else 0.0
        text += f" (surface {format_length(float(record['geodesic']), surface_sigma, unit)})"
    return text


def _decimals_for(number: float, significant: int) -> int:
    """Decimal places that show ``significant`` figures of ``number`` (0 for large numbers, at most 6)."""
    if number == 0:
        return 0
    return int(min(6, max(0, significant - 1 - math.floor(math.log10(abs(number))))))


def text_size(text: str, frame_long_side: int) -> tuple[int, int]:
    """``(width, height)`` in pixels of ``text`` as :func:`draw_labels` draws it on a frame of that long side."""
    import cv2

    scale = label_scale(frame_long_side)
    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, LABEL_FONT_SCALE * scale, scale)
    return width + 4, height + baseline + 4


def label_scale(frame_long_side: int) -> int:
    """Line width and font multiplier for a frame (1 up to 600 px on the long side)."""
    return max(1, round(frame_long_side / 400))


# Offsets of a label's top-left corner from its anchor, in units of the label's (width, height),
# nearest first: right-above, left-above, right-below, left-below, centred above, centred below;
# then the same again one, two and three label heights further up or down.
_NEAR = ((0.1, -1.0), (-1.1, -1.0), (0.1, 0.1), (-1.1, 0.1), (-0.5, -1.2), (-0.5, 0.3))
_CANDIDATES = [(dx, dy - ring * 1.1 if dy < 0 else dy + ring * 1.1) for ring in range(4) for dx, dy in _NEAR]


def place_labels(
    anchors: np.ndarray, sizes: np.ndarray, image_size: tuple[int, int], obstacles: Sequence[np.ndarray] = ()
) -> np.ndarray:
    """Greedy label placement in image space: top-left corners ``[N, 2]`` for boxes ``sizes [N, 2]``
    (width, height, px) next to ``anchors [N, 2]`` (u, v, px) in an image ``(width, height)``.

    Labels are placed in order (the first gets the best spot); each takes the nearest candidate
    spot around its anchor that stays inside the image and overlaps no label placed before it
    (nor an ``obstacles`` box ``[x0, y0, x1, y1]``); where every spot is taken, the one with the
    least overlap. Boxes are clipped into the image.
    """
    anchors = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    width, height = image_size
    placed: list[np.ndarray] = [np.asarray(o, dtype=np.float64) for o in obstacles]
    corners = np.zeros_like(anchors)
    for row, ((u, v), (w, h)) in enumerate(zip(anchors, sizes)):
        best, best_overlap = None, math.inf
        for dx, dy in _CANDIDATES:
            x0 = min(max(u + dx * w, 0.0), max(width - w, 0.0))
            y0 = min(max(v + dy * h, 0.0), max(height - h, 0.0))
            box = np.array([x0, y0, x0 + w, y0 + h])
            overlap = sum(_overlap_area(box, other) for other in placed)
            if overlap < best_overlap:
                best, best_overlap = box, overlap
            if overlap == 0:
                break
        assert best is not None
        placed.append(best)
        corners[row] = best[:2]
    return corners


def _overlap_area(a: np.ndarray, b: np.ndarray) -> float:
    return max(0.0, min(a[2], b[2]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[1], b[1]))


@dataclass(frozen=True)
class Label:
    """A text label of the frame overlay: ``anchor`` (u, v px) is what it names, ``colour`` RGB."""

    text: str
    anchor: tuple[float, float]
    colour: tuple[int, int, int]


def draw_labels(
    image: np.ndarray, labels: Sequence[Label], avoid: Sequence[tuple[Sequence[float], Sequence[float]]] = ()
) -> np.ndarray:
    """Draw ``labels`` on an RGB frame ``[H, W, 3]`` uint8 (a copy), placed by :func:`place_labels`:
    each on a dark box for contrast, with a leader line to its anchor when it had to move away.

    ``avoid``: line segments ``((u1, v1), (u2, v2))`` (px) the labels should not cover (a
    measurement's own line), where there is room elsewhere.
    """
    import cv2

    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    if not labels:
        return out
    long_side = max(out.shape[:2])
    scale = label_scale(long_side)
    sizes = np.array([text_size(label.text, long_side) for label in labels], dtype=np.float64)
    anchors = np.array([label.anchor for label in labels], dtype=np.float64)
    corners = place_labels(anchors, sizes, (out.shape[1], out.shape[0]), segment_boxes(avoid, 2.0 * scale))
    for label, (x0, y0), (w, h) in zip(labels, corners, sizes):
        colour = tuple(int(c) for c in label.colour)
        x0, y0, w, h = int(round(x0)), int(round(y0)), int(w), int(h)
        centre = np.array([x0 + w / 2, y0 + h / 2])
        anchor = np.asarray(label.anchor, dtype=np.float64)
        if np.abs(centre - anchor).max() > max(w, h):
            nearest = np.clip(anchor, [x0, y0], [x0 + w, y0 + h])
            cv2.line(out, _px(anchor), _px(nearest), colour, 1, cv2.LINE_AA)
        region = out[max(y0, 0) : y0 + h, max(x0, 0) : x0 + w]
        region[:] = (0.35 * region).astype(np.uint8)
        cv2.putText(
            out,
            label.text,
            (x0 + 2, y0 + h - 2 - scale * 2),
            cv2.FONT_HERSHEY_SIMPLEX,
            LABEL_FONT_SCALE * scale,
            colour,
            scale,
            cv2.LINE_AA,
        )
    return out


def segment_boxes(segments: Sequence[tuple[Sequence[float], Sequence[float]]], half_width: float) -> list[np.ndarray]:
    """Line segments as a chain of small boxes ``[x0, y0, x1, y1]`` (about ``4·half_width`` px
    apart), obstacles for :func:`place_labels` that follow a slanted line instead of its bounding box."""
    boxes = []
    for first, second in segments:
        a, b = np.asarray(first, dtype=np.float64), np.asarray(second, dtype=np.float64)
        steps = max(1, int(np.ceil(np.linalg.norm(b - a) / (4 * half_width))))
        for t in np.linspace(0.0, 1.0, steps + 1):
            u, v = a + t * (b - a)
            boxes.append(np.array([u - 2 * half_width, v - half_width, u + 2 * half_width, v + half_width]))
    return boxes


def _px(point: np.ndarray) -> tuple[int, int]:
    return int(round(point[0])), int(round(point[1]))


@dataclass(frozen=True)
class Letterbox:
    """Where an image ``(width, height)`` lies on a canvas of aspect ``canvas_aspect`` (width /
    height) when shown whole and undistorted: centred, with bars on two sides.

    viser stretches a scene background image over the whole canvas; padding the image to the
    canvas's aspect first (:meth:`pad`) keeps the frame's pixels square, and the canvas position
    of a click (0..1 across and down) maps back to a frame pixel with :meth:`to_image`.
    """

    width: int
    height: int
    canvas_aspect: float

    @property
    def padded_size(self) -> tuple[int, int]:
        """``(width, height)`` of the padded image."""
        if self.canvas_aspect >= self.width / self.height:
            return max(self.width, round(self.height * self.canvas_aspect)), self.height
        return self.width, max(self.height, round(self.width / self.canvas_aspect))

    @property
    def offset(self) -> tuple[int, int]:
        """Top-left corner of the image in the padded one (px)."""
        padded_w, padded_h = self.padded_size
        return (padded_w - self.width) // 2, (padded_h - self.height) // 2

    def pad(self, image: np.ndarray) -> np.ndarray:
        """``image [height, width, 3]`` centred on a black canvas of :attr:`padded_size`."""
        padded_w, padded_h = self.padded_size
        x0, y0 = self.offset
        out = np.zeros((padded_h, padded_w, image.shape[2]), dtype=image.dtype)
        out[y0 : y0 + self.height, x0 : x0 + self.width] = image
        return out

    def to_image(self, screen_pos: Sequence[float] | np.ndarray) -> np.ndarray | None:
        """A canvas position (0..1, 0..1) → image pixel ``[2]`` (u, v; pixel centres at +0.5), or
        ``None`` on the bars."""
        padded_w, padded_h = self.padded_size
        x0, y0 = self.offset
        u, v = screen_pos[0] * padded_w - x0, screen_pos[1] * padded_h - y0
        if not (0 <= u < self.width and 0 <= v < self.height):
            return None
        return np.array([u, v], dtype=np.float64)

    def to_screen(self, uv: Sequence[float] | np.ndarray) -> tuple[float, float]:
        """An image pixel (u, v) → canvas position (0..1, 0..1); the inverse of :meth:`to_image`."""
        padded_w, padded_h = self.padded_size
        x0, y0 = self.offset
        return (uv[0] + x0) / padded_w, (uv[1] + y0) / padded_h


def click_hint(name: str, suggestion: dict | None, current_frame: int) -> str | None:
    """The viewer's hint for label ``name`` from its least sure frame (``ar.label_check.suggest_click_frame``
    on its ``visibility.json`` rows): where one correction click would help most, or ``None``.

    >>> click_hint("acl", {"frame": 42, "confidence": 0.613}, 7)
    'acl: least sure on frame 42 (confidence 0.61): a click there helps most'
    >>> click_hint("acl", {"frame": 42, "confidence": 0.613}, 42)
    'acl: least sure here (confidence 0.61): add or remove a click on this frame'
    """
    if suggestion is None:
        return None
    confidence = float(suggestion["confidence"])
    if int(suggestion["frame"]) == int(current_frame):
        return f"{name}: least sure here (confidence {confidence:.2f}): add or remove a click on this frame"
    frame = int(suggestion["frame"])
    return f"{name}: least sure on frame {frame} (confidence {confidence:.2f}): a click there helps most"
