"""AR tools on analytic Gaussian scenes and a synthetic run folder: picking, distances, scale,
annotation and the CLI's JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arthrosplat.ar.model import GaussianModel, render_depth
from arthrosplat.camera import Camera
from arthrosplat.geometry import look_at
from arthrosplat.io import write_image, write_json
from arthrosplat.run import RunPaths

from helpers.ar_runs import AR_CAMERA as CAMERA
from helpers.ar_runs import NATIVE, combine, ligament_scene, make_run, plane_gaussians, run_cli, scene_poses

# ---------------------------------------------------------------------------------------------
# Analytic scenes


def two_planes() -> tuple[GaussianModel, int]:
    """A red plane at z = 5 in front of a blue plane at z = 8; returns the model and the front count."""
    front = plane_gaussians(5.0, 2.0, 0.1, (0.9, 0.2, 0.2))
    back = plane_gaussians(8.0, 3.0, 0.1, (0.2, 0.2, 0.9))
    return combine(front, back), len(front["means"])


# ---------------------------------------------------------------------------------------------
# Picking


def centre_pick(model: GaussianModel, T_world_cam, K, uv, half=5):
    """The authors' Unity pick: centroid of every Gaussian whose projected centre is in a box."""
    from arthrosplat.geometry import invert_pose, project_points

    means = model.means.numpy().astype(np.float64)
    px, z = project_points(K, invert_pose(T_world_cam), means)
    inside = (np.abs(px - uv).max(axis=1) <= half) & (z > 0)
    return means[inside].mean(axis=0)


def test_pick_hits_the_visible_plane_not_the_one_behind():
    from arthrosplat.ar.picking import pick_pixels

    model, _ = two_planes()
    T = np.eye(4)
    uv = np.array([[48.0, 40.0], [20.3, 15.7], [70.5, 60.5]])
    picks = pick_pixels(model, T, CAMERA.K, uv)
    assert picks.valid.all()
    np.testing.assert_allclose(picks.points[:, 2], 5.0, atol=1e-3)
    # The point lies on the pixel's ray: x = (u - cx) / fx · z.
    np.testing.assert_allclose(picks.points[:, 0], (uv[:, 0] - 48.0) / 80.0 * 5.0, atol=1e-3)
    np.testing.assert_allclose(picks.points[:, 1], (uv[:, 1] - 40.0) / 80.0 * 5.0, atol=1e-3)
    # Every Gaussian used is on the front plane (ids below the front count).
    assert all(len(g) and (g < 41 * 41).all() for g in picks.gaussians)
    # Picking by projected centre (no occlusion test) lands between the planes.
    naive = centre_pick(model, T, CAMERA.K, uv[0])
    assert naive[2] > 5.5


def test_pick_on_tilted_plane_and_rays_agree():
    from arthrosplat.ar.picking import pick_pixels, pick_rays

    model, _ = two_planes()
    T = look_at([0.4, -0.3, 0.0], [0.0, 0.0, 5.0], [0.0, -1.0, 0.0])
    uv = np.array([[30.5, 30.5], [60.2, 50.9]])
    picks = pick_pixels(model, T, CAMERA.K, uv)
    np.testing.assert_allclose(picks.points[:, 2], 5.0, atol=2e-3)
    assert np.all(picks.sigma < 0.01)
    rays = pick_rays(model, picks.origins, picks.directions, focal_px=80.0)
    np.testing.assert_allclose(rays.points, picks.points, atol=2e-3)


def test_pick_misses_empty_space():
    from arthrosplat.ar.picking import pick_pixels

    model = combine(plane_gaussians(5.0, 0.5, 0.1, (1, 0, 0)))
    picks = pick_pixels(model, np.eye(4), CAMERA.K, np.array([[2.0, 2.0], [48.0, 40.0]]))
    assert not picks.valid[0] and picks.valid[1]


# ---------------------------------------------------------------------------------------------
# Distances


def analytic_depth(K, T_world_cam, W, H, surface):
    """Depth map of an analytic surface by ray marching with bisection: ``surface(points) > 0`` inside."""
    rays = Camera(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2]).pixel_rays().reshape(-1, 3)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    lo, hi = np.full(len(rays), 0.1), np.full(len(rays), 30.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        inside = surface((rays * mid[:, None]) @ R.T + t) > 0
        hi = np.where(inside, mid, hi)
        lo = np.where(inside, lo, mid)
    return (0.5 * (lo + hi)).reshape(H, W)


def test_geodesic_equals_euclidean_on_a_plane():
    from arthrosplat.ar.geodesic import surface_geodesic

    K = CAMERA.K
    T = look_at([1.0, -0.5, 0.0], [0.0, 0.0, 5.0], [0.0, -1.0, 0.0])
    normal = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    depth = analytic_depth(K, T, 96, 80, lambda p: p @ normal - 5.0)
    p1 = np.array([-1.0, -0.5, 0.0])
    p1[2] = (5.0 - p1[:2] @ normal[:2]) / normal[2]
    p2 = np.array([1.2, 0.7, 0.0])
    p2[2] = (5.0 - p2[:2] @ normal[:2]) / normal[2]
    path = surface_geodesic(depth, K, T, p1, p2)
    assert path is not None
    assert path.length == pytest.approx(np.linalg.norm(p2 - p1), rel=1e-4)
    assert path.length >= np.linalg.norm(p2 - p1) - 1e-12


def test_geodesic_over_a_ridge_follows_the_profile():
    """Over a smooth ridge (a developable surface) the geodesic is the profile's arc length."""
    from arthrosplat.ar.geodesic import surface_geodesic

    K = np.array([[120.0, 0, 80.0], [0, 120.0, 60.0], [0, 0, 1]])
    T = np.eye(4)
    ridge = lambda x: 6.0 - 0.6 * np.exp(-x**2 / (2 * 0.3**2))
    depth = analytic_depth(K, T, 160, 120, lambda p: p[:, 2] - ridge(p[:, 0]))
    p1, p2 = np.array([-1.5, 0.1, ridge(-1.5)]), np.array([1.5, 0.1, ridge(1.5)])
    path = surface_geodesic(depth, K, T, p1, p2)
    x = np.linspace(-1.5, 1.5, 20001)
    expected = np.sum(np.hypot(np.diff(x), np.diff(ridge(x))))
    assert path.length == pytest.approx(expected, rel=3e-3)
    assert path.length > np.linalg.norm(p2 - p1) * 1.1


def test_geodesic_at_least_euclidean_on_the_model():
    from arthrosplat.ar.geodesic import surface_geodesic
    from arthrosplat.ar.picking import pick_pixels

    model, _ = two_planes()
    T = look_at([0.5, -0.3, 0.5], [0.0, 0.0, 5.0], [0.0, -1.0, 0.0])
    depth, _ = render_depth(model, T, CAMERA.K, 96, 80)
    picks = pick_pixels(model, T, CAMERA.K, np.array([[28.5, 25.5], [70.5, 55.5]]))
    path = surface_geodesic(depth, CAMERA.K, T, picks.points[0], picks.points[1])
    chord = np.linalg.norm(picks.points[1] - picks.points[0])
    assert chord <= path.length <= chord * 1.003


def test_distance_sigma_propagation():
    from arthrosplat.ar.measure import euclidean_with_sigma

    p1, p2 = np.array([[0.0, 0, 5]]), np.array([[3.0, 0, 9]])
    r1 = np.array([[0.0, 0, 1]])
    r2 = np.array([[1.0, 0, 0]])
    d, s = euclidean_with_sigma(p1, p2, r1, r2, np.array([0.1]), np.array([0.2]))
    assert d[0] == pytest.approx(5.0)
    assert s[0] == pytest.approx(np.hypot(0.8 * 0.1, 0.6 * 0.2))


def test_input_mapping_round_trip_with_distortion():
    from arthrosplat.ar.pixels import InputMapping

    native = Camera(640, 480, 500.0, 500.0, 320.0, 240.0, (-0.2, 0.05, 0.001, -0.001, 0.0))
    working = native.resized(320, 240).without_distortion()
    mapping = InputMapping(native, working, True)
    uv = np.array([[10.5, 20.5], [320.0, 240.0], [600.0, 400.0]])
    back = mapping.to_input(mapping.to_working(uv))
    np.testing.assert_allclose(back, uv, atol=1e-3)
    np.testing.assert_allclose(mapping.to_working([[320.0, 240.0]]), [[160.0, 120.0]], atol=1e-9)
    plain = InputMapping(NATIVE, CAMERA, False)
    np.testing.assert_allclose(plain.to_working([[96.0, 80.0], [1.0, 2.0]]), [[48.0, 40.0], [0.5, 1.0]])


# ---------------------------------------------------------------------------------------------
# A run folder: scale, annotation, persistence, CLI


@pytest.fixture(scope="module")
def ligament_run(tmp_path_factory):
    model, member = ligament_scene()
    root = tmp_path_factory.mktemp("ar_run")
    return make_run(root, model, scene_poses()), member


def fresh_run(tmp_path, base: RunPaths) -> RunPaths:
    import shutil

    shutil.copytree(base.root, tmp_path / "run")
    return RunPaths(tmp_path / "run")


def test_calibration_rescales_exactly(ligament_run, tmp_path):
    from arthrosplat.ar.session import ArRun

    paths = fresh_run(tmp_path, ligament_run[0])
    session = ArRun(paths)
    a = (40.0, 60.0), (150.0, 100.0)  # input pixels (native 192x160)
    b = (20.0, 20.0), (170.0, 140.0)
    before_a, before_b = session.measure(0, [a[0]], [a[1]])[0], session.measure(0, [b[0]], [b[1]])[0]
    assert before_a["unit"] == "arbitrary" and before_a["scale_source"] == "none"
    record = session.calibrate(0, a[0], a[1], 12.5)
    after_a, after_b = session.measure(0, [a[0]], [a[1]])[0], session.measure(0, [b[0]], [b[1]])[0]
    assert after_a["unit"] == "mm" and after_a["scale_source"] == "calibration"
    assert after_a["euclidean"] == pytest.approx(12.5, rel=1e-12)
    factor = record["mm_per_unit"]
    assert after_b["euclidean"] == pytest.approx(before_b["euclidean"] * factor, rel=1e-12)
    assert after_b["geodesic"] == pytest.approx(before_b["geodesic"] * factor, rel=1e-12)
    # σ: the points' part scales exactly; the length's scale term becomes the calibration's own
    # relative σ (its two picks) instead of the σ model's fitted c_scale.
    c_scale = session.reliability.sigma_model.scale
    length = before_b["euclidean"]
    points_part = before_b["euclidean_sigma"] ** 2 - c_scale * length**2
    expected = factor * np.sqrt(points_part + record["relative_sigma"] ** 2 * length**2)
    assert after_b["euclidean_sigma"] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert after_a["p1"] == before_a["p1"]  # points stay in run units
    # Reloads from disk in a new session.
    assert ArRun(paths).scale.mm_per_unit == pytest.approx(factor)


def test_scale_from_evaluation_alignment(ligament_run, tmp_path):
    from arthrosplat.ar.measure import load_scale

    paths = fresh_run(tmp_path, ligament_run[0])
    assert load_scale(paths).unit == "arbitrary"
    write_json(paths.eval_dir / "alignment.json", {"scale": 3.0, "rotation": np.eye(3).tolist(),
                                                  "translation": [0, 0, 0]})
    scale = load_scale(paths)
    assert (scale.unit, scale.source, scale.mm_per_unit) == ("mm", "evaluate", 3.0)


def test_measure_matches_the_plane_geometry(ligament_run):
    """Two pixels on the floor of frame 0: the distance equals the GT plane intersection distance."""
    from arthrosplat.ar.session import ArRun

    paths, _ = ligament_run
    session = ArRun(paths)
    T = session.pose(0)
    uv_in = np.array([[30.0, 130.0], [170.0, 140.0]])
    uv = uv_in / 2.0
    rays = np.stack([(uv[:, 0] - 48) / 80, (uv[:, 1] - 40) / 80, np.ones(2)], axis=1) @ T[:3, :3].T
    t = (6.0 - T[2, 3]) / rays[:, 2]
    truth = T[:3, 3] + rays * t[:, None]
    result = session.measure(0, uv_in[:1], uv_in[1:])[0]
    np.testing.assert_allclose(result["p1"], truth[0], atol=5e-3)
    np.testing.assert_allclose(result["p2"], truth[1], atol=5e-3)
    assert result["euclidean"] == pytest.approx(np.linalg.norm(truth[1] - truth[0]), rel=2e-3)
    assert result["geodesic"] >= result["euclidean"]
    # The evaluation's callable gives the same points.
    p1, p2 = session.measure_points(0, uv_in[:1], uv_in[1:])
    np.testing.assert_allclose(p1[0], result["p1"])


def test_mask_to_gaussians_to_masks(ligament_run, tmp_path):
    """Seed mask → label → reprojected masks: IoU ≈ 1 on the seed frame and on the other frames;
    the floor behind the patch is not labelled."""
    from arthrosplat.ar.annotate import label_masks
    from arthrosplat.ar.session import ArRun
    from arthrosplat.evaluate.annotation import iou

    base, member = ligament_run
    paths = fresh_run(tmp_path, base)
    session = ArRun(paths)
    indices, poses = session.trajectory
    truth = label_masks(session.model, np.nonzero(member)[0], poses, CAMERA.K, 96, 80)
    seed = truth[0]
    ids = session.gaussians_for_mask(int(indices[0]), seed)
    # No floor Gaussian hidden behind the patch (centre projecting 4 px or more inside the mask) is
    # labelled, though many project there (picking by projected centre would take them all).
    from scipy.ndimage import binary_erosion

    from arthrosplat.geometry import invert_pose, project_points

    uv, _ = project_points(CAMERA.K, invert_pose(poses[0]), session.model.means.numpy().astype(np.float64))
    inside = np.zeros(len(member), bool)
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < 96) & (uv[:, 1] >= 0) & (uv[:, 1] < 80)
    inner = binary_erosion(seed, iterations=4)
    inside[ok] = inner[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    hidden_floor = inside & ~member
    assert hidden_floor.sum() > 50
    assert not np.isin(np.nonzero(hidden_floor)[0], ids).any(), "floor Gaussians behind the patch were labelled"
    assert member[ids].mean() > 0.9
    session.add_label("acl", int(indices[0]), ids)
    summary = session.export_label("acl", video=True)
    assert summary["frames"] == len(indices)
    for row, index in enumerate(indices):
        from arthrosplat.io import read_image

        mask = read_image(paths.annotations_dir / "acl" / f"{int(index):06d}.png", grayscale=True) > 127
        assert iou(mask, truth[row]) > (0.98 if row == 0 else 0.93), f"frame {index}"
    assert (paths.annotations_dir / "acl" / "overlay.mp4").stat().st_size > 0
    # The evaluation's callable: native-resolution seed → native masks.
    native_seed = np.kron(seed, np.ones((2, 2), bool))
    masks = session.annotate_mask(int(indices[0]), native_seed)
    assert set(masks) == set(map(int, indices))
    assert iou(masks[int(indices[0])], native_seed) > 0.98
    # The label reloads.
    assert ArRun(paths).label("acl")["gaussians"] == ids.tolist()


def test_grabcut_segments_a_box_prompt(ligament_run):
    from arthrosplat.ar.annotate import grabcut_mask, label_masks
    from arthrosplat.ar.session import ArRun
    from arthrosplat.evaluate.annotation import iou

    paths, member = ligament_run
    session = ArRun(paths)
    truth = label_masks(session.model, np.nonzero(member)[0], session.pose(0)[None], CAMERA.K, 96, 80)[0]
    rows, cols = np.nonzero(truth)
    box = (cols.min() - 3, rows.min() - 3, cols.max() + 4, rows.max() + 4)
    mask = grabcut_mask(session.frame_image(0), box=box)
    assert iou(mask, truth) > 0.85
    mask_points = grabcut_mask(session.frame_image(0), points=np.array([[cols.mean() + 0.5, rows.mean() + 0.5]]))
    assert iou(mask_points, truth) > 0.6


def test_landmarks_project_and_persist(ligament_run, tmp_path):
    from arthrosplat.ar.session import ArRun

    paths = fresh_run(tmp_path, ligament_run[0])
    session = ArRun(paths)
    record = session.landmark_at("notch", 0, (60.0, 60.0))
    tracks = ArRun(paths).landmark_tracks()
    track = tracks["landmarks"]["notch"]
    assert len(track["uv"]) == len(tracks["frames"])
    assert np.allclose(track["uv"][0], (60.0, 60.0), atol=0.05)
    assert all(track["visible"])
    # Re-picking its projection in another frame lands on the same 3D point.
    other = session.pick(int(tracks["frames"][2]), np.array([track["uv"][2]]))
    np.testing.assert_allclose(other.points[0], record["point"], atol=0.01)


def test_landmark_hidden_behind_the_patch(ligament_run):
    from arthrosplat.ar.annotate import project_landmarks
    from arthrosplat.ar.session import ArRun

    session = ArRun(ligament_run[0])
    behind = np.array([[0.2, -0.1, 6.0]])  # on the floor, right behind the patch's centre
    _, visible = project_landmarks(session.model, behind, session.trajectory[1], CAMERA.K, 96, 80)
    assert not visible.any()


def test_a_landmark_is_seen_in_the_view_it_was_picked_in_and_its_sigma_widens_the_test(ligament_run, tmp_path,
                                                                                         monkeypatch):
    """A landmark is picked on the layer that owns its pixel (a weighted median); the rendered expected
    depth, which a translucent layer pulls ahead by a few per cent, called it hidden in its own frame
    (3 of 4 picks on a phantom run). Visibility is now judged by the same pick; its σ widens the test."""
    import arthrosplat.ar.annotate as annotate
    from arthrosplat.ar.picking import pick_views
    from arthrosplat.ar.session import ArRun

    session = ArRun(fresh_run(tmp_path, ligament_run[0]))
    frame = int(session.trajectory[0][0])
    for number, uv in enumerate(((30.0, 30.0), (60.0, 60.0), (48.0, 20.0), (20.0, 60.0))):
        session.landmark_at(f"mark{number}", frame, uv)
    marks = session.landmarks()
    _, visible = session.project_landmarks(marks, session.pose(frame)[None])
    assert visible.all()

    def nearer(model, T, K, uv, settings=None):  # a surface found 3 % in front of every landmark
        picks = pick_views(model, T, K, uv)
        picks.distance[:] = picks.distance * 0.97
        return picks

    monkeypatch.setattr(annotate, "pick_views", nearer)
    points = np.array([m["point"] for m in marks])
    pose = session.pose(frame)[None]
    _, fixed = annotate.project_landmarks(session.model, points, pose, CAMERA.K, 96, 80)
    assert not fixed.any()
    own = np.linalg.norm(points - pose[0, :3, 3], axis=1)
    _, widened = annotate.project_landmarks(session.model, points, pose, CAMERA.K, 96, 80, sigmas=0.02 * own)
    assert widened.all()  # 2 σ = 4 % covers the 3 %


# ---------------------------------------------------------------------------------------------
# CLI


def test_cli_measure_calibrate_pairs_json(ligament_run, tmp_path):
    paths = fresh_run(tmp_path, ligament_run[0])
    run = str(paths.root)
    code, out, err = run_cli("-q", "measure", run, "--frame", "0", "--from", "40,60", "--to", "150,100")
    assert code == 0, err
    single = json.loads(out)
    assert {"euclidean", "geodesic", "unit", "p1", "p2", "euclidean_sigma", "geodesic_sigma"} <= set(single)
    assert single["unit"] == "arbitrary" and len(single["p1"]) == 3
    code, out, err = run_cli("-q", "calibrate", run, "--frame", "0", "--from", "40,60", "--to", "150,100",
                             "--length-mm", "10")
    assert code == 0, err
    assert json.loads(out)["mm_per_unit"] == pytest.approx(10.0 / single["euclidean"])
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps([[0, 40, 60, 150, 100], [2, 10, 10, 100, 120], [0, 1, 1, 2, 2]]))
    code, out, err = run_cli("-q", "measure", run, "--pairs", str(pairs))
    assert code == 0, err
    batch = json.loads(out)
    assert isinstance(batch, list) and len(batch) == 3
    assert batch[0]["unit"] == "mm" and batch[0]["euclidean"] == pytest.approx(10.0)
    assert batch[1]["frame"] == 2
    saved = json.loads((paths.ar_dir / "measurements.json").read_text())
    assert len(saved) == 4
    code, _, err = run_cli("measure", run, "--frame", "1", "--from", "1,1", "--to", "2,2")
    assert code == 2 and "not registered" in err
    code, _, err = run_cli("measure", run, "--frame", "0", "--from", "1;1", "--to", "2,2")
    assert code == 2 and "--from" in err


def test_cli_landmark_prints_one_line_and_writes_the_tracks(ligament_run, tmp_path):
    """A landmark's track has one entry per frame (397 lines of JSON on a real run): it goes to
    RUN/ar/landmark_tracks.json, and the terminal gets one line."""
    paths = fresh_run(tmp_path, ligament_run[0])
    code, out, err = run_cli("-q", "landmark", str(paths.root), "--frame", "0", "--at", "100,80", "--name", "tip")
    assert code == 0, err
    tracks_file = paths.ar_dir / "landmark_tracks.json"
    assert out.count("\n") == 1 and "landmark tip at (" in out and "visible in 5 of 5" in out, out
    assert str(tracks_file) in out
    tracks = json.loads(tracks_file.read_text())
    assert len(tracks["frames"]) == 5 and len(tracks["landmarks"]["tip"]["uv"]) == 5
    code, out, err = run_cli("-q", "landmark", str(paths.root), "--frame", "2", "--at", "90,70", "--name", "base",
                             "--json")
    assert code == 0, err
    assert json.loads(out)["landmark"]["name"] == "base"
    assert sorted(json.loads(tracks_file.read_text())["landmarks"]) == ["base", "tip"]


def test_cli_annotate_and_landmark(ligament_run, tmp_path):
    base, member = ligament_run
    paths = fresh_run(tmp_path, base)
    from arthrosplat.ar.session import ArRun

    session = ArRun(paths)
    truth = session.render_label(np.nonzero(member)[0], [0])[1][0]
    mask_png = tmp_path / "seed.png"
    write_image(mask_png, np.kron(truth, np.ones((2, 2), bool)).astype(np.uint8) * 255)  # input resolution
    code, out, err = run_cli("-q", "annotate", str(paths.root), "--frame", "0", "--mask", str(mask_png),
                             "--name", "acl", "--no-video")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["frames"] == 5 and summary["gaussians"] > 0
    assert sorted(p.name for p in (paths.annotations_dir / "acl").glob("*.png"))[:2] == ["000000.png", "000002.png"]
    rows, cols = np.nonzero(truth)
    box = f"{2 * cols.min() - 4},{2 * rows.min() - 4},{2 * cols.max() + 6},{2 * rows.max() + 6}"
    code, out, err = run_cli("-q", "annotate", str(paths.root), "--frame", "2", "--box", box, "--name", "acl2",
                             "--no-video")
    assert code == 0, err
    assert json.loads(out)["method"] == "grabcut"
    assert [r["name"] for r in ArRun(paths).labels()] == ["acl", "acl2"]
    code, out, err = run_cli("-q", "landmark", str(paths.root), "--frame", "0", "--at", "100,80", "--name", "tip",
                             "--json")
    assert code == 0, err
    assert len(json.loads(out)["track"]["visible"]) == 5
    code, _, err = run_cli("annotate", str(paths.root), "--frame", "0", "--points", "1,2,3", "--name", "x")
    assert code == 2 and "--points" in err
    code, _, err = run_cli("annotate", str(paths.root), "--frame", "0", "--points", "1,2", "--name", "../x")
    assert code == 2 and "name" in err
