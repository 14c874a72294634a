"""A plane of Gaussians seen by six cameras under a known light and exposure, for the photometric
model's tests (test_photometric.py, test_train_speed_colour.py)."""

from __future__ import annotations

import math

import numpy as np
import torch

from arthrosplat.splat.config import PhotometricConfig
from arthrosplat.splat.photometric import PhotometricModel

WIDTH, HEIGHT, FOCAL = 64, 48, 40.0


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World→camera ``[4, 4]`` (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])          # rows: camera axes in the world
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def intrinsics() -> np.ndarray:
    return np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])


def plane_scene(n_side: int = 24, half: float = 12.0):
    """Gaussians on the plane z = 0 (normal +z, flat along z), a grid over ±half mm."""
    xs = np.linspace(-half, half, n_side)
    X, Y = np.meshgrid(xs, xs)
    means = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    n = len(means)
    quats = np.zeros((n, 4))
    quats[:, 0] = 1.0
    spacing = xs[1] - xs[0]
    scales = np.tile([0.6 * spacing, 0.6 * spacing, 1e-3], (n, 1))
    return means, quats, scales


def cameras(distances=(8.0, 11.0, 15.0, 20.0, 9.0, 13.0)):
    """Cameras above the plane at several distances, shifted and tilted."""
    rng = np.random.default_rng(3)
    viewmats = []
    for d in distances:
        eye = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), d])
        target = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0])
        viewmats.append(look_at(eye, target))
    return np.stack(viewmats)


def model_with(frames, profile, vignetting, ambient, log_gains, **config) -> PhotometricModel:
    model = PhotometricModel(frames, 12.0, (WIDTH / 2, HEIGHT / 2, 0.5 * HEIGHT), (WIDTH, HEIGHT),
                             PhotometricConfig(**config))
    with torch.no_grad():
        model.profile.copy_(torch.tensor(profile, dtype=torch.float64))
        model.vignetting.copy_(torch.tensor(vignetting, dtype=torch.float64))
        model.ambient_logit.fill_(math.log(ambient / (1 - ambient)))
        model.log_gain.copy_(torch.tensor(log_gains, dtype=torch.float64).reshape(model.log_gain.shape))
    return model


def synthetic_observations():
    """Per-Gaussian colours of a plane seen by six cameras under a known light and exposure."""
    means, quats, scales = plane_scene(16)
    rng = np.random.default_rng(7)
    # Tilted discs (a bumpy plane): on a flat one seen from above, the incidence angle and the
    # angle off the axis are nearly the same function of position, and the ambient floor would
    # trade against the angular profile.
    quats = quats + np.concatenate([np.zeros((len(quats), 1)), rng.normal(0, 0.35, (len(quats), 3))], axis=1)
    albedo = rng.uniform(0.15, 0.85, (len(means), 3))
    viewmats = cameras()
    frames = [0, 3, 6, 9, 12, 15]
    true_log_gains = np.log([1.0, 0.7, 1.5, 2.2, 0.8, 1.2])
    truth = model_with(frames, [-1.2, -0.4], [-0.25, -0.15, 0.0], 0.06, true_log_gains)
    args = [torch.tensor(x) for x in (means, quats, scales)]
    Ks = torch.tensor(intrinsics())[None].repeat(len(frames), 1, 1)
    with torch.no_grad():
        observed = truth(*args, torch.tensor(albedo), torch.tensor(viewmats), Ks, WIDTH, HEIGHT, frames)
    cam = np.einsum("cij,nj->cni", viewmats[:, :3, :3], means) + viewmats[:, None, :3, 3]
    u = FOCAL * cam[..., 0] / cam[..., 2] + WIDTH / 2
    v = FOCAL * cam[..., 1] / cam[..., 2] + HEIGHT / 2
    visible = (cam[..., 2] > 0) & (u > 0) & (u < WIDTH) & (v > 0) & (v < HEIGHT)
    return args, albedo, viewmats, Ks, frames, truth, observed, torch.tensor(visible)
