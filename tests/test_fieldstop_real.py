"""The field-stop detector on the committed real clips, against their hand-made masks (issue 13: IoU >= 0.97)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.ingest.mask import detect_field_of_view
from arthrosplat.io import read_image

DATA = Path(__file__).resolve().parents[1] / "benchmarks" / "data" / "real"


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / np.logical_or(a, b).sum())


@cache
def _surgt_left() -> np.ndarray:
    """The committed SurgT clip's left view ``[10, 1024, 1280, 3]`` uint8 (decoded once; do not modify)."""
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

    frames = _surgt_left()[::2]  # five frames: enough for the statistic, and quick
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


@pytest.mark.slow
def test_committed_clips_convert_to_the_input_layout(tmp_path: Path) -> None:
    """benchmarks/real_data.py on the committed clips: frames, camera (OpenCV centres + 0.5) and mask."""
    import json
    import sys

    sys.path.insert(0, str(DATA.parents[1]))
    import real_data
    from arthrosplat.camera import Camera

    surgt = real_data.convert("surgt-left", DATA / "surgt-left", tmp_path / "surgt")
    assert surgt["frames"] == 10 and len(list((tmp_path / "surgt" / "frames").glob("*.png"))) == 10
    camera = Camera.load(tmp_path / "surgt" / "camera.json")
    # calibration.yaml, M1 and D1 (read by eye from the file): fx 1035.30811, cx 596.955017, k3 1.82959007e-03.
    assert (camera.width, camera.height) == (1280, 1024)
    assert camera.fx == pytest.approx(1035.30811) and camera.cx == pytest.approx(596.955017 + 0.5)
    assert camera.cy == pytest.approx(520.410034 + 0.5) and camera.distortion[4] == pytest.approx(1.82959007e-03)
    first = read_image(tmp_path / "surgt" / "frames" / "000000.png")
    assert first.shape == (1024, 1280, 3)
    liver = real_data.convert("open-cas-liver", DATA / "open-cas-liver", tmp_path / "liver")
    camera = Camera.load(tmp_path / "liver" / "camera.json")
    assert camera.fx == pytest.approx(439.1244812012) and camera.cy == pytest.approx(308.6358642578 + 0.5)
    assert len(camera.distortion) == 5 and camera.distortion[0] == pytest.approx(-0.7391278148)
    np.testing.assert_array_equal(read_image(tmp_path / "liver" / "reference_mask.png", grayscale=True),
                                  read_image(DATA / "open-cas-liver" / "reference_mask.png", grayscale=True))
    record = json.loads((tmp_path / "liver" / "sequence.json").read_text())
    assert record["commit"] == "240b1fa" and "BSD-3" in record["licence"] and liver["frames"] == 1
