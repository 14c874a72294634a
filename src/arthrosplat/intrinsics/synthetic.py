"""Synthetic board videos rendered through a known camera: the ground truth of ``calibrate-camera``.

Every output pixel is traced exactly through the lens: its sub-pixel sample positions are
undistorted to rays (``Camera.undistort_pixels``, iterated to 1e-12), each ray is intersected
with the board plane at the view's pose and the board's texture is looked up there
(``cv2.remap``). So the distortion in the picture is the model's, with no resampling of a
pinhole image. Used by the tests and ``benchmarks/calibration.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.intrinsics.board import Board

#: Sub-pixel samples per pixel along each axis (box-filtered): anti-aliased edges, unbiased corners.
_SUPERSAMPLE = 3


@dataclass(frozen=True)
class BoardPose:
    """``T_cam_board``: board-frame mm → camera-frame mm, ``x_cam = R @ x_board + t``."""

    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle)[0]


def spread_poses(
    camera: Camera,
    board: Board,
    count: int,
    *,
    fov_radius: float,
    distance_mm: float,
    max_tilt_deg: float = 40.0,
    spread: float = 0.55,
    seed: int = 0,
) -> list[BoardPose]:
    """``count`` board poses whose centres spread over the field of view and whose tilts spread too.

    Board centres aim at pixels on a sunflower spiral out to ``spread`` × ``fov_radius`` (pixels)
    about the principal point, at ``distance_mm`` (±15 %); each board is tilted by up to
    ``max_tilt_deg`` about an axis in the image plane (azimuth advancing by the golden angle) and
    rolled at random. ``spread = 0`` puts every board in the centre, fronto-parallel when
    ``max_tilt_deg = 0`` (a view set that must be refused).
    """
    rng = np.random.default_rng(seed)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    centre_mm = np.array([*board.size_mm, 0.0]) / 2
    poses = []
    for i in range(count):
        radius = spread * fov_radius * math.sqrt((i + 0.5) / count)
        pixel = np.array([[camera.cx + radius * math.cos(i * golden), camera.cy + radius * math.sin(i * golden)]])
        ray = camera.undistort_pixels(pixel, np.eye(3))[0]
        direction = np.array([ray[0], ray[1], 1.0])
        depth = distance_mm * rng.uniform(0.85, 1.15)
        tilt = math.radians(max_tilt_deg) * rng.uniform(0.35, 1.0) if max_tilt_deg > 0 else 0.0
        azimuth = i * golden * 1.7 + rng.uniform(-0.3, 0.3)
        R = _rotation(np.array([math.cos(azimuth), math.sin(azimuth), 0.0]), tilt) if tilt else np.eye(3)
        R = R @ _rotation(np.array([0.0, 0.0, 1.0]), rng.uniform(-0.5, 0.5))
        position = direction / np.linalg.norm(direction) * depth
        poses.append(BoardPose(R, position - R @ centre_mm))
    return poses


class BoardRenderer:
    """Renders views of ``board`` through ``camera`` inside a circular field stop.

    The sample rays are traced once per camera; a view costs one plane intersection and one remap.
    """

    def __init__(self, camera: Camera, board: Board, *, fov_radius: float, pixels_per_mm: float = 40.0) -> None:
        self.camera = camera
        self.board = board
        self.texture, self.margin_mm = board.texture(pixels_per_mm)
        self.pixels_per_mm = pixels_per_mm
        s = _SUPERSAMPLE
        offsets = (np.arange(s) + 0.5) / s  # sample positions inside a pixel, continuous frame
        u = (np.arange(camera.width)[:, None] + offsets[None, :]).ravel()
        v = (np.arange(camera.height)[:, None] + offsets[None, :]).ravel()
        uu, vv = np.meshgrid(u, v)
        rays = camera.undistort_pixels(np.stack([uu.ravel(), vv.ravel()], axis=1), np.eye(3))
        self.rays = np.concatenate([rays, np.ones((len(rays), 1))], axis=1).reshape(*uu.shape, 3)
        fov = np.hypot(np.arange(camera.width) + 0.5 - camera.cx, (np.arange(camera.height) + 0.5 - camera.cy)[:, None])
        self.field_stop = fov < fov_radius  # [H, W] the picture's disc, about the principal point

    def render(
        self, pose: BoardPose, *, rng: np.random.Generator, noise: float = 1.5, blur_px: float = 0.6
    ) -> np.ndarray:
        """One view ``[H, W, 3]`` uint8: the board on a grey background, black outside the field stop.

        ``noise``: sensor noise σ in grey levels; ``blur_px``: Gaussian optical blur σ, pixels.
        """
        import cv2

        normal = pose.R[:, 2]
        denominator = self.rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (normal @ pose.t) / denominator
            points = self.rays * depth[..., None] - pose.t
        board_xy = points @ pose.R[:, :2]  # R^T (x - t), first two components, mm
        map_xy = ((board_xy + self.margin_mm) * self.pixels_per_mm - 0.5).astype(np.float32)
        map_xy[~(depth > 0)] = -1.0e6  # behind the camera: background
        sampled = cv2.remap(
            self.texture,
            map_xy[..., 0],
            map_xy[..., 1],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=110,
        ).astype(np.float32)
        s = _SUPERSAMPLE
        image = sampled.reshape(self.camera.height, s, self.camera.width, s).mean(axis=(1, 3))
        image = 30.0 + image * (200.0 / 255.0)  # the print's contrast under a scope's light
        if blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_px)
        image = image + rng.normal(0.0, noise, image.shape)
        image[~self.field_stop] = 0.0
        grey = np.clip(np.round(image), 0, 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)
