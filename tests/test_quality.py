"""Bad-frame detection (``ingest/quality.py``): blurred frames among sharp ones, at ingest."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.ingest import IngestConfig, main, read_frames_index
from arthrosplat.ingest.quality import (
    BAD_RATIO,
    WINDOW,
    assess_frames,
    relative_sharpness,
)
from arthrosplat.io import write_image
from arthrosplat.run import RunPaths

H, W = 120, 160


def textured_sequence(n: int, blurred: set[int], seed: int = 0) -> np.ndarray:
    """``[n, H, W, 3]`` uint8: a red texture panning across a disc, ``blurred`` frames smeared by
    a 9 px linear kernel, sensor noise (σ = 2 grey levels) on all."""
    rng = np.random.default_rng(seed)
    size = (W + 4 * n, H)
    # Octaves of detail from 16 px down to 2 px, as tissue texture has (not per-pixel white noise:
    # that is sensor noise).
    texture = np.full((H, size[0]), 0.55, np.float32)
    for cell in (16, 8, 4, 2):
        layer = rng.uniform(-0.12, 0.12, size=(H // cell + 1, size[0] // cell + 1)).astype(np.float32)
        texture += cv2.resize(layer, size, interpolation=cv2.INTER_CUBIC)
    texture = np.clip(texture, 0, 1)
    u = np.arange(W) + 0.5 - W / 2
    v = np.arange(H) + 0.5 - H / 2
    inside = np.hypot(u[None, :], v[:, None]) < 55
    kernel = np.zeros((9, 9), np.float32)
    kernel[4, :] = 1.0 / 9.0
    frames = np.empty((n, H, W, 3), np.uint8)
    for i in range(n):
        view = texture[:, 4 * i:4 * i + W]
        if i in blurred:
            view = cv2.filter2D(view, -1, kernel, borderType=cv2.BORDER_REFLECT)
        rgb = view[..., None] * np.array([230.0, 120.0, 90.0]) * inside[..., None]
        noisy = rgb + rng.normal(0, 2.0, rgb.shape) * inside[..., None]
        frames[i] = np.clip(noisy, 1, 255).astype(np.uint8) * inside[..., None].astype(np.uint8)
    return frames


def test_relative_sharpness_is_the_ratio_to_the_neighbours_median() -> None:
    rng = np.random.default_rng(1)
    values = rng.uniform(10, 100, size=25)
    got = relative_sharpness(values)
    for i in range(25):
        lo, hi = max(0, i - WINDOW), min(25, i + WINDOW + 1)
        neighbours = [values[j] for j in range(lo, hi) if j != i]
        assert got[i] == pytest.approx(values[i] / np.median(neighbours))
    assert relative_sharpness(np.array([5.0]))[0] == 1.0


def test_blurred_frames_are_found(tmp_path: Path) -> None:
    blurred = {4, 11, 12, 20}
    frames = textured_sequence(24, blurred)
    for i, frame in enumerate(frames):
        write_image(tmp_path / f"{i:06d}.png", frame)
    valid = frames.max(axis=(0, 3)) > 0
    result = assess_frames(tmp_path, np.arange(24), valid)
    assert result["bad_frames"] == sorted(blurred)
    quality = np.array(result["quality"])
    sharp = np.setdiff1d(np.arange(24), sorted(blurred))
    assert quality[sharp].min() > BAD_RATIO + 0.15
    assert quality[sorted(blurred)].max() < BAD_RATIO


def test_ingest_records_quality_and_bad_frames(tmp_path: Path) -> None:
    frames = textured_sequence(16, {5, 9})
    folder = tmp_path / "images"
    for i, frame in enumerate(frames):
        write_image(folder / f"{i:06d}.png", frame)
    Camera(W, H, 140.0, 140.0, W / 2, H / 2).save(tmp_path / "camera.json")
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(folder), str(tmp_path / "camera.json"), frames="1:", long_side=0), paths)
    index = read_frames_index(paths)
    assert index["bad_frames"] == [5, 9]
    assert len(index["quality"]) == len(index["indices"]) == 15


@pytest.mark.slow
def test_phantom_blurred_frames_are_the_bad_frames(tmp_path: Path) -> None:
    from arthrosplat.phantom import PhantomConfig, generate

    generate(tmp_path / "ph", PhantomConfig(frames=30, width=192, height=160, fps=10.0, seed=1,
                                           blurred_frames=0.15, instruments=True))
    truth = json.loads((tmp_path / "ph" / "gt" / "blurred_frames.json").read_text())["frames"]
    paths = RunPaths(tmp_path / "run")
    main(IngestConfig(str(tmp_path / "ph" / "frames"), str(tmp_path / "ph" / "camera.json"), long_side=192), paths)
    assert read_frames_index(paths)["bad_frames"] == truth
