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
