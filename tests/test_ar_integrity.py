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

from helpers.ar_runs import ligament_scene, make_run, record_stages, scene_poses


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


# --- item 6: concurrent AR writes keep every entry --------------------------------------------------
PARALLEL = 6


def test_parallel_measure_calls_all_land_their_entries(recorded_run, tmp_path):
    """Six ``measure`` processes at once (and landmarks from this process meanwhile): every entry lands."""
    import subprocess
    import sys

    from arthrosplat.ar.session import ArRun

    paths = _copy(recorded_run, tmp_path)
    procs = [
        subprocess.Popen([sys.executable, "-m", "arthrosplat", "-q", "measure", str(paths.root), "--frame", "0",
                          "--from", f"{40 + i},60", "--to", "150,100", "--no-geodesic"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for i in range(PARALLEL)
    ]
    session = ArRun(paths)
    for i in range(3):
        session.add_landmark(f"mark{i}", np.array([0.0, 0.0, 6.0 + i]))
    for proc in procs:
        assert proc.wait(timeout=300) == 0, proc.stderr.read().decode()
    saved = json.loads((paths.ar_dir / "measurements.json").read_text())
    assert sorted(entry["from"][0] for entry in saved) == [40.0 + i for i in range(PARALLEL)]
    assert [m["name"] for m in session.landmarks()] == ["mark0", "mark1", "mark2"]
    assert not [p for p in paths.ar_dir.iterdir() if p.name.endswith(".tmp")]


SAVERS, SAVES = 4, 30


def test_racing_saves_from_processes_and_threads_all_land(recorded_run, tmp_path):
    """Processes and threads appending measurements in a tight loop, released together: none is lost."""
    import subprocess
    import sys
    import textwrap
    import threading
    import time

    from arthrosplat.ar.session import ArRun

    paths = _copy(recorded_run, tmp_path)
    go = tmp_path / "go"
    saver = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from arthrosplat.ar.session import ArRun
        from arthrosplat.run import RunPaths
        session, who = ArRun(RunPaths({str(paths.root)!r})), int(sys.argv[1])
        session.lineage("slam")  # verified before the race, so the loop only appends
        print("ready", flush=True)
        while not Path({str(go)!r}).exists():
            time.sleep(0.001)
        for k in range({SAVES}):
            session.save_measurements([{{"from": [who, k]}}])
    """)
    procs = [subprocess.Popen([sys.executable, "-c", saver, str(who)], stdout=subprocess.PIPE, text=True)
             for who in range(SAVERS)]
    for proc in procs:
        assert proc.stdout.readline().strip() == "ready"
    session = ArRun(paths)
    threads = [threading.Thread(target=lambda who=who: [session.save_measurements([{"from": [who, k]}])
                                                         for k in range(SAVES)])
               for who in range(SAVERS, SAVERS + 2)]
    go.touch()
    time.sleep(0.01)
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for proc in procs:
        assert proc.wait(timeout=300) == 0
    saved = {tuple(entry["from"]) for entry in session.measurements()}
    assert saved == {(who, k) for who in range(SAVERS + 2) for k in range(SAVES)}


def test_the_ar_lock_is_reentrant_waits_for_another_process_and_names_the_holder(tmp_path):
    import subprocess
    import sys
    import textwrap

    from arthrosplat.ar.records import ar_lock
    from arthrosplat.errors import ArthrosplatError

    paths = RunPaths(tmp_path)
    with ar_lock(paths), ar_lock(paths):  # nested in one process (annotate's label inside its commit)
        pass
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from arthrosplat.ar.records import ar_lock
        from arthrosplat.run import RunPaths
        with ar_lock(RunPaths({str(tmp_path)!r})):
            print("locked", flush=True)
            time.sleep(60)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ArthrosplatError, match=f"ar/.lock is held by PID {holder.pid} for over 0.3 s"):
            with ar_lock(paths, timeout_s=0.3):
                pass
    finally:
        holder.kill()
        holder.wait()
    with ar_lock(paths, timeout_s=5):  # the lock goes with its holder's death
        pass


# --- item 10: a label and its masks are one commit ------------------------------------------------
class Killed(BaseException):
    """Stands for a SIGKILL in-process: nothing catches it (the slow test sends real ones)."""


def _annotate(paths: RunPaths, mask_png: Path, *extra: str) -> int:
    return cli_main(["-q", "annotate", str(paths.root), "--frame", "0", "--mask", str(mask_png), "--name", "acl",
                     "--no-refine-edges", "--no-video", *extra])


def _seed_masks(tmp_path: Path) -> tuple[Path, Path]:
    """Two prompts at the input size (192x160): the patch, and a box over part of it."""
    from arthrosplat.io import write_image

    whole, part = np.zeros((160, 192), np.uint8), np.zeros((160, 192), np.uint8)
    whole[50:100, 80:140] = 255
    part[55:80, 85:115] = 255
    write_image(tmp_path / "whole.png", whole)
    write_image(tmp_path / "part.png", part)
    return tmp_path / "whole.png", tmp_path / "part.png"


def test_an_interrupted_replace_leaves_the_label_and_its_masks_agreeing(recorded_run, tmp_path, monkeypatch):
    import os

    import arthrosplat.ar.label_export as label_export
    from arthrosplat.ar.session import ArRun

    from helpers.ar_runs import labels_agree

    whole, part = _seed_masks(tmp_path)
    reference = _copy(recorded_run, tmp_path / "reference")
    assert _annotate(reference, whole) == 0 and _annotate(reference, part, "--replace") == 0
    paths = _copy(recorded_run, tmp_path)
    assert _annotate(paths, whole) == 0
    labels_agree(paths)

    # killed while the masks are written (the prompt's trimap is written before, then one mask)
    real_write_image, calls = label_export.write_image, []

    def dies_on_the_second_mask(path, image):
        calls.append(path)
        if len(calls) == 2:
            raise Killed
        real_write_image(path, image)

    monkeypatch.setattr(label_export, "write_image", dies_on_the_second_mask)
    with pytest.raises(Killed):
        _annotate(paths, part, "--replace")
    monkeypatch.undo()
    labels_agree(paths)

    # killed after the masks, before labels.json is replaced: the next AR command completes it
    real_replace = os.replace

    def dies_before_labels_json(source, target):
        if Path(target).name == "labels.json":
            raise Killed
        real_replace(source, target)

    monkeypatch.setattr(os, "replace", dies_before_labels_json)
    with pytest.raises(Killed):
        _annotate(paths, part, "--replace")
    monkeypatch.undo()
    ArRun(paths).labels()
    labels_agree(paths)
    assert not [p for p in paths.root.rglob("*") if p.name.endswith(".tmp") or p.name.endswith(".old")]

    assert _annotate(paths, part, "--replace") == 0
    labels_agree(paths)
    for png in sorted((reference.annotations_dir / "acl").glob("*.png")):
        assert (paths.annotations_dir / "acl" / png.name).read_bytes() == png.read_bytes()


# --- the low items: what the user gave is checked and named ---------------------------------------------
@pytest.mark.parametrize("row, fragment", [
    ([True, 40, 60, 150, 100], "entry 0 needs an integer frame"),
    ([0, "40", 60, 150, 100], "entry 0 needs an integer frame and four finite pixel numbers"),
    ([0.0, 40, 60, 150, 100], "got [0.0, 40, 60, 150, 100]"),
    ([0, 40, False, 150, 100], "four finite pixel numbers"),
])
def test_pairs_json_types_are_checked_strictly(recorded_run, tmp_path, capsys, row, fragment):
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps([row]))
    capsys.readouterr()
    assert cli_main(["-q", "measure", str(recorded_run.root), "--pairs", str(pairs), "--no-save"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err and "pairs.json" in err, err


def test_pixels_outside_the_image_or_the_field_of_view_are_named_as_such(recorded_run, tmp_path):
    from arthrosplat.ar.session import ArRun
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import write_image

    paths = _copy(recorded_run, tmp_path)
    disc = np.zeros((80, 96), np.uint8)
    disc[10:70, 10:86] = 255
    write_image(paths.mask, disc)
    record_stages(paths)  # the run as ingest would leave it with this field stop
    session = ArRun(paths)
    with pytest.raises(ArthrosplatError, match=r"pixel \(200, 60\) is outside the image \(192×160\)"):
        session.measure(0, [[200.0, 60.0]], [[150.0, 100.0]])
    with pytest.raises(ArthrosplatError, match=r"pixel \(4, 4\) is outside the field of view"):
        session.calibrate(0, (4.0, 4.0), (150.0, 100.0), 10.0)
    with pytest.raises(ArthrosplatError, match=r"outside the image"):
        session.landmark_at("tip", 0, (-1.0, 80.0))


def test_calibration_with_points_too_close_is_refused_and_a_loose_one_warns(recorded_run, tmp_path, caplog):
    import logging

    from arthrosplat.ar.measurements import CALIBRATION_MAX_RELATIVE_SIGMA
    from arthrosplat.ar.session import ArRun
    from arthrosplat.errors import ArthrosplatError

    paths = _copy(recorded_run, tmp_path)
    session = ArRun(paths)
    with pytest.raises(ArthrosplatError, match=r"calibration refused: its scale would be uncertain by \d+ %"):
        session.calibrate(0, (100.0, 80.0), (100.1, 80.0), 1.0)
    assert not (paths.ar_dir / "calibration.json").exists()
    caplog.set_level(logging.WARNING)
    record = session.calibrate(0, (40.0, 60.0), (150.0, 100.0), 10.0)
    assert record["relative_sigma"] <= CALIBRATION_MAX_RELATIVE_SIGMA
    assert ("uncertain by" in caplog.text) == (record["relative_sigma"] > 0.05)
