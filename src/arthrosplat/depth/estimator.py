"""The ``DepthEstimator`` interface and the keyframe data every estimator receives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from arthrosplat.camera import Camera

Output = Literal["disparity", "depth"]


@dataclass
class KeyframeViews:
    """The keyframes of one run, as the depth stage hands them to an estimator.

    Attributes:
        frame_indices: ``[K]`` int64 input frame indices, increasing.
        images: ``[K, H, W, 3]`` uint8 RGB at the working resolution.
        camera: working-resolution pinhole intrinsics.
        mask: ``[H, W]`` bool field of view.
        T_world_cam: ``[K, 4, 4]`` float64 camera→world keyframe poses (SLAM units).
        sparse_uv: per keyframe ``[n_k, 2]`` float64 pixel positions of the SLAM points it sees
            (pixel centres at +0.5).
        sparse_depth: per keyframe ``[n_k]`` float64 those points' z-depth in its camera (SLAM units).
        ignore: ``[K, H, W]`` bool, True where the user's masks (``ingest --masks``) say ignore; None: none.
    """

    frame_indices: np.ndarray
    images: np.ndarray
    camera: Camera
    mask: np.ndarray
    T_world_cam: np.ndarray
    sparse_uv: list[np.ndarray]
    sparse_depth: list[np.ndarray]
    ignore: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frame_indices)


@dataclass
class DepthPrediction:
    """One keyframe's estimate.

    ``values [H, W]`` float32: relative disparity (larger = nearer, arbitrary affine scale) when the
    estimator's ``output`` is ``"disparity"``, z-depth in SLAM units when it is ``"depth"``; 0 or
    non-finite where there is no estimate. ``confidence [H, W]`` float32 in 0..1.
    """

    values: np.ndarray
    confidence: np.ndarray


@runtime_checkable
class DepthEstimator(Protocol):
    """Anything that turns keyframes into per-keyframe disparity or depth with a confidence map.

    ``name`` identifies it in ``summary.json``; ``output`` says whether ``values`` are relative
    disparity (scale recovered by the stage) or depth already in SLAM units.
    """

    name: str
    output: Output

    def estimate(self, views: KeyframeViews) -> list[DepthPrediction]:
        """One :class:`DepthPrediction` per keyframe of ``views``, in order."""
        ...


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample ``image [H, W]`` at pixel positions ``uv [N, 2]`` (centres at +0.5) → ``[N]`` float64.

    Positions outside the image give NaN.
    """
    import cv2

    uv = np.asarray(uv, dtype=np.float32).reshape(-1, 1, 2) - 0.5
    image = np.asarray(image, dtype=np.float32)
    out = cv2.remap(image, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return out.reshape(-1).astype(np.float64)
