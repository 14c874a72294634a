"""``arthrosplat measure`` answers a refusal with JSON and exit code 0, with the calibrated σ keys."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helpers.ar_runs import ligament_scene, make_run, run_cli, scene_poses


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    model, _ = ligament_scene()
    return make_run(tmp_path_factory.mktemp("cli") / "run", model, scene_poses())


def test_refusal_is_json_and_exit_zero(run):
    # (1, 1) input = working pixel (0, 0): a corner of the frame the floor does not reach.
    code, out, err = run_cli("-q", "measure", str(run.root), "--frame", "0", "--from", "1,1", "--to", "97,81",
                             "--no-save")
    assert code == 0, err
    record = json.loads(out)
    assert record["euclidean"] is None and record["sigma_mm"] is None
    assert record["refusal"] == {"from": "hole"}
    assert record["error"].startswith("refused") and "hole" in record["reason"]


def test_answer_has_sigma_keys_and_sigma_mm_once_scaled(run):
    code, out, err = run_cli("-q", "measure", str(run.root), "--frame", "0", "--from", "97,81", "--to", "150,81",
                             "--no-save")
    assert code == 0, err
    record = json.loads(out)
    assert record["unit"] == "arbitrary" and record["sigma_mm"] is None and "error" not in record
    assert record["euclidean_sigma"] > 0 and record["p1_sigma"] > 0
    code, _, err = run_cli("-q", "calibrate", str(run.root), "--frame", "0", "--from", "97,81", "--to", "150,81",
                           "--length-mm", "10")
    assert code == 0, err
    code, out, _ = run_cli("-q", "measure", str(run.root), "--frame", "0", "--from", "97,81", "--to", "150,81",
                           "--no-save")
    scaled = json.loads(out)
    factor = 10.0 / record["euclidean"]
    assert scaled["euclidean"] == pytest.approx(10.0)
    # After a calibration the scale term is the calibration's own relative σ (its two picks), not the
    # fitted c_scale; the two picks are the measured ones, so σ² = σ_points² + (rel · L)² = 2 σ_points².
    calibration = json.loads((run.ar_dir / "calibration.json").read_text())
    points_sigma = calibration["distance_sigma_units"] * factor
    assert calibration["relative_sigma"] == pytest.approx(calibration["distance_sigma_units"]
                                                          / calibration["distance_units"])
    assert scaled["sigma_mm"] == pytest.approx(np.sqrt(2.0) * points_sigma, rel=1e-6)
    assert scaled["p1_sigma_mm"] == pytest.approx(record["p1_sigma"] * factor, rel=1e-6)
