"""Hole filling of a keyframe's pseudo depth: confidence-weighted, image-guided propagation.

Where the estimator is unsure (low matching score, no multi-view agreement, a window that left the
field of view) the depth is missing. Each such pixel of the field of view takes a joint-bilateral
weighted plane fit of the *measured* inverse depths around it, evaluated at the pixel: weights are
the measured pixels' confidence × a spatial Gaussian × a Gaussian on the guide-image difference,
so that the fit stays on the surface that looks like the pixel (tissue boundaries are mostly
colour boundaries too). Inverse depth is fitted because it is linear in image coordinates across a
plane: a first-order fit extrapolates a slanted surface into a hole at the field-stop border, where
a weighted mean would flatten it (measured: filled pixels +4 % too far on the phantom's slanted
floor). A pixel with too little support (no measured pixel of its look nearby), or whose support
does not fit one plane (it straddles a depth step), stays a hole.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _bilateral_fill(
    inverse: np.ndarray,
    weight: np.ndarray,
    guide: np.ndarray,
    holes: np.ndarray,
    radius: int,
    inv_two_sigma_s2: float,
    inv_two_sigma_r2: float,
    min_spread: float,
    out: np.ndarray,
    support: np.ndarray,
    spread: np.ndarray,
) -> None:
    H, W = inverse.shape
    C = guide.shape[2]
    for r in range(H):
        for c in range(W):
            if not holes[r, c]:
                continue
            # weighted first-order fit x ≈ a + b·dc + e·dr (x: inverse depth, linear on a plane)
            s0 = 0.0
            su = 0.0
            sv = 0.0
            suu = 0.0
            suv = 0.0
            svv = 0.0
            sx = 0.0
            sxx = 0.0
            sux = 0.0
            svx = 0.0
            for dr in range(-radius, radius + 1):
                rr = r + dr
                if rr < 0 or rr >= H:
                    continue
                for dc in range(-radius, radius + 1):
                    cc = c + dc
                    if cc < 0 or cc >= W or weight[rr, cc] <= 0.0:
                        continue
                    d2 = dr * dr + dc * dc
                    if d2 > radius * radius:
                        continue
                    g2 = 0.0
                    for ch in range(C):
                        diff = guide[r, c, ch] - guide[rr, cc, ch]
                        g2 += diff * diff
                    w = weight[rr, cc] * np.exp(-d2 * inv_two_sigma_s2 - g2 * inv_two_sigma_r2)
                    x = inverse[rr, cc]
                    s0 += w
                    su += w * dc
                    sv += w * dr
                    suu += w * dc * dc
                    suv += w * dc * dr
                    svv += w * dr * dr
                    sx += w * x
                    sxx += w * x * x
                    sux += w * dc * x
                    svx += w * dr * x
            support[r, c] = s0
            if s0 <= 0.0:
                continue
            mean = sx / s0
            cxx = sxx / s0 - mean * mean
            # centred second moments; the slope is used only where the support spreads in 2-D
            cuu = suu / s0 - (su / s0) ** 2
            cuv = suv / s0 - (su / s0) * (sv / s0)
            cvv = svv / s0 - (sv / s0) ** 2
            cux = sux / s0 - (su / s0) * mean
            cvx = svx / s0 - (sv / s0) * mean
            det = cuu * cvv - cuv * cuv
            if det > min_spread * min_spread * min_spread * min_spread and cuu > 0.0 and cvv > 0.0:
                b = (cvv * cux - cuv * cvx) / det
                e = (cuu * cvx - cuv * cux) / det
                out[r, c] = mean - b * (su / s0) - e * (sv / s0)
                residual = cxx - b * cux - e * cvx
            else:
                out[r, c] = mean
                residual = cxx
            spread[r, c] = np.sqrt(max(residual, 0.0)) / max(mean, 1e-12)


def fill_depth(
    depth: np.ndarray,
    confidence: np.ndarray,
    measured: np.ndarray,
    region: np.ndarray,
    image: np.ndarray,
    *,
    radius: int,
    sigma_colour: float = 0.08,
    min_support: float = 3.0,
    max_spread: float = 0.03,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill the holes of one depth map from its measured pixels.

    Args:
        depth: ``[H, W]`` float32 z-depth (any unit; read only where ``measured``).
        confidence: ``[H, W]`` float32 0..1 of the measured pixels (their weight).
        measured: ``[H, W]`` bool, the pixels to trust.
        region: ``[H, W]`` bool, where depth is wanted (field of view minus ignored pixels).
        image: ``[H, W, 3]`` uint8 RGB (or ``[H, W]`` grey) guide at the same resolution.
        radius: largest distance (pixels) a depth is carried; the spatial σ is half of it.
        sigma_colour: σ of the guide difference (RGB in 0..1, Euclidean).
        min_support: smallest total weight (≈ full-confidence pixels near in space and look)
            a filled pixel needs.
        max_spread: largest weighted RMS residual of the fit, relative to the fitted inverse depth:
            a support that straddles a depth step does not fit one plane, and a fill there would
            land between the surfaces.

    Returns:
        ``filled_depth [H, W]`` float32 (0 where neither measured nor filled), and
        ``support [H, W]`` float32 (the total weight behind each filled pixel; 0 elsewhere).
    """
    guide = np.asarray(image, dtype=np.float32) / 255.0
    if guide.ndim == 2:
        guide = guide[..., None]
    valid = measured & (depth > 0) & np.isfinite(depth)
    inverse = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0).astype(np.float64)
    weight = np.where(valid, np.clip(confidence, 0.0, 1.0), 0.0).astype(np.float64)
    holes = region & ~valid
    out = np.zeros(depth.shape, np.float64)
    support = np.zeros(depth.shape, np.float64)
    spread = np.zeros(depth.shape, np.float64)
    sigma_s = max(radius / 2.0, 0.5)
    _bilateral_fill(
        inverse,
        weight,
        np.ascontiguousarray(guide, dtype=np.float64),
        holes,
        int(radius),
        1.0 / (2.0 * sigma_s * sigma_s),
        1.0 / (2.0 * sigma_colour * sigma_colour),
        max(1.0, radius / 4.0),
        out,
        support,
        spread,
    )
    filled = holes & (support >= min_support) & (spread <= max_spread) & (out > 0)
    result = np.where(valid, depth, 0.0).astype(np.float32)
    result[filled] = (1.0 / out[filled]).astype(np.float32)
    return result, np.where(filled, support, 0.0).astype(np.float32)
