"""benchmarks/real_data.py's C3VDv3 preview converter, on a synthetic six-panel video with known content."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.io import read_image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import real_data  # noqa: E402 - found through the sys.path entry added just above


def _spot_frame(x: float, y: float) -> np.ndarray:
    """``[1080, 1350, 3]`` uint8: a dim background, a bright Gaussian spot (sigma 60 px) centred at native (x, y)."""
    u = np.arange(1350)[None, :] + 0.5
    v = np.arange(1080)[:, None] + 0.5
    spot = 40 + 200 * np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 60.0**2))
    return np.repeat(np.clip(spot, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(image: np.ndarray) -> tuple[float, float]:
    weight = np.clip(image[..., 0].astype(np.float64) - 60, 0, None)
    v, u = np.mgrid[: image.shape[0], : image.shape[1]] + 0.5
    return float((weight * u).sum() / weight.sum()), float((weight * v).sum() / weight.sum())


@pytest.mark.slow
def test_preview_converter_drops_repeats_and_restores_the_native_geometry(tmp_path: Path) -> None:
    """Five distinct native frames (a spot moving right), each squeezed into the colour panel of a 2678x448
    composite (independently, with cv2.resize) and repeated 3-5 times as in the 60 fps preview; the converter
    must keep exactly five frames and put the spot back where it was in native pixels."""
    import av
    import cv2

    spots = [(300.0 + 150 * i, 420.0 + 60 * i) for i in range(5)]
    repeats = [3, 4, 5, 4, 3]
    video = tmp_path / "aligned_prev_final.mp4"
    with av.open(str(video), "w") as container:
        stream = container.add_stream("libx264", rate=60)
        stream.width, stream.height, stream.pix_fmt = 2678, 448, "yuv420p"
        stream.options = {"crf": "10"}
        for (x, y), n in zip(spots, repeats):
            composite = np.zeros((448, 2678, 3), np.uint8)
            # The six 1350x1080 panels side by side (colour first, the others black), squeezed to 2678x448.
            strip = np.zeros((1080, 8100, 3), np.uint8)
            strip[:, :1350] = _spot_frame(x, y)
            composite[:] = cv2.resize(strip, (2678, 448), interpolation=cv2.INTER_AREA)
            for _ in range(n):
                container.mux(stream.encode(av.VideoFrame.from_ndarray(composite, format="rgb24")))
        container.mux(stream.encode())

    record = real_data.convert("c3vd-preview", tmp_path, tmp_path / "out")
    assert record["frames"] == 5 and record["video_frames"] == sum(repeats)
    assert record["original_frame_numbers"] == list(np.cumsum([0, *repeats[:-1]]))
    natives = sorted((tmp_path / "out" / "native_frames").glob("*.png"))
    assert len(natives) == 5 and len(list((tmp_path / "out" / "frames").glob("*.png"))) == 5
    for path, (x, y) in zip(natives, spots):
        image = read_image(path)
        assert image.shape == (1080, 1350, 3)
        cx, cy = _centroid(image)
        assert abs(cx - x) < 1.5 and abs(cy - y) < 1.5  # a wrong panel scale moves it by tens of pixels
    camera = Camera.load(tmp_path / "out" / "camera.json")
    assert (camera.width, camera.height) == (1350, 1080)
    assert camera.fx == pytest.approx(767.386) and camera.cx == pytest.approx(679.054 + 0.5)
    mask = read_image(tmp_path / "out" / "reference_mask_native.png", grayscale=True) > 127
    # The cecum octagon, less the preview's last (grey codec) row: native rows from 1077.6 on.
    octagon = real_data.HAND_MASKS["c3vd-cecum-t1a"]()
    np.testing.assert_array_equal(mask[:1077], octagon[:1077])
    assert not mask[1078:].any() and octagon[1078:].any()


def test_preview_converter_refuses_another_video(tmp_path: Path) -> None:
    import av

    with av.open(str(tmp_path / "aligned_prev_final.mp4"), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        container.mux(stream.encode(av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="rgb24")))
        container.mux(stream.encode())
    with pytest.raises(SystemExit, match="2678x448"):
        real_data.convert("c3vd-preview", tmp_path, tmp_path / "out")


def test_kalia_converter_keeps_the_colour_half(tmp_path: Path) -> None:
    """colour | depth side by side (192 px each): the frames written are the left half, the mask the fitted circle."""
    import av

    with av.open(str(tmp_path / "colonoscopy.mp4"), "w") as container:
        stream = container.add_stream("libx264", rate=6)
        stream.width, stream.height, stream.pix_fmt = 384, 192, "yuv420p"
        stream.options = {"crf": "0"}
        for level in (60, 120, 180):
            frame = np.zeros((192, 384, 3), np.uint8)
            frame[:, :192] = level  # colour half
            frame[:, 192:] = 250  # the depth map beside it
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    record = real_data.convert("kalia-colonoscopy", tmp_path, tmp_path / "out")
    assert record["frames"] == 3 and not (tmp_path / "out" / "camera.json").exists()
    for i, level in enumerate((60, 120, 180)):
        image = read_image(tmp_path / "out" / "frames" / f"{i:06d}.png")
        assert image.shape == (192, 192, 3) and abs(float(image.mean()) - level) < 3
    mask = read_image(tmp_path / "out" / "reference_mask.png", grayscale=True) > 127
    # Circle centre (95.25, 96.0), r 110.6: the image centre is inside, the corners (distance ~135 px) are not,
    # and the stop clips every border (the middle of each edge is inside).
    assert mask[96, 96] and not mask[0, 0] and not mask[191, 191] and not mask[0, 191] and not mask[191, 0]
    assert mask[0, 95] and mask[191, 95] and mask[96, 0] and mask[96, 191]
