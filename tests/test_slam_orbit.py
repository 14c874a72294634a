"""SLAM on the orbit phantom: fast sweeps onto the ACL, views that turn and jump (slow: renders it)."""

from __future__ import annotations

import json

import pytest

from arthrosplat.cli import main as cli_main
from arthrosplat.run import RunPaths

pytestmark = pytest.mark.slow

FRAMES = 60
# Measured on this clip (docs/slam.md): before relocalisation by descriptors and segment merging
# 35 of 60 frames were kept (the sweep at frames 33-43 turns the view by up to 160 degrees
# between frames); now 39, in one map, with an ATE of 1.0 % of the path. Frames 41-59 see the
# ACL from a side no earlier frame saw, so they form their own map and are reported lost.
MIN_REGISTERED = 38
MAX_ATE_PERCENT = 2.0


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    from arthrosplat.phantom import generator

    out = tmp_path_factory.mktemp("phantom") / "orbit"
    generator.generate(out, generator.PhantomConfig(frames=FRAMES, width=192, height=160, motion="orbit", seed=0))
    return out


def test_orbit_registers_through_the_sweep(orbit, tmp_path):
    run = tmp_path / "run"
    assert cli_main(["-q", "slam", str(orbit / "frames"), "--out", str(run)]) == 0
    summary = json.loads(RunPaths(run).slam_summary.read_text())
    assert summary["frames_registered"] >= MIN_REGISTERED
    assert summary["relocalisations_by"].get("descriptors", 0) >= 1
    # Every frame is either registered or reported lost with a reason.
    assert summary["frames_registered"] + len(summary["lost"]) == FRAMES
    out = tmp_path / "ate.json"
    gt = orbit / "gt" / "trajectory.tum"
    assert cli_main(["-q", "evaluate-trajectory", str(run), "--gt", str(gt), "--json", str(out)]) == 0
    ate = json.loads(out.read_text())
    assert 100.0 * ate["ate_rmse"] / ate["gt_path_length"] < MAX_ATE_PERCENT
