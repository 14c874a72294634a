"""The input's pixel coordinates ↔ the working resolution the model was trained at.

Users (and the evaluation) address pixels of the *input* frames: the video's own size, with its
lens distortion. The run works on resized, undistorted frames (``RUN/frames/``, ``RUN/camera.json``).
``frames.json`` records both cameras, so the mapping is exact: scale by the working/native ratio
(pixel centres at +0.5 make resizing a pure scale), then, if ingest undistorted, move the point
to where the ideal pinhole with the same K sees its ray (``cv2.undistortPoints``; normalised
coordinates do not depend on the ``-0.5`` OpenCV offset, so the continuous K is used as is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths


@dataclass(frozen=True)
class InputMapping:
    """Maps between input (native) and working pixel coordinates of one run.

    ``native``: the input camera (with its distortion); ``working``: ``RUN/camera.json``;
    ``undistorted``: whether ingest removed the distortion.
    """

    native: Camera
    working: Camera
    undistorted: bool

    @classmethod
    def identity(cls, camera: Camera) -> InputMapping:
        """The mapping of a run whose input already had the working size and no distortion."""
        return cls(camera, camera, False)

    @classmethod
    def load(cls, paths: RunPaths) -> InputMapping:
        """From ``RUN/frames.json`` and ``RUN/camera.json``."""
        from arthrosplat.ingest import read_frames_index

        working = Camera.load(paths.camera)
        index = read_frames_index(paths)
        if "native_camera" not in index:
            raise ArthrosplatError(f"{paths.frames_index} has no native_camera; rerun `arthrosplat ingest --force`")
        native = Camera.from_dict(index["native_camera"], source=f"{paths.frames_index} native_camera")
        undistorted = bool(index.get("working", {}).get("undistorted", False))
        return cls(native, working, undistorted)

    @property
    def _resized(self) -> Camera:
        return self.native.resized(self.working.width, self.working.height)

    def _needs_undistortion(self) -> bool:
        return self.undistorted and self._resized.has_distortion

    def to_working(self, uv: np.ndarray) -> np.ndarray:
        """Input pixel positions ``uv [P, 2]`` (float, centres at +0.5) → working positions ``[P, 2]``."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        scaled = uv * [self.working.width / self.native.width, self.working.height / self.native.height]
        if not self._needs_undistortion() or len(scaled) == 0:
            return scaled
        return self._resized.undistort_pixels(scaled, self.working.K)

    def to_input(self, uv: np.ndarray) -> np.ndarray:
        """Working pixel positions ``uv [P, 2]`` → input positions ``[P, 2]`` (re-distorted, scaled up)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if self._needs_undistortion() and len(uv):
            K = self.working.K
            rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)
            uv = self._resized.project_rays(rays)
        return uv * [self.native.width / self.working.width, self.native.height / self.working.height]

    def mask_to_working(self, mask: np.ndarray) -> np.ndarray:
        """An input-resolution bool mask ``[H, W]`` → working resolution ``[h, w]`` bool (ingest's own warp)."""
        from arthrosplat.ingest.rectify import Rectifier

        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (self.native.height, self.native.width):
            raise ArthrosplatError(
                f"mask is {mask.shape[1]}x{mask.shape[0]}; expected the input's size "
                f"{self.native.width}x{self.native.height}"
            )
        if self.native == self.working and not self._needs_undistortion():
            return mask
        rectifier = Rectifier.build(self.native, max(self.working.width, self.working.height), self.undistorted)
        return rectifier.apply_mask(mask)

    def mask_to_input(self, mask: np.ndarray) -> np.ndarray:
        """A working-resolution bool mask ``[h, w]`` → input resolution ``[H, W]`` bool.

        Each input pixel centre is mapped into the working image and the mask sampled there
        (bilinear coverage ≥ 1/2); input pixels whose ray leaves the working image are False.
        """
        import cv2

        mask = np.asarray(mask, dtype=bool)
        H, W = self.native.height, self.native.width
        if (H, W) == mask.shape and not self._needs_undistortion():
            return mask
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        working_uv = self.to_working(np.stack([u.ravel(), v.ravel()], axis=1)).astype(np.float32) - 0.5
        coverage = cv2.remap(
            mask.astype(np.float32),
            working_uv[:, 0].reshape(H, W),
            working_uv[:, 1].reshape(H, W),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        return coverage >= 0.5
