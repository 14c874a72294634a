"""Foreground fattening at a depth step: the box-window sweep against the guided cost aggregation.

Scene: a textured half-plane at 20 mm (x < 0) in front of a darker textured plane at 45 mm, seen by
cameras moving along x. Near the step, a box window on a background pixel holds the bright
foreground's texture, which outweighs the background's in the NCC: the pixel takes the foreground's
depth (too near) — the phantom's far-depth tail. The guided filter aggregates the cost over pixels
that look like the centre one and keeps the background's own depth.
"""

import cv2
import numpy as np
import pytest

from arthrosplat.depth.stereo import plane_sweep, to_gray
from arthrosplat.geometry import invert_pose, look_at

from helpers.stereo_scenes import STEREO_CAMERA as CAMERA
from helpers.stereo_scenes import make_texture

NEAR, FAR = 20.0, 45.0


def _render_step(T_world_cam: np.ndarray, near_tex: np.ndarray, far_tex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 ``[H, W, 3]`` and z-depth ``[H, W]`` of the step scene (analytic ray casting)."""
    R, centre = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays = CAMERA.pixel_rays() @ R.T
    t_near = (NEAR - centre[2]) / rays[..., 2]
    t_far = (FAR - centre[2]) / rays[..., 2]
    X_near = centre + rays * t_near[..., None]
    X_far = centre + rays * t_far[..., None]
    on_near = X_near[..., 0] < 0.0
    X = np.where(on_near[..., None], X_near, X_far)
    size = near_tex.shape[0]

    def sample(texture: np.ndarray, extent: float) -> np.ndarray:
        mx = ((X[..., 0] / extent + 0.5) * size - 0.5).astype(np.float32)
        my = ((X[..., 1] / extent + 0.5) * size - 0.5).astype(np.float32)
        return cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    # the foreground bright and contrasty, the background dim and faint (as tissue far from the light)
    albedo = np.where(on_near, 0.15 + 0.8 * sample(near_tex, 60.0), 0.3 + 0.3 * sample(far_tex, 120.0))
    shading = (NEAR / np.linalg.norm(X - centre, axis=-1)) ** 2
    image = np.clip(albedo * shading * 255, 0, 255).astype(np.uint8)
    # z-depth of fronto-parallel planes seen by unrotated cameras at z = 0
    depth = np.where(on_near, NEAR, FAR).astype(np.float32)
    return np.repeat(image[..., None], 3, axis=-1), depth


@pytest.fixture(scope="module")
def step_scene():
    near_tex, far_tex = make_texture(1), make_texture(2)
    poses = np.array(
        [look_at([1.0 * (i - 2), 0.0, 0.0], [1.0 * (i - 2), 0.0, 30.0], [0.0, -1.0, 0.0]) for i in range(5)]
    )
    renders = [_render_step(T, near_tex, far_tex) for T in poses]
    return poses, [r[0] for r in renders], [r[1] for r in renders]


def _sweep(step_scene, **options):
    poses, images, _ = step_scene
    ref = 2
    others = [i for i in range(len(poses)) if i != ref]
    T_cam_world = invert_pose(poses)
    return plane_sweep(to_gray(images[ref]), [to_gray(images[i]) for i in others],
                       [T_cam_world[i] @ poses[ref] for i in others], CAMERA, (12.0, 90.0), planes=64, **options)


def _background_band(depth_gt: np.ndarray, width: int) -> np.ndarray:
    """Background pixels within ``width`` px of the step."""
    near = (depth_gt < 0.5 * (NEAR + FAR)).astype(np.uint8)
    grown = cv2.dilate(near, np.ones((1, 2 * width + 1), np.uint8)) > 0
    return grown & (near == 0)


def test_guided_aggregation_removes_foreground_fattening(step_scene):
    _, _, depths = step_scene
    truth = depths[2]
    band = _background_band(truth, 6)
    assert band.sum() > 500
    shares = {}
    for name, options in {"box 9x9": {"window": 9, "guide_radius": 0},
                          "guided": {"window": 5, "guide_radius": 4}}.items():
        depth = _sweep(step_scene, **options).depth
        has = band & (depth > 0)
        # background taking (nearly) the foreground's depth: far too near
        shares[name] = float(np.mean(depth[has] < 0.8 * truth[has]))
        rel = np.abs(depth[has] / truth[has] - 1.0)
        shares[name + " median"] = float(np.median(rel))
    assert shares["box 9x9"] > 0.3, shares  # the old aggregation is biased near here
    assert shares["guided"] < 0.5 * shares["box 9x9"], shares
    assert shares["guided median"] < 0.02, shares


def test_guided_aggregation_keeps_flat_regions_exact(step_scene):
    _, _, depths = step_scene
    truth = depths[2]
    far_from_step = ~cv2.dilate((_background_band(truth, 12) | (truth < 30)).astype(np.uint8),
                                np.ones((3, 3), np.uint8)).astype(bool) | (truth < 30)
    result = _sweep(step_scene, window=5, guide_radius=4)
    ok = far_from_step & (result.depth > 0)
    assert ok.mean() > 0.6
    rel = np.abs(result.depth[ok] / truth[ok] - 1.0)
    assert np.median(rel) < 0.01
