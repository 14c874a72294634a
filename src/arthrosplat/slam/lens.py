"""The one-coefficient radial lens of ``--auto-k1``: undistorted working frames and pixel maps.

The self-calibration's rounds (``slam/autocalib.py``) run the SLAM on the frames *re-undistorted*
with the candidate ``k1`` rather than teaching the SLAM a distorted camera: the tracker, PnP,
triangulation and every bundle adjustment stay the pinhole code they are, and each round sees
exactly the images that ingest writes once it undistorts with the estimated camera (the same
``Rectifier``: resize first, then remap with the same ``K``), so the second pass of ``--auto-k1``
reproduces the last round. The focal/``k1`` refinement then needs the map's observations back in
the distorted image, where ``k1`` acts: :func:`distort_pixels` maps them there in closed form.

Model: OpenCV's radial polynomial cut after ``k1`` on normalised coordinates,
``u = fx·(1 + k1·r²)·x + cx`` with ``r² = x² + y²`` (``bundle_intrinsics.project_radial``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from arthrosplat.camera import Camera


def with_k1(camera: Camera, k1: float) -> Camera:
    """``camera`` (a pinhole) with the radial lens ``k1`` (OpenCV order ``k1 k2 p1 p2``); a pinhole when 0."""
    if k1 == 0.0:
        return camera.without_distortion()
    return replace(camera, distortion=(float(k1), 0.0, 0.0, 0.0), distortion_model="opencv")


def k1_of(camera: Camera) -> float:
    """The ``k1`` of an OpenCV-model ``camera`` (0 for a pinhole)."""
    return float(camera.distortion[0]) if camera.distortion and not camera.is_fisheye else 0.0


def rim_displacement_px(k1: float, fx: float, radius_px: float) -> float:
    """How far (px, signed: negative inwards, barrel) ``k1`` moves a point on the field stop's rim
    ``radius_px`` from the principal point: ``fx · k1 · (R/fx)³`` (the undistorted radius ``R``)."""
    return float(k1 * radius_px**3 / fx**2)


def distort_pixels(uv: np.ndarray, camera: Camera, k1: float) -> np.ndarray:
    """Pixels ``[N, 2]`` (px, centres at +0.5) of the pinhole ``camera`` → the same rays through
    ``camera`` with the radial lens ``k1`` (exact: the forward model needs no iteration)."""
    uv = np.asarray(uv, dtype=np.float64)
    x = (uv[:, 0] - camera.cx) / camera.fx
    y = (uv[:, 1] - camera.cy) / camera.fy
    d = 1.0 + k1 * (x * x + y * y)
    return np.stack([camera.fx * d * x + camera.cx, camera.fy * d * y + camera.cy], axis=1)


@dataclass(frozen=True)
class UndistortedFrames:
    """Working frames as ingest would write them with the lens removed.

    Attributes:
        camera: the pinhole they are in (the lens camera's ``K``, no distortion).
        images: ``[N, H, W, 3]`` uint8 RGB.
        mask: ``[H, W]`` bool, the field of view after the same warp (area coverage ≥ 1/2).
        ignore: ``[N, H, W]`` bool or ``None``: the user's ignore masks after the same warp.
    """

    camera: Camera
    images: np.ndarray
    mask: np.ndarray
    ignore: np.ndarray | None


def undistort_frames(
    images: np.ndarray, mask: np.ndarray, ignore: np.ndarray | None, lens: Camera
) -> UndistortedFrames:
    """``images [N, H, W, 3]`` uint8, ``mask [H, W]`` bool and ``ignore [N, H, W]`` bool (or
    ``None``) seen through ``lens`` (working size) → the same frames through its pinhole, by
    ingest's own rectifier (``ingest.rectify.Rectifier``; no remap when ``lens`` has none)."""
    from arthrosplat.ingest.rectify import Rectifier

    rectifier = Rectifier.build(lens, 0, True)
    if rectifier.map_x is None:
        return UndistortedFrames(rectifier.working, images, mask, ignore)
    out = np.stack([rectifier.apply(image) for image in images])
    warped_ignore = None if ignore is None else np.stack([rectifier.apply_mask(m) for m in ignore])
    return UndistortedFrames(rectifier.working, out, rectifier.apply_mask(mask), warped_ignore)
