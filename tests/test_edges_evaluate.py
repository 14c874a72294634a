"""Issue 17 case 7: evaluate refuses a ground truth that is not the run's, and flags a doubtful alignment.

The run is ``helpers.eval_runs.synthetic_run``'s synthetic one (real ingest of a tiny phantom, its GT poses and
surface seen through a known similarity of scale 2.5). Wrong GTs: another phantom of another size,
the same anatomy with another seed (another sequence), a trajectory of another length or frame
rate, a garbage mesh.
"""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from arthrosplat.cli import main
from arthrosplat.geometry import read_tum, write_tum

from helpers.eval_runs import TRUTH, make_phantom, synthetic_run


def _other_phantom(out, seed: int, width: int = 96, height: int = 80, frames: int = 16):
    from arthrosplat.phantom import PhantomConfig, generate

    generate(out, PhantomConfig(frames=frames, width=width, height=height, fps=25.0, voxel_mm=1.0, seed=seed))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("edges_evaluate")
    phantom = make_phantom(root / "phantom")
    return root, phantom, synthetic_run(phantom, root / "run")


def _evaluate(paths, gt, capsys) -> tuple[int, str]:
    capsys.readouterr()      # what came before (a phantom's progress bar) is not the command's
    code = main(["-q", "evaluate", str(paths.root), "--gt", str(gt), "--pairs", "20", "--skip-annotation",
                 "--skip-baseline", "--skip-images", "--skip-measurement"])
    return code, capsys.readouterr().err


def test_the_right_gt_passes_every_check_without_a_flag(runs, capsys):
    _, phantom, paths = runs
    code, err = _evaluate(paths, phantom / "gt", capsys)
    assert code == 0, err
    metrics = json.loads((paths.eval_dir / "metrics.json").read_text())
    assert metrics["alignment_flags"] == 0
    # independent of the alignment: the viewing depths alone give the known scale within a few per cent
    assert metrics["scale_expected_depth"] == pytest.approx(TRUTH.scale, rel=0.1)
    assert metrics["alignment_camera_residual_mm"] < 0.01
    notes = json.loads((paths.eval_dir / "evaluation.json").read_text())["notes"]
    assert any("match the GT's pictures" in n for n in notes)
    checks = json.loads((paths.eval_dir / "alignment.json").read_text())["checks"]
    assert checks["flags"] == []


def test_a_gt_of_another_image_size_is_refused(runs, capsys):
    root, _, paths = runs
    other = _other_phantom(root / "small", seed=1, width=64, height=48)
    code, err = _evaluate(paths, other / "gt", capsys)
    assert code == 2 and err.count("\n") == 1
    assert "is for 64x48 images but the run's input is 96x80" in err and str(other / "camera.json") in err


def test_another_sequences_gt_is_refused_by_its_pictures(runs, capsys):
    root, _, paths = runs
    other = _other_phantom(root / "seed2", seed=2)
    code, err = _evaluate(paths, other / "gt", capsys)
    assert code == 2 and err.count("\n") == 1
    assert "does not show the run's frame" in err and "another sequence's" in err


def test_another_sequences_gt_without_pictures_is_flagged(runs, capsys, tmp_path):
    """No frames beside the GT, so nothing refuses it: the alignment's checks must say it is doubtful."""
    root, _, paths = runs
    other = root / "seed2" if (root / "seed2").is_dir() else _other_phantom(root / "seed2", seed=2)
    shutil.copytree(other / "gt", tmp_path / "gt")
    code, err = _evaluate(paths, tmp_path / "gt", capsys)
    assert code == 0, err
    metrics = json.loads((paths.eval_dir / "metrics.json").read_text())
    flags = json.loads((paths.eval_dir / "alignment.json").read_text())["checks"]["flags"]
    assert metrics["alignment_flags"] == len(flags) >= 1
    assert "WARNING alignment" in (paths.eval_dir / "report.md").read_text()


def _gt_copy(phantom, tmp_path):
    shutil.copytree(phantom, tmp_path / "ph", ignore=shutil.ignore_patterns("video.mp4"))
    return tmp_path / "ph" / "gt"


@pytest.mark.parametrize("rows, expected", [
    (slice(0, 12), "has one pose per frame for 12 frames but the run's input has 16"),
    (slice(None), None),   # placeholder replaced below by a longer trajectory
])
def test_a_trajectory_of_another_length_is_refused(runs, capsys, tmp_path, rows, expected):
    _, phantom, paths = runs
    gt = _gt_copy(phantom, tmp_path)
    stamps, T = read_tum(gt / "trajectory.tum")
    if expected is None:   # four more frames than the input has
        stamps = np.concatenate([stamps, stamps[-1] + (np.arange(1, 5) / 25.0)])
        T = np.concatenate([T, np.repeat(T[-1:], 4, axis=0)])
        expected = "has poses for frames 0..19 but the run's input has 16 frames"
    else:
        stamps, T = stamps[rows], T[rows]
    write_tum(gt / "trajectory.tum", stamps, T)
    code, err = _evaluate(paths, gt, capsys)
    assert code == 2 and expected in err and str(gt / "trajectory.tum") in err


def test_timestamps_of_another_frame_rate_are_refused(runs, capsys, tmp_path):
    _, phantom, paths = runs
    gt = _gt_copy(phantom, tmp_path)
    stamps, T = read_tum(gt / "trajectory.tum")
    write_tum(gt / "trajectory.tum", stamps * 25.0 / 30.0, T)        # the same poses at 30 fps
    code, err = _evaluate(paths, gt, capsys)
    assert code == 2 and "is not a frame time of the run" in err and "--fps" in err


def test_gt_frames_of_another_count_are_refused(runs, capsys, tmp_path):
    _, phantom, paths = runs
    gt = _gt_copy(phantom, tmp_path)
    (gt.parent / "frames" / "000015.png").unlink()
    code, err = _evaluate(paths, gt, capsys)
    assert code == 2 and "has 15 frames but the run's input has 16" in err


@pytest.mark.parametrize("labels", [True, False])
def test_a_garbage_mesh_is_exit_2_with_its_path(runs, capsys, tmp_path, labels):
    """Issue 17 case 9: not an internal error."""
    _, phantom, paths = runs
    gt = _gt_copy(phantom, tmp_path)
    if not labels:
        (gt / "labels.json").unlink()
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty double x\nproperty double y\n"
              b"property double z\nelement face 10\nproperty list uchar int vertex_indices\nend_header\n")
    (gt / "mesh.ply").write_bytes(header + b"\x01\x02")
    code, err = _evaluate(paths, gt, capsys)
    assert code == 2 and err.count("\n") == 1
    assert f"ground-truth mesh {gt / 'mesh.ply'} is unreadable" in err and "internal error" not in err


def test_depth_implied_scale_of_a_plane():
    """A plane 10 run units ahead, seen where the GT says 25 mm: the depths imply a scale of 2.5."""
    from arthrosplat.evaluate.align import depth_implied_scale

    grid = np.stack(np.meshgrid(np.linspace(-8, 8, 40), np.linspace(-8, 8, 40)), axis=-1).reshape(-1, 2)
    cloud = np.concatenate([grid, np.full((len(grid), 1), 10.0)], axis=1)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.5, -0.5]   # sideways moves keep the depth
    assert depth_implied_scale(cloud, poses, K, (64, 48), np.full(3, 25.0)) == pytest.approx(2.5)
    assert depth_implied_scale(cloud[:10], poses, K, (64, 48), np.full(3, 25.0)) is None


def test_alignment_flags_name_a_collapsed_scale_and_large_residuals():
    from arthrosplat.evaluate.align import alignment_flags

    assert alignment_flags(0.9, expected_scale=0.95, scale_trajectory=0.88, camera_residual_mm=0.1,
                           icp_rmse_mm=0.4, gt_median_depth_mm=26.0) == []
    flags = alignment_flags(0.35, expected_scale=0.9, scale_trajectory=0.89, camera_residual_mm=3.0,
                            icp_rmse_mm=0.4, gt_median_depth_mm=26.0)
    assert len(flags) == 3
    assert flags[0].startswith("degenerate alignment: scale 0.35 but the viewing depths imply 0.9")
    assert "trajectories gave 0.89" in flags[1] and flags[2].startswith("large camera residual: 3 mm")


def test_a_flagged_alignment_is_no_mm_scale_unless_accepted(runs, capsys, caplog, tmp_path):
    """Issue 24, item 11: evaluate against another scene warns once per flag; measure then reports
    arbitrary units with one warning naming the flags and the option, until the user accepts it."""
    from arthrosplat.ar.measure import load_scale

    root, _, paths = runs
    other = root / "seed2" if (root / "seed2").is_dir() else _other_phantom(root / "seed2", seed=2)
    shutil.copytree(other / "gt", tmp_path / "gt")
    caplog.set_level(logging.INFO)
    code, err = _evaluate(paths, tmp_path / "gt", capsys)
    assert code == 0, err
    logged = [r.getMessage() for r in caplog.records]
    alignment = json.loads((paths.eval_dir / "alignment.json").read_text())
    flags = alignment["checks"]["flags"]
    assert flags and alignment["accepted_flagged"] is False
    assert all(sum(flag in m for m in logged) == 1 for flag in flags), logged
    caplog.clear()
    assert load_scale(paths).unit == "arbitrary" and load_scale(paths).unit == "arbitrary"
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and flags[0] in warnings[0] and "--accept-flagged-alignment" in warnings[0], warnings

    capsys.readouterr()
    code = main(["-q", "evaluate", str(paths.root), "--gt", str(tmp_path / "gt"), "--pairs", "20", "--skip-annotation",
                 "--skip-baseline", "--skip-images", "--skip-measurement", "--accept-flagged-alignment"])
    assert code == 0
    alignment = json.loads((paths.eval_dir / "alignment.json").read_text())
    assert alignment["accepted_flagged"] is True
    scale = load_scale(paths)
    assert (scale.unit, scale.source, scale.mm_per_unit) == ("mm", "evaluate", alignment["scale"])
