"""Rigid transforms, quaternions, projection and TUM trajectories.

Poses are named by their frames: ``T_world_cam`` maps camera coordinates to world coordinates
(camera→world, the TUM and COLMAP-inverse convention), ``T_cam_world`` the inverse. All are
``[4, 4]`` (or batched ``[N, 4, 4]``) float64 homogeneous matrices. Quaternions are ``wxyz``
(gsplat, 3DGS PLY) unless a name says ``xyzw`` (TUM files).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import write_bytes_atomic


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms ``[..., 4, 4]`` exactly (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build ``[4, 4]`` from a rotation ``[3, 3]`` and translation ``[3]``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T [4, 4]`` to ``points [N, 3]`` → ``[N, 3]``."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def project_points(K: np.ndarray, T_cam_world: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a pinhole camera.

    Args:
        K: ``[3, 3]`` intrinsics (pixel centres at +0.5).
        T_cam_world: ``[4, 4]`` world→camera.
        points_world: ``[N, 3]``.

    Returns:
        ``uv [N, 2]`` pixel coordinates and ``z [N]`` camera-frame depth (same unit as the world).
        Points with ``z <= 0`` get ``uv = nan``.
    """
    X = transform_points(T_cam_world, points_world)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = X[:, 0] / z
        y = X[:, 1] / z
    uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def unproject_depth(K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Back-project a z-depth map ``[H, W]`` to camera-frame points ``[H, W, 3]`` (pixel centres)."""
    H, W = depth.shape
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    uu, vv = np.meshgrid(u, v)
    x = (uu - K[0, 2]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1)


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit-normalise quaternions ``[..., 4]`` (wxyz) and convert to rotations ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotations ``[..., 3, 3]`` → unit quaternions ``[..., 4]`` (wxyz, w ≥ 0)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    wxyz[wxyz[:, 0] < 0] *= -1
    return wxyz.reshape(R.shape[:-2] + (4,))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``T_world_cam [4, 4]`` of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    ``up`` is the world direction that should appear towards the top of the image (−y camera).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    norm = np.linalg.norm(x)
    if norm < 1e-9:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x /= norm
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def write_tum(path: str | Path, timestamps: np.ndarray, T_world_cam: np.ndarray) -> None:
    """Write a TUM trajectory (``timestamp tx ty tz qx qy qz qw``, camera→world), atomically.

    Args:
        timestamps: ``[N]`` seconds.
        T_world_cam: ``[N, 4, 4]`` camera→world.
    """
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    q = rotmat_to_quat_wxyz(T_world_cam[:, :3, :3])
    lines = ["# timestamp tx ty tz qx qy qz qw (camera->world)"]
    for stamp, T, (w, x, y, z) in zip(np.asarray(timestamps, dtype=np.float64), T_world_cam, q):
        t = T[:3, 3]
        lines.append(f"{stamp:.6f} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {x:.12g} {y:.12g} {z:.12g} {w:.12g}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory → ``(timestamps [N], T_world_cam [N, 4, 4])``."""
    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"trajectory not found: {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise ArthrosplatError(f"{path}:{number}: a TUM line has 8 numbers, found {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError:
            raise ArthrosplatError(f"{path}:{number}: non-numeric value in TUM line") from None
    if not rows:
        raise ArthrosplatError(f"trajectory {path} has no poses")
    data = np.array(rows)
    wxyz = np.concatenate([data[:, 7:8], data[:, 4:7]], axis=1)
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, :3] = quat_wxyz_to_rotmat(wxyz)
    T[:, :3, 3] = data[:, 1:4]
    return data[:, 0], T
