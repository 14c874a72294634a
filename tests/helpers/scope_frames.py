"""Synthetic scope frames (tissue texture inside a field-stop disc) and the ingest inputs made of
them (test_ingest.py, test_edges_exit.py, test_edges_camera.py, test_run_integrity.py, test_slam_autocalib.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.ingest import FieldStop
from arthrosplat.io import write_image

SCOPE_WIDTH, SCOPE_HEIGHT = 160, 120
DISC = FieldStop(cx=81.3, cy=58.7, radius=54.2)


def scope_frames(n: int, width: int = SCOPE_WIDTH, height: int = SCOPE_HEIGHT, disc: FieldStop = DISC, *,
                 dark_fraction: float = 0.0, seed: int = 0) -> np.ndarray:
    """``[n, H, W, 3]`` uint8: moving red tissue texture inside ``disc``, vignetting, noise, black outside.

    A ``dark_fraction`` of the frames is black or nearly so (scope against tissue, light off).
    """
    rng = np.random.default_rng(seed)
    u = np.arange(width) + 0.5 - disc.cx
    v = np.arange(height) + 0.5 - disc.cy
    r = np.hypot(u[None, :], v[:, None])
    inside = r < disc.radius
    vignette = 1.0 - 0.55 * (r / disc.radius) ** 2
    frames = np.empty((n, height, width, 3), dtype=np.uint8)
    for i in range(n):
        coarse = rng.uniform(0.25, 1.0, size=(height // 10 + 2, width // 10 + 2)).astype(np.float32)
        texture = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
        gain = rng.uniform(0.6, 1.0)
        if rng.uniform() < dark_fraction:
            gain = float(rng.choice([0.0, 0.02, 0.06]))
        shade = (texture * vignette * inside * gain)[..., None] * np.array([235.0, 125.0, 95.0])
        frames[i] = np.clip(shade + rng.normal(0.0, 2.5, shade.shape), 0, 255).astype(np.uint8)
    return frames


def write_folder(folder: Path, frames: np.ndarray, suffix: str = ".png") -> Path:
    """Write ``frames [n, H, W, 3]`` uint8 as ``frame_<i><suffix>`` images in ``folder``; returns ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        write_image(folder / f"frame_{i}{suffix}", frame)  # unpadded: natural sort must order them
    return folder


def write_camera(path: Path, camera: Camera) -> Path:
    """Save ``camera`` as ``camera.json`` at ``path``; returns ``path``."""
    camera.save(path)
    return path


def default_camera(distortion: tuple[float, ...] = ()) -> Camera:
    """Intrinsics of the ``SCOPE_WIDTH`` × ``SCOPE_HEIGHT`` scope frames (px), optional OpenCV distortion."""
    return Camera(SCOPE_WIDTH, SCOPE_HEIGHT, 140.0, 141.0, 80.5, 60.25, distortion)
