"""Pinhole camera intrinsics and ``camera.json``.

Conventions (see ``docs/conventions.md``): OpenCV axes (x right, y down, z forward); a pixel
with column ``c`` and row ``r`` covers ``[c, c+1) × [r, r+1)`` and its centre is at
``(c + 0.5, r + 0.5)``. ``cx, cy`` are given in that continuous frame, so resizing an image
by a factor ``s`` scales ``fx, fy, cx, cy`` by ``s`` exactly. OpenCV functions that address
pixels by integer index (remap, undistort maps, optical flow) put pixel centres at integers:
hand them :meth:`Camera.K_opencv` and add 0.5 to the pixel positions they return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_json, write_json

_REQUIRED_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one pinhole camera (optionally with OpenCV distortion) at one resolution.

    ``distortion``: OpenCV ``(k1, k2, p1, p2, k3)``; empty for an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default=())

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]`` float64, pixel centres at +0.5."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_opencv(self) -> np.ndarray:
        """Intrinsic matrix ``[3, 3]`` for OpenCV's integer pixel centres (``cx - 0.5, cy - 0.5``)."""
        K = self.K
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K

    @property
    def has_distortion(self) -> bool:
        return any(abs(c) > 0.0 for c in self.distortion)

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera seen at another resolution (intrinsics scaled per axis)."""
        sx = width / self.width
        sy = height / self.height
        return replace(
            self, width=int(width), height=int(height),
            fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
        )

    def without_distortion(self) -> "Camera":
        return replace(self, distortion=())

    def fov_degrees(self) -> tuple[float, float]:
        """Horizontal and vertical field of view of the full image, in degrees."""
        return (
            math.degrees(2 * math.atan(self.width / (2 * self.fx))),
            math.degrees(2 * math.atan(self.height / (2 * self.fy))),
        )

    def pixel_rays(self) -> np.ndarray:
        """Camera-frame ray directions through every pixel centre, ``[H, W, 3]`` float64, z = 1."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        uu, vv = np.meshgrid(u, v)
        return np.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "width": self.width, "height": self.height,
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
        }
        if self.distortion:
            data["distortion"] = list(self.distortion)
        return data

    @classmethod
    def from_dict(cls, data: Any, source: str = "camera.json") -> "Camera":
        """Validate and build; every problem is an ``ArthrosplatError`` naming ``source``."""
        if not isinstance(data, dict):
            raise ArthrosplatError(f"{source}: expected a JSON object with keys {', '.join(_REQUIRED_KEYS)}")
        missing = [key for key in _REQUIRED_KEYS if key not in data]
        if missing:
            raise ArthrosplatError(f"{source}: missing key(s) {', '.join(missing)}")
        try:
            width, height = int(data["width"]), int(data["height"])
            fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
            distortion = tuple(float(c) for c in data.get("distortion") or ())
        except (TypeError, ValueError) as exc:
            raise ArthrosplatError(f"{source}: non-numeric intrinsics ({exc})") from None
        if width <= 0 or height <= 0:
            raise ArthrosplatError(f"{source}: width and height must be positive, got {width}x{height}")
        if not (fx > 0 and fy > 0 and math.isfinite(fx) and math.isfinite(fy)):
            raise ArthrosplatError(f"{source}: fx and fy must be positive, got fx={fx}, fy={fy}")
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise ArthrosplatError(f"{source}: cx and cy must be finite")
        if len(distortion) not in (0, 4, 5, 8):
            raise ArthrosplatError(
                f"{source}: distortion must have 4, 5 or 8 OpenCV coefficients (k1, k2, p1, p2[, k3...]), "
                f"got {len(distortion)}"
            )
        return cls(width, height, fx, fy, cx, cy, distortion)

    @classmethod
    def load(cls, path: str | Path) -> "Camera":
        return cls.from_dict(read_json(path, "camera file"), source=str(path))

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())
