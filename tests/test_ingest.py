"""The ingest stage: inputs, frame selection, intrinsics, undistortion, field-stop mask, bad input."""

from __future__ import annotations

import dataclasses
import json
import math
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.ingest import (
    FieldStop,
    IngestConfig,
    detect_field_stop,
    detect_fov_mask,
    load_frames,
    load_mask,
    main,
    read_frames_index,
)
from arthrosplat.ingest.mask import brightness_statistic
from arthrosplat.ingest.source import FrameRange, natural_key
from arthrosplat.io import read_image, write_image, write_json
from arthrosplat.options import ConfigError
from arthrosplat.run import RunPaths

from helpers.scope_frames import DISC, default_camera, scope_frames, write_camera, write_folder
from helpers.scope_frames import SCOPE_HEIGHT as H
from helpers.scope_frames import SCOPE_WIDTH as W

# --------------------------------------------------------------------------- synthetic inputs

def write_lossless_video(path: Path, frames: np.ndarray, fps: int = 30) -> Path:
    """H.264 in RGB with crf 0 (libx264rgb): mathematically lossless, so decoded frames equal ``frames``."""
    import av

    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264rgb", rate=Fraction(fps))
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "rgb24"
        stream.options = {"crf": "0", "preset": "ultrafast"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture()
def folder_input(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    frames = scope_frames(12, dark_fraction=0.25)
    folder = write_folder(tmp_path / "images", frames)
    camera = write_camera(tmp_path / "camera.json", default_camera())
    return folder, camera, frames


# --------------------------------------------------------------------------- video vs folder

def test_video_and_folder_inputs_give_the_same_frames(tmp_path: Path) -> None:
    frames = scope_frames(10, dark_fraction=0.2, seed=1)
    folder = write_folder(tmp_path / "images", frames)
    video = write_lossless_video(tmp_path / "scope.mp4", frames, fps=30)
    camera = write_camera(tmp_path / "camera.json", default_camera((-0.12, 0.02, 0.001, -0.001, 0.0)))

    runs = {}
    for name, source in (("folder", folder), ("video", video)):
        paths = RunPaths(tmp_path / f"run_{name}")
        main(IngestConfig(str(source), str(camera), frames="1:9:2", long_side=96, fps=30), paths)
        runs[name] = paths

    idx_f, img_f = load_frames(runs["folder"])
    idx_v, img_v = load_frames(runs["video"])
    np.testing.assert_array_equal(idx_f, [1, 3, 5, 7])
    np.testing.assert_array_equal(idx_v, idx_f)
    np.testing.assert_array_equal(img_v, img_f)  # lossless video: identical, not merely close
    np.testing.assert_array_equal(load_mask(runs["video"]), load_mask(runs["folder"]))
    assert Camera.load(runs["video"].camera) == Camera.load(runs["folder"].camera)
    video_index, folder_index = read_frames_index(runs["video"]), read_frames_index(runs["folder"])
    assert video_index["source"]["kind"] == "video" and folder_index["source"]["kind"] == "images"
    assert video_index["fps"] == pytest.approx(30.0)
    assert video_index["timestamps"] == pytest.approx([1 / 30, 3 / 30, 5 / 30, 7 / 30])
    assert video_index["source"]["frame_count"] == folder_index["source"]["frame_count"] == 10


def test_frames_are_written_by_input_index(tmp_path: Path, folder_input) -> None:
    folder, camera, frames = folder_input
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(camera), frames="3:11:4", long_side=0, undistort=False), paths)
    assert sorted(p.name for p in paths.frames_dir.iterdir()) == ["000003.png", "000007.png"]
    # Native size, no distortion: the frames are the inputs themselves.
    np.testing.assert_array_equal(read_image(paths.frame_png(7)), frames[7])
    index = read_frames_index(paths)
    assert index["fps"] == 25.0  # an image folder's default rate
    assert index["timestamps"] == pytest.approx([3 / 25, 7 / 25])


def test_natural_sort_of_image_names() -> None:
    names = ["f10.png", "f2.png", "F1.png", "f0002b.png"]
    assert sorted(names, key=natural_key) == ["F1.png", "f2.png", "f0002b.png", "f10.png"]


# --------------------------------------------------------------------------- frame selection

@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        (None, list(range(12))),
        ("2:7", [2, 3, 4, 5, 6]),
        ("::3", [0, 3, 6, 9]),
        ("5:", list(range(5, 12))),
        (":4", [0, 1, 2, 3]),
        ("1:12:4", [1, 5, 9]),
        ("-3:", [9, 10, 11]),
        (" 0 : 12 : 5 ", [0, 5, 10]),
    ],
)
def test_frame_range_follows_python_slices(spec: str | None, expected: list[int]) -> None:
    selected = FrameRange.parse(spec).resolve(12)
    assert selected.dtype == np.int64
    assert selected.tolist() == expected
    if spec is not None:
        assert expected == eval(f"list(range(12))[{spec}]")  # Python's own slicing agrees


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("abc", "malformed"),
        ("1-5", "malformed"),
        ("1:2:3:4", "malformed"),
        ("1.5:3", "malformed"),
        ("::0", "STEP must be a positive"),
        ("::-1", "STEP must be a positive"),
        ("0:13", "out of bounds: STOP=13"),
        ("12:", "out of bounds: START=12"),
        ("-13:", "out of bounds: START=-13"),
        ("5:5", "selects no frames"),
        ("8:3", "selects no frames"),
    ],
)
def test_bad_frame_ranges_are_refused(spec: str, message: str) -> None:
    with pytest.raises(ArthrosplatError, match=message):
        FrameRange.parse(spec).resolve(12)


class _CountingContainer:
    """Wraps a PyAV container and counts the frames decoded from it."""

    decoded = 0

    def __init__(self, container) -> None:
        self._container = container

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self._container.close()

    def __getattr__(self, name: str):
        return getattr(self._container, name)

    def decode(self, *args, **kwargs):
        for frame in self._container.decode(*args, **kwargs):
            _CountingContainer.decoded += 1
            yield frame


def test_video_selection_gives_exactly_those_frames_and_stops_decoding(tmp_path: Path, monkeypatch) -> None:
    """A range inside a video (MKV: no frame count in the container, it is counted)."""
    import av

    frames = scope_frames(8, seed=4)
    video = write_lossless_video(tmp_path / "v.mkv", frames)
    camera = write_camera(tmp_path / "camera.json", default_camera())
    paths = RunPaths(tmp_path / "run")
    real_open = av.open
    monkeypatch.setattr(av, "open", lambda *a, **k: _CountingContainer(real_open(*a, **k)))
    main(IngestConfig(str(video), str(camera), frames="2:5", long_side=0), paths)
    assert _CountingContainer.decoded == 5  # frames 0..4: nothing after the last selected one
    indices, images = load_frames(paths)
    assert indices.tolist() == [2, 3, 4]
    np.testing.assert_array_equal(images, frames[2:5])


# --------------------------------------------------------------------------- intrinsics and resizing

def smooth_pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth grey pattern over normalised image coordinates (``x = X/Z``, ``y = Y/Z``)."""
    return 128.0 + 90.0 * np.sin(2 * np.pi * x / 0.45 + 0.3) * np.cos(2 * np.pi * y / 0.5 - 0.2)


def render_pattern(camera: Camera) -> np.ndarray:
    """``[H, W, 3]`` uint8 image of :func:`smooth_pattern` seen by ``camera`` (with its distortion).

    Each pixel centre is taken back to normalised coordinates with ``cv2.undistortPoints`` iterated
    to convergence (the iterative inverse of the distortion model, a different routine from the undistortion maps).
    """
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    if camera.has_distortion:
        pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        normalised = cv2.undistortPoints(pixels, camera.K_opencv, np.asarray(camera.distortion), None, None, None,
                                         criteria).reshape(camera.height, camera.width, 2)
        x, y = normalised[..., 0], normalised[..., 1]
    else:
        x, y = (u + 0.5 - camera.cx) / camera.fx, (v + 0.5 - camera.cy) / camera.fy
    grey = np.clip(np.round(smooth_pattern(x, y)), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def ingest_single(tmp_path: Path, image: np.ndarray, camera: Camera, **options) -> RunPaths:
    folder = write_folder(tmp_path / "images", image[None])
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(write_camera(tmp_path / "camera.json", camera)), **options), paths)
    return paths


def test_intrinsics_are_scaled_with_the_image(tmp_path: Path) -> None:
    native = Camera(240, 120, 300.0, 310.0, 120.5, 59.5)
    paths = ingest_single(tmp_path, render_pattern(native), native, long_side=96)
    working = Camera.load(paths.camera)
    s = 96 / 240
    assert (working.width, working.height) == (96, 48)
    assert (working.fx, working.fy, working.cx, working.cy) == pytest.approx((300 * s, 310 * s, 120.5 * s, 59.5 * s))
    assert working.distortion == ()
    # The scaled K describes the resized pixels: the pattern rendered directly at working resolution
    # matches. Half a native pixel of offset in cx would leave errors of ~2 grey levels on average.
    _, images = load_frames(paths)
    expected = render_pattern(working).astype(float)
    error = np.abs(images[0].astype(float) - expected)
    assert error.mean() < 0.6 and error.max() <= 4


def test_portrait_input_scales_its_height(tmp_path: Path) -> None:
    native = Camera(90, 150, 120.0, 120.0, 45.0, 75.0)
    paths = ingest_single(tmp_path, render_pattern(native), native, long_side=60)
    working = Camera.load(paths.camera)
    assert (working.width, working.height) == (36, 60)
    assert (working.fx, working.fy, working.cx, working.cy) == pytest.approx((48.0, 48.0, 18.0, 30.0))
    assert load_frames(paths)[1].shape == (1, 60, 36, 3)


# --------------------------------------------------------------------------- undistortion

DISTORTION = (-0.28, 0.09, 0.002, -0.0015, -0.01)


@pytest.mark.parametrize("long_side", [0, 120])
def test_undistortion_gives_the_pinhole_image(tmp_path: Path, long_side: int) -> None:
    native = Camera(200, 160, 170.0, 171.0, 101.0, 79.0, DISTORTION)
    paths = ingest_single(tmp_path, render_pattern(native), native, long_side=long_side)
    working = Camera.load(paths.camera)
    assert working.distortion == ()
    scale = 1.0 if long_side == 0 else long_side / 200
    assert (working.fx, working.cx) == pytest.approx((170.0 * scale, 101.0 * scale))  # same K, scaled
    _, images = load_frames(paths)
    expected = render_pattern(working).astype(float)
    valid = load_mask(paths)  # no field stop in these frames: the pixels that see the native image
    error = np.abs(images[0].astype(float) - expected)[valid]
    assert valid.mean() > 0.95
    assert error.mean() < 0.8 and np.percentile(error, 99) < 3
    # The distorted input itself is far from the pinhole image: the check can fail.
    if long_side == 0:
        assert np.abs(render_pattern(native).astype(float) - expected)[valid].mean() > 10


def test_no_undistort_keeps_the_distortion(tmp_path: Path) -> None:
    native = Camera(200, 160, 170.0, 171.0, 101.0, 79.0, DISTORTION)
    image = render_pattern(native)
    paths = ingest_single(tmp_path, image, native, long_side=100, undistort=False)
    working = Camera.load(paths.camera)
    assert working.distortion == DISTORTION
    _, images = load_frames(paths)
    np.testing.assert_array_equal(images[0], cv2.resize(image, (100, 80), interpolation=cv2.INTER_AREA))
    assert read_frames_index(paths)["working"]["undistorted"] is False


# --------------------------------------------------------------------------- field-stop mask

@pytest.mark.parametrize(
    ("disc", "dark_fraction"),
    [
        (DISC, 0.0),
        (DISC, 0.5),
        (DISC, 0.8),  # most frames dark, a few lit ones suffice
        (FieldStop(78.0, 64.0, 71.0), 0.3),  # cut by the top and bottom borders
        (FieldStop(95.0, 52.0, 38.0), 0.3),  # small and off-centre
    ],
)
def test_mask_detection_finds_a_known_disc(disc: FieldStop, dark_fraction: float) -> None:
    frames = scope_frames(24, disc=disc, dark_fraction=dark_fraction, seed=7)
    truth = disc.mask(W, H)
    assert iou(detect_fov_mask(frames), truth) >= 0.98
    circle = detect_field_stop(frames)
    assert abs(circle.cx - disc.cx) < 0.5 and abs(circle.cy - disc.cy) < 0.5 and abs(circle.radius - disc.radius) < 0.5


@pytest.mark.parametrize("count", [1, 5, 48, 120])
@pytest.mark.parametrize("percentile", [0.0, 50.0, 90.0, 100.0])
def test_brightness_statistic_is_the_per_pixel_percentile(count: int, percentile: float) -> None:
    frames = np.random.default_rng(count).integers(0, 256, size=(count, 9, 11, 3), dtype=np.uint8)
    rank = math.ceil(percentile / 100 * (count - 1))
    expected = np.sort(frames.max(axis=3), axis=0)[rank]
    np.testing.assert_array_equal(brightness_statistic(frames, percentile), expected)


def test_mask_detection_finds_a_tiny_disc() -> None:
    """A disc covering a twentieth of the image (r = 18 px: there IoU 0.98 would need 0.2 px)."""
    disc = FieldStop(60.0, 70.0, 18.0)
    circle = detect_field_stop(scope_frames(24, disc=disc, dark_fraction=0.3, seed=7))
    assert math.hypot(circle.cx - disc.cx, circle.cy - disc.cy) < 0.5 and abs(circle.radius - disc.radius) < 0.5


def test_mask_detection_resists_flashes_notches_and_dark_rim_tissue() -> None:
    frames = scope_frames(30, dark_fraction=0.3, seed=3)
    frames[0] = 255  # a blown-out frame (a per-pixel maximum would see no black at all)
    frames[:, 40:70, 110:150] //= 8  # dark tissue at the rim in every frame
    frames[:, 54:62, 22:32] = 0  # an orientation notch in the field stop
    assert iou(detect_fov_mask(frames), DISC.mask(W, H)) >= 0.98


def test_mask_detection_without_a_field_stop_keeps_every_pixel() -> None:
    rng = np.random.default_rng(0)
    coarse = rng.uniform(40, 255, size=(5, 12, 16)).astype(np.float32)
    frames = np.stack([cv2.resize(c, (W, H), interpolation=cv2.INTER_CUBIC) for c in coarse])
    frames = np.repeat(np.clip(frames, 0, 255).astype(np.uint8)[..., None], 3, axis=3)
    assert detect_field_stop(frames) is None
    assert detect_fov_mask(frames).all()
    assert detect_fov_mask(np.zeros((3, H, W, 3), dtype=np.uint8)).all()  # all black: nothing to go on


def test_mask_is_warped_like_the_frames(tmp_path: Path) -> None:
    native = default_camera(DISTORTION)
    frames = scope_frames(16, dark_fraction=0.3, seed=5)
    folder = write_folder(tmp_path / "images", frames)
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(write_camera(tmp_path / "camera.json", native)), long_side=120), paths)
    working = Camera.load(paths.camera)
    # Independent check: every working pixel's ray projected into the native, distorted image
    # with cv2.projectPoints lands inside the native disc.
    rays = working.pixel_rays().reshape(-1, 3)
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), native.K, np.asarray(native.distortion))
    projected = projected.reshape(working.height, working.width, 2)
    expected = np.hypot(projected[..., 0] - DISC.cx, projected[..., 1] - DISC.cy) < DISC.radius
    mask = load_mask(paths)
    assert mask.shape == (working.height, working.width) and mask.dtype == bool
    assert iou(mask, expected) >= 0.98
    info = read_frames_index(paths)["mask"]
    assert info["source"] == "detected"
    assert info["circle_native_px"]["radius"] == pytest.approx(DISC.radius, abs=0.5)


def test_override_mask_is_used(tmp_path: Path, folder_input) -> None:
    folder, camera, _ = folder_input
    override = np.zeros((H, W), dtype=np.uint8)
    override[20:100, 30:130] = 255
    write_image(tmp_path / "override.png", override)
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(camera), long_side=80, mask=str(tmp_path / "override.png")), paths)
    expected = np.zeros((60, 80), dtype=bool)
    expected[10:50, 15:65] = True
    np.testing.assert_array_equal(load_mask(paths), expected)
    assert read_frames_index(paths)["mask"]["source"] == "override"


@pytest.fixture(scope="module")
def tiny_phantom(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A few frames of the phantom (coarse mesh, small images: seconds, not minutes)."""
    from arthrosplat.phantom import PhantomConfig, generate

    out = tmp_path_factory.mktemp("phantom")
    generate(out, PhantomConfig(frames=6, width=160, height=128, voxel_mm=1.0, seed=2))
    return out


def test_mask_detection_matches_the_phantom_field_stop(tmp_path: Path, tiny_phantom: Path) -> None:
    truth = read_image(tiny_phantom / "gt" / "fov_mask.png", grayscale=True) > 127
    frames = np.stack([read_image(p) for p in sorted((tiny_phantom / "frames").glob("*.png"))])
    assert iou(detect_fov_mask(frames), truth) >= 0.98
    # As a user runs it: from the (lossy H.264) video, through the whole stage.
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(tiny_phantom / "video.mp4"), str(tiny_phantom / "camera.json"), long_side=0), paths)
    assert iou(load_mask(paths), truth) >= 0.98
    assert read_frames_index(paths)["mask"]["source"] == "detected"


def test_phantom_video_and_frames_agree_within_codec_loss(tmp_path: Path, tiny_phantom: Path) -> None:
    """The phantom's video is H.264 (crf 18, 4:2:0) of its PNG frames: ingested, they agree to
    codec loss. Measured: mean |diff| 3.1 grey levels, PSNR 36 dB here (2.1 and 39 dB on the 384x320
    phantom), against 28 dB between neighbouring frames; the bounds leave room for changes to the
    phantom's noise, and a shifted or wrong frame breaks them."""
    runs = {}
    for name, source in (("video", tiny_phantom / "video.mp4"), ("frames", tiny_phantom / "frames")):
        runs[name] = RunPaths(tmp_path / name)
        main(IngestConfig(str(source), str(tiny_phantom / "camera.json"), frames="1:6:2", long_side=128), runs[name])
    idx_v, img_v = load_frames(runs["video"])
    idx_f, img_f = load_frames(runs["frames"])
    assert idx_v.tolist() == idx_f.tolist() == [1, 3, 5]
    inside = load_mask(runs["frames"])
    diff = img_v.astype(float)[:, inside] - img_f.astype(float)[:, inside]
    psnr = 10 * np.log10(255.0**2 / np.mean(diff**2))
    assert np.abs(diff).mean() < 5.0 and psnr > 32.0
    shifted = img_v.astype(float)[1:, inside] - img_f.astype(float)[:-1, inside]  # the check can fail
    assert 10 * np.log10(255.0**2 / np.mean(shifted**2)) < psnr - 3


# --------------------------------------------------------------------------- resume

def test_rerun_is_skipped_unless_something_changed(tmp_path: Path, folder_input) -> None:
    folder, camera, _ = folder_input
    paths = RunPaths(tmp_path / "run")
    conf = IngestConfig(str(folder), str(camera), frames="0:6", long_side=80)
    assert main(conf, paths)["skipped"] is False
    later = paths.stage_record("slam")
    write_json(later, {})  # as the project writes a record: one the user put there is never deleted
    assert main(conf, paths)["skipped"] is True
    assert later.exists()
    assert main(conf, paths, force=True)["skipped"] is False
    assert not later.exists()  # later stages depend on the frames: their records go
    result = main(dataclasses.replace(conf, frames="2:4"), paths)
    assert result["skipped"] is False
    assert sorted(p.name for p in paths.frames_dir.iterdir()) == ["000002.png", "000003.png"]  # no stale frames
    assert load_frames(paths)[0].tolist() == [2, 3]


def test_load_frames_subset(tmp_path: Path, folder_input) -> None:
    folder, camera, _ = folder_input
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(camera), frames="0:8:2", long_side=80), paths)
    indices, images = load_frames(paths, [6, 2])
    assert indices.tolist() == [6, 2] and images.shape == (2, 60, 80, 3) and images.dtype == np.uint8
    with pytest.raises(ArthrosplatError, match=r"frame\(s\) \[3\] were not ingested"):
        load_frames(paths, [3])
    with pytest.raises(ArthrosplatError, match="run `arthrosplat ingest` first"):
        load_frames(RunPaths(tmp_path / "empty"))


# --------------------------------------------------------------------------- bad input

def _camera_json(tmp_path: Path, data) -> str:
    path = tmp_path / "bad_camera.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


def test_bad_inputs_name_their_problem(tmp_path: Path, folder_input) -> None:
    folder, camera, _ = folder_input
    run = RunPaths(tmp_path / "run")

    def fails(conf: IngestConfig, message: str) -> None:
        with pytest.raises(ArthrosplatError, match=message):
            main(conf, run)

    good = {"width": W, "height": H, "fx": 100, "fy": 100, "cx": 80, "cy": 60}
    fails(IngestConfig(str(tmp_path / "missing.mp4"), str(camera)), "input not found: .*missing.mp4")
    (tmp_path / "garbage.mp4").write_bytes(b"not a video" * 50)
    fails(IngestConfig(str(tmp_path / "garbage.mp4"), str(camera)), "cannot read video .*garbage.mp4")
    (tmp_path / "notes.txt").write_text("hello")
    fails(IngestConfig(str(tmp_path / "notes.txt"), str(camera)), "neither a folder nor a video")
    empty = tmp_path / "empty_folder"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    fails(IngestConfig(str(empty), str(camera)), "contains no images")
    fails(IngestConfig(str(folder), str(tmp_path / "nope.json")), "camera file not found: .*nope.json")
    fails(IngestConfig(str(folder), _camera_json(tmp_path, {"width": W, "height": H, "fx": 1})),
          "missing key\\(s\\) fy, cx, cy")
    fails(IngestConfig(str(folder), _camera_json(tmp_path, {**good, "fx": "wide"})), "key fx = 'wide' is not a number")
    fails(IngestConfig(str(folder), _camera_json(tmp_path, "{not json")), "not valid JSON")
    fails(IngestConfig(str(folder), _camera_json(tmp_path, {**good, "width": 320, "height": 240})),
          f"is for 320x240 but the input .* is {W}x{H}")
    fails(IngestConfig(str(folder), str(camera), frames="5:40"), "out of bounds: STOP=40 .* 12 frame")
    fails(IngestConfig(str(folder), str(camera), frames="4:4"), "selects no frames")
    fails(IngestConfig(str(folder), str(camera), frames="1..5"), "malformed")
    for bad, message in (({"long_side": -5}, "--long-side must be positive"),
                         ({"fps": 0}, "--fps 0 must be a finite, positive frame rate")):
        with pytest.raises(ConfigError, match=message):  # refused when built: a ValueError and a user error
            IngestConfig(str(folder), str(camera), **bad)
    write_image(tmp_path / "small_mask.png", np.full((10, 10), 255, dtype=np.uint8))
    fails(IngestConfig(str(folder), str(camera), mask=str(tmp_path / "small_mask.png")),
          "mask .*small_mask.png is 10x10 but the input is 160x120")
    write_image(tmp_path / "black_mask.png", np.zeros((H, W), dtype=np.uint8))
    fails(IngestConfig(str(folder), str(camera), mask=str(tmp_path / "black_mask.png")), "black everywhere")
    fails(IngestConfig(str(folder), str(camera), mask=str(tmp_path / "no_mask.png")), "image not found")
    with pytest.raises(ArthrosplatError, match="exists and is not a folder"):
        main(IngestConfig(str(folder), str(camera)), RunPaths(tmp_path / "notes.txt"))


def test_images_of_differing_sizes_are_refused(tmp_path: Path) -> None:
    frames = scope_frames(4)
    folder = write_folder(tmp_path / "images", frames)
    write_image(folder / "frame_2.png", frames[2][:100, :150])
    camera = write_camera(tmp_path / "camera.json", default_camera())
    with pytest.raises(ArthrosplatError, match="differing sizes: image .*frame_2.png is 150x100"):
        main(IngestConfig(str(folder), str(camera)), RunPaths(tmp_path / "run"))
    assert not RunPaths(tmp_path / "run").stage_record("ingest").exists()


def test_video_without_decodable_frames_is_refused(tmp_path: Path) -> None:
    """A container that promises frames whose data is gone: zero frames decoded."""
    import av

    path = tmp_path / "cut.mp4"
    with av.open(str(path), mode="w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream("libx264", rate=Fraction(25))
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for frame in scope_frames(4):
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"mdat") + 8])  # header kept, every frame's data cut off
    camera = write_camera(tmp_path / "camera.json", default_camera())
    with pytest.raises(ArthrosplatError, match="no frames could be decoded from video .*cut.mp4"):
        main(IngestConfig(str(path), str(camera)), RunPaths(tmp_path / "run"))


def test_non_positive_camera_values_are_refused(tmp_path: Path, folder_input) -> None:
    folder, _, _ = folder_input
    bad = {"width": W, "height": H, "fx": -100, "fy": 100, "cx": 80, "cy": 60}
    with pytest.raises(ArthrosplatError, match="key fx = -100 must be a positive focal length"):
        main(IngestConfig(str(folder), _camera_json(tmp_path, bad)), RunPaths(tmp_path / "run"))
