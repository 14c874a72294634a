"""Specular highlights: the small white blobs the scope's light leaves on wet tissue.

A highlight is the light source mirrored by the saline film: it moves with the scope, not with the
anatomy, so a tracker, a stereo matcher or the photometric loss that used it would chase the light.
It is found per frame, on three cues:

1. **near saturation**: the brightest channel at or above :data:`CORE_LEVEL` (of 255);
2. **low chroma**: ``(max − min) / max`` of R, G, B at most :data:`MAX_CHROMA`. Tissue is red or
   ivory, so a clipped red channel alone (bright synovium) is not a highlight; the mirrored light
   is white;
3. **small blobs**: the core is grown by hysteresis into the less bright, still white pixels that
   touch it (:data:`HALO_LEVEL`), and only connected blobs covering at most
   :data:`MAX_BLOB_FRACTION` of the field of view are kept: a large white area is overexposed
   tissue (cartilage close to the light), not a mirror image of the light.

The kept blobs are then dilated by a margin (:func:`margin_px`, ~1 % of the image's shorter side,
at least 2 px) for the halo and the blur around the blob, which carry the highlight's gradient
(a corner detector fires on it) without crossing the thresholds. Everything is vectorised OpenCV.

The levels are tight because lit cartilage and meniscus are themselves bright and nearly white
(ivory): on the phantom with ``--speculars`` (192×160, 4 frames) looser levels (235 / 200 / 0.25)
flagged 10 % of the field of view, mostly diffuse cartilage; these find 99.7 % of the pixels whose
specular term alone reaches a quarter of full scale, and 54 % of what they flag (margin included)
carries a specular term of at least a tenth of full scale (``docs/ingest.md``).
"""

from __future__ import annotations

import cv2
import numpy as np

#: Brightest channel (of 255) at which a pixel can seed a highlight.
CORE_LEVEL = 245
#: Brightest channel (of 255) to which a seeded highlight grows.
HALO_LEVEL = 230
#: Largest ``(max − min) / max`` of a highlight's pixels.
MAX_CHROMA = 0.15
#: Largest blob, as a fraction of the field of view's area (the whole image without ``valid``).
MAX_BLOB_FRACTION = 0.03


def margin_px(height: int, width: int) -> int:
    """Dilation margin (pixels) around a highlight for an image of ``height × width`` pixels."""
    return max(2, round(0.01 * min(height, width)))


def specular_mask(image: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Specular highlights of one frame, with a safety margin.

    Args:
        image: ``[H, W, 3]`` uint8 RGB frame.
        valid: ``[H, W]`` bool field of view, or None for the whole image. Pixels outside it are
            never highlights, and the blob size limit is relative to its area.

    Returns:
        ``[H, W]`` bool, True on a highlight or within :func:`margin_px` of one (inside ``valid``).
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:  # the caller's mistake
        error = TypeError if image.dtype != np.uint8 else ValueError
        raise error(f"specular_mask needs an [H, W, 3] uint8 RGB image, got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    if valid is None:
        valid = np.ones((height, width), dtype=bool)
    else:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != (height, width):
            raise ValueError(f"specular_mask: valid mask {valid.shape} does not match the image {(height, width)}")
    brightest = image.max(axis=2)
    darkest = image.min(axis=2)
    white = (brightest - darkest).astype(np.float32) <= MAX_CHROMA * brightest.astype(np.float32)
    halo = white & (brightest >= HALO_LEVEL) & valid
    core = halo & (brightest >= CORE_LEVEL)
    if not core.any():
        return np.zeros((height, width), dtype=bool)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(halo.astype(np.uint8), connectivity=8)
    seeded = np.zeros(count, dtype=bool)
    seeded[np.unique(labels[core])] = True
    small = stats[:, cv2.CC_STAT_AREA] <= MAX_BLOB_FRACTION * max(int(valid.sum()), 1)
    keep = seeded & small
    keep[0] = False  # background label
    blobs = keep[labels]
    if not blobs.any():
        return blobs
    m = margin_px(height, width)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1))
    grown = cv2.dilate(blobs.astype(np.uint8), kernel).astype(bool)
    return grown & valid


def unreliable_pixels(
    image: np.ndarray, valid: np.ndarray | None = None, ignore: np.ndarray | None = None, *, clearance_px: int = 0
) -> np.ndarray:
    """Pixels no stage may take as evidence of the static anatomy in this frame.

    Args:
        image: ``[H, W, 3]`` uint8 RGB frame; ``valid``: ``[H, W]`` bool field of view or None.
        ignore: ``[H, W]`` bool, True where the user's mask says ignore (``ingest --masks``), or None.
        clearance_px: the highlights are grown by this many more pixels (a matching window's or a
            corner detector's half size).

    Returns:
        ``[H, W]`` bool: specular highlights (:func:`specular_mask`, grown) or ignored pixels.
    """
    out = specular_mask(image, valid)
    if clearance_px > 0 and out.any():
        size = 2 * clearance_px + 1
        out = cv2.dilate(out.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))).astype(bool)
    if ignore is not None:
        out = out | ignore
    return out
