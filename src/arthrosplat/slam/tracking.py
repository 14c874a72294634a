"""Point tracking: photometric normalisation, the ``PointTracker`` interface, pyramidal LK.

Knee interiors are lit by a light travelling with the scope, so the same tissue brightens and
darkens as the scope moves. Trackers therefore see a *normalised* image: the grey level minus
its local mean, divided by its local standard deviation (a Gaussian window), mapped back to
8 bits. That keeps texture contrast constant while removing the slowly varying illumination,
which LK's brightness-constancy assumption needs.

Pixel positions handed in and out use arthrosplat's convention (centres at +0.5); OpenCV's
optical flow addresses pixels by integer centres, so the shift happens here and nowhere else.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np


def to_gray(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` → grey uint8 ``[H, W]``."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def scope_brightness(gray: np.ndarray, mask: np.ndarray | None, stride: int = 4) -> np.ndarray:
    """A per-frame model of the scope's look: ``exp(a + b ρ² + c ρ⁴)`` ``[H, W]`` float32.

    ρ is the distance to the field stop's centre over its radius (the circle with the mask's
    centroid and area). The fit (least squares on the log grey level of every ``stride``-th
    pixel inside the field of view, dark pixels left out) takes the frame's exposure (``a``)
    and the radial decline of vignetting and light fall-off together (``b``, ``c``); texture
    stays. The light model of training (``arthrosplat.splat.photometric``) has the same
    vignetting and gain terms, but it exists only after SLAM.
    """
    h, w = gray.shape
    inside = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    rows, cols = np.nonzero(inside)
    if len(rows) < 16:
        return np.full((h, w), max(float(np.mean(gray)), 1.0), np.float32)
    cx, cy = cols.mean() + 0.5, rows.mean() + 0.5
    radius = max(float(np.sqrt(len(rows) / np.pi)), 1.0)
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rho2 = ((u + 0.5 - cx) ** 2 + (v + 0.5 - cy) ** 2) / radius**2
    sample = np.zeros((h, w), bool)
    sample[::stride, ::stride] = True
    sample &= inside & (gray > 4)
    if sample.sum() < 16:
        return np.full((h, w), max(float(np.mean(gray[inside])), 1.0), np.float32)
    r2 = rho2[sample].astype(np.float64)
    design = np.stack([np.ones_like(r2), r2, r2 * r2], axis=1)
    coeffs, *_ = np.linalg.lstsq(design, np.log(gray[sample].astype(np.float64)), rcond=None)
    r2 = np.minimum(rho2, 1.5)  # outside the stop the polynomial is not evidence
    return np.exp(coeffs[0] + coeffs[1] * r2 + coeffs[2] * r2 * r2).astype(np.float32)


def normalise_illumination(
    gray: np.ndarray, mask: np.ndarray | None, method: str = "local", sigma: float = 8.0
) -> np.ndarray:
    """Remove slowly varying illumination from a grey image ``[H, W]`` uint8 → uint8.

    Args:
        method: ``"local"`` (local mean / standard deviation in a Gaussian window of ``sigma``
            pixels, ±3 standard deviations mapped to 0..255), ``"scope"`` (the frame divided by a
            per-frame model of the scope's look, :func:`scope_brightness`), ``"clahe"`` (OpenCV's
            contrast-limited adaptive histogram equalisation) or ``"none"``.
        mask: ``[H, W]`` bool field of view; outside it the result is mid-grey so the scope's
            black border never attracts tracks.
    """
    if method == "none":
        out = gray.copy()
    elif method == "scope":
        g = gray.astype(np.float32)
        out = np.clip(g / scope_brightness(g, mask) * 128.0, 0, 255).astype(np.uint8)
    elif method == "clahe":
        out = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(gray)
    elif method == "local":
        # The local statistics are smooth fields: compute them at a quarter of the resolution
        # (a tenth of the cost of full-size blurs) and interpolate back.
        h, w = gray.shape
        small = (max(w // 4, 1), max(h // 4, 1))
        g = gray.astype(np.float32)
        gs = cv2.resize(g, small, interpolation=cv2.INTER_AREA)
        ws = (
            cv2.resize(mask.astype(np.float32), small, interpolation=cv2.INTER_AREA)
            if mask is not None
            else np.ones_like(gs)
        )
        s = sigma / 4.0
        # Normalised convolution: statistics only from pixels inside the field of view.
        wsum = cv2.GaussianBlur(ws, (0, 0), s) + 1e-6
        mean = cv2.GaussianBlur(gs * ws, (0, 0), s) / wsum
        var = cv2.GaussianBlur(gs * gs * ws, (0, 0), s) / wsum - mean * mean
        mean = cv2.resize(mean, (w, h), interpolation=cv2.INTER_LINEAR)
        inv_std = cv2.resize(1.0 / np.sqrt(np.maximum(var, 1.0)), (w, h), interpolation=cv2.INTER_LINEAR)
        out = np.clip((g - mean) * inv_std * (127.5 / 3.0) + 127.5, 0, 255).astype(np.uint8)
    else:
        raise ValueError(f"unknown illumination normalisation {method!r}")
    if mask is not None:
        out[~mask] = 128
    return out


class PointTracker(Protocol):
    """Tracks 2D points from one frame to the next.

    ``prepare`` turns a normalised grey frame into whatever the tracker keeps per frame (an
    image pyramid, features); ``track`` moves points between two prepared frames.
    """

    def prepare(self, image: np.ndarray) -> Any:
        """Per-frame state from a normalised grey image ``[H, W]`` uint8."""
        ...

    def track(
        self, prev: Any, cur: Any, uv: np.ndarray, guess: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Move ``uv [N, 2]`` (pixels in ``prev``) into ``cur``.

        ``guess [N, 2]``: predicted positions in ``cur`` (a motion prior), or ``None``.
        Returns ``(uv [N, 2] in cur, ok [N] bool)``; positions where ``ok`` is false are undefined.
        """
        ...


@dataclass
class LKTracker:
    """Pyramidal Lucas–Kanade (OpenCV) with a forward–backward consistency check.

    A point is kept when LK converges both ways, comes back within ``fb_threshold_px`` of where
    it started, and its mean absolute patch residual is below ``max_patch_error``.
    """

    window: int = 21
    levels: int = 3
    fb_threshold_px: float = 0.5
    max_patch_error: float = 30.0
    iterations: int = 30

    def prepare(self, image: np.ndarray) -> np.ndarray:
        # OpenCV's Python binding takes no pre-built pyramids, so the frame itself is the state.
        return image

    def track(self, prev, cur, uv, guess=None):
        n = len(uv)
        if n == 0:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.iterations, 0.01)
        p0 = (uv - 0.5).astype(np.float32).reshape(-1, 1, 2)
        flags = 0
        p1 = None
        if guess is not None:
            p1 = (guess - 0.5).astype(np.float32).reshape(-1, 1, 2)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        win = (self.window, self.window)
        p1, st1, err1 = cv2.calcOpticalFlowPyrLK(
            prev, cur, p0, p1, winSize=win, maxLevel=self.levels, criteria=criteria, flags=flags
        )
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(
            cur,
            prev,
            p1,
            p0.copy(),
            winSize=win,
            maxLevel=self.levels,
            criteria=criteria,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
        ok = (
            (st1.ravel() == 1)
            & (st2.ravel() == 1)
            & (fb < self.fb_threshold_px)
            & (err1.ravel() < self.max_patch_error)
        )
        out = p1.reshape(-1, 2).astype(np.float64) + 0.5
        h, w = cur.shape[:2]
        ok &= (out[:, 0] >= 0) & (out[:, 0] < w) & (out[:, 1] >= 0) & (out[:, 1] < h)
        return out, ok


def inside_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``[N]`` bool: the pixel under each position ``uv [N, 2]`` is inside ``mask [H, W]``."""
    h, w = mask.shape
    c = np.floor(uv[:, 0]).astype(np.int64)
    r = np.floor(uv[:, 1]).astype(np.int64)
    ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    result = np.zeros(len(uv), dtype=bool)
    result[ok] = mask[r[ok], c[ok]]
    return result


#: Tracks keep this many pixels from a specular highlight beyond the detector's own margin: the
#: corner detector's half block, so that no corner's window holds the highlight's edge.
SPECULAR_CLEARANCE_PX = 3


def excluded_pixels(rgb: np.ndarray, mask: np.ndarray, ignore: np.ndarray | None = None) -> np.ndarray:
    """``[H, W]`` bool: where no track may start or stay in this frame.

    Specular highlights (``ingest.specular.specular_mask`` inside the field of view ``mask [H, W]``
    bool, grown by :data:`SPECULAR_CLEARANCE_PX`) move with the light, not with the tissue, so a
    track on one follows the light; ``ignore [H, W]`` bool (True = ignore: the user's masks)
    adds instruments and the like.
    """
    from arthrosplat.ingest.specular import unreliable_pixels

    return unreliable_pixels(rgb, mask, ignore, clearance_px=SPECULAR_CLEARANCE_PX)


def sample_points(
    image: np.ndarray,
    mask: np.ndarray,
    existing_uv: np.ndarray,
    count: int,
    min_distance: float,
    quality: float = 0.001,
) -> np.ndarray:
    """New track positions ``[n ≤ count, 2]`` (pixels) at corners inside ``mask``, away from existing ones.

    Shi–Tomasi corners with a low quality level, so that the weak texture of cartilage still
    yields points; an area within ``min_distance`` of an existing track is excluded, which puts
    new points where tracks dropped out.
    """
    if count <= 0:
        return np.zeros((0, 2))
    allowed = mask.astype(np.uint8) * 255
    radius = max(int(round(min_distance)), 1)
    for u, v in existing_uv:
        cv2.circle(allowed, (int(u), int(v)), radius, 0, -1)
    corners = cv2.goodFeaturesToTrack(
        image, maxCorners=int(count), qualityLevel=quality, minDistance=float(min_distance), mask=allowed, blockSize=7
    )
    if corners is None:
        return np.zeros((0, 2))
    return corners.reshape(-1, 2).astype(np.float64) + 0.5
