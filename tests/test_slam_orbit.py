"""SLAM on the orbit phantom: the view rolls onto the ACL, swings around it, rolls away and back (slow: renders it)."""

from __future__ import annotations

import json

import pytest

from arthrosplat.cli import main as cli_main
from arthrosplat.run import RunPaths

pytestmark = pytest.mark.slow

FRAMES = 60
# Measured on this clip (docs/slam.md): 60/60 frames in one map, ATE 0.29 % of the path, no
# relocalisation needed. The orbit's first version jumped 160 degrees between frames (a fault of
# the phantom's motion, docs/phantom.md); then 39 of 60 were kept, with relocalisation.
MIN_REGISTERED = 58
MAX_ATE_PERCENT = 1.0


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    from arthrosplat.phantom import PhantomConfig, generator

    out = tmp_path_factory.mktemp("phantom") / "orbit"
    generator.generate(out, PhantomConfig(frames=FRAMES, width=192, height=160, motion="orbit", seed=0))
    return out


def test_orbit_registers_through_the_sweep(orbit, tmp_path):
    run = tmp_path / "run"
    assert cli_main(["-q", "slam", str(orbit / "frames"), "--out", str(run)]) == 0
    summary = json.loads(RunPaths(run).slam_summary.read_text())
    assert summary["frames_registered"] >= MIN_REGISTERED
    # Every frame is either registered or reported lost with a reason.
    assert summary["frames_registered"] + len(summary["lost"]) == FRAMES
    out = tmp_path / "ate.json"
    gt = orbit / "gt" / "trajectory.tum"
    assert cli_main(["-q", "evaluate-trajectory", str(run), "--gt", str(gt), "--json", str(out)]) == 0
    ate = json.loads(out.read_text())
    assert 100.0 * ate["ate_rmse"] / ate["gt_path_length"] < MAX_ATE_PERCENT
