"""Resizing to the working resolution and undistortion to an ideal pinhole with the same K.

Both lens models of :class:`Camera`: OpenCV's (``cv2.initUndistortRectifyMap``) and the fisheye
model (``cv2.fisheye.initUndistortRectifyMap``), which wide-angle scopes need.

A native frame is first resized to the working size (``cv2.INTER_AREA`` when shrinking, so fine
texture does not alias), then, when the camera has distortion, remapped to the pinhole camera
that has the *same* (scaled) K and no distortion. Distortion coefficients act on normalised
image coordinates, so they hold unchanged at every resolution; doing the remap at working
resolution is exact up to interpolation and several times cheaper than at native resolution.
No ``getOptimalNewCameraMatrix``: keeping K means the working camera is the calibrated one, and
pixels whose ray leaves the native image stay black (and outside the mask).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.options import ConfigError


def working_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """Working ``(width, height)`` whose long side is ``long_side`` (0 keeps the native size).

    The short side is rounded to the nearest integer, at least 1 pixel.
    """
    if long_side < 0:
        raise ConfigError(f"--long-side must be positive (or 0 for the native size), got {long_side}")
    if long_side == 0:
        return width, height
    scale = long_side / max(width, height)
    if width >= height:
        return long_side, max(1, round(height * scale))
    return max(1, round(width * scale)), long_side


@dataclass(frozen=True)
class Rectifier:
    """Maps native frames of ``native`` to the working camera ``working``.

    ``working`` is ``native`` scaled to the working size, without distortion when undistorting
    (otherwise it keeps the distortion coefficients, scaled cameras share them).
    ``map_x``/``map_y``: ``[h, w]`` float32, for each working pixel the position (OpenCV integer
    pixel centres) to sample in the resized, still distorted frame; ``None`` when no remap is needed.
    """

    native: Camera
    resized: Camera
    working: Camera
    map_x: np.ndarray | None
    map_y: np.ndarray | None

    @classmethod
    def build(cls, native: Camera, long_side: int, undistort: bool) -> Rectifier:
        import cv2

        width, height = working_size(native.width, native.height, long_side)
        resized = native.resized(width, height)
        if not (undistort and resized.has_distortion):
            return cls(native, resized, resized, None, None)
        working = resized.without_distortion()
        coefficients = np.asarray(resized.distortion, dtype=np.float64)
        if resized.is_fisheye:
            map_x, map_y = cv2.fisheye.initUndistortRectifyMap(
                resized.K_opencv,
                coefficients,
                np.eye(3),
                working.K_opencv,
                (width, height),
                cv2.CV_32FC1,
            )
        else:
            map_x, map_y = cv2.initUndistortRectifyMap(
                resized.K_opencv,
                coefficients,
                None,
                working.K_opencv,
                (width, height),
                cv2.CV_32FC1,
            )
        return cls(native, resized, working, map_x, map_y)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """Native ``[H, W(, C)]`` image → working ``[h, w(, C)]``, same dtype (float32 for masks).

        Pixels whose ray falls outside the native image become 0.
        """
        import cv2

        if image.shape[:2] != (self.native.height, self.native.width):
            raise ValueError(  # the stage checks the input's size against the camera before
                f"image is {image.shape[1]}x{image.shape[0]} but the camera is {self.native.width}x{self.native.height}"
            )
        size = (self.resized.width, self.resized.height)
        if size != (self.native.width, self.native.height):
            shrinking = size[0] < self.native.width
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
        if self.map_x is None:
            return image
        return cv2.remap(
            image,
            self.map_x,
            self.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def apply_mask(self, mask: np.ndarray) -> np.ndarray:
        """Native ``[H, W]`` bool mask → working ``[h, w]`` bool: area coverage ≥ 1/2 after the same warp."""
        coverage = self.apply(mask.astype(np.float32))
        return coverage >= 0.5
