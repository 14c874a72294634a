"""The field-stop detector on the committed real clips, against their hand-made masks (issue 13: IoU >= 0.97)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arthrosplat.ingest.mask import detect_field_of_view
from arthrosplat.io import read_image

DATA = Path(__file__).resolve().parents[1] / "benchmarks" / "data" / "real"


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / np.logical_or(a, b).sum())


def _surgt_left() -> np.ndarray:
    import av

    with av.open(str(DATA / "surgt-left" / "video.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return np.stack([f[:, : f.shape[1] // 2] for f in frames])


def _open_cas() -> np.ndarray:
    return read_image(DATA / "open-cas-liver" / "Stereo_SD_d_complete_22_IMG_left.png")[None]


@pytest.mark.parametrize(("name", "frames", "kind"), [
    ("surgt-left", _surgt_left, "none"),  # a full-frame picture: no field stop, every pixel inside
    ("open-cas-liver", _open_cas, "ellipse"),  # PAL: a round stop through non-square pixels; soft, dim rim
])
def test_detector_matches_the_hand_made_mask(name: str, frames, kind: str) -> None:
    truth = read_image(DATA / name / "reference_mask.png", grayscale=True) > 127
    fov = detect_field_of_view(frames())
    assert fov.kind == kind
    assert fov.mask().shape == truth.shape
    assert iou(fov.mask(), truth) >= 0.97


def test_real_tissue_behind_an_off_centre_clipped_soft_stop() -> None:
    """The in-vivo case of issue 13 rebuilt on real pixels: SurgT's tissue seen through an
    off-centre field stop clipped flat by the top and bottom borders, with a soft rim (Gaussian
    edge, 4 px), a dark noisy surround, a burned-in caption and JPEG compression; the circle is
    the exact truth."""
    import cv2
    from scipy.special import erf

    frames = _surgt_left()
    height, width = frames.shape[1:3]
    cx, cy, r = 700.3, 498.6, 560.0
    u = np.arange(width)[None, :] + 0.5
    v = np.arange(height)[:, None] + 0.5
    coverage = 0.5 * (1 + erf((r - np.hypot(u - cx, v - cy)) / (np.sqrt(2) * 4.0)))
    rng = np.random.default_rng(0)
    out = []
    for frame in frames:
        image = frame * coverage[..., None] + 6.0 + rng.normal(0, 2.0, frame.shape)
        image = np.clip(image, 0, 255).astype(np.uint8)
        cv2.putText(image, "OR 3  2026-12-15", (20, 60), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
        _, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 50])
        out.append(cv2.imdecode(data, cv2.IMREAD_COLOR))
    fov = detect_field_of_view(np.stack(out))
    assert fov.kind == "circle"
    assert abs(fov.circle.radius - r) < 1.5 and np.hypot(fov.circle.cx - cx, fov.circle.cy - cy) < 1.5
    assert iou(fov.mask(), np.hypot(u - cx, v - cy) < r) >= 0.99
