"""``arthrosplat batch``: sequences from folders and manifests, forwarded options, resume, summary,
and end to end on local Ray (three tiny phantoms + one broken video; second call; kill + rerun)."""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from arthrosplat.batch.manifest import Sequence, load_sequences
from arthrosplat.cli import build_parser
from arthrosplat.cli import main as cli_main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import write_json
from arthrosplat.run import STAGES

SRC = Path(__file__).resolve().parents[1] / "src"
#: A small reconstruct that initialises SLAM with margin on the phantom (32 frames, 192x160).
# 60 steps with a checkpoint every 10: the kill tests strike between the first checkpoint and the end,
# a window of 50 steps (with 20 steps, the 10 between the two checkpoints passed quicker than the poll).
TINY = ["--estimator", "stereo", "--iterations", "60", "--init-points", "500", "--max-gaussians", "1000",
        "--checkpoint-every", "10", "--long-side", "0"]
CAMERA = {"model": "pinhole", "width": 160, "height": 128, "fx": 120.0, "fy": 120.0, "cx": 80.0, "cy": 64.0}


def _touch(path: Path, data: bytes = b"") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


# --- sequences -----------------------------------------------------------------------------------
def test_folder_discovery_videos_image_folders_cameras_and_gt(tmp_path):
    inputs = tmp_path / "in"
    _touch(inputs / "a.mp4")
    write_json(inputs / "camera.json", CAMERA)
    _touch(inputs / "b" / "video.mp4")  # a phantom folder: the video wins over frames/
    _touch(inputs / "b" / "frames" / "000000.png")
    write_json(inputs / "b" / "camera.json", CAMERA)
    _touch(inputs / "c" / "000000.png")
    _touch(inputs / "c" / "000001.png")  # image folder, camera.json beside it (INPUTS/camera.json)
    _touch(inputs / "d" / "notes.txt")  # neither: skipped
    _touch(inputs / ".cache" / "x.mp4")  # hidden: skipped
    gt_root = tmp_path / "gt"
    (gt_root / "b" / "gt").mkdir(parents=True)
    (gt_root / "c").mkdir(parents=True)

    seqs = load_sequences(inputs, gt_root)

    assert [s.name for s in seqs] == ["a", "b", "c"]
    assert seqs[0] == Sequence("a", str((inputs / "a.mp4").resolve()), str((inputs / "camera.json").resolve()),
                               str((gt_root / "a").resolve()))
    assert seqs[1].input == str((inputs / "b" / "video.mp4").resolve())
    assert seqs[1].camera == str((inputs / "b" / "camera.json").resolve())
    assert seqs[1].gt == str((gt_root / "b" / "gt").resolve())
    assert seqs[2].input == str((inputs / "c").resolve())
    assert seqs[2].camera == str((inputs / "camera.json").resolve())
    assert seqs[2].gt == str((gt_root / "c").resolve())
    assert all(s.gt is None for s in load_sequences(inputs))


def test_csv_and_json_manifests_resolve_relative_paths(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "list.csv").write_text(
        "name, input, camera, gt\nknee1, videos/one.mp4, cams/one.json, gt1\nknee2, /data/two.mp4, , \n")
    seqs = load_sequences(tmp_path / "m" / "list.csv")
    base = (tmp_path / "m").resolve()
    assert seqs == [Sequence("knee1", str(base / "videos/one.mp4"), str(base / "cams/one.json"), str(base / "gt1")),
                    Sequence("knee2", "/data/two.mp4", None, None)]
    write_json(tmp_path / "m" / "list.json", {"sequences": [
        {"name": "knee1", "input": "videos/one.mp4", "camera": "cams/one.json", "gt": "gt1"},
        {"name": "knee2", "input": "/data/two.mp4"}]})
    assert load_sequences(tmp_path / "m" / "list.json") == seqs
    # a manifest's own gt wins over --gt-root
    with_root = load_sequences(tmp_path / "m" / "list.csv", tmp_path / "root")
    assert with_root[0].gt == str(base / "gt1") and with_root[1].gt == str((tmp_path / "root" / "knee2").resolve())


@pytest.mark.parametrize("text, message", [
    ("name,input\nk,a.mp4\n", "lacks the column(s) camera"),
    ("name,input,camera\nk,a.mp4,\nk,b.mp4,\n", "appears twice"),
    ("name,input,camera\n../up,a.mp4,\n", "not usable as a run folder name"),
    ("name,input,camera\nbatch.json,a.mp4,\n", "not usable as a run folder name"),
    ("name,input,camera\nk,,\n", "needs a name and an input"),
    ("name,input,camera\n", "no sequences"),
])
def test_bad_manifests_are_one_line_errors(tmp_path, capsys, text, message):
    (tmp_path / "list.csv").write_text(text)
    with pytest.raises(ArthrosplatError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_sequences(tmp_path / "list.csv")
    assert cli_main(["batch", str(tmp_path / "list.csv"), "--out", str(tmp_path / "root")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("arthrosplat batch: error:") and message in err[0]
    assert not (tmp_path / "root").exists()


def test_missing_inputs_and_contradicting_flags(tmp_path, capsys):
    assert cli_main(["batch", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "x.txt").write_text("")
    assert cli_main(["batch", str(tmp_path / "x.txt"), "--out", str(tmp_path / "r")]) == 2
    assert "neither a folder nor a .csv or .json manifest" in capsys.readouterr().err
    assert cli_main(["batch", str(tmp_path), "--out", str(tmp_path / "r"), "--resume", "--force"]) == 2
    assert "contradict" in capsys.readouterr().err


# --- forwarded options ---------------------------------------------------------------------------
def test_reconstruct_options_reproduce_every_stage_configuration():
    from arthrosplat.batch.cli import reconstruct_options
    from arthrosplat.ingest.cli import ingest_config_from_args
    from arthrosplat.pipeline import _depth_config
    from arthrosplat.slam.cli import slam_config_from_args
    from arthrosplat.splat.cli import train_config_from_args

    given = ["--frames=-20:", "--no-undistort", "--fps", "12.5", "--long-side", "96", "--max-points", "300",
             "--illumination", "clahe", "--seed", "4", "--estimator", "stereo", "--iterations", "7", "--no-flat",
             "--losses", "depth,normal", "--opacity-weight", "0.01", "--train-seed", "3", "--no-photometric",
             "--sh-degree", "0", "--device", "cpu"]
    parser = build_parser()
    batch = parser.parse_args(["batch", "INPUTS", "--out", "ROOT", "--cpus-per-task", "2", *given])
    forwarded = reconstruct_options(batch)
    assert not any(flag in forwarded for flag in ("--out", "--camera", "--cpus-per-task", "--resume", "--force"))
    direct = parser.parse_args(["reconstruct", "v.mp4", "--camera", "c.json", "--out", "R", *given])
    via_batch = parser.parse_args(["reconstruct", "v.mp4", "--camera", "c.json", "--out", "R", *forwarded])
    for make in (ingest_config_from_args, slam_config_from_args, _depth_config, train_config_from_args):
        assert make(via_batch) == make(direct)
    # defaults forward nothing, and a default-only reconstruct equals the plain one
    plain = parser.parse_args(["batch", "INPUTS", "--out", "ROOT"])
    assert reconstruct_options(plain) == []


def test_help_does_not_import_ray_or_torch():
    code = ("import sys; from arthrosplat.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('ray', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(SRC)})
    assert out.stdout.strip() == "[]"


# --- resume and summary on hand-made run folders -----------------------------------------------------
def _finished_run(root: Path, seq: Sequence, argv: list[str], psnr: float, gaussians: int) -> None:
    from arthrosplat.batch.manifest import sequence_record_path
    from arthrosplat.run import RunPaths

    paths = RunPaths(root / seq.name)
    for stage in STAGES:
        write_json(paths.stage_record(stage), {"stage": stage, "config": {}, "seconds": 1.0})
    seconds = {"ingest": 1.5, "slam": 2.0, "depth": 3.25, "splat": 10.0}
    write_json(paths.summary, {"frames": 32, "keyframes": 6, "gaussians": gaussians, "heldout_psnr": psnr,
                               "heldout_ssim": 0.5, "seconds": {**seconds, "total": 16.75}})
    if seq.gt:
        write_json(paths.eval_dir / "metrics.json", {"rmse_mm": 0.75, "ate_mm": 0.125})
    write_json(sequence_record_path(root, seq.name), {**seq.to_dict(), "argv": argv, "state": "finished",
                                                       "error": None, "seconds_evaluate": 4.0})


def test_finished_means_same_options_and_every_artefact(tmp_path):
    from arthrosplat.batch.core import BatchOptions, is_finished, reconstruct_argv
    from arthrosplat.run import RunPaths

    seq = Sequence("k", "/v.mp4", "/c.json", "/gt")
    options = BatchOptions(reconstruct_options=["--iterations=20"])
    argv = reconstruct_argv(seq, tmp_path, options)
    assert argv == ["reconstruct", "/v.mp4", "--out", str(tmp_path / "k"), "--camera", "/c.json", "--iterations=20"]
    assert not is_finished(seq, tmp_path, argv)
    _finished_run(tmp_path, seq, argv, 20.0, 100)
    assert is_finished(seq, tmp_path, argv)
    assert not is_finished(seq, tmp_path, reconstruct_argv(seq, tmp_path, BatchOptions()))  # other options
    assert not is_finished(Sequence("k", "/v.mp4", "/c.json", None), tmp_path, argv)  # other ground truth
    (RunPaths(tmp_path / "k").eval_dir / "metrics.json").unlink()
    assert not is_finished(seq, tmp_path, argv)


def test_summary_rows_csv_and_html(tmp_path):
    import numpy as np

    from arthrosplat.batch.manifest import sequence_record_path
    from arthrosplat.batch.summary import BASE_COLUMNS, write_summary
    from arthrosplat.io import write_image

    good = Sequence("good", "/g.mp4", None, "/gt")
    plain = Sequence("plain", "/p.mp4", None, None)
    bad = Sequence("bad", "/b.mp4", None, None)
    _finished_run(tmp_path, good, [], 21.5, 1234)
    _finished_run(tmp_path, plain, [], 19.0, 99)
    render = np.zeros((40, 100, 3), np.uint8)
    render[:, 50:] = 200
    write_image(tmp_path / "good" / "splat" / "renders" / "000003.png", render)
    error = "arthrosplat reconstruct: error: video /b.mp4 is unreadable"
    write_json(sequence_record_path(tmp_path, "bad"), {**bad.to_dict(), "state": "failed", "error": error,
                                                        "failed_command": "reconstruct"})
    summary = write_summary([good, plain, bad], tmp_path, {}, skipped=["plain"])

    assert summary["counts"] == {"total": 3, "finished": 2, "failed": 1, "skipped": 1}
    on_disk = json.loads((tmp_path / "batch.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    rows = {row["name"]: row for row in on_disk["sequences"]}
    assert rows["good"]["status"] == "finished" and rows["good"]["gaussians"] == 1234
    assert rows["good"]["seconds_depth"] == 3.25 and rows["good"]["seconds_total"] == 16.75 + 4.0
    assert rows["good"]["rmse_mm"] == 0.75 and rows["good"]["heldout_psnr"] == 21.5
    assert "rmse_mm" not in rows["plain"] and rows["plain"]["skipped"] is True
    assert rows["bad"]["status"] == "failed" and rows["bad"]["error"] == error and rows["bad"]["frames"] is None
    with open(tmp_path / "batch.csv", newline="") as handle:
        table = list(csv.DictReader(handle))
    assert [r["name"] for r in table] == ["good", "plain", "bad"]
    assert list(table[0])[:len(BASE_COLUMNS)] == list(BASE_COLUMNS) and list(table[0])[-2:] == ["ate_mm", "rmse_mm"]
    assert table[0]["gaussians"] == "1234" and table[1]["rmse_mm"] == "" and table[2]["error"] == error
    page = (tmp_path / "batch.html").read_text()
    assert page.count("<img src=\"data:image/png;base64,") == 1 and '<a href="good/">good</a>' in page
    assert "video /b.mp4 is unreadable" in page and "2 of 3 finished" in page


def test_thumbnail_is_a_downscaled_render(tmp_path):
    import base64

    import cv2
    import numpy as np

    from arthrosplat.batch.summary import thumbnail
    from arthrosplat.io import write_image

    assert thumbnail(tmp_path) is None
    image = np.zeros((120, 480, 3), np.uint8)
    image[:, :240] = (255, 0, 0)
    write_image(tmp_path / "splat" / "renders" / "000007.png", image)
    write_image(tmp_path / "splat" / "renders" / "000002.png", image[:, ::-1].copy())  # the first one is used
    uri = thumbnail(tmp_path, width=240)
    small = cv2.imdecode(np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert small.shape == (60, 240, 3)
    assert small[30, 200].tolist() == [0, 0, 255]  # BGR: red on the right, as in 000002.png
    assert small[30, 20].tolist() == [0, 0, 0]


def test_task_records_the_one_line_error_and_forces_only_its_first_attempt(tmp_path):
    """``run_sequence`` in this process (as a Ray worker runs it) on an unreadable video."""
    from arthrosplat.batch.core import BatchOptions, reconstruct_argv, run_sequence

    video = _touch(tmp_path / "in" / "bad.mp4", b"not a video" * 20)
    write_json(tmp_path / "in" / "camera.json", CAMERA)
    seq = load_sequences(tmp_path / "in")[0]
    root = tmp_path / "root"
    argv = reconstruct_argv(seq, root, BatchOptions(reconstruct_options=["--long-side=0"]))
    first = run_sequence(seq.to_dict(), str(root), argv, True, 1, "call-1")
    retry = run_sequence(seq.to_dict(), str(root), argv, True, 1, "call-1")  # Ray's retry: same call
    again = run_sequence(seq.to_dict(), str(root), argv, True, 1, "call-2")  # a new batch call
    assert [r["attempt"] for r in (first, retry, again)] == [1, 2, 1]
    assert first["state"] == "failed" and first["failed_command"] == "reconstruct" and first["exit_code"] == 2
    assert first["error"].startswith("arthrosplat reconstruct: error:") and str(video) in first["error"]
    assert json.loads((root / ".batch" / "bad.json").read_text()) == json.loads(json.dumps(again))
    commands = [line for line in (root / ".batch" / "bad.log").read_text().splitlines() if line.startswith("$ ")]
    assert [line.endswith(" --force") for line in commands] == [True, False, True]


# --- the batch root (--out ROOT) -------------------------------------------------------------------
def _one_video_inputs(tmp_path: Path) -> Path:
    """INPUTS with one (unreadable) video and its camera.json: enough for every --out check, which
    comes before Ray starts and before any video is read."""
    inputs = tmp_path / "in"
    _touch(inputs / "knee.mp4", b"not a video")
    write_json(inputs / "camera.json", CAMERA)
    return inputs


def _batch_line(capsys, *argv) -> tuple[int, str]:
    """Exit code and the one stderr line of ``arthrosplat batch ARGV``."""
    code = cli_main(["batch", *map(str, argv)])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("arthrosplat batch: error:"), err
    return code, err[0]


def test_batch_root_holding_or_inside_an_input_is_refused(tmp_path, capsys):
    """24.8: ROOT = INPUTS, ROOT inside INPUTS, ROOT inside a sequence's image folder, ROOT holding
    the manifest: exit 2 naming the input, nothing written there, the inputs untouched."""
    inputs = _one_video_inputs(tmp_path)
    images = tmp_path / "images"
    _touch(images / "000000.png")
    manifest = tmp_path / "list.csv"
    manifest.write_text("name,input,camera\nknee,images,in/camera.json\n")
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    for source, root in ((inputs, inputs), (inputs, inputs / "runs"), (manifest, images / "runs"),
                         (manifest, tmp_path)):
        code, line = _batch_line(capsys, source, "--out", root)
        assert code == 2 and f"--out {root} holds the input" in line and "--force-out" in line
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before  # nothing created, nothing touched


def test_batch_root_that_is_a_foreign_folder_or_a_run_folder_is_refused(tmp_path, capsys):
    """24.8: a non-empty folder without the batch marker, a run folder, and a batch root of a newer
    format are refused before anything is written; --force-out accepts the foreign folder and keeps its files."""
    from arthrosplat.batch.manifest import BATCH_MARKER_NAME
    from arthrosplat.run import RunPaths, prepare_out

    inputs = _one_video_inputs(tmp_path)
    mine = tmp_path / "mine"
    _touch(mine / "thesis.txt", b"years of work")
    code, line = _batch_line(capsys, inputs, "--out", mine)
    assert code == 2 and "not an arthrosplat batch folder (no .arthrosplat-batch)" in line
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.txt"]
    run = RunPaths(tmp_path / "run")
    prepare_out(run, [])
    for force in ([], ["--force-out"]):
        code, line = _batch_line(capsys, inputs, "--out", run.root, *force)
        assert code == 2 and "is a run folder; a batch's ROOT holds one run folder per sequence" in line
    newer = tmp_path / "newer"
    _touch(newer / BATCH_MARKER_NAME, b'{"format": "arthrosplat batch folder", "version": 2}')
    code, line = _batch_line(capsys, inputs, "--out", newer, "--force-out")
    assert code == 2 and "batch folder of a newer arthrosplat (format 2)" in line
    from arthrosplat.batch.manifest import load_sequences, prepare_root

    prepare_root(mine, load_sequences(inputs), force_out=True)
    assert (mine / "thesis.txt").read_bytes() == b"years of work"
    assert json.loads((mine / BATCH_MARKER_NAME).read_text()) == {"format": "arthrosplat batch folder", "version": 1}


@pytest.mark.parametrize("name", ["batch.json", "batch.csv", ".batch/knee.json"])
def test_a_users_batch_summary_survives_force_out(tmp_path, capsys, name):
    """24.8: a batch.json/batch.csv (or a sequence record) the user put in ROOT is never replaced,
    --force-out or not: one line naming it, before Ray starts; the writers refuse it too."""
    from arthrosplat.batch.summary import write_summary

    inputs = _one_video_inputs(tmp_path)
    root = tmp_path / "root"
    _touch(root / name, b"my own table")
    code, line = _batch_line(capsys, inputs, "--out", root)
    assert code == 2 and "not an arthrosplat batch folder" in line
    code, line = _batch_line(capsys, inputs, "--out", root, "--force-out")
    assert code == 2 and f"{root / name} was not written by arthrosplat; refusing to replace it" in line
    assert (root / name).read_bytes() == b"my own table"
    with pytest.raises(ArthrosplatError, match="was not written by arthrosplat"):
        if name.startswith(".batch"):
            write_json(root / name, {})  # as the task writes its record
        else:
            write_summary(load_sequences(inputs), root, {}, skipped=[])
    assert (root / name).read_bytes() == b"my own table"


def test_a_batch_root_is_marked_and_accepted_again(tmp_path):
    """A new ROOT gets the batch marker and a manifest; a second call accepts it, non-empty as it is,
    and rewrites the summary the project wrote there."""
    from arthrosplat.batch.manifest import BATCH_MARKER_NAME, prepare_root
    from arthrosplat.batch.summary import write_summary
    from arthrosplat.io import MANIFEST_NAME

    inputs = _one_video_inputs(tmp_path)
    sequences, root = load_sequences(inputs), tmp_path / "runs" / "root"
    prepare_root(root, sequences, (inputs,))
    assert json.loads((root / BATCH_MARKER_NAME).read_text()) == {"format": "arthrosplat batch folder", "version": 1}
    assert (root / MANIFEST_NAME).is_file()
    for _ in range(2):
        write_summary(sequences, root, {}, skipped=[])
        prepare_root(root, sequences, (inputs,))
    assert json.loads((root / "batch.json").read_text())["counts"]["failed"] == 1


# --- end to end on local Ray -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    saved = os.environ.get("PYTHONPATH")
    # Ray's workers inherit the environment: they must import this checkout's arthrosplat.
    os.environ["PYTHONPATH"] = os.pathsep.join([str(SRC), saved or ""])
    ray.init(address="local", num_cpus=2, object_store_memory=100 * 1024 ** 2, include_dashboard=False,
             log_to_driver=False)
    yield ray
    ray.shutdown()
    if saved is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = saved


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    from arthrosplat.phantom import PhantomConfig, generate

    out = tmp_path_factory.mktemp("batch-phantom") / "phantom"
    generate(out, PhantomConfig(frames=32, width=192, height=160))
    return out


def _sequence_folder(phantom: Path, folder: Path, with_gt: bool = False) -> Path:
    """A copy of the phantom as one sequence folder (video.mp4 + camera.json [+ gt/])."""
    folder.mkdir(parents=True)
    shutil.copy(phantom / "video.mp4", folder / "video.mp4")
    shutil.copy(phantom / "camera.json", folder / "camera.json")
    if with_gt:
        shutil.copytree(phantom / "gt", folder / "gt")
    return folder


@pytest.fixture(scope="module")
def batch_run(ray_local, phantom, tmp_path_factory):
    """Three copies of one phantom (the first evaluated) + a broken video, run once."""
    work = tmp_path_factory.mktemp("batch")
    inputs = work / "inputs"
    for name in ("knee_a", "knee_b", "knee_c"):
        _sequence_folder(phantom, inputs / name)
    _touch(inputs / "broken" / "video.mp4", b"this is not a video" * 50)
    shutil.copy(phantom / "camera.json", inputs / "broken" / "camera.json")
    manifest = work / "list.csv"
    manifest.write_text("name,input,camera,gt\n" + "".join(
        f"{name},inputs/{name}/video.mp4,inputs/{name}/camera.json,{gt}\n"
        for name, gt in (("knee_a", str(phantom / "gt")), ("knee_b", ""), ("knee_c", ""), ("broken", ""))))
    root = work / "root"
    code = cli_main(["-q", "batch", str(manifest), "--out", str(root), *TINY])
    return manifest, root, code


@pytest.mark.slow
def test_batch_three_finished_one_failed(batch_run):
    from arthrosplat.run import RunPaths

    _, root, code = batch_run
    assert code == 2
    summary = json.loads((root / "batch.json").read_text())
    assert summary["counts"] == {"total": 4, "finished": 3, "failed": 1, "skipped": 0}
    rows = {row["name"]: row for row in summary["sequences"]}
    assert rows["broken"]["status"] == "failed" and rows["broken"]["failed_command"] == "reconstruct"
    assert rows["broken"]["error"].startswith("arthrosplat reconstruct: error:")
    for name in ("knee_a", "knee_b", "knee_c"):
        row, paths = rows[name], RunPaths(root / name)
        assert row["status"] == "finished" and row["error"] is None
        run_summary = json.loads(paths.summary.read_text())
        assert (row["frames"], row["gaussians"], row["heldout_psnr"]) == (
            32, run_summary["gaussians"], run_summary["heldout_psnr"])
        assert row["seconds_splat"] == run_summary["seconds"]["splat"] > 0
        assert paths.splat_ply.is_file()
    metrics = json.loads((root / "knee_a" / "eval" / "metrics.json").read_text())
    assert rows["knee_a"]["rmse_mm"] == metrics["rmse_mm"] and rows["knee_a"]["seconds_evaluate"] > 0
    assert "rmse_mm" not in rows["knee_b"] and not (root / "knee_b" / "eval").exists()
    # one tiny phantom, same options, one torch thread each: the three models are the same bytes
    assert (root / "knee_a" / "splat.ply").read_bytes() == (root / "knee_c" / "splat.ply").read_bytes()
    with open(root / "batch.csv", newline="") as handle:
        assert [r["status"] for r in csv.DictReader(handle)] == ["finished"] * 3 + ["failed"]
    assert (root / "batch.html").read_text().count("<img src=\"data:image/png;base64,") == 3


@pytest.mark.slow
def test_second_call_does_no_work(batch_run, capsys):
    from arthrosplat.run import RunPaths

    manifest, root, _ = batch_run
    watched = [p for name in ("knee_a", "knee_b", "knee_c") for p in
               [RunPaths(root / name).stage_record(s) for s in STAGES]
               + [RunPaths(root / name).summary, root / name / "splat.ply", root / ".batch" / f"{name}.json"]]
    watched.append(root / "knee_a" / "eval" / "metrics.json")
    before = {p: p.stat().st_mtime_ns for p in watched}
    capsys.readouterr()
    assert cli_main(["-q", "batch", str(manifest), "--out", str(root), *TINY]) == 2
    assert capsys.readouterr().out.strip() == (
        f"batch: 3 of 4 finished (3 already), 1 failed -> {root / 'batch.json'}")
    assert {p: p.stat().st_mtime_ns for p in watched} == before
    summary = json.loads((root / "batch.json").read_text())
    assert summary["counts"] == {"total": 4, "finished": 3, "failed": 1, "skipped": 3}
    assert [row["skipped"] for row in summary["sequences"]] == [True, True, True, False]
    # other options are other work: then the finished sequence is not skipped
    from arthrosplat.batch.cli import reconstruct_options
    from arthrosplat.batch.core import BatchOptions, is_finished, reconstruct_argv

    seq = load_sequences(manifest)[1]
    same = reconstruct_options(build_parser().parse_args(["batch", "I", "--out", "R", *TINY]))
    assert is_finished(seq, root, reconstruct_argv(seq, root, BatchOptions(reconstruct_options=same)))
    assert not is_finished(seq, root, reconstruct_argv(seq, root, BatchOptions(reconstruct_options=same[2:])))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return not Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("Z")  # a zombie is gone
    except (ProcessLookupError, FileNotFoundError):
        return False


def _checkpointed(folder: Path) -> bool:
    """Whether training has written a checkpoint before its last step (one ``step_*.pt`` short of 60)."""
    return any(path.name != "step_000060.pt" for path in folder.glob("step_*.pt"))


@pytest.mark.slow
def test_killed_batch_reruns_to_the_same_artefacts(batch_run, phantom, tmp_path):
    """SIGKILL the driver's process group mid-training; the rerun resumes and ends bit-identical."""
    _, first_root, _ = batch_run
    inputs = tmp_path / "inputs"
    _sequence_folder(phantom, inputs / "knee_b")
    root = tmp_path / "root"
    checkpoints = root / "knee_b" / "splat" / "checkpoints"
    env = {**os.environ, "PYTHONPATH": str(SRC), "RAY_DEFAULT_OBJECT_STORE_MEMORY_PROPORTION": "0.01"}
    log = tmp_path / "driver.log"
    with log.open("wb") as out:
        driver = subprocess.Popen([sys.executable, "-m", "arthrosplat", "-q", "batch", str(inputs), "--out", str(root),
                                   *TINY], env=env, start_new_session=True, stdout=out, stderr=subprocess.STDOUT)
    deadline = time.time() + 240
    while not _checkpointed(checkpoints) and driver.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert _checkpointed(checkpoints) and driver.poll() is None, (
        f"the batch ended (status {driver.poll()}) or stalled before its first checkpoint; it said:\n"
        + log.read_text(errors="replace")[-3000:]
    )
    # The whole batch dies at once, as in a crash: the driver's group (driver, raylet, GCS) and the
    # worker, which Ray puts in a group of its own (left alone it would follow its raylet in ~3 s).
    worker = json.loads((root / ".batch" / "knee_b.json").read_text())["pid"]
    os.killpg(driver.pid, signal.SIGKILL)
    os.killpg(os.getpgid(worker), signal.SIGKILL)
    driver.wait()
    deadline = time.time() + 30
    while _alive(worker) and time.time() < deadline:
        time.sleep(0.1)
    assert not _alive(worker)
    assert not (root / "batch.json").exists() and not (root / "knee_b" / "splat.ply").exists()
    assert json.loads((root / ".batch" / "knee_b.json").read_text())["state"] == "running"

    assert cli_main(["-q", "batch", str(inputs), "--out", str(root), *TINY]) == 0
    train = json.loads((root / "knee_b" / "splat" / "train.json").read_text())
    assert train["history"]["resumed_from"] >= 10
    assert (root / "knee_b" / "splat.ply").read_bytes() == (first_root / "knee_b" / "splat.ply").read_bytes()
    assert json.loads((root / "batch.json").read_text())["counts"]["finished"] == 1


@pytest.mark.slow
def test_a_dead_worker_is_retried_and_resumes(batch_run, phantom, tmp_path):
    """SIGKILL the worker mid-training: Ray retries the task, which resumes from the checkpoint."""
    import threading

    _, first_root, _ = batch_run
    inputs = tmp_path / "inputs"
    _sequence_folder(phantom, inputs / "knee_b")
    root = tmp_path / "root"
    checkpoints = root / "knee_b" / "splat" / "checkpoints"
    killed: list[int] = []

    def kill_the_worker_once() -> None:
        deadline = time.time() + 240
        while not _checkpointed(checkpoints) and time.time() < deadline:
            time.sleep(0.05)
        if _checkpointed(checkpoints):
            pid = json.loads((root / ".batch" / "knee_b.json").read_text())["pid"]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    watcher = threading.Thread(target=kill_the_worker_once, daemon=True)
    watcher.start()
    assert cli_main(["-q", "batch", str(inputs), "--out", str(root), *TINY]) == 0
    watcher.join()
    record = json.loads((root / ".batch" / "knee_b.json").read_text())
    assert killed and record["pid"] != killed[0] and record["state"] == "finished" and record["attempt"] == 2
    train = json.loads((root / "knee_b" / "splat" / "train.json").read_text())
    assert train["history"]["resumed_from"] >= 10
    assert (root / "knee_b" / "splat.ply").read_bytes() == (first_root / "knee_b" / "splat.ply").read_bytes()


@pytest.mark.slow
def test_a_locked_run_folder_is_not_written(ray_local, phantom, tmp_path):
    """Another writer holds RUN/.lock: the batch's task fails on it and changes nothing in RUN."""
    import fcntl

    from arthrosplat.batch.manifest import prepare_root
    from arthrosplat.run import RunPaths

    inputs = tmp_path / "inputs"
    _sequence_folder(phantom, inputs / "knee")
    paths = RunPaths(tmp_path / "root" / "knee")
    prepare_root(paths.root.parent, [])  # a batch root, as the first batch call made it
    assert cli_main(["-q", "ingest", str(inputs / "knee" / "video.mp4"), "--out", str(paths.root),
                     "--long-side", "0"]) == 0  # a real run folder, as a first writer left it
    before = sorted((p.relative_to(paths.root), p.stat().st_mtime_ns) for p in paths.root.rglob("*"))
    with open(paths.root / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        code = cli_main(["-q", "batch", str(inputs), "--out", str(tmp_path / "root"), *TINY])
    summary = json.loads((tmp_path / "root" / "batch.json").read_text())
    assert code == 2 and f"in use by PID {os.getpid()}" in summary["sequences"][0]["error"]
    after = sorted((p.relative_to(paths.root), p.stat().st_mtime_ns) for p in paths.root.rglob("*"))
    assert [item for item in after if item[0].name != ".lock"] == [item for item in before if item[0].name != ".lock"]


# --- a killed driver: no Ray process left, honest records, the same results -----------------------
def _processes_under(folder: Path) -> dict[int, tuple[int, str]]:
    """``{pid: (start time, name)}`` of this user's processes that hold a file under ``folder`` or name
    it on their command line (every process of a Ray session keeps its logs in its temp folder)."""
    prefix = str(folder) + "/"
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            named = prefix.encode() in (entry / "cmdline").read_bytes()
            if named or any(os.readlink(fd).startswith(prefix) for fd in (entry / "fd").iterdir()):
                stat = (entry / "stat").read_text()
                found[int(entry.name)] = (int(stat.rsplit(")", 1)[1].split()[19]), (entry / "comm").read_text().strip())
        except OSError:
            continue
    return found


def _still_running(pid: int, start: int) -> bool:
    """The process exists with that start time and one of its threads is not a zombie."""
    try:
        if int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]) != start:
            return False
        states = [(task / "stat").read_text().rsplit(")", 1)[1].split()[0]
                  for task in Path(f"/proc/{pid}/task").iterdir()]
    except OSError:
        return False
    return any(state != "Z" for state in states)


class _Session:
    """``arthrosplat batch`` in a subprocess whose Ray session lives under ``ray_tmp`` (TMPDIR), and
    every process of that session seen while it ran."""

    def __init__(self, inputs: Path, root: Path, ray_tmp: Path):
        env = {**os.environ, "PYTHONPATH": str(SRC), "TMPDIR": str(ray_tmp),
               "RAY_DEFAULT_OBJECT_STORE_MEMORY_PROPORTION": "0.01"}
        self.ray_tmp, self.seen = ray_tmp, {}
        self.driver = subprocess.Popen([sys.executable, "-m", "arthrosplat", "-q", "batch", str(inputs), "--out",
                                        str(root), *TINY], env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE)

    def watch(self, seconds: float) -> bool:
        """Note the session's processes for ``seconds`` or until the driver ends; True when it ended."""
        deadline = time.monotonic() + seconds
        while self.driver.poll() is None and time.monotonic() < deadline:
            self.seen.update(_processes_under(self.ray_tmp))
            time.sleep(0.05)
        return self.driver.poll() is not None

    def left_over(self, within: float) -> dict[int, str]:
        """The session's processes still running ``within`` seconds after the driver ended (name by PID)."""
        deadline = time.monotonic() + within
        while True:
            self.seen.update(_processes_under(self.ray_tmp))
            alive = {pid: name for pid, (start, name) in self.seen.items() if _still_running(pid, start)}
            if not alive or time.monotonic() > deadline:
                return alive
            time.sleep(0.1)

    def kill_left_over(self) -> None:
        """SIGKILL what the session left (only its own processes: those found under its temp folder)."""
        for pid, (start, _) in self.seen.items():
            if _still_running(pid, start):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def ray_tmp():
    """A short temp folder for Ray (its socket paths must stay under 107 bytes), removed after the test."""
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


def test_the_reaper_stops_only_the_processes_of_its_session(tmp_path):
    """``reap(folder)`` stops a process holding a file in its session folder, also one that ignores
    SIGTERM, and leaves alone one of another session's folder."""
    from arthrosplat.batch.reaper import reap

    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    code = ("import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "log = open(sys.argv[1] + '/x.log', 'w'); print('up', flush=True); time.sleep(60)")
    procs = []
    for folder in (ours, ours, theirs):
        folder.mkdir(exist_ok=True)
        proc = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE)
        assert proc.stdout.readline() == b"up\n"
        procs.append(proc)
    try:
        stopped = reap(ours, spare=frozenset({os.getpid()}))
        assert stopped == {procs[0].pid, procs[1].pid}
        assert procs[0].wait(timeout=5) == -signal.SIGKILL and procs[1].wait(timeout=5) == -signal.SIGKILL
        assert procs[2].poll() is None
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_a_killed_driver_leaves_no_ray_process(phantom, tmp_path, ray_tmp):
    """Low: SIGKILL of the driver alone (not its group) mid-batch: within 20 s no process of its Ray
    session runs (Ray's dashboard and runtime-env agents used to hang on for a minute)."""
    inputs = tmp_path / "inputs"
    for name in ("knee_a", "knee_b"):
        _sequence_folder(phantom, inputs / name)
    root = tmp_path / "root"
    session = _Session(inputs, root, ray_tmp)
    try:
        deadline = time.monotonic() + 120
        while not (root / "knee_a" / "stages" / "ingest.json").is_file() and time.monotonic() < deadline:
            assert not session.watch(0.2), session.driver.stderr.read().decode()
        session.watch(1.0)
        names = {name for _, name in session.seen.values()}
        assert {"ray::DashboardA", "ray::RuntimeEnv"} <= names, names  # the agents run, and are seen
        session.driver.kill()
        session.driver.wait()
        assert session.left_over(within=20.0) == {}
    finally:
        session.kill_left_over()


#: Driver SIGKILLs of the fault injection (every fourth during Ray's start, the others while the
#: sequences run), and the most episodes (fresh ROOTs) it may take.
BATCH_KILLS = 5
BATCH_EPISODES = 6


def _comparable_summary(root: Path) -> tuple[dict, list[dict], list[dict]]:
    """``batch.json``'s counts and rows and ``batch.csv``'s rows, less what differs between two
    equal batches: wall times (``seconds_*``), ``root``, and ``skipped`` (which sequences a rerun
    found finished depends on where the kills landed)."""
    def keep(row: dict) -> dict:
        return {key: value for key, value in row.items() if not key.startswith("seconds_") and key != "skipped"}

    summary = json.loads((root / "batch.json").read_text())
    with open(root / "batch.csv", newline="") as handle:
        table = [keep(row) for row in csv.DictReader(handle)]
    counts = {key: value for key, value in summary["counts"].items() if key != "skipped"}
    return counts, [keep(row) for row in summary["sequences"]], table


def _tasks_started(root: Path, since: float) -> bool:
    """Whether a sequence task of the batch started at ``since`` has begun (its record written)."""
    return any(path.stat().st_mtime >= since for path in (root / ".batch").glob("*.json"))


def _wait_for_tasks(session: _Session, root: Path, since: float) -> bool:
    """Watch ``session`` until one of its tasks began; False when the driver ended first."""
    while not _tasks_started(root, since):
        if session.watch(0.05):
            return False
    return True


def _where(root: Path, names: tuple[str, ...], since: float) -> str:
    """Where a kill landed: Ray's start, or each sequence's stage."""
    from arthrosplat.batch.core import current_stage

    if not _tasks_started(root, since):
        return "ray start"
    return " ".join(f"{name}:{current_stage(root / name)}" for name in names)


@pytest.mark.slow
def test_sigkill_the_batch_driver_at_random_points_then_rerun(phantom, tmp_path, ray_tmp):
    """SIGKILLs of the driver at seeded random points of a two-sequence batch, each followed by a
    rerun: after every kill no process of its Ray session is left within 20 s and every stage record
    present verifies; the finished batch's batch.json/batch.csv equal an uninterrupted batch's apart
    from wall times, and each splat.ply is byte-identical to the uninterrupted run's."""
    import numpy as np

    from arthrosplat.run import RunPaths, stage_problem

    names = ("knee_a", "knee_b")
    inputs = tmp_path / "inputs"
    for name in names:
        _sequence_folder(phantom, inputs / name)
    started = time.time()
    reference = _Session(inputs, tmp_path / "reference", ray_tmp)
    assert _wait_for_tasks(reference, tmp_path / "reference", started)
    ray_start = time.time() - started
    assert reference.watch(600) and reference.driver.returncode == 0, reference.driver.stderr.read().decode()
    work = time.time() - started - ray_start
    assert reference.left_over(within=20.0) == {}
    expected = _comparable_summary(tmp_path / "reference")
    rng = np.random.default_rng(24)
    kills: list[str] = []
    for episode in range(1, BATCH_EPISODES + 1):
        root = tmp_path / f"episode{episode}"
        while True:  # kill, rerun, kill… until a run finishes (the last one once every kill is spent)
            since = time.time()
            session = _Session(inputs, root, ray_tmp)
            try:
                if len(kills) == BATCH_KILLS:
                    ended = True
                elif len(kills) % 4 == 0:
                    ended = session.watch(rng.uniform(0.5, ray_start))
                else:
                    ended = not _wait_for_tasks(session, root, since) or session.watch(rng.uniform(0.0, work))
                if ended:
                    assert session.watch(600) and session.driver.returncode == 0, session.driver.stderr.read().decode()
                    assert session.left_over(within=20.0) == {}
                    break
                session.driver.kill()
                session.driver.wait()
                kills.append(_where(root, names, since))
                assert session.left_over(within=20.0) == {}, f"after the kill in {kills[-1]}"
            finally:
                session.kill_left_over()
            for name in names:  # every record present tells the truth
                paths = RunPaths(root / name)
                for stage in STAGES:
                    if paths.stage_record(stage).is_file():
                        assert stage_problem(paths, stage) is None, f"after the kill in {kills[-1]}"
        assert _comparable_summary(root) == expected
        for name in names:
            ply = f"{name}/splat.ply"
            assert (root / ply).read_bytes() == (tmp_path / "reference" / ply).read_bytes()
        if len(kills) == BATCH_KILLS:
            break
    assert len(kills) == BATCH_KILLS, f"the kills kept missing: {kills}"
    print(f"{len(kills)} driver SIGKILLs in {episode} episode(s), landed in: {kills}; uninterrupted batch: "
          f"Ray start {ray_start:.0f} s, sequences {work:.0f} s")


def test_a_camera_of_auto_is_no_input_path_of_the_root_check(tmp_path, monkeypatch):
    """A sequence's camera ``auto`` names no file: it must not be taken for ``./auto`` (here a folder
    the batch root lies in, which would be refused as "inside an input folder")."""
    from arthrosplat.batch.manifest import BATCH_MARKER_NAME, prepare_root

    monkeypatch.chdir(tmp_path)
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    root = tmp_path / "auto" / "root"
    root.parent.mkdir()
    prepare_root(root, [Sequence(name="clip", input=str(video), camera="auto")])
    assert (root / BATCH_MARKER_NAME).is_file()
