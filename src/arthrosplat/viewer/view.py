"""A pinhole view of the scene, as the tools need one, and its conversion from a browser's camera.

Viser's camera follows OpenCV's axes (+z forward, +y down), its ``wxyz``/``position`` are
camera→world and its ``fov`` is vertical; a view from the browser is rendered at most
``VIEW_LONG_SIDE`` pixels on its long side for the tools that need one in the free 3D view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthrosplat.geometry import make_pose, quat_wxyz_to_rotmat

VIEW_LONG_SIDE = 320


@dataclass(frozen=True)
class View:
    """A pinhole view: ``T_world_cam [4, 4]``, ``K [3, 3]``, ``width``, ``height``."""

    T_world_cam: np.ndarray
    K: np.ndarray
    width: int
    height: int

    @classmethod
    def from_viser(cls, position, wxyz, fov: float, aspect: float, long_side: int = VIEW_LONG_SIDE) -> View:
        """From a viser camera (``fov`` vertical, radians; ``aspect`` width / height)."""
        if aspect >= 1:
            width, height = long_side, max(8, round(long_side / aspect))
        else:
            width, height = max(8, round(long_side * aspect)), long_side
        f = 0.5 * height / np.tan(0.5 * fov)
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        return cls(
            make_pose(quat_wxyz_to_rotmat(np.asarray(wxyz, float)), np.asarray(position, float)), K, width, height
        )

    def focal(self) -> float:
        return float(self.K[0, 0])
