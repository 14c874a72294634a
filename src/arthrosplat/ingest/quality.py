"""Bad frames: motion-blurred or turbulent frames, found at ingest and never made keyframes.

Blur (the scope jerked during the exposure) and saline turbulence both take away fine detail,
so a frame is judged by its high-frequency energy, **relative to its neighbours** (the scene's own
texture varies along the sequence far more than blur changes it within a few frames):

1. sharpness = variance of the Laplacian of the grey frame at a fine scale (Gaussian σ = 0.7 px,
   against pixel noise) over that at a coarse scale (σ = 2 px), inside the field of view shrunk
   by :data:`RIM_FRACTION` of its radius (the rim's edge is not scene detail) and off specular
   highlights (their own edges would make a blurred frame look sharp). The ratio is a spectral
   slope: blur takes the fine scale away and leaves the coarse one, while a change of content
   (an instrument or a strong edge entering, more texture in view) moves both. The plain variance
   of the Laplacian missed a 7 px shake on the phantom with an instrument (relative 1.06);
   the ratio gives ≤ 0.57 on blurred frames and ≥ 0.72 on sharp ones there;
2. relative sharpness = sharpness over the median sharpness of up to :data:`WINDOW` frames on
   each side (the frame itself left out);
3. a frame is bad when its relative sharpness is below :data:`BAD_RATIO`.

The per-frame relative sharpness goes to ``frames.json`` as ``"quality"`` (aligned with
``"indices"``) and the bad frames' input indices as ``"bad_frames"``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: Neighbours on each side whose median sharpness a frame is compared with.
WINDOW = 6
#: A frame with less than this share of its neighbours' median sharpness is bad.
BAD_RATIO = 0.65
#: The field of view is shrunk by this fraction of its equivalent radius before measuring.
RIM_FRACTION = 0.08
#: Gaussian scales (px) of the fine and the coarse Laplacian.
FINE_SIGMA = 0.7
COARSE_SIGMA = 2.0


def measurement_region(valid: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool: the field of view ``valid`` shrunk away from its rim."""
    radius = np.sqrt(max(int(valid.sum()), 1) / np.pi)
    r = max(1, int(round(RIM_FRACTION * radius)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    return cv2.erode(valid.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def sharpness(image: np.ndarray, region: np.ndarray) -> float:
    """Fine-over-coarse Laplacian energy (dimensionless) of the grey ``image [H, W, 3]`` uint8 RGB
    inside ``region [H, W]`` bool, off highlights; 0 without enough pixels or detail."""
    from arthrosplat.ingest.specular import specular_mask

    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    use = region & ~specular_mask(image, region)
    if use.sum() <= 16:
        return 0.0
    fine = cv2.Laplacian(cv2.GaussianBlur(gray, (0, 0), FINE_SIGMA), cv2.CV_32F)[use].var()
    coarse = cv2.Laplacian(cv2.GaussianBlur(gray, (0, 0), COARSE_SIGMA), cv2.CV_32F)[use].var()
    return float(fine / coarse) if coarse > 0 else 0.0


def relative_sharpness(values: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Each of ``values [N]`` over the median of up to ``window`` values on each side (itself
    excluded) ``[N]`` float64; 1 where a frame has no neighbours or they have no detail."""
    values = np.asarray(values, dtype=np.float64)
    n = len(values)
    out = np.ones(n)
    for i in range(n):
        around = np.concatenate([values[max(0, i - window) : i], values[i + 1 : i + 1 + window]])
        if around.size:
            reference = float(np.median(around))
            if reference > 0:
                out[i] = values[i] / reference
    return out


def assess_frames(frames_dir: Path, indices: np.ndarray, valid: np.ndarray) -> dict[str, Any]:
    """Rate the written working-resolution frames ``frames_dir/%06d.png`` of ``indices [N]``
    inside the field of view ``valid [H, W]`` bool.

    Returns the ``frames.json`` entries: ``quality`` (relative sharpness per frame, aligned with
    ``indices``), ``bad_frames`` (input indices) and ``quality_method``.
    """
    from arthrosplat.io import read_image

    region = measurement_region(valid)
    raw = np.array([sharpness(read_image(Path(frames_dir) / f"{int(i):06d}.png"), region) for i in indices])
    relative = relative_sharpness(raw)
    bad = [int(i) for i, r in zip(indices, relative) if r < BAD_RATIO]
    return {
        "quality": [round(float(r), 4) for r in relative],
        "bad_frames": bad,
        "quality_method": {
            "measure": "variance of the Laplacian at Gaussian sigma 0.7 px over that at 2 px, inside the field "
            "of view, off speculars, over the median of the neighbouring frames",
            "window": WINDOW,
            "bad_below": BAD_RATIO,
        },
    }
