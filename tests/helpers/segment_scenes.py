"""Closed surfel objects for 3D segmentation: a ligament on a table with a neighbouring block, a
separate same-coloured cylinder and a hidden knob, its poses, true masks and run folder
(test_segment3d.py, test_annotate.py)."""

from __future__ import annotations

import numpy as np

from arthrosplat.ar.model import GaussianModel
from arthrosplat.camera import Camera
from arthrosplat.geometry import look_at

from helpers.ar_runs import make_run

SEGMENT_CAMERA = Camera(96, 80, 90.0, 90.0, 48.0, 40.0)
LIGAMENT = (0.85, 0.45, 0.40)
TABLE = (0.55, 0.6, 0.65)
CARTILAGE = (0.85, 0.8, 0.45)


def _quat_from_z(normals: np.ndarray) -> np.ndarray:
    """wxyz quaternions rotating the z axis onto unit ``normals [N, 3]``."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(np.broadcast_to(z, normals.shape), normals)
    s = np.linalg.norm(axis, axis=1)
    c = normals @ z
    angle = np.arctan2(s, c)
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    return np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], axis=1)


def surfels(points: np.ndarray, normals: np.ndarray, rgb, spacing: float) -> dict[str, np.ndarray]:
    n = len(points)
    return {"means": points, "quats": _quat_from_z(normals),
            "scales": np.tile([0.75 * spacing, 0.75 * spacing, 0.03 * spacing], (n, 1)),
            "opacities": np.full(n, 0.97), "rgb": np.tile(np.asarray(rgb, float), (n, 1))}


def cylinder(centre, radius: float, half_length: float, rgb, spacing: float) -> dict[str, np.ndarray]:
    """Surfels on a closed cylinder along x (side and end caps), normals outwards."""
    centre = np.asarray(centre, float)
    xs = np.arange(-half_length, half_length + 1e-9, spacing)
    angles = np.arange(0, 2 * np.pi, spacing / radius)
    gx, ga = np.meshgrid(xs, angles)
    normals = np.stack([np.zeros(gx.size), np.cos(ga.ravel()), np.sin(ga.ravel())], axis=1)
    points = centre + np.stack([gx.ravel(), np.zeros(gx.size), np.zeros(gx.size)], axis=1) + radius * normals
    caps_p, caps_n = [], []
    for side in (-1.0, 1.0):
        for r in np.arange(spacing / 2, radius, spacing):
            for a in np.arange(0, 2 * np.pi, spacing / r):
                caps_p.append(centre + [side * half_length, r * np.cos(a), r * np.sin(a)])
                caps_n.append([side, 0.0, 0.0])
    return surfels(np.concatenate([points, np.array(caps_p)]), np.concatenate([normals, np.array(caps_n)]), rgb,
                   spacing)


def sphere(centre, radius: float, rgb, spacing: float) -> dict[str, np.ndarray]:
    count = int(4 * np.pi * radius**2 / spacing**2)
    k = np.arange(count) + 0.5
    phi = np.arccos(1 - 2 * k / count)
    theta = np.pi * (1 + 5**0.5) * k
    normals = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    return surfels(np.asarray(centre, float) + radius * normals, normals, rgb, spacing)


def plane_y(y: float, extent: float, rgb, spacing: float, z=(2.5, 7.5)) -> dict[str, np.ndarray]:
    xs = np.arange(-extent, extent + 1e-9, spacing)
    zs = np.arange(z[0], z[1] + 1e-9, spacing)
    gx, gz = np.meshgrid(xs, zs)
    points = np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], axis=1)
    return surfels(points, np.tile([0.0, -1.0, 0.0], (len(points), 1)), rgb, spacing)


def combine_parts(*parts) -> tuple[GaussianModel, np.ndarray]:
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    part = np.concatenate([np.full(len(p["means"]), i) for i, p in enumerate(parts)])
    model = GaussianModel.from_arrays(merged["means"], merged["quats"], merged["scales"], merged["opacities"],
                                      merged["rgb"])
    return model, part


def ligament_scene():
    """A ligament (cylinder along x at z = 5) resting on a table (y = 0.6), a cartilage-coloured
    block touching its +x end, and a second ligament-coloured cylinder 0.6 apart (not touching).

    A ligament-coloured knob touches its -x end behind it (hidden in the seed view): the
    neighbour a 3D propagation takes in and one --remove click must take out.

    Parts: 0 ligament, 1 table, 2 cartilage block, 3 separate cylinder, 4 knob.
    """
    return combine_parts(cylinder((0.0, 0.0, 5.0), 0.5, 1.2, LIGAMENT, 0.08),
                   plane_y(0.6, 3.0, TABLE, 0.1),
                   sphere((1.75, 0.0, 5.0), 0.55, CARTILAGE, 0.08),
                   cylinder((0.0, -0.2, 6.6), 0.4, 1.2, LIGAMENT, 0.08),
                   sphere((-1.45, -0.05, 5.75), 0.45, LIGAMENT, 0.08))


def front_pose() -> np.ndarray:
    return look_at(np.array([0.0, -1.5, 1.0]), np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0]))


def back_pose() -> np.ndarray:
    """Behind the scene, looking back at the ligament's far side (the separate cylinder is not in the way)."""
    return look_at(np.array([0.0, -3.5, 7.5]), np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0]))


def views() -> np.ndarray:
    out = []
    for angle in np.linspace(-np.pi / 2, 3 * np.pi / 2, 6, endpoint=False):
        eye = np.array([2.5 * np.sin(angle) * 0.6, -2.0, 5.0 - 4.0 * np.cos(angle)])
        out.append(look_at(eye, np.array([0.0, 0.0, 5.0]), np.array([0.0, -1.0, 0.0])))
    return np.stack(out)


def truth_masks(model, part, wanted, poses):
    from arthrosplat.ar.model import render_coverage

    camera = SEGMENT_CAMERA
    return render_coverage(model, np.isin(part, wanted), poses, camera.K, camera.width, camera.height) >= 0.5


def scene_run(root, model):
    """A run folder of ``model`` seen from the front, from behind and from :func:`views`."""
    poses = np.concatenate([front_pose()[None], back_pose()[None], views()])
    return make_run(root, model, poses, camera=SEGMENT_CAMERA, native=SEGMENT_CAMERA)
