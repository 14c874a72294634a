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
