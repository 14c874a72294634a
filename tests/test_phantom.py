"""The synthetic knee phantom: files, ground-truth self-consistency, safety of the scope motion,
determinism and the command line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.cli import main as cli_main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, read_tum, transform_points
from arthrosplat.io import read_image
from arthrosplat.phantom import PhantomConfig, generate, load_gt_mesh

REQUIRED_PARTS = {"femoral_condyle_medial", "femoral_condyle_lateral", "tibial_plateau", "meniscus_medial",
                  "meniscus_lateral", "acl", "pcl", "synovium"}

# Small and fast, but over 4 s of motion (fps 3) so that frames differ by millimetres. 192×160
# rather than smaller: at coarser pixels, interpolating depth between pixel centres (the test's
# own approximation of the surface) errs by more than the 0.05 mm being checked.
SMALL = PhantomConfig(frames=12, width=192, height=160, fps=3.0, motion="common", seed=3)


@pytest.fixture(scope="module")
def phantom(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("phantom") / "knee"
    generate(out, SMALL)
    return out


@pytest.fixture(scope="module")
def gt_mesh(phantom):
    """The written mesh with its proximity structure built once for all motion tests."""
    mesh, labels, names = load_gt_mesh(phantom / "gt")
    return mesh, labels, names


def _load_frame(out: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    depth = np.load(out / "gt" / "depth" / f"{index:06d}.npy")
    normals = np.load(out / "gt" / "normals" / f"{index:06d}.npy")
    labels = read_image(out / "gt" / "labels" / f"{index:06d}.png", unchanged=True)
    return depth, normals, labels


def test_writes_every_file_with_the_documented_types(phantom):
    camera = Camera.load(phantom / "camera.json")
    assert (camera.width, camera.height) == (192, 160)
    assert abs(camera.cx - 96.0) < 1e-9 and abs(camera.cy - 80.0) < 1e-9
    for index in range(SMALL.frames):
        frame = read_image(phantom / "frames" / f"{index:06d}.png")
        assert frame.shape == (160, 192, 3) and frame.dtype == np.uint8
        depth, normals, labels = _load_frame(phantom, index)
        assert depth.dtype == np.float32 and depth.shape == (160, 192)
        assert normals.dtype == np.float32 and normals.shape == (160, 192, 3)
        assert labels.dtype == np.uint8 and labels.shape == (160, 192)
    from arthrosplat.video import iter_video_frames

    decoded = list(iter_video_frames(phantom / "video.mp4"))
    assert len(decoded) == SMALL.frames
    for index in (0, SMALL.frames - 1):
        png = read_image(phantom / "frames" / f"{index:06d}.png").astype(np.float64)
        mse = np.mean((decoded[index].astype(np.float64) - png) ** 2)
        assert 10 * np.log10(255.0**2 / mse) > 30.0          # the same frames, lossy H.264
    names = json.loads((phantom / "gt" / "labels.json").read_text())
    assert names["0"] == "none"
    assert REQUIRED_PARTS <= set(names.values())
    stamps, T = read_tum(phantom / "gt" / "trajectory.tum")
    assert len(stamps) == SMALL.frames
    np.testing.assert_allclose(stamps, np.arange(SMALL.frames) / SMALL.fps, atol=1e-6)
    exposure = json.loads((phantom / "gt" / "exposure.json").read_text())
    assert len(exposure["frames"]) == SMALL.frames
    assert {"vignetting_r2", "vignetting_r4", "light_power", "exposure_target"} <= set(exposure["optics"])
    summary = json.loads((phantom / "phantom.json").read_text())
    assert summary["frames"] == SMALL.frames


def test_notch_landmarks_lie_on_the_condyle_walls(phantom):
    from arthrosplat.phantom.anatomy import part_distances

    landmarks = json.loads((phantom / "gt" / "landmarks.json").read_text())
    medial = np.array(landmarks["points"]["notch_medial_wall"])
    lateral = np.array(landmarks["points"]["notch_lateral_wall"])
    width = landmarks["distances_mm"]["notch_width"]["mm"]
    assert abs(width - np.linalg.norm(medial - lateral)) < 1e-9
    assert 15.0 < width < 25.0                                   # an adult notch is ~20 mm wide
    assert medial[0] < 0 < lateral[0] and np.allclose(medial[1:], lateral[1:])
    # On the implicit surfaces of the two condyles (rows 0 and 1), to marching-cubes accuracy.
    distances = part_distances(np.stack([medial, lateral]))
    assert abs(distances[0, 0]) < 0.1 and abs(distances[1, 1]) < 0.1


def test_field_stop_mask_matches_frames_and_ground_truth(phantom):
    mask = read_image(phantom / "gt" / "fov_mask.png", unchanged=True)
    assert set(np.unique(mask)) == {0, 255}
    inside = mask == 255
    camera = Camera.load(phantom / "camera.json")
    u, v = np.meshgrid(np.arange(192) + 0.5, np.arange(160) + 0.5)
    radius = np.sqrt(inside.sum() / np.pi)
    expected = (u - camera.cx) ** 2 + (v - camera.cy) ** 2 < radius**2
    assert (expected == inside).mean() > 0.99
    # Field of view across the stop, as an arthroscope's.
    fov = 2 * np.degrees(np.arctan(radius / camera.fx))
    assert 70 <= fov <= 90
    for index in (0, 7):
        frame = read_image(phantom / "frames" / f"{index:06d}.png")
        depth, normals, labels = _load_frame(phantom, index)
        assert frame[~inside].max() == 0
        assert (depth[~inside] == 0).all() and (labels[~inside] == 0).all()
        assert (depth[inside] > 0).all() and (labels[inside] > 0).all()   # a closed cavity: every ray hits
        assert frame[inside].mean() > 40                                   # and the image is exposed


def _inverse_depth_bilinear(depth: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth at continuous pixel positions by bilinear interpolation of 1/z (exact on a plane);
    also whether all four neighbours are valid and on one smooth surface (no occlusion edge)."""
    H, W = depth.shape
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < W) & (y0 + 1 < H)
    x0c, y0c = np.clip(x0, 0, W - 2), np.clip(y0, 0, H - 2)
    corners = np.stack([depth[y0c, x0c], depth[y0c, x0c + 1], depth[y0c + 1, x0c], depth[y0c + 1, x0c + 1]])
    ok &= (corners > 0).all(axis=0)
    ok &= (corners.max(axis=0) - corners.min(axis=0)) < 0.6
    fx, fy = x - x0c, y - y0c
    inv = 1.0 / np.where(corners > 0, corners, 1.0)
    interp = ((1 - fx) * (1 - fy) * inv[0] + fx * (1 - fy) * inv[1] + (1 - fx) * fy * inv[2] + fx * fy * inv[3])
    return 1.0 / interp, ok


def _correspondences(out: Path, i: int, j: int, T_world_cam: np.ndarray, K: np.ndarray):
    depth_i, _, labels_i = _load_frame(out, i)
    depth_j, _, labels_j = _load_frame(out, j)
    H, W = depth_i.shape
    v, u = np.nonzero(depth_i > 0)
    z = depth_i[v, u].astype(np.float64)
    rays = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones_like(z)], axis=1)
    points_world = transform_points(T_world_cam[i], rays * z[:, None])
    points_j = transform_points(invert_pose(T_world_cam[j]), points_world)
    in_front = points_j[:, 2] > 0.5
    uv = np.stack([K[0, 0] * points_j[:, 0] / points_j[:, 2] + K[0, 2],
                   K[1, 1] * points_j[:, 1] / points_j[:, 2] + K[1, 2]], axis=1)
    z_interp, ok = _inverse_depth_bilinear(depth_j, np.where(in_front[:, None], uv, -10.0))
    ok &= in_front
    return points_j[:, 2], z_interp, ok, labels_i[v, u], labels_j, uv


def test_gt_depth_reprojects_onto_other_frames(phantom):
    K = Camera.load(phantom / "camera.json").K
    _, T = read_tum(phantom / "gt" / "trajectory.tum")
    moved = np.linalg.norm(T[6, :3, 3] - T[0, :3, 3])
    assert moved > 1.0, "frames too close together for a meaningful test"
    for i, j in ((0, 3), (0, 6), (5, 11)):
        z_pred, z_interp, ok, *_ = _correspondences(phantom, i, j, T, K)
        visible = ok & (z_pred < z_interp + 0.5)          # the rest is occluded in frame j
        assert visible.sum() > 0.2 * ok.size
        error = np.abs(z_pred[visible] - z_interp[visible])
        assert np.quantile(error, 0.99) < 0.05, (i, j, np.quantile(error, [0.5, 0.99]))
        assert np.median(error) < 0.01
    # The check has teeth: a 0.3 mm error in one pose shows up.
    shifted = T.copy()
    shifted[6, :3, 3] += 0.3 * shifted[6, :3, 2]
    z_pred, z_interp, ok, *_ = _correspondences(phantom, 0, 6, shifted, K)
    visible = ok & (z_pred < z_interp + 0.5)
    assert np.median(np.abs(z_pred[visible] - z_interp[visible])) > 0.1


def test_labels_agree_between_frames(phantom):
    K = Camera.load(phantom / "camera.json").K
    _, T = read_tum(phantom / "gt" / "trajectory.tum")
    for i, j in ((0, 4), (3, 9)):
        z_pred, z_interp, ok, labels_i, labels_j, uv = _correspondences(phantom, i, j, T, K)
        visible = ok & (np.abs(z_pred - z_interp) < 0.05)
        cols = np.floor(uv[visible, 0]).astype(int)
        rows = np.floor(uv[visible, 1]).astype(int)
        agree = labels_j[rows, cols] == labels_i[visible]
        assert agree.mean() > 0.97, agree.mean()


def _first_hit(v0: np.ndarray, e1: np.ndarray, e2: np.ndarray, origin: np.ndarray,
               direction: np.ndarray) -> tuple[int, float]:
    """Möller–Trumbore against every triangle (corner ``v0 [F, 3]``, edges ``e1, e2 [F, 3]``):
    (face, ray parameter) of the first hit."""
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    safe = np.where(np.abs(det) > 1e-15, det, 1.0)
    s = origin - v0
    a = np.einsum("ij,ij->i", s, p) / safe
    q = np.cross(s, e1)
    b = (q @ direction) / safe
    t = np.einsum("ij,ij->i", e2, q) / safe
    hit = (np.abs(det) > 1e-15) & (a >= 0) & (b >= 0) & (a + b <= 1) & (t > 0)
    face = int(np.argmin(np.where(hit, t, np.inf)))
    return face, float(t[face])


def test_depth_labels_and_normals_match_an_independent_ray_cast(phantom, gt_mesh):
    """Intersect pixel rays with the written mesh.ply by brute force (not embree, not the renderer)."""
    mesh, face_labels, names = gt_mesh
    assert len(face_labels) == len(mesh.faces) and set(np.unique(face_labels)) <= set(names)
    assert mesh.is_watertight
    camera = Camera.load(phantom / "camera.json")
    _, T = read_tum(phantom / "gt" / "trajectory.tum")
    index = 5
    depth, normals, labels = _load_frame(phantom, index)
    rng = np.random.default_rng(0)
    v, u = np.nonzero(depth > 0)
    pick = rng.choice(len(v), 30, replace=False)
    R, eye = T[index, :3, :3], T[index, :3, 3]
    triangles = np.asarray(mesh.triangles)
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    agreement = []
    for r, c in zip(v[pick], u[pick]):
        ray = np.array([(c + 0.5 - camera.cx) / camera.fx, (r + 0.5 - camera.cy) / camera.fy, 1.0])
        face, t = _first_hit(v0, e1, e2, eye, R @ ray)     # z-component 1: t is the z-depth
        assert abs(t - depth[r, c]) < 1e-3
        assert face_labels[face] == labels[r, c]
        n = normals[r, c]
        assert abs(np.linalg.norm(n) - 1) < 1e-4 and n @ ray < 0      # unit, facing the camera
        agreement.append(n @ (R.T @ mesh.face_normals[face]))
    # Shading normals are smooth, so they differ from the facet's a little (a lot only on the
    # rare facets that marching cubes stretches across a sharp rim).
    assert np.quantile(agreement, 0.1) > np.cos(np.radians(15)) and min(agreement) > 0


def test_auto_exposure_gain_is_smooth_and_follows_brightness(phantom):
    exposure = json.loads((phantom / "gt" / "exposure.json").read_text())
    optics = exposure["optics"]
    rows = exposure["frames"]
    gain = optics["exposure_target"] / rows[0]["brightness"]
    for row in rows:
        wanted = optics["exposure_target"] / row["brightness"]
        if row["index"] > 0:
            gain = np.exp(np.log(gain) + optics["exposure_rate"] * (np.log(wanted) - np.log(gain)))
        assert abs(row["gain"] - gain) < 1e-9 * gain


def test_same_seed_gives_identical_output_and_another_seed_does_not(tmp_path):
    conf = PhantomConfig(frames=4, width=96, height=80, fps=3.0, motion="pivot", seed=5, motion_blur=True)
    generate(tmp_path / "a", conf)
    generate(tmp_path / "b", conf)
    for rel in ("frames/000000.png", "frames/000003.png", "gt/depth/000002.npy", "gt/normals/000003.npy",
                "gt/labels/000001.png", "gt/trajectory.tum", "gt/mesh.ply", "gt/exposure.json", "camera.json"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    generate(tmp_path / "c", dataclasses.replace(conf, seed=6))
    assert (tmp_path / "c/frames/000001.png").read_bytes() != (tmp_path / "a/frames/000001.png").read_bytes()
    assert (tmp_path / "c/gt/trajectory.tum").read_bytes() != (tmp_path / "a/gt/trajectory.tum").read_bytes()


@pytest.mark.parametrize("motion", ["common", "pivot", "inout", "roll"])
def test_scope_stays_inside_the_cavity_and_clear_of_tissue(motion, gt_mesh):
    """For 200 frames of every motion: ray parity against the closed mesh says the tip is inside
    the cavity, the mesh is ≥ 2.5 mm away, and the median viewing distance is 5–40 mm."""
    import trimesh

    from arthrosplat.phantom.motion import _view_rays, plan_trajectory

    mesh = gt_mesh[0]
    trajectory = plan_trajectory(motion, 200, 25.0, 0)
    tips = trajectory.tips
    intersector = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)
    for direction in ([0.3, 0.5, 0.81], [-0.7, 0.1, -0.7]):
        dirs = np.tile(np.asarray(direction) / np.linalg.norm(direction), (len(tips), 1))
        _, ray_index = intersector.intersects_id(tips, dirs, multiple_hits=True)
        crossings = np.bincount(ray_index, minlength=len(tips))
        assert (crossings % 2 == 1).all(), f"{motion}: tip outside the cavity"
    _, distance, _ = trimesh.proximity.closest_point(mesh, tips)
    assert distance.min() > 2.5, f"{motion}: tip {distance.min():.2f} mm from tissue"
    # Typical viewing distance: median over 13 rays across the field of view.
    rays = _view_rays(80.0)
    origins = np.repeat(tips, len(rays), axis=0)
    dirs = np.einsum("nij,rj->nri", trajectory.T_world_cam[:, :3, :3], rays).reshape(-1, 3)
    locations, ray_index, _ = intersector.intersects_location(origins, dirs, multiple_hits=False)
    assert len(np.unique(ray_index)) == len(origins), "a ray left the closed cavity"
    reach = np.zeros(len(origins))
    reach[ray_index] = np.linalg.norm(locations - origins[ray_index], axis=1)
    typical = np.median(reach.reshape(len(tips), len(rays)), axis=1)
    assert typical.min() > 5.0 and typical.max() < 40.0, (typical.min(), typical.max())
    # Smooth and really moving: tens of mm of tip travel or tens of degrees of view.
    steps = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert steps.max() < 1.0
    axes = trajectory.T_world_cam[:, :3, 2]
    turned = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", axes[1:], axes[:-1]), -1, 1))).sum()
    assert steps.sum() > 10.0 or turned > 60.0


def test_distorted_frames_follow_opencv_distortion_of_camera_json(tmp_path):
    """Render one pose with and without lens distortion: each pinhole pixel's 3D point, projected
    with OpenCV's forward model and camera.json's coefficients, lands on the same depth."""
    import cv2

    conf = PhantomConfig(frames=2, width=192, height=160, fps=3.0, motion="pivot", seed=1)
    generate(tmp_path / "pinhole", conf)
    generate(tmp_path / "distorted", dataclasses.replace(conf, distortion=(-0.12, 0.02, 0.001, -0.001)))
    pinhole = Camera.load(tmp_path / "pinhole" / "camera.json")
    distorted = Camera.load(tmp_path / "distorted" / "camera.json")
    assert distorted.distortion == (-0.12, 0.02, 0.001, -0.001) and pinhole.K.tolist() == distorted.K.tolist()
    depth_pin = np.load(tmp_path / "pinhole" / "gt" / "depth" / "000001.npy")
    depth_dis = np.load(tmp_path / "distorted" / "gt" / "depth" / "000001.npy")
    v, u = np.nonzero(depth_pin > 0)
    z = depth_pin[v, u].astype(np.float64)
    K = pinhole.K
    X = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], axis=1)
    projected, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), distorted.K_opencv, np.asarray(distorted.distortion))
    uv = projected.reshape(-1, 2) + 0.5
    z_dis, ok = _inverse_depth_bilinear(depth_dis, uv)
    assert ok.mean() > 0.5
    error = np.abs(z_dis[ok] - z[ok])
    assert np.quantile(error, 0.99) < 0.1 and np.median(error) < 0.01
    # ... and the distortion is not negligible: pixels really moved.
    assert np.abs(uv - np.stack([u + 0.5, v + 0.5], axis=1)).max() > 3.0


def test_cli_writes_every_listed_file(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["-q", "phantom", str(out), "--frames", "3", "--width", "64", "--height", "48",
                     "--motion", "roll", "--seed", "2", "--fps", "10"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "phantom.json").read_text())
    for rel in summary["files"].values():
        if "%06d" in rel:
            for index in range(3):
                assert (out / (rel % index)).is_file(), rel % index
        else:
            assert (out / rel).is_file(), rel
        assert rel.split("/")[-1].split("%")[0] in printed
    assert Camera.load(out / "camera.json").width == 64


@pytest.mark.parametrize("args", [
    ["--frames", "0"], ["--width", "95"], ["--height", "16"], ["--fps", "-1"], ["--motion", "spin"],
    ["--frames", "many"], ["--distortion", "a,b"], ["--distortion", "0.1,0.2"],
])
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as info:
        code = cli_main(["phantom", str(tmp_path / "bad"), *args])
        raise SystemExit(code)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error" in err


def test_refuses_to_write_into_a_foreign_folder(tmp_path):
    from arthrosplat.errors import ArthrosplatError

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ArthrosplatError, match="not empty"):
        generate(tmp_path, PhantomConfig(frames=2, width=64, height=48))


def test_generate_or_reuse_renders_once_per_configuration(tmp_path):
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    conf = PhantomConfig(frames=3, width=64, height=48, seed=1)
    _, reused = generate_or_reuse(tmp_path / "ph", conf)
    assert not reused
    stamp = (tmp_path / "ph" / "phantom.json").stat().st_mtime_ns
    _, reused = generate_or_reuse(tmp_path / "ph", conf)
    assert reused and (tmp_path / "ph" / "phantom.json").stat().st_mtime_ns == stamp
    _, reused = generate_or_reuse(tmp_path / "ph", PhantomConfig(frames=3, width=64, height=48, seed=2))
    assert not reused


@pytest.mark.parametrize("changes, message", [
    ({"frames": 1}, "frames must be at least 2"),
    ({"width": 95}, "width must be an even number"),
    ({"motion": "spin"}, "unknown motion 'spin'"),
    ({"texture": "coarse"}, "unknown texture"),
    ({"distortion": (0.1, 0.2)}, "distortion takes 4 or 5"),
    ({"blurred_frames": 0.9}, "blurred_frames is a fraction"),
])
def test_a_config_is_checked_when_it_is_built(changes, message):
    """An unusable setting is refused on construction, as a ``ConfigError`` (a ``ValueError`` for
    library callers, one line and exit 2 at the command line), not later in ``generate``."""
    from arthrosplat.options import ConfigError

    with pytest.raises(ConfigError, match=message):
        PhantomConfig(**changes)
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(PhantomConfig(), **changes)


def test_every_flag_sets_its_config_field(tmp_path):
    """The parser's flags come from PhantomConfig's field metadata: each one reaches its field."""
    import argparse

    from arthrosplat.options import config_from_args
    from arthrosplat.phantom import cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args([
        "phantom", str(tmp_path), "--motion", "orbit", "--frames", "7", "--seed", "4", "--width", "96",
        "--height", "80", "--fps", "12.5", "--motion-blur", "--instruments", "--speculars", "--debris", "3",
        "--blurred-frames", "0.25", "--texture", "fine", "--tissue-colours", "similar",
    ])
    conf = config_from_args(PhantomConfig, args)
    assert conf == PhantomConfig(
        frames=7, width=96, height=80, fps=12.5, motion="orbit", seed=4, motion_blur=True, instruments=True,
        speculars=True, debris=3, blurred_frames=0.25, texture="fine", tissue_colours="similar",
    )
    assert config_from_args(PhantomConfig, parser.parse_args(["phantom", str(tmp_path)])) == PhantomConfig()


def test_an_unknown_motion_from_code_is_a_value_error():
    from arthrosplat.phantom.motion import plan_trajectory

    with pytest.raises(ValueError, match="unknown motion 'spin'") as info:
        plan_trajectory("spin", 10, 25.0, 0)
    assert not isinstance(info.value, ArthrosplatError)
