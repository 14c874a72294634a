"""``benchmarks/paper_table.py --texture``: each texture keeps its own trial folders, and the tables say which."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "paper_table.py"


def load():
    spec = importlib.util.spec_from_file_location("paper_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["paper_table"] = module
    spec.loader.exec_module(module)
    return module


def test_texture_keys_the_trial_folders_and_is_named_in_the_results():
    table = load()
    out = Path("/tmp/x")
    assert table.trial_folder(out, "A", "none") == out / "A"  # the historical table's folders
    assert table.trial_folder(out, "A", "fine") == out / "A-fine"
    results = {"A": {"Ours": {"measure_pairs": 10, "measure_err_mm_mean": 1.0, "measure_share_over_2mm": 0.25,
                              "measure_share_over_3mm": 0.1, "measure_refused_share": 0.05}}}
    text = table.results_markdown(results, {}, (), "fine")
    assert "Tissue texture: `fine`" in text
    assert "| A | 10 | 1.00 ± - | - | - | 25.0 | 10.0 | 5.0 |" in text


def test_evaluate_only_scores_no_run_it_cannot_find(tmp_path):
    """``--evaluate-only`` never reconstructs: a trial without a finished run gets a note, not a run."""
    table = load()
    result, notes = table.run_trial(table.TRIALS[0], tmp_path, frames_scale=0.05, width=64, height=48, pairs=10,
                                    colmap=False, reconstruct_args=[], texture="none", evaluate_only=True)
    assert result == {}
    assert notes == [f"A: no finished run in {tmp_path / 'A' / 'run'} to evaluate again"]
    assert (tmp_path / "A" / "phantom" / "phantom.json").is_file() and not (tmp_path / "A" / "run").exists()


def test_trial_g_is_the_far_motion_and_the_tables_report_depth_bands_and_pseudo_depth():
    table = load()
    assert [t.motion for t in table.TRIALS if t.name == "G"] == ["far"]
    ours = {"measure_pairs": 4, "measure_pairs_depth_20_30": 3, "measure_signed_err_mm_mean_depth_20_30": -0.5,
            "measure_err_mm_mean_depth_20_30": 0.75, "measure_pairs_depth_40_60": 1,
            "measure_signed_err_mm_mean_depth_40_60": -1.7, "measure_err_mm_mean_depth_40_60": 1.7,
            "pseudo_depth_keyframes": 2, "pseudo_depth_coverage": 0.8125, "pseudo_depth_absrel_mean": 0.03,
            "pseudo_depth_absrel_median": 0.02, "pseudo_depth_coverage_absrel_05": 0.7}
    results = {"G": {"Ours": ours}}
    assert "| G | - | - | -0.50 / 0.75 (3) | - | -1.70 / 1.70 (1) | - |" in table.depth_band_table(results)
    assert "| G | 2 | 0.812 | 0.030 | 0.020 | 0.700 | - | - | - |" in table.pseudo_depth_table(results)
    text = table.results_markdown(results, {}, (), "fine")
    assert "By depth band" in text and "Pseudo depth against GT" in text


def test_pseudo_depth_figures_score_the_run_depth_at_the_alignment_scale(tmp_path):
    import json

    import cv2
    import numpy as np

    table = load()
    run, gt = tmp_path / "run", tmp_path / "gt"
    (run / "depth" / "depth").mkdir(parents=True)
    (run / "eval").mkdir()
    (gt / "depth").mkdir(parents=True)
    (run / "eval" / "alignment.json").write_text(json.dumps({"scale": 2.0}))
    fov = np.zeros((4, 4), np.uint8)
    fov[:, :2] = 255  # the left half is the field of view
    cv2.imwrite(str(gt / "fov_mask.png"), fov)
    truth = np.full((4, 4), 20.0, np.float32)
    truth[0, 0] = 0.0  # no GT surface: not counted
    depth = np.full((4, 4), 10.0, np.float32)  # x 2.0 = 20 mm: exact
    depth[1, 0] = 11.0  # 10 % off
    depth[2, 0] = 0.0  # a hole
    depth[:, 2:] = 0.0  # outside the field of view: not counted either way
    np.save(run / "depth" / "depth" / "000003.npy", depth)
    np.save(gt / "depth" / "000003.npy", truth)
    figures = table.pseudo_depth_figures(run, gt)
    assert figures["pseudo_depth_keyframes"] == 1
    assert figures["pseudo_depth_coverage"] == 6 / 7
    assert figures["pseudo_depth_coverage_absrel_05"] == 5 / 7
    assert abs(figures["pseudo_depth_absrel_mean"] - 0.1 / 6) < 1e-9 and figures["pseudo_depth_absrel_median"] == 0.0
    # at its own scale (median ratio 2.0 here too) the keyframe scores the same
    assert figures["pseudo_depth_coverage_absrel_05_kf_scale"] == 5 / 7
    (run / "eval" / "alignment.json").write_text(json.dumps({"scale": 1.0}))  # the run's scale 2x off
    off = table.pseudo_depth_figures(run, gt)
    assert off["pseudo_depth_coverage_absrel_05"] == 0.0 and off["pseudo_depth_coverage_absrel_05_kf_scale"] == 5 / 7
    assert table.pseudo_depth_figures(tmp_path / "nothing", gt) == {}
