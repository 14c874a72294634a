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

from arthrosplat.evaluate.align import Similarity
from arthrosplat.run import RunPaths

from helpers.eval_runs import TRUTH, make_phantom, synthetic_run

EVERY_KEY = (
    "rmse_mm", "mean_mm", "median_mm", "hausdorff_mm", "hausdorff_sym_mm", "psnr_train", "ssim_train",
    "psnr_test", "ssim_test", "psnr_test_no_specular", "ssim_test_no_specular", "ate_mm", "rpe_mm",
    "measure_err_mm_mean", "measure_err_mm_std",
    "measure_err_mm_median", "measure_err_mm_p95", "annotation_miou", "baseline_miou", "scale",
    "annotation_precision", "annotation_recall", "annotation_out_of_view_frames", "baseline_precision",
)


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

    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.stage import main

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
    assert main(["evaluate", str(paths.root), "--gt", str(phantom / "gt"), "--seed-pixels", "0"]) == 2
    assert "--seed-pixels" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_after_a_real_reconstruct(tmp_path):
    """The real pipeline on a tiny phantom, then every metric; the accuracy bounds fail on a 2x
    regression of what this clip reaches (measured at 192x160: RMSE 3.20 mm, median 2.23 mm,
    ATE 0.51 mm, held-out PSNR 19.0 dB; a 2x larger squared error is 3 dB of PSNR)."""
    from arthrosplat.cli import main

    # 5 fps: the scope moves enough between frames for the SLAM to initialise on 30 frames
    phantom = make_phantom(tmp_path / "phantom", frames=30, width=192, height=160, fps=5.0)
    run = tmp_path / "run"
    assert main(["-q", "reconstruct", str(phantom / "video.mp4"), "--out", str(run), "--long-side", "0",
                 "--iterations", "40", "--init-points", "4000"]) == 0
    assert main(["-q", "evaluate", str(run), "--gt", str(phantom / "gt"), "--pairs", "100"]) == 0
    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    missing = [key for key in EVERY_KEY if key not in metrics]
    assert not missing, f"missing metrics: {missing}"
    assert 0 < metrics["rmse_mm"] < 6.4 and 0 < metrics["median_mm"] < 3.5 and metrics["scale"] > 0
    assert metrics["ate_mm"] < 1.0 and metrics["psnr_test"] > 16.0
