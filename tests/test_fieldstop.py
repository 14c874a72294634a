"""Field-of-view detection on what real scopes show: synthetic sequences with a known field of view.

Each case renders moving tissue texture inside a known region given by its signed distance (px,
positive inside), so that soft rims, clipping by the image border and non-circular stops have an
exact ground truth: the pixels whose centre has a positive distance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.ingest import IngestConfig, load_mask, read_frames_index
from arthrosplat.ingest.mask import (
    detect_field_of_view,
    detect_field_stop,
    detect_fov_mask,
    field_of_view_changes,
)
from arthrosplat.ingest.stage import main
from arthrosplat.io import write_image
from arthrosplat.run import RunPaths

W, H = 320, 240
Distance = Callable[[np.ndarray, np.ndarray], np.ndarray]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / np.logical_or(a, b).sum())


def circle_distance(cx: float, cy: float, r: float) -> Distance:
    return lambda u, v: r - np.hypot(u - cx, v - cy)


def ellipse_distance(cx: float, cy: float, a: float, b: float) -> Distance:
    # Radial distance scaled by the mean semi-axis: exact on the ellipse, close near it.
    return lambda u, v: (1.0 - np.hypot((u - cx) / a, (v - cy) / b)) * 0.5 * (a + b)


def polygon_distance(vertices: list[tuple[float, float]]) -> Distance:
    """Convex polygon, clockwise on screen (y down): distance to the nearest edge line, positive inside."""
    def distance(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.full(np.broadcast(u, v).shape, np.inf)
        for (x0, y0), (x1, y1) in zip(vertices, vertices[1:] + vertices[:1]):
            length = math.hypot(x1 - x0, y1 - y0)
            out = np.minimum(out, ((y1 - y0) * (u - x0) - (x1 - x0) * (v - y0)) / length)
        return out
    return distance


def truth_mask(distance: Distance, width: int = W, height: int = H) -> np.ndarray:
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    return distance(u[None, :], v[:, None]) > 0


def scope_sequence(distance: Distance, n: int = 12, width: int = W, height: int = H, *, rim_px: float = 0.6,
                   surround: float = 0.0, seed: int = 0) -> np.ndarray:
    """``[n, H, W, 3]`` uint8: red tissue texture (moving), vignetting and noise inside, ``surround`` grey outside.

    The rim is a Gaussian edge of ``rim_px`` (a soft rim for a few px); its midpoint is the boundary.
    """
    rng = np.random.default_rng(seed)
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    d = distance(u[None, :], v[:, None])
    from scipy.special import erf

    coverage = 0.5 * (1.0 + erf(d / (math.sqrt(2.0) * rim_px)))
    centre_distance = np.hypot(u[None, :] - width / 2, v[:, None] - height / 2)
    vignette = 1.0 - 0.45 * (centre_distance / centre_distance.max()) ** 2
    frames = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        coarse = rng.uniform(0.3, 1.0, size=(height // 16 + 2, width // 16 + 2)).astype(np.float32)
        texture = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        gain = rng.uniform(0.6, 1.0)
        lit = (texture * vignette * gain)[..., None] * np.array([235.0, 125.0, 95.0])
        image = coverage[..., None] * lit + (1.0 - coverage[..., None]) * surround
        frames[i] = np.clip(image + rng.normal(0.0, 2.5, image.shape), 0, 255).astype(np.uint8)
    return frames


def jpeg(frames: np.ndarray, quality: int) -> np.ndarray:
    out = np.empty_like(frames)
    for i, frame in enumerate(frames):
        ok, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        out[i] = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


# An off-centre disc larger than the image's height: clipped flat by the top and bottom borders,
# as on the 1920x1080 in-vivo recording of issue 13 (there 0.39 IoU with the old detector).
CLIPPED = (171.3, 113.8, 131.0)


def test_off_centre_circle_clipped_flat_by_the_border() -> None:
    cx, cy, r = CLIPPED
    frames = scope_sequence(circle_distance(cx, cy, r))
    fov = detect_field_of_view(frames)
    assert fov.kind == "circle"
    assert math.hypot(fov.circle.cx - cx, fov.circle.cy - cy) < 0.5 and abs(fov.circle.radius - r) < 0.5
    assert iou(fov.mask(), truth_mask(circle_distance(cx, cy, r))) >= 0.99


@pytest.mark.parametrize(("rim_px", "surround"), [(3.0, 0.0), (6.0, 0.0), (4.0, 28.0)])
def test_soft_rim_and_a_grey_surround(rim_px: float, surround: float) -> None:
    """A soft rim (Gaussian edge of several px) on black or on a non-black surround: the circle
    is its midpoint."""
    distance = circle_distance(150.2, 125.6, 98.0)
    fov = detect_field_of_view(scope_sequence(distance, rim_px=rim_px, surround=surround, seed=1))
    assert fov.kind == "circle"
    assert abs(fov.circle.radius - 98.0) < 1.0
    assert math.hypot(fov.circle.cx - 150.2, fov.circle.cy - 125.6) < 1.0
    assert iou(fov.mask(), truth_mask(distance)) >= 0.98


@pytest.mark.parametrize("quality", [30, 60])
def test_jpeg_noise_in_the_black_border(quality: int) -> None:
    distance = circle_distance(*CLIPPED)
    frames = jpeg(scope_sequence(distance, seed=2), quality)
    outside = ~truth_mask(distance)
    assert frames.max(axis=3)[:, outside].max() > 10  # the blocks really do lift the black
    fov = detect_field_of_view(frames)
    assert fov.kind == "circle" and iou(fov.mask(), truth_mask(distance)) >= 0.98


def test_overlays_outside_the_circle() -> None:
    """Burned-in text, a timestamp that changes and a logo in the black border, one of them
    touching the rim."""
    distance = circle_distance(160.0, 120.0, 100.0)
    frames = scope_sequence(distance, seed=3)
    for i, frame in enumerate(frames):
        cv2.putText(frame, "PATIENT 0042", (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        cv2.putText(frame, f"12:0{i % 10}:31", (228, 232), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1)
        cv2.rectangle(frame, (262, 8), (312, 30), (40, 200, 255), -1)  # a logo
        cv2.putText(frame, "LEFT", (236, 120), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)  # touches the rim
    fov = detect_field_of_view(frames)
    assert fov.kind == "circle"
    assert abs(fov.circle.radius - 100.0) < 0.7
    assert iou(fov.mask(), truth_mask(distance)) >= 0.98


@pytest.mark.parametrize("outward", [True, False])
def test_notch_marker(outward: bool) -> None:
    """A triangular orientation notch on the rim: bright and sticking out, or dark and cutting in."""
    cx, cy, r = 158.0, 121.0, 96.0
    frames = scope_sequence(circle_distance(cx, cy, r), seed=4)
    tip = (cx, cy - r - 9.0) if outward else (cx, cy - r + 10.0)
    triangle = np.array([[cx - 7, cy - r + (3 if outward else -3)], [cx + 7, cy - r + (3 if outward else -3)], tip])
    for frame in frames:
        cv2.fillPoly(frame, [np.round(triangle).astype(np.int32)], (200, 110, 90) if outward else (0, 0, 0))
    fov = detect_field_of_view(frames)
    assert fov.kind == "circle"
    assert abs(fov.circle.radius - r) < 0.7 and math.hypot(fov.circle.cx - cx, fov.circle.cy - cy) < 0.7


def test_rectangular_crop_is_a_polygon() -> None:
    """A video processor's rectangular crop with black bars: no circle, the rectangle itself."""
    rectangle = [(52.0, 14.0), (52.0, 226.0), (281.0, 226.0), (281.0, 14.0)]
    distance = polygon_distance(rectangle)
    fov = detect_field_of_view(jpeg(scope_sequence(distance, seed=5), 70))
    assert fov.kind == "polygon"
    assert iou(fov.mask(), truth_mask(distance)) >= 0.98


def test_octagonal_stop_is_a_polygon() -> None:
    """A disc cut by the frame and with its corners cut (as C3VD's Olympus processor shows it)."""
    octagon = [(60.0, 0.0), (0.0, 70.0), (0.0, 170.0), (60.0, 240.0), (260.0, 240.0), (320.0, 170.0),
               (320.0, 70.0), (260.0, 0.0)]
    distance = polygon_distance(octagon)
    fov = detect_field_of_view(scope_sequence(distance, seed=6))
    assert fov.kind == "polygon"
    assert iou(fov.mask(), truth_mask(distance)) >= 0.99


def test_round_stop_through_non_square_pixels_is_an_ellipse() -> None:
    """PAL 720x576 has non-square pixels: a round stop is an ellipse in pixel coordinates."""
    distance = ellipse_distance(158.0, 126.0, 104.0, 113.0)
    fov = detect_field_of_view(scope_sequence(distance, seed=7))
    assert fov.kind == "ellipse"
    assert abs(fov.ellipse.cx - 158.0) < 1.0 and abs(fov.ellipse.cy - 126.0) < 1.0
    assert sorted([fov.ellipse.a, fov.ellipse.b]) == pytest.approx([104.0, 113.0], abs=1.5)
    assert iou(fov.mask(), truth_mask(distance)) >= 0.98


def test_no_field_stop_with_dark_tissue_on_the_border() -> None:
    """A full-frame laparoscope image with a dark organ touching the border is no field stop."""
    frames = scope_sequence(lambda u, v: np.full(np.broadcast(u, v).shape, 100.0), seed=8)
    frames[:, :70, 120:200] //= 10  # a dark organ reaching the top border, in every frame
    fov = detect_field_of_view(frames)
    assert fov.kind == "none" and fov.mask().all()
    assert detect_field_stop(frames) is None and detect_fov_mask(frames).all()


def test_one_frame_is_enough() -> None:
    distance = circle_distance(*CLIPPED)
    fov = detect_field_of_view(scope_sequence(distance, n=1, seed=9))
    assert fov.kind == "circle" and iou(fov.mask(), truth_mask(distance)) >= 0.99


def test_a_zoom_half_way_is_reported() -> None:
    """The scope zooms after 12 frames: the stretches after it are reported as moved, none before."""
    before = scope_sequence(circle_distance(160.0, 120.0, 100.0), n=12, seed=10)
    after = scope_sequence(circle_distance(166.0, 118.0, 88.0), n=12, seed=11)
    frames = np.concatenate([before, after])
    indices = np.arange(100, 124)
    whole = detect_field_of_view(frames)
    segments = field_of_view_changes(frames, indices, whole, segments=4)
    assert [s["first"] for s in segments] == [100, 106, 112, 118]
    # Independent: each stretch's own truth against the whole fit.
    assert [s["moved"] for s in segments] == [False, False, True, True] or [s["moved"] for s in segments] == [
        True, True, False, False]
    steady = field_of_view_changes(before, indices[:12], detect_field_of_view(before), segments=3)
    assert len(steady) == 3 and not any(s["moved"] for s in steady) and min(s["iou"] for s in steady) > 0.99
    # A dark stretch (scope against tissue, light off) shows no field stop: reported, not "moved".
    dark = before.copy()
    dark[4:8] //= 40
    segments = field_of_view_changes(dark, indices[:12], detect_field_of_view(dark), segments=3)
    assert [s["kind"] for s in segments] == ["circle", "none", "circle"] and not any(s["moved"] for s in segments)


def _camera(path: Path, width: int, height: int) -> Path:
    from arthrosplat.camera import Camera

    Camera(width=width, height=height, fx=0.8 * width, fy=0.8 * width, cx=width / 2, cy=height / 2).save(path)
    return path


def test_ingest_records_the_field_of_view_and_its_check(tmp_path: Path) -> None:
    distance = polygon_distance([(52.0, 14.0), (52.0, 226.0), (281.0, 226.0), (281.0, 14.0)])
    frames = scope_sequence(distance, n=16, seed=12)
    folder = tmp_path / "images"
    folder.mkdir()
    for i, frame in enumerate(frames):
        write_image(folder / f"{i:03d}.png", frame)
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(_camera(tmp_path / "camera.json", W, H)), long_side=0), paths)
    info = read_frames_index(paths)["mask"]
    assert info["source"] == "detected" and info["kind"] == "polygon" and len(info["polygon_native_px"]) >= 4
    assert info["moved"] is False and len(info["segments"]) == 4 and all(s["iou"] > 0.99 for s in info["segments"])
    assert iou(load_mask(paths), truth_mask(distance)) >= 0.98
