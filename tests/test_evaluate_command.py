"""``arthrosplat evaluate`` end to end on a tiny phantom.

The fast test builds the run from synthetic artefacts with a known answer: real ingest of the
phantom's frames, then a trajectory and a Gaussian model made from the GT (poses and surface
points) mapped into an arbitrary frame by a known similarity. The evaluation must find that
similarity, near-zero surface error and near-zero measurement error, and write every key. The
slow test runs the real ``reconstruct`` pipeline before ``evaluate``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.evaluate.align import Similarity
from arthrosplat.geometry import read_tum, transform_points, unproject_depth, write_tum
from arthrosplat.io import load_npy, read_image, write_json
from arthrosplat.run import RunPaths

#: run frame → GT millimetres
TRUTH = Similarity(2.5, Rotation.from_euler("xyz", [30, -20, 110], degrees=True).as_matrix(), np.array([4.0, -7.0, 11.0]))

EVERY_KEY = (
    "rmse_mm", "mean_mm", "median_mm", "hausdorff_mm", "hausdorff_sym_mm", "psnr_train", "ssim_train",
    "psnr_test", "ssim_test", "ate_mm", "rpe_mm", "measure_err_mm_mean", "measure_err_mm_std",
    "measure_err_mm_median", "measure_err_mm_p95", "annotation_miou", "baseline_miou", "scale",
)


def make_phantom(out, frames=16, width=96, height=80, fps=25.0):
    from arthrosplat.phantom import PhantomConfig, generate

    generate(out, PhantomConfig(frames=frames, width=width, height=height, fps=fps, voxel_mm=1.0, seed=1))
    return out


def synthetic_run(phantom, root, model_frames=(0, 5, 10, 15), gaussians=6000, seed=0) -> RunPaths:
    """A run whose trajectory and model are the GT's, seen through ``TRUTH.inverse()``."""
    from arthrosplat.camera import Camera
    from arthrosplat.ingest import IngestConfig
    from arthrosplat.ingest import main as ingest_main
    from arthrosplat.splat.gaussians import quats_from_normals, rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply, write_point_ply

    paths = RunPaths(root)
    fps = json.loads((phantom / "phantom.json").read_text())["config"]["fps"]
    ingest_main(IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), long_side=0,
                             fps=fps), paths)
    to_run = TRUTH.inverse()
    stamps, T_gt = read_tum(phantom / "gt" / "trajectory.tum")
    write_tum(paths.trajectory, stamps, to_run.apply_poses(T_gt))
    camera = Camera.load(phantom / "camera.json")
    points, normals, colors = [], [], []
    for frame in model_frames:
        depth = load_npy(phantom / "gt" / "depth" / f"{frame:06d}.npy")
        normal = load_npy(phantom / "gt" / "normals" / f"{frame:06d}.npy")
        image = read_image(phantom / "frames" / f"{frame:06d}.png")
        valid = depth > 0
        T = T_gt[frame]
        points.append(transform_points(T, unproject_depth(camera.K, depth)[valid]))
        normals.append(normal[valid] @ T[:3, :3].T)
        colors.append(image[valid])
    rng = np.random.default_rng(seed)
    pick = rng.choice(sum(len(p) for p in points), gaussians, replace=False)
    points, normals, colors = (np.concatenate(a)[pick] for a in (points, normals, colors))
    means = to_run.apply(points)
    normals_run = normals @ to_run.rotation.T
    sigma = 0.35 / TRUTH.scale                                    # 0.35 mm in run units
    scales = np.log(np.tile([sigma, sigma, sigma * 0.05], (gaussians, 1)))
    write_gaussian_ply(paths.splat_ply, means.astype(np.float32), quats_from_normals(normals_run).astype(np.float32),
                       scales.astype(np.float32), np.full(gaussians, 4.0, np.float32),
                       rgb_to_sh0(colors / 255.0)[:, None, :].astype(np.float32),
                       np.zeros((gaussians, 0, 3), np.float32))
    write_point_ply(paths.points_ply, means, colors, normals_run)
    held = [3, 11]
    write_json(paths.splat_dir / "train.json", {"metrics": {
        "train": {"frames": [{"frame": f} for f in model_frames]},
        "heldout_keyframes": {"frames": [{"frame": f} for f in held]},
        "heldout_frames": {"frames": []}}})
    return paths


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    phantom = make_phantom(root / "phantom")
    return phantom, synthetic_run(phantom, root / "run")


def test_evaluate_a_tiny_run_writes_every_key_and_finds_the_known_answer(tiny, capsys):
    from arthrosplat.cli import main

    phantom, paths = tiny
    code = main(["-q", "evaluate", str(paths.root), "--gt", str(phantom / "gt"), "--pairs", "100"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    metrics = json.loads((paths.eval_dir / "metrics.json").read_text())
    assert printed == metrics
    missing = [key for key in EVERY_KEY if metrics.get(key) is None]
    assert not missing, f"missing metrics: {missing}"
    # the known similarity is found, and the model lies on the GT surface
    assert metrics["scale"] == pytest.approx(TRUTH.scale, rel=2e-3)
    alignment = Similarity.from_dict(json.loads((paths.eval_dir / "alignment.json").read_text()))
    probe = np.random.default_rng(0).normal(size=(20, 3)) * 10
    np.testing.assert_allclose(alignment.apply(probe), TRUTH.apply(probe), atol=0.1)
    assert metrics["rmse_mm"] < 0.05 and metrics["hausdorff_mm"] < 0.5
    assert metrics["hausdorff_sym_mm"] >= metrics["hausdorff_mm"]
    assert metrics["ate_mm"] < 1e-3
    # picking on a model made of the GT surface measures GT distances
    assert metrics["measure_err_mm_median"] < 0.5
    assert metrics["measure_pairs"] >= 80
    assert 0.0 <= metrics["baseline_miou"] <= 1.0 and metrics["annotation_miou"] > 0.5
    for name in ("report.md", "report.html", "error_cloud.ply", "error_histogram.png", "measurement.png",
                 "annotation_iou.png", "alignment.json", "measurement_pairs.json"):
        assert (paths.eval_dir / name).is_file(), name
    assert "rmse_mm" in (paths.eval_dir / "report.md").read_text()
    assert (paths.root / "stages" / "evaluate.json").is_file()


def test_missing_parts_are_skipped_with_a_note(tiny, tmp_path):
    import shutil

    from arthrosplat.evaluate.pipeline import EvaluateConfig, main

    phantom, base = tiny
    shutil.copytree(base.root, tmp_path / "run", ignore=shutil.ignore_patterns("eval", "splat.ply", "splat"))
    paths = RunPaths(tmp_path / "run")
    gt = tmp_path / "gt"
    shutil.copytree(phantom / "gt", gt, ignore=shutil.ignore_patterns("labels", "depth"))
    metrics = main(EvaluateConfig(gt_dir=str(gt), pairs=50, gt_samples=100_000), paths)
    assert metrics["rmse_mm"] < 0.05 and "ate_mm" in metrics
    for absent in ("psnr_test", "measure_err_mm_mean", "annotation_miou", "hausdorff_sym_mm"):
        assert absent not in metrics
    notes = json.loads((paths.eval_dir / "evaluation.json").read_text())["notes"]
    assert any(n.startswith("images: skipped") for n in notes)
    assert any(n.startswith("measurement: skipped") for n in notes)
    assert any(n.startswith("annotation: skipped") for n in notes)
    assert "## Notes" in (paths.eval_dir / "report.md").read_text()


def test_bad_inputs_are_one_line_errors(tiny, tmp_path, capsys):
    from arthrosplat.cli import main

    phantom, paths = tiny
    assert main(["evaluate", str(paths.root), "--gt", str(tmp_path)]) == 2
    assert "mesh.ply" in capsys.readouterr().err
    assert main(["evaluate", str(paths.root), "--gt", str(phantom / "gt"), "--structure", "tendon"]) == 2
    assert "tendon" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_after_a_real_reconstruct(tmp_path):
    """The real pipeline on a tiny phantom, then every metric; the accuracy bounds fail on a 2x
    regression of what this clip reaches (measured: RMSE 4.87 mm, median 2.17 mm, ATE 0.64 mm,
    held-out PSNR 18.1 dB)."""
    from arthrosplat.cli import main

    # 5 fps: the scope moves enough between frames for the SLAM to initialise on 30 frames
    phantom = make_phantom(tmp_path / "phantom", frames=30, width=160, height=128, fps=5.0)
    run = tmp_path / "run"
    assert main(["-q", "reconstruct", str(phantom / "video.mp4"), "--out", str(run), "--long-side", "0",
                 "--iterations", "40", "--init-points", "4000"]) == 0
    assert main(["-q", "evaluate", str(run), "--gt", str(phantom / "gt"), "--pairs", "100"]) == 0
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    missing = [key for key in EVERY_KEY if key not in metrics]
    assert not missing, f"missing metrics: {missing}"
    assert 0 < metrics["rmse_mm"] < 7.5 and 0 < metrics["median_mm"] < 3.5 and metrics["scale"] > 0
    assert metrics["ate_mm"] < 1.0 and metrics["psnr_test"] > 15.5
