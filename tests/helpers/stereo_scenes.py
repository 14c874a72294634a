"""Textured planes ray-cast from known poses, for the stereo depth estimator's tests
(test_depth_stereo.py, test_depth_stage.py, test_stereo_edges.py, test_slam_autocalib.py)."""

from __future__ import annotations

import cv2
import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.geometry import look_at

STEREO_CAMERA = Camera(192, 160, 150.0, 150.0, 96.0, 80.0)


def make_texture(seed: int = 0, size: int = 512) -> np.ndarray:
    """A multi-scale random texture, float32 0..1 ``[size, size]``."""
    rng = np.random.default_rng(seed)
    texture = np.zeros((size, size), np.float32)
    for cell in (4, 16, 64):
        noise = rng.random((size // cell + 2, size // cell + 2)).astype(np.float32)
        texture += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)[:size, :size] / 3
    return texture


def render_plane(camera, T_world_cam, point, normal, texture, extent=80.0):
    """Ray-cast a textured plane; light at the camera with inverse-square fall-off.

    Returns RGB uint8 ``[H, W, 3]`` and z-depth ``[H, W]`` float32.
    """
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    R, centre = T_world_cam[:3, :3], T_world_cam[:3, 3]
    directions = camera.pixel_rays() @ R.T
    t = ((point - centre) @ normal) / (directions @ normal)
    X = centre + directions * t[..., None]
    a = np.cross(normal, [0.0, 1.0, 0.1])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    size = texture.shape[0]
    map_x = (((X - point) @ a / extent + 0.5) * size - 0.5).astype(np.float32)
    map_y = (((X - point) @ b / extent + 0.5) * size - 0.5).astype(np.float32)
    albedo = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    shading = (30.0 / np.linalg.norm(X - centre, axis=-1)) ** 2
    image = np.clip(albedo * shading * 255, 0, 255).astype(np.uint8)
    return np.repeat(image[..., None], 3, axis=-1), (t * 1.0).astype(np.float32)


def plane_sequence(normal, count=5, point=(0.0, 0.0, 30.0), step=1.2):
    """Camera positions along x (small pivot), the rendered views and their GT depth."""
    texture = make_texture()
    poses = np.array(
        [
            look_at([step * (i - count // 2), 0.3 * step * (i - count // 2), 0.0], [0.0, 0.0, 30.0], [0.0, -1.0, 0.0])
            for i in range(count)
        ]
    )
    renders = [render_plane(STEREO_CAMERA, T, np.asarray(point), np.asarray(normal), texture) for T in poses]
    images = np.stack([r[0] for r in renders])
    depths = np.stack([r[1] for r in renders])
    return poses, images, depths
