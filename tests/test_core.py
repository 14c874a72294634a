"""The shared foundation: atomic I/O, camera.json, rigid transforms, TUM files, run folder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import (
    invert_pose,
    look_at,
    project_points,
    quat_wxyz_to_rotmat,
    read_tum,
    rotmat_to_quat_wxyz,
    transform_points,
    unproject_depth,
    write_tum,
)
from arthrosplat.io import atomic_path, jsonable, load_npy, read_image, read_json, save_npy, write_image, write_json
from arthrosplat.run import RunPaths, invalidate_from, require_stage, stage_finished, write_stage_record


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    return T


def test_atomic_path_keeps_old_file_when_writer_fails(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_json_and_npy_round_trip(tmp_path):
    write_json(tmp_path / "x.json", {"a": np.float32(1.5), "b": np.arange(3)})
    assert read_json(tmp_path / "x.json") == {"a": 1.5, "b": [0, 1, 2]}
    data = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32)
    save_npy(tmp_path / "d.npy", data)
    np.testing.assert_array_equal(load_npy(tmp_path / "d.npy"), data)


def test_jsonable_strict_mode_nulls_only_non_finite_floats():
    obj = {"a": np.float64("nan"), "b": [1.0, np.inf, -np.inf], 3: np.array([0.5, np.nan]), "c": "nan"}
    strict = jsonable(obj, nonfinite_as_null=True)
    assert strict == {"a": None, "b": [1.0, None, None], "3": [0.5, None], "c": "nan"}
    json.loads(json.dumps(strict, allow_nan=False))  # strict JSON: no NaN literal left
    assert jsonable(obj)["b"][1] == float("inf")  # the default keeps floats as they are


def test_corrupt_artefacts_are_clear_errors(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ArthrosplatError, match="not valid JSON"):
        read_json(tmp_path / "bad.json")
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    with pytest.raises(ArthrosplatError, match="unreadable"):
        load_npy(tmp_path / "bad.npy")
    with pytest.raises(ArthrosplatError, match="not found"):
        read_json(tmp_path / "missing.json")


def test_image_round_trip_rgb_and_uint16(tmp_path):
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red stays red: RGB on both sides
    write_image(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "c.png"), rgb)
    depth = (np.arange(24, dtype=np.uint16) * 2000).reshape(4, 6)
    write_image(tmp_path / "d.png", depth)
    np.testing.assert_array_equal(read_image(tmp_path / "d.png", unchanged=True), depth)


def test_camera_json_validation(tmp_path):
    good = {"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240}
    cam = Camera.from_dict(good)
    assert cam.K[0, 2] == 320 and cam.K_opencv[0, 2] == 319.5
    for key in ("fx", "height"):
        bad = dict(good)
        del bad[key]
        with pytest.raises(ArthrosplatError, match=f"missing key.*{key}"):
            Camera.from_dict(bad)
    with pytest.raises(ArthrosplatError, match="positive"):
        Camera.from_dict({**good, "fx": -1})
    with pytest.raises(ArthrosplatError, match="key cx = .abc. is not a number"):
        Camera.from_dict({**good, "cx": "abc"})
    with pytest.raises(ArthrosplatError, match="distortion"):
        Camera.from_dict({**good, "distortion": [0.1, 0.2, 0.3]})
    path = tmp_path / "camera.json"
    Camera.from_dict({**good, "distortion": [0.1, 0, 0, 0, 0]}).save(path)
    assert Camera.load(path).distortion == (0.1, 0, 0, 0, 0)


def test_resized_camera_maps_pixel_centres_exactly():
    cam = Camera(640, 480, 500.0, 510.0, 321.0, 239.0)
    small = cam.resized(320, 240)
    point = np.array([[3.0, -2.0, 40.0]])
    uv_full, _ = project_points(cam.K, np.eye(4), point)
    uv_small, _ = project_points(small.K, np.eye(4), point)
    np.testing.assert_allclose(uv_small, uv_full / 2)
    # the centre of pixel (0, 0) of the small image is the corner shared by full pixels 0 and 1
    assert small.pixel_rays()[0, 0, 0] == pytest.approx((0.5 * 2 - cam.cx) / cam.fx)


def test_invert_and_transform():
    T = random_poses(5)
    np.testing.assert_allclose(invert_pose(T) @ T, np.tile(np.eye(4), (5, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(invert_pose(T), np.linalg.inv(T), atol=1e-12)
    X = np.random.default_rng(1).normal(size=(7, 3))
    np.testing.assert_allclose(transform_points(T[0], X), (T[0] @ np.c_[X, np.ones(7)].T).T[:, :3])


def test_quaternion_conversions_match_scipy():
    R = Rotation.random(20, random_state=3)
    xyzw = R.as_quat()
    wxyz = np.c_[xyzw[:, 3], xyzw[:, :3]] * 2.5  # unnormalised on purpose
    np.testing.assert_allclose(quat_wxyz_to_rotmat(wxyz), R.as_matrix(), atol=1e-12)
    back = rotmat_to_quat_wxyz(R.as_matrix())
    np.testing.assert_allclose(quat_wxyz_to_rotmat(back), R.as_matrix(), atol=1e-12)
    assert np.all(back[:, 0] >= 0)


def test_projection_and_unprojection_invert_each_other():
    K = np.array([[200.0, 0, 96], [0, 210.0, 80], [0, 0, 1]])
    depth = np.full((160, 192), 25.0)
    points_cam = unproject_depth(K, depth).reshape(-1, 3)
    uv, z = project_points(K, np.eye(4), points_cam)
    vv, uu = np.mgrid[0:160, 0:192]
    np.testing.assert_allclose(uv[:, 0], uu.ravel() + 0.5)
    np.testing.assert_allclose(uv[:, 1], vv.ravel() + 0.5)
    np.testing.assert_allclose(z, 25.0)
    uv, _ = project_points(K, np.eye(4), np.array([[0.0, 0.0, -1.0]]))
    assert np.isnan(uv).all()


def test_look_at_points_the_optical_axis_at_the_target():
    T = look_at(np.array([1.0, 2.0, 3.0]), np.array([4.0, 6.0, 3.0]), up=np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(T[:3, 2], np.array([3.0, 4.0, 0.0]) / 5)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0  # image "down" points away from world up


def test_tum_round_trip(tmp_path):
    T = random_poses(6, seed=2)
    stamps = np.arange(6) / 25.0
    write_tum(tmp_path / "t.tum", stamps, T)
    stamps2, T2 = read_tum(tmp_path / "t.tum")
    np.testing.assert_allclose(stamps2, stamps)
    np.testing.assert_allclose(T2, T, atol=1e-7)
    line = (tmp_path / "t.tum").read_text().splitlines()[1].split()
    xyzw = Rotation.from_matrix(T[0, :3, :3]).as_quat()
    sign = np.sign(xyzw[3])
    np.testing.assert_allclose(np.array(line[4:], float), xyzw * sign, atol=1e-9)
    (tmp_path / "bad.tum").write_text("0 1 2 3\n")
    with pytest.raises(ArthrosplatError, match="8 numbers"):
        read_tum(tmp_path / "bad.tum")


def test_stage_records_and_resume(tmp_path):
    paths = RunPaths(tmp_path / "run")
    config = {"long_side": 384, "frames": None}
    assert not stage_finished(paths, "ingest", config)
    with pytest.raises(ArthrosplatError, match="no finished ingest"):
        require_stage(paths, "ingest")
    write_stage_record(paths, "ingest", config, started=0.0)
    write_stage_record(paths, "slam", {"a": 1}, started=0.0)
    assert stage_finished(paths, "ingest", config)
    assert not stage_finished(paths, "ingest", {**config, "long_side": 256})
    invalidate_from(paths, "ingest")
    assert not paths.stage_record("slam").exists()
    paths.stage_record("ingest").parent.mkdir(parents=True, exist_ok=True)
    paths.stage_record("ingest").write_text("{torn")
    assert not stage_finished(paths, "ingest", config)


def test_run_paths_refuse_escapes(tmp_path):
    paths = RunPaths(tmp_path / "run")
    assert paths.inside("annotations/acl/000001.png").is_relative_to((tmp_path / "run").resolve())
    for bad in ("../outside.json", "/etc/passwd", "a/../../b"):
        with pytest.raises(ArthrosplatError, match="leaves the run folder"):
            paths.inside(bad)
    assert json.loads(json.dumps(str(paths.frame_png(7)))).endswith("frames/000007.png")
