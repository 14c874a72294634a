"""SIGKILL ``annotate`` and ``annotate --replace`` at seeded random points (issue 24, item 10): after
every kill the label and its masks agree, the next AR command leaves no temp file, and a rerun
gives the masks of an uninterrupted run byte for byte."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.ar.session import ArRun
from arthrosplat.io import is_temp_name, write_image
from arthrosplat.run import RunPaths

from helpers.ar_runs import labels_agree, ligament_scene, make_run, record_stages, scene_poses

KILLS = 12


def _command(paths: RunPaths, mask: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "arthrosplat", "-q", "annotate", str(paths.root), "--frame", "0", "--mask",
            str(mask), "--name", "acl", "--no-refine-edges", *extra]


def _masks(paths: RunPaths) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((paths.annotations_dir / "acl").glob("*.png"))}


@pytest.mark.slow
def test_sigkill_during_annotate_keeps_labels_and_masks_agreeing(tmp_path):
    model, _ = ligament_scene()
    base = make_run(tmp_path / "base", model, scene_poses())
    record_stages(base)
    whole, part = np.zeros((160, 192), np.uint8), np.zeros((160, 192), np.uint8)
    whole[50:100, 80:140] = 255
    part[55:80, 85:115] = 255
    write_image(tmp_path / "whole.png", whole)
    write_image(tmp_path / "part.png", part)
    plans = {"annotate": (tmp_path / "whole.png",), "annotate --replace": (tmp_path / "part.png", "--replace")}

    # the uninterrupted runs: each command's duration and its masks
    reference = RunPaths(tmp_path / "reference")
    shutil.copytree(base.root, reference.root)
    durations, expected = {}, {}
    for plan, args in plans.items():
        started = time.monotonic()
        subprocess.run(_command(reference, *args), check=True, stdout=subprocess.DEVNULL)
        durations[plan], expected[plan] = time.monotonic() - started, _masks(reference)
    with_first_label = RunPaths(tmp_path / "first")
    shutil.copytree(base.root, with_first_label.root)
    subprocess.run(_command(with_first_label, *plans["annotate"]), check=True, stdout=subprocess.DEVNULL)

    rng = np.random.default_rng(24)
    killed = 0
    for episode in range(KILLS):
        plan = list(plans)[episode % 2]
        paths = RunPaths(tmp_path / f"episode{episode}")
        shutil.copytree((base if plan == "annotate" else with_first_label).root, paths.root)
        proc = subprocess.Popen(_command(paths, *plans[plan]), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(rng.uniform(0.0, durations[plan]))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            killed += 1
        proc.wait()
        ArRun(paths).labels()  # the next AR command
        labels_agree(paths)
        assert not [p for p in paths.root.rglob("*") if is_temp_name(p.name)], episode
        subprocess.run(_command(paths, *plans[plan]), check=True, stdout=subprocess.DEVNULL)
        labels_agree(paths)
        assert _masks(paths) == expected[plan], episode
    print(f"{killed} SIGKILLs in {KILLS} episodes; durations {durations}")
    assert killed >= KILLS // 2
