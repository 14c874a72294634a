"""The COLMAP model written for the sparse map round-trips and is the classic binary layout."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, make_pose, rotmat_to_quat_wxyz, write_tum
from arthrosplat.io import write_json
from arthrosplat.run import RunPaths
from arthrosplat.slam import SparseMap, load_sparse_map, load_trajectory, save_sparse_map

CAMERA = Camera(384, 320, 300.0, 310.0, 192.0, 160.0)


def _random_map(seed: int = 0) -> SparseMap:
    rng = np.random.default_rng(seed)
    K, M = 6, 50
    T = np.stack([make_pose(Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix(), rng.normal(size=3))
                  for _ in range(K)])
    obs_point, obs_keyframe = [], []
    for m in range(M):
        views = rng.choice(K, size=int(rng.integers(2, 5)), replace=False)
        obs_point += [m] * len(views)
        obs_keyframe += list(views)
    return SparseMap(
        keyframe_indices=np.array([0, 4, 9, 15, 22, 30], dtype=np.int64),
        T_world_cam=T,
        points=rng.normal(size=(M, 3)),
        colors=rng.integers(0, 256, size=(M, 3)).astype(np.uint8),
        obs_point=np.array(obs_point, dtype=np.int64),
        obs_keyframe=np.array(obs_keyframe, dtype=np.int64),
        obs_uv=rng.uniform(0, 300, size=(len(obs_point), 2)),
    )


def _canonical_obs(smap: SparseMap) -> np.ndarray:
    order = np.lexsort((smap.obs_keyframe, smap.obs_point))
    return np.column_stack([smap.obs_point[order], smap.obs_keyframe[order], smap.obs_uv[order]])


def test_round_trip(tmp_path):
    smap = _random_map()
    paths = RunPaths(tmp_path)
    save_sparse_map(paths, smap, CAMERA)
    back = load_sparse_map(paths)
    np.testing.assert_array_equal(back.keyframe_indices, smap.keyframe_indices)
    np.testing.assert_allclose(back.T_world_cam, smap.T_world_cam, atol=1e-12)
    np.testing.assert_array_equal(back.points, smap.points)
    np.testing.assert_array_equal(back.colors, smap.colors)
    np.testing.assert_array_equal(_canonical_obs(back), _canonical_obs(smap))
    assert back.unit == "arbitrary"


def test_a_camera_with_distortion_is_a_callers_mistake(tmp_path):
    from dataclasses import replace

    with pytest.raises(ValueError, match="still has distortion"):
        save_sparse_map(RunPaths(tmp_path), _random_map(), replace(CAMERA, distortion=(0.1, 0.0, 0.0, 0.0, 0.0)))


def test_classic_binary_layout(tmp_path):
    """Parse cameras.bin / images.bin by hand as nerfstudio's and gsplat's readers do."""
    smap = _random_map(1)
    save_sparse_map(tmp_path / "sparse", smap, CAMERA)
    data = (tmp_path / "sparse" / "cameras.bin").read_bytes()
    (count,) = struct.unpack_from("<Q", data, 0)
    camera_id, model_id, width, height = struct.unpack_from("<iiQQ", data, 8)
    params = struct.unpack_from("<4d", data, 8 + 24)
    assert (count, camera_id, model_id, width, height) == (1, 1, 1, 384, 320)  # model 1 = PINHOLE
    assert params == (300.0, 310.0, 192.0, 160.0)

    data = (tmp_path / "sparse" / "images.bin").read_bytes()
    (count,) = struct.unpack_from("<Q", data, 0)
    assert count == len(smap.keyframe_indices)
    offset = 8
    image_id = struct.unpack_from("<I", data, offset)[0]
    qwxyz = np.array(struct.unpack_from("<4d", data, offset + 4))
    t = np.array(struct.unpack_from("<3d", data, offset + 36))
    offset += 64
    end = data.index(b"\0", offset)
    name = data[offset:end].decode()
    (n_points2d,) = struct.unpack_from("<Q", data, end + 1)
    first_xy = struct.unpack_from("<2d", data, end + 9)
    T_cam_world = invert_pose(smap.T_world_cam[image_id - 1])
    q_expected = rotmat_to_quat_wxyz(T_cam_world[:3, :3])
    assert name == f"{smap.keyframe_indices[image_id - 1]:06d}.png"
    assert min(np.abs(qwxyz - q_expected).max(), np.abs(qwxyz + q_expected).max()) < 1e-12
    np.testing.assert_allclose(t, T_cam_world[:3, 3], atol=1e-12)
    mine = smap.obs_keyframe == image_id - 1
    assert n_points2d == mine.sum()
    np.testing.assert_array_equal(first_xy, smap.obs_uv[mine][0])  # pixel centres stay at +0.5


def test_missing_model_is_clear(tmp_path):
    with pytest.raises(ArthrosplatError, match="no COLMAP model"):
        load_sparse_map(RunPaths(tmp_path))


def test_load_trajectory_indices_from_fps(tmp_path):
    paths = RunPaths(tmp_path)
    write_json(paths.frames_index, {"fps": 30.0})
    indices = np.array([0, 1, 2, 5, 7, 299])
    T = np.tile(np.eye(4), (len(indices), 1, 1))
    T[:, :3, 3] = np.arange(len(indices))[:, None]
    write_tum(paths.trajectory, indices / 30.0, T)
    got_indices, got_T = load_trajectory(paths)
    np.testing.assert_array_equal(got_indices, indices)
    np.testing.assert_allclose(got_T, T, atol=1e-9)
