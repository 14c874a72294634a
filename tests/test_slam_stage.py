"""The slam stage and its CLI on a short phantom clip (slow: renders the phantom first)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from arthrosplat.cli import main as cli_main
from arthrosplat.io import load_npz, read_image, write_image
from arthrosplat.run import RunPaths

pytestmark = pytest.mark.slow

FRAMES = 64
# Measured on this clip: ATE 0.027 mm (every frame) and 0.022 mm (five black frames lost), mean
# reprojection error 0.31 px. The bounds fail on a 2x regression of either (the project's goal,
# ATE <= 0.3 mm at 384x320 over >= 150 frames, is far looser).
ATE_BOUND_MM = 0.045
REPROJECTION_BOUND_PX = 0.5


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    from arthrosplat.phantom import PhantomConfig, generator

    out = tmp_path_factory.mktemp("phantom") / "pivot"
    generator.generate(out, PhantomConfig(frames=FRAMES, width=192, height=160, motion="pivot", seed=1))
    return out


def _ate(run, gt, tmp_path):
    out = tmp_path / "ate.json"
    assert cli_main(["evaluate-trajectory", str(run), "--gt", str(gt), "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_slam_cli_on_phantom(phantom, tmp_path, capsys):
    from arthrosplat.slam import load_sparse_map, load_trajectory

    run = tmp_path / "run"
    assert cli_main(["-q", "slam", str(phantom / "frames"), "--out", str(run)]) == 0
    assert "slam wrote" in capsys.readouterr().out
    paths = RunPaths(run)
    indices, T = load_trajectory(paths)
    np.testing.assert_array_equal(indices, np.arange(FRAMES))  # every frame registered
    summary = json.loads(paths.slam_summary.read_text())
    assert summary["frames_registered"] == FRAMES and summary["lost"] == []
    assert summary["mean_reprojection_error_px"] < REPROJECTION_BOUND_PX
    smap = load_sparse_map(paths)
    keyframes = json.loads(paths.keyframes.read_text())
    assert smap.keyframe_indices.tolist() == keyframes["keyframes"]
    assert len(smap.points) == summary["points"] > 100
    # Keyframe poses in the model are the trajectory's poses of those frames.
    rows = np.searchsorted(indices, smap.keyframe_indices)
    np.testing.assert_allclose(T[rows], smap.T_world_cam, atol=1e-6)
    tracks = load_npz(paths.tracks)
    assert set(tracks) == {"frame", "track", "uv", "point"}
    assert tracks["point"].max() < len(smap.points)
    assert paths.stage_record("slam").is_file()

    metrics = _ate(run, phantom / "gt" / "trajectory.tum", tmp_path)
    assert metrics["frames_matched"] == FRAMES
    assert metrics["ate_rmse"] < ATE_BOUND_MM, metrics

    # Same options again: nothing is redone.
    assert cli_main(["-q", "slam", str(phantom / "frames"), "--out", str(run)]) == 0
    assert "already finished" in capsys.readouterr().out


def test_black_frames_are_lost_and_tracking_recovers(phantom, tmp_path):
    frames = tmp_path / "frames"
    shutil.copytree(phantom / "frames", frames)
    shutil.copy(phantom / "camera.json", tmp_path / "camera.json")
    black = [30, 31, 32, 33, 34]
    shape = read_image(frames / "000000.png").shape
    for index in black:
        write_image(frames / f"{index:06d}.png", np.zeros(shape, dtype=np.uint8))
    run = tmp_path / "run"
    assert cli_main(["-q", "slam", str(frames), "--out", str(run), "--fps", "25"]) == 0
    summary = json.loads((run / "slam.json").read_text())
    assert summary["lost"] == [{"index": i, "reason": "dark"} for i in black]
    assert summary["frames_registered"] == FRAMES - len(black)
    assert summary["segments"] == 1
    metrics = _ate(run, phantom / "gt" / "trajectory.tum", tmp_path)
    assert metrics["frames_matched"] == FRAMES - len(black)
    assert metrics["ate_rmse"] < ATE_BOUND_MM, metrics
