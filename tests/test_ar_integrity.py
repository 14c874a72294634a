"""The AR tools on a run folder whose files may be damaged or written by several commands at once
(issue 24): readers verify what they read, AR record writes do not lose each other's entries, a
label and its masks are committed together, and the inputs of measure and calibrate are checked."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.cli import main as cli_main
from arthrosplat.run import RunPaths

from conftest import ligament_scene, make_run, record_stages, scene_poses


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> RunPaths:
    """The ligament scene as a run folder with stage records (as the pipeline leaves one)."""
    model, _ = ligament_scene()
    paths = make_run(tmp_path_factory.mktemp("ar_integrity") / "run", model, scene_poses())
    record_stages(paths)
    return paths


def _copy(base: RunPaths, tmp_path: Path) -> RunPaths:
    shutil.copytree(base.root, tmp_path / "run")
    return RunPaths(tmp_path / "run")


def _measure(paths: RunPaths, capsys, *extra: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = cli_main(["-q", "measure", str(paths.root), "--frame", "0", "--from", "40,60", "--to", "150,100", *extra])
    out, err = capsys.readouterr()
    return code, out, err


# --- item 5: readers verify the model files against their records -------------------------------------
def test_measure_refuses_an_edited_pose_or_a_corrupt_model_naming_the_file_and_the_fix(recorded_run, tmp_path, capsys):
    paths = _copy(recorded_run, tmp_path)
    code, out, err = _measure(paths, capsys)
    assert code == 0, err
    good = json.loads(out)["euclidean"]

    # one pose edited by hand (a few mm moved): a wrong distance with rc 0 before
    lines = paths.trajectory.read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    fields = lines[row].split()
    fields[1] = f"{float(fields[1]) + 0.05:.6f}"
    lines[row] = " ".join(fields)
    paths.trajectory.write_text("\n".join(lines) + "\n")
    code, out, err = _measure(paths, capsys, "--no-save")
    assert code == 2 and out == "", out
    assert err.count("\n") == 1 and "trajectory.tum changed" in err and "arthrosplat reconstruct" in err, err

    # a same-size corrupt splat.ply
    paths = _copy(recorded_run, tmp_path / "b")
    data = bytearray(paths.splat_ply.read_bytes())
    data[-4000:-3000] = bytes(1000)
    paths.splat_ply.write_bytes(bytes(data))
    code, out, err = _measure(paths, capsys, "--no-save")
    assert code == 2 and "splat.ply changed content" in err and f"arthrosplat splat {paths.root} --force" in err, err
    for command in (["landmark", "--frame", "0", "--at", "100,80", "--name", "tip"],
                    ["calibrate", "--frame", "0", "--from", "40,60", "--to", "150,100", "--length-mm", "10"],
                    ["annotate", "--frame", "0", "--points", "100,80", "--name", "acl", "--no-video"]):
        assert cli_main(["-q", command[0], str(paths.root), *command[1:]]) == 2, command
        assert "splat.ply changed content" in capsys.readouterr().err

    # restored, it answers again, the same as before
    shutil.copy(recorded_run.splat_ply, paths.splat_ply)
    code, out, err = _measure(paths, capsys, "--no-save")
    assert code == 0 and json.loads(out)["euclidean"] == good, err
