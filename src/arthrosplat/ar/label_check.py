"""How sure a 3D label is in each frame, checked against that frame's own image (issue 25).

A 3D label (``ar.segment3d``) is rendered into every registered frame; most of those frames were
never prompted, so the label there is the model's inference. Two things say how far to trust it:

- **The model's own doubt**: pixels whose rendered weight is split between the label and the rest
  (``annotate.uncertain_band``, coverage between 0.2 and 0.8). A frame whose labelled area is
  mostly band is a guess.
- **The frame's image**: GrabCut (OpenCV) run in a band of ``CHECK_BAND_PX`` around the projected
  label's ½ contour — certain foreground deeper inside, certain background further outside, the
  band "probably" as the render says — decides the band from this frame's colour statistics and
  edges. Where the image agrees with the projection, GrabCut leaves it (IoU near 1); where the
  label's edge runs across uniform tissue or misses an image edge, GrabCut moves it, and the IoU
  between the two masks drops.

``confidence`` = (1 − band share) × image agreement, 1 for a frame where the label is neither
shown nor in doubt. The frame where one click helps most is the labelled frame of lowest
confidence (:func:`suggest_click_frame`) — the same hint the evaluation's click simulation gets
from the ground truth, here from the model and the images alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.ar.annotate import refine_edges, uncertain_band

#: Half-width (px) of the band around the projected contour that GrabCut re-decides for the check.
CHECK_BAND_PX = 3
#: A frame's label needs this many pixels (mask or band) to be checked against its image.
CHECK_MIN_PX = 30
#: Below this confidence the viewer suggests a click (the frame where the label is least sure).
SUGGEST_BELOW = 0.9


def image_agreement(
    image: np.ndarray, coverage: np.ndarray, valid: np.ndarray | None = None, band_px: int = CHECK_BAND_PX
) -> float:
    """IoU between the projected label (``coverage [H, W]`` ≥ ½) and GrabCut's decision of a
    ``band_px`` band around its contour in ``image [H, W, 3]`` uint8 RGB; 1 when the label is empty
    or fills the view (nothing to check)."""
    projected = np.asarray(coverage) >= 0.5
    if valid is not None:
        projected &= np.asarray(valid, dtype=bool)
    if not projected.any():
        return 1.0
    checked = refine_edges(image, coverage, band_px=band_px, iterations=2, valid=valid)
    union = np.count_nonzero(projected | checked)
    return float(np.count_nonzero(projected & checked) / union) if union else 1.0


def frame_confidence(
    image: np.ndarray, coverage: np.ndarray, valid: np.ndarray | None = None, min_px: int = CHECK_MIN_PX
) -> dict[str, Any]:
    """One frame's check of a label: ``{"confidence", "image_agreement", "uncertain_px"}``.

    Args:
        image: ``[H, W, 3]`` uint8 RGB frame; ``coverage``: ``[H, W]`` the label's share of each
            pixel's rendered weight (0..1); ``valid``: ``[H, W]`` bool field of view.
        min_px: a label smaller than this (mask and band together) is not checked against the image.

    Returns:
        ``confidence`` in 0..1 (``(1 − band share) × image_agreement``), ``image_agreement``
        (``None`` when not checked) and ``uncertain_px`` (the band's pixels).
    """
    coverage = np.asarray(coverage, dtype=np.float64)
    inside = np.ones(coverage.shape, bool) if valid is None else np.asarray(valid, dtype=bool)
    band = uncertain_band(coverage) & inside
    shown = (coverage >= 0.5) & inside
    area = int(np.count_nonzero(shown | band))
    if area == 0:
        return {"confidence": 1.0, "image_agreement": None, "uncertain_px": 0}
    certain = 1.0 - np.count_nonzero(band) / area
    agreement = image_agreement(image, coverage, valid) if area >= min_px and shown.any() else None
    confidence = certain * (1.0 if agreement is None else agreement)
    return {"confidence": float(confidence), "image_agreement": agreement, "uncertain_px": int(np.count_nonzero(band))}


def suggest_click_frame(rows: Sequence[dict[str, Any]], below: float = SUGGEST_BELOW) -> dict[str, Any] | None:
    """The ``visibility.json`` row (``frame``, ``visible_px``, ``confidence``) where one click helps
    most: the frame showing the label with the lowest confidence, when that is below ``below``;
    ``None`` when every shown frame is sure enough (or none has a confidence).

    >>> suggest_click_frame([{"frame": 3, "visible_px": 90, "confidence": 0.95},
    ...                      {"frame": 8, "visible_px": 40, "confidence": 0.6},
    ...                      {"frame": 9, "visible_px": 0, "confidence": 0.1}])["frame"]
    8
    """
    shown = [r for r in rows if r.get("visible_px", 0) > 0 and r.get("confidence") is not None]
    if not shown:
        return None
    worst = min(shown, key=lambda r: (float(r["confidence"]), -int(r["visible_px"])))
    return worst if float(worst["confidence"]) < below else None


def exported_suggestion(folder: Path) -> dict[str, Any] | None:
    """:func:`suggest_click_frame` on an exported label's ``folder/visibility.json`` (``None`` without one)."""
    import json

    path = Path(folder) / "visibility.json"
    try:
        rows = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return suggest_click_frame(rows) if isinstance(rows, list) else None
