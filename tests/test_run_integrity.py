"""The run folder never lies and never loses a user's file (issue 17): lineage, verified outputs,
safe ``--out``, the writer lock, validate-then-invalidate, temp clean-up and permissions.

Fast unit tests on hand-made records first; then end-to-end cases on a tiny phantom (slow).
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.cli import main as cli_main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import atomic_dir, read_json, remove_written, write_json
from arthrosplat.run import (
    RunPaths,
    clean_temp,
    lineage,
    lineage_problem,
    prepare_out,
    require_stage,
    run_lock,
    stage_problem,
    write_stage_record,
)


def _run_folder(tmp_path: Path) -> RunPaths:
    paths = RunPaths(tmp_path / "run")
    prepare_out(paths, [])
    return paths


def _fake_stage(paths: RunPaths, stage: str, name: str, text: str, config: dict | None = None) -> None:
    write_json(paths.root / name, {"value": text})
    write_stage_record(paths, stage, config or {"stage": stage}, 0.0, outputs=[paths.root / name])


# --- lineage and verified outputs (unit) -----------------------------------------------------------
def test_a_damaged_or_missing_output_means_not_finished(tmp_path):
    paths = _run_folder(tmp_path)
    _fake_stage(paths, "ingest", "a.json", "one")
    _fake_stage(paths, "slam", "b.json", "two")
    assert stage_problem(paths, "slam") is None
    target = paths.root / "b.json"
    target.write_bytes(target.read_bytes().replace(b"two", b"tw0"))  # same size, other content
    assert "b.json changed content" in stage_problem(paths, "slam")
    (paths.root / "b.json").unlink()
    assert "b.json is missing" in stage_problem(paths, "slam")
    with pytest.raises(ArthrosplatError, match="b.json is missing.*run `arthrosplat slam`"):
        require_stage(paths, "slam")


def test_an_upstream_rerun_invalidates_downstream_and_derived_artefacts(tmp_path):
    paths = _run_folder(tmp_path)
    _fake_stage(paths, "ingest", "a.json", "one")
    _fake_stage(paths, "slam", "b.json", "two")
    made_from = lineage(paths, ("slam",))
    assert lineage_problem(paths, made_from, "calibration") is None
    # slam rerun with other options → other outputs → another digest
    _fake_stage(paths, "slam", "b.json", "three", config={"max_points": 400})
    assert "another slam result" in lineage_problem(paths, made_from, "calibration")
    # an identical rerun keeps the digest, wall times aside: downstream stays valid
    _fake_stage(paths, "ingest", "a.json", "one")
    assert stage_problem(paths, "slam") is None
    # an ingest with other content invalidates slam through its recorded input digest
    _fake_stage(paths, "ingest", "a.json", "uno")
    assert "from another ingest result" in stage_problem(paths, "slam")
    assert "no lineage" in lineage_problem(paths, None, "labels")  # a run with records: made by an older version
    assert lineage_problem(RunPaths(tmp_path / "by-hand"), None, "labels") is None


def test_wall_times_do_not_change_a_stage_digest_but_are_verified(tmp_path):
    paths = _run_folder(tmp_path)
    _fake_stage(paths, "ingest", "a.json", "one")

    def slam(seconds: float) -> str:
        write_json(paths.slam_summary, {"seconds": seconds})
        write_json(paths.trajectory, {"map": "same"})
        write_stage_record(paths, "slam", {}, 0.0, outputs=[paths.slam_summary, paths.trajectory])
        return read_json(paths.stage_record("slam"))["digest"]

    assert slam(1.25) == slam(3.5)
    paths.slam_summary.write_text("garbage")
    assert "slam.json changed size" in stage_problem(paths, "slam")


def test_an_edited_record_is_not_trusted(tmp_path):
    paths = _run_folder(tmp_path)
    _fake_stage(paths, "ingest", "a.json", "one")
    record = read_json(paths.stage_record("ingest"))
    record["config"]["stage"] = "edited"
    write_json(paths.stage_record("ingest"), record)
    assert "edited" in stage_problem(paths, "ingest")


# --- never delete or replace a user's file (unit) ---------------------------------------------------
def test_folder_swap_and_removal_keep_files_the_project_did_not_write(tmp_path):
    paths = _run_folder(tmp_path)
    frames = paths.frames_dir
    with atomic_dir(frames) as tmp:
        write_json(tmp / "000000.json", {"n": 0})
    (frames / "my_photo.png").write_bytes(b"user data")
    with atomic_dir(frames) as tmp:
        write_json(tmp / "000001.json", {"n": 1})
    assert sorted(p.name for p in frames.iterdir()) == ["000001.json", "my_photo.png"]
    assert (frames / "my_photo.png").read_bytes() == b"user data"
    remove_written(frames)
    assert [p.name for p in frames.iterdir()] == ["my_photo.png"]
    (paths.root / "notes.json").write_text("{}")
    with pytest.raises(ArthrosplatError, match="notes.json was not written by arthrosplat"):
        write_json(paths.root / "notes.json", {"x": 1})
    with pytest.raises(ArthrosplatError, match="my_photo.png was not written by arthrosplat"):
        with atomic_dir(frames) as tmp:
            (tmp / "my_photo.png").write_bytes(b"ours")
    assert (frames / "my_photo.png").read_bytes() == b"user data"


def test_prepare_out_refuses_foreign_folders_and_input_folders(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("years of work")
    with pytest.raises(ArthrosplatError, match="non-empty folder that is not an arthrosplat run folder"):
        prepare_out(RunPaths(foreign), [])
    images = tmp_path / "images"
    images.mkdir()
    (images / "0001.png").write_bytes(b"")
    for out in (images, images / "run", tmp_path):
        with pytest.raises(ArthrosplatError, match="holds the input"):
            prepare_out(RunPaths(out), [images])
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    prepare_out(RunPaths(tmp_path / "runs" / "a"), [video])  # beside a video is fine
    prepare_out(RunPaths(foreign), [], force_out=True)
    assert (foreign / "thesis.txt").read_text() == "years of work"


# --- lock, temp files, permissions (unit) ----------------------------------------------------------
def test_a_second_writer_is_refused_with_the_holders_pid(tmp_path):
    paths = _run_folder(tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from arthrosplat.run import RunPaths, run_lock
            with run_lock(RunPaths({str(paths.root)!r})):
                print("locked", flush=True)
                time.sleep(60)
        """)], stdout=subprocess.PIPE, text=True, env={**os.environ})
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(ArthrosplatError, match=f"run is in use by PID {holder.pid}"):
            with run_lock(paths):
                pass
    finally:
        holder.kill()
        holder.wait()
    with run_lock(paths):  # released when its holder dies
        with run_lock(paths):  # re-entrant in one process (reconstruct holds it around the stages)
            pass


def test_temp_files_of_a_killed_writer_are_removed_when_the_lock_is_taken(tmp_path):
    paths = _run_folder(tmp_path)
    left = [paths.root / ".frames.ab12cd.tmp" / "000001.png", paths.root / ".frames.json.x1y2.json.tmp",
            paths.root / "splat" / ".checkpoints.old" / "step_000010.pt"]
    kept = [paths.ar_dir / ".labels.json.q.json.tmp", paths.root / "frames.json"]
    for path in left + kept:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
    with run_lock(paths):
        pass
    assert not any(p.exists() for p in left)
    assert all(p.exists() for p in kept)  # readers write ar/ without the lock; not a temp name
    assert clean_temp(paths) == []


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_files_and_folders_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        paths = _run_folder(tmp_path)
        write_json(paths.root / "x.json", {})
        with atomic_dir(paths.root / "sparse") as tmp:
            write_json(tmp / "y.json", {})
    finally:
        os.umask(old)
    assert stat.S_IMODE((paths.root / "x.json").stat().st_mode) == 0o666 & ~umask
    assert stat.S_IMODE((paths.root / "sparse" / "y.json").stat().st_mode) == 0o666 & ~umask
    assert stat.S_IMODE((paths.root / "sparse").stat().st_mode) == 0o777 & ~umask


# --- end to end on a tiny phantom -------------------------------------------------------------------
TINY = ("--long-side", "0", "--estimator", "stereo", "--iterations", "20", "--init-points", "500",
        "--max-gaussians", "1000", "--checkpoint-every", "4")


def _cli(*argv: str) -> int:
    return cli_main(["-q", *map(str, argv)])


@pytest.fixture(scope="module")
def finished(tiny_phantom_32, tmp_path_factory):
    """A finished tiny reconstruct (photometric model on), copied per test by :func:`_copy`."""
    out = tmp_path_factory.mktemp("integrity") / "run"
    assert _cli("reconstruct", tiny_phantom_32 / "video.mp4", "--out", out, *TINY) == 0
    return out


def _copy(finished: Path, tmp_path: Path) -> RunPaths:
    target = tmp_path / "run"
    shutil.copytree(finished, target, symlinks=True)
    return RunPaths(target)


def _records(paths: RunPaths) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((paths.root / "stages").glob("*.json"))}


@pytest.mark.slow
def test_upstream_change_retrains_instead_of_resuming(finished, tiny_phantom_32, tmp_path):
    """Case 1: --frames / --max-points change → slam, depth and splat rerun; training starts from
    step 0 (no stale model), and the photometric model's new keyframe count loads no old state."""
    paths = _copy(finished, tmp_path)
    before = read_json(paths.splat_dir / "checkpoints" / "config.json")
    assert before["lineage"] == lineage(paths, ("ingest", "slam", "depth"))
    assert _cli("reconstruct", tiny_phantom_32 / "video.mp4", "--out", paths.root, *TINY,
                "--frames", "0:30", "--max-points", "400") == 0
    train = read_json(paths.splat_dir / "train.json")
    assert train["history"]["resumed_from"] == 0
    after = read_json(paths.splat_dir / "checkpoints" / "config.json")
    assert after["lineage"] != before["lineage"]
    assert after["lineage"] == lineage(paths, ("ingest", "slam", "depth"))
    assert read_json(paths.summary)["lineage"] == lineage(paths)


@pytest.mark.slow
def test_scale_and_labels_made_against_another_result_are_refused(finished, tiny_phantom_32, tmp_path):
    """Case 1: a calibration or evaluation alignment from another SLAM run is not trusted by the
    scale; labels do not survive a retrain; summary.json's lineage shows it is stale."""
    from arthrosplat.ar.session import ArRun
    from arthrosplat.run import finished_lineage

    paths = _copy(finished, tmp_path)
    session = ArRun(paths)
    session.calibrate_points(np.zeros(3), np.ones(3), 10.0)
    write_json(paths.eval_dir / "alignment.json", {"scale": 2.0, "lineage": finished_lineage(paths)})
    session.add_label("femur", int(session.trajectory[0][0]), np.arange(5))
    assert session.scale.source == "calibration"
    assert session.label_ids(session.label("femur")).tolist() == [0, 1, 2, 3, 4]

    # retrain with another seed: the label's ids name other Gaussians now
    assert _cli("splat", paths.root, *TINY[4:], "--train-seed", "1") == 0
    session = ArRun(paths)
    with pytest.raises(ArthrosplatError, match="label 'femur' was made from another splat result"):
        session.label_ids(session.label("femur"))
    assert session.scale.source == "calibration"  # the SLAM scale still holds after a retrain
    assert "another splat result" in lineage_problem(paths, read_json(paths.summary)["lineage"], "summary.json")

    # SLAM rerun with other options: a new scale, so neither scale source is trusted
    assert _cli("slam", tiny_phantom_32 / "video.mp4", "--out", paths.root, "--long-side", "0",
                "--max-points", "400") == 0
    with pytest.raises(ArthrosplatError, match="calibration.json was made from another slam result"):
        _ = ArRun(paths).scale
    (paths.ar_dir / "calibration.json").unlink()
    with pytest.raises(ArthrosplatError, match="alignment.json was made from another slam result"):
        _ = ArRun(paths).scale


@pytest.mark.slow
def test_out_never_destroys_user_data(tiny_phantom_32, tmp_path, capsys):
    """Case 2: a foreign non-empty --out and the input's own folder are refused; with --force-out
    the user's files stay untouched."""
    video = tiny_phantom_32 / "video.mp4"
    user = tmp_path / "user"
    for name, data in (("frames/my_photo.png", b"photo"), ("depth/mydepth.txt", b"depth"), ("camera.json", b"{}")):
        (user / name).parent.mkdir(parents=True, exist_ok=True)
        (user / name).write_bytes(data)
    snapshot = {p: p.read_bytes() for p in user.rglob("*") if p.is_file()}
    assert _cli("ingest", video, "--out", user, "--long-side", "0") == 2
    assert "not an arthrosplat run folder" in capsys.readouterr().err
    assert _cli("ingest", video, "--out", user, "--long-side", "0", "--force-out") == 2
    assert "camera.json was not written by arthrosplat" in capsys.readouterr().err
    (user / "camera.json").unlink()
    del snapshot[user / "camera.json"]
    assert _cli("ingest", video, "--out", user, "--long-side", "0", "--force-out") == 0
    assert _cli("ingest", video, "--out", user, "--long-side", "0", "--frames", "0:8", "--force") == 0
    assert {p: p.read_bytes() for p in snapshot} == snapshot
    assert len(list((user / "frames").glob("0*.png"))) == 8

    phantom = {p: p.stat().st_mtime_ns for p in tiny_phantom_32.rglob("*")}
    assert _cli("ingest", video, "--out", tiny_phantom_32, "--long-side", "0") == 2
    assert "holds the input" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in tiny_phantom_32.rglob("*")} == phantom


@pytest.mark.slow
def test_second_writer_exits_2_and_readers_do_not_block(finished, tmp_path, capsys):
    """Case 3: while one writer holds RUN, another gets 'RUN is in use by PID N' (exit 2); measure works."""
    paths = _copy(finished, tmp_path)
    records = _records(paths)
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from arthrosplat.run import RunPaths, run_lock
        with run_lock(RunPaths({str(paths.root)!r})):
            print("locked", flush=True)
            time.sleep(120)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert _cli("splat", paths.root, *TINY[4:], "--train-seed", "3") == 2
        assert f"is in use by PID {holder.pid}" in capsys.readouterr().err
        frame = read_json(paths.keyframes)["keyframes"][0]
        assert _cli("measure", paths.root, "--frame", frame, "--from", "70,60", "--to", "90,66", "--no-save") == 0
    finally:
        holder.kill()
        holder.wait()
    assert _records(paths) == records


@pytest.mark.slow
def test_failed_commands_keep_finished_records(finished, tiny_phantom_32, tmp_path, capsys):
    """Case 4: options and devices are checked before any record is removed."""
    import torch

    paths = _copy(finished, tmp_path)
    records = _records(paths)
    assert _cli("slam", tiny_phantom_32 / "video.mp4", "--out", paths.root, "--long-side", "0", "--seed", "-1") == 2
    assert "seed must be an integer" in capsys.readouterr().err
    assert _cli("depth", paths.root, "--estimator", "depth-anything", "--model", tmp_path / "no-weights") == 2
    assert "no-weights" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert _cli("splat", paths.root, *TINY[4:], "--device", "cuda") == 2
        assert "CUDA" in capsys.readouterr().err
    assert _records(paths) == records
    assert all(stage_problem(paths, stage) is None for stage in ("ingest", "slam", "depth", "splat"))


@pytest.mark.slow
def test_missing_or_garbage_outputs_are_not_finished_and_get_rerun(finished, tiny_phantom_32, tmp_path):
    """Case 5: rm -rf R/sparse or garbage in trajectory.tum → slam is not finished; reconstruct reruns it."""
    paths = _copy(finished, tmp_path)
    trajectory = paths.trajectory.read_bytes()
    shutil.rmtree(paths.sparse_dir)
    assert "sparse/cameras.bin is missing" in stage_problem(paths, "slam")
    assert "no finished slam" not in stage_problem(paths, "splat")  # downstream names the cause
    assert "slam" in stage_problem(paths, "splat")
    paths.trajectory.write_bytes(b"garbage\n" * 10)
    with pytest.raises(ArthrosplatError, match="run `arthrosplat slam`"):
        require_stage(paths, "slam")
    assert _cli("reconstruct", tiny_phantom_32 / "video.mp4", "--out", paths.root, *TINY) == 0
    assert all(stage_problem(paths, stage) is None for stage in ("ingest", "slam", "depth", "splat"))
    assert paths.trajectory.read_bytes() == trajectory  # SLAM is deterministic: the same result again


# --- fault injection ----------------------------------------------------------------------------------
PIPELINE = ("ingest", "slam", "depth", "splat")
# Where each episode's kills are aimed, in order: every stage, and training (the longest) thrice.
KILL_PLAN = ("ingest", "slam", "depth", "splat", "splat", "splat")
KILLS = 30


def _start(phantom: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "arthrosplat", "-q", "reconstruct", str(phantom / "video.mp4"),
                             "--out", str(out), *TINY], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _in_progress(paths: RunPaths) -> str | None:
    """The first stage without a record (``None``: all have one)."""
    return next((s for s in PIPELINE if not paths.stage_record(s).is_file()), None)


def _stage_windows(phantom: Path, out: Path) -> tuple[dict[str, float], float]:
    """Run once uninterrupted; returns each stage's measured duration (seconds) and the total."""
    import time

    proc = _start(phantom, out)
    started = last = time.monotonic()
    durations: dict[str, float] = {}
    paths = RunPaths(out)
    while proc.poll() is None:
        for stage in PIPELINE:
            if stage not in durations and paths.stage_record(stage).is_file():
                now = time.monotonic()
                durations[stage], last = now - last, now
        time.sleep(0.02)
    assert proc.returncode == 0, proc.stderr.read().decode()
    return durations, time.monotonic() - started


def _honest(paths: RunPaths) -> None:
    """Every record present describes files that are there, as written ("no record that lies")."""
    for stage in PIPELINE:
        if paths.stage_record(stage).is_file():
            assert stage_problem(paths, stage) is None, stage


def _artefacts(paths: RunPaths) -> dict[str, str]:
    """Each stage's digest: its options, lineage and the checksum of every output but the
    summaries that hold wall times (``RunPaths.timed_outputs``)."""
    return {stage: read_json(paths.stage_record(stage))["digest"] for stage in PIPELINE}


@pytest.mark.slow
def test_sigkill_at_random_points_then_rerun_gives_identical_artefacts(tiny_phantom_32, tmp_path):
    """30+ SIGKILLs aimed at every stage (a seeded random delay within the stage's measured duration
    in the uninterrupted run), each followed by a rerun: the final artefacts equal the uninterrupted
    run's (splat.ply bit-identical), no temp file is left, no record lies."""
    import signal
    import time

    from arthrosplat.io import is_temp_name

    reference = RunPaths(tmp_path / "reference")
    durations, total = _stage_windows(tiny_phantom_32, reference.root)
    expected, expected_ply = _artefacts(reference), reference.splat_ply.read_bytes()
    rng = np.random.default_rng(17)
    killed_in: list[str] = []
    episode = 0
    while len(killed_in) < KILLS:
        episode += 1
        assert episode <= 3 * KILLS // len(KILL_PLAN), f"the kills keep missing: {killed_in}"
        paths = RunPaths(tmp_path / f"episode{episode}")
        for target in KILL_PLAN:
            proc = _start(tiny_phantom_32, paths.root)
            # wait until the target stage runs, then a random part of its measured duration
            deadline = time.monotonic() + 4 * total
            while proc.poll() is None and PIPELINE.index(_in_progress(paths) or "splat") < PIPELINE.index(target):
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, durations[target]))
            if proc.poll() is not None:  # finished before the kill: the episode is done
                assert proc.returncode == 0, proc.stderr.read().decode()
                break
            stage = _in_progress(paths)
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            killed_in.append(stage or "summary")
            _honest(paths)
        final = _start(tiny_phantom_32, paths.root)
        assert final.wait() == 0, final.stderr.read().decode()
        _honest(paths)
        assert not [p for p in paths.root.rglob("*") if is_temp_name(p.name)]
        assert _artefacts(paths) == expected, f"episode {episode}"
        assert paths.splat_ply.read_bytes() == expected_ply
    print(f"{len(killed_in)} kills in {episode} episodes:", {s: killed_in.count(s) for s in sorted(set(killed_in))})
    assert set(PIPELINE) <= set(killed_in), killed_in


# --- the one stage protocol (issue 18) ----------------------------------------------------------------
def test_stage_configs_are_frozen_validate_themselves_and_share_the_seed_check():
    import dataclasses

    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.run import check_config
    from arthrosplat.splat.config import TrainConfig

    for conf in (IngestConfig(input="v.mp4", camera="c.json"), DepthConfig(), TrainConfig()):
        assert dataclasses.fields(conf) and type(conf).__dataclass_params__.frozen, type(conf).__name__
        check_config(conf)
        with pytest.raises(dataclasses.FrozenInstanceError):
            conf.device = "x"  # type: ignore[misc]
    with pytest.raises(ArthrosplatError, match="seed must be an integer"):
        check_config(TrainConfig(seed=-1))
    from arthrosplat.options import ConfigError

    with pytest.raises(ConfigError, match="scale_loss must be one of"):  # refused when built
        DepthConfig(scale_loss="l1")
    with pytest.raises(ConfigError, match="planes must be at least 3"):
        dataclasses.replace(DepthConfig().stereo, planes=2)
    with pytest.raises(ConfigError, match="a camera estimate is only taken with camera auto"):
        IngestConfig(input="v.mp4", camera="c.json", camera_estimate={})
    assert TrainConfig(seed=5).densify.seed == 5  # in the library, not only through the CLI


def test_command_line_defaults_are_the_dataclass_defaults():
    from arthrosplat.cli import build_parser
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.ingest.cli import ingest_config_from_args
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.pipeline import _depth_config
    from arthrosplat.slam.cli import slam_config_from_args
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.cli import train_config_from_args
    from arthrosplat.splat.config import TrainConfig

    args = build_parser().parse_args(["reconstruct", "v.mp4", "--camera", "c.json", "--out", "R"])
    assert ingest_config_from_args(args) == IngestConfig(input="v.mp4", camera="c.json")
    assert slam_config_from_args(args) == SlamConfig()
    assert _depth_config(args) == DepthConfig()
    assert train_config_from_args(args) == TrainConfig()
    depth_args = build_parser().parse_args(["depth", "R"])
    assert {k: getattr(depth_args, k) for k in ("estimator", "model", "device", "batch_size", "min_points")} == \
        {k: getattr(DepthConfig(), k) for k in ("estimator", "model", "device", "batch_size", "min_points")}


# --- issue 24: what a hostile probe still broke ---------------------------------------------------------
def _scope_input(tmp_path: Path, frames: int = 8) -> tuple[Path, Path]:
    """A small image-folder input (160x120 scope frames) and its camera.json."""
    from helpers.scope_frames import default_camera, scope_frames, write_camera, write_folder

    folder = write_folder(tmp_path / "images", scope_frames(frames, seed=3))
    return folder, write_camera(tmp_path / "camera.json", default_camera())


def _ingested(tmp_path: Path) -> tuple[RunPaths, Path, Path]:
    """A real ingest of :func:`_scope_input` with a (fake) slam record made from it."""
    folder, camera = _scope_input(tmp_path)
    paths = RunPaths(tmp_path / "run")
    assert _cli("ingest", folder, "--camera", camera, "--out", paths.root) == 0
    _fake_stage(paths, "slam", "b.json", "map")
    return paths, folder, camera


def test_a_folder_that_only_looks_like_a_run_is_the_users(tmp_path, capsys):
    """24.1: ``stages/``, ``frames/``, even a record-shaped file, do not make a run folder: the
    user's files are neither adopted nor destroyed, with or without --force-out."""
    from arthrosplat.run import is_run_folder

    folder, camera = _scope_input(tmp_path)
    user = tmp_path / "U"
    for name, data in (("frames/my_photo.png", b"mine"), ("depth/mydepth.txt", b"d"), ("camera.json", b"mycam"),
                       ("stages/ingest.json", b'{"stage": "ingest", "digest": "0"}')):
        (user / name).parent.mkdir(parents=True, exist_ok=True)
        (user / name).write_bytes(data)
    snapshot = {p: p.read_bytes() for p in user.rglob("*") if p.is_file()}
    assert not is_run_folder(user)
    assert _cli("ingest", folder, "--camera", camera, "--out", user) == 2
    assert "not an arthrosplat run folder (no .arthrosplat-run)" in capsys.readouterr().err
    assert _cli("ingest", folder, "--camera", camera, "--out", user, "--force-out") == 2
    assert "stages/ingest.json was not written by arthrosplat" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in snapshot} == snapshot
    (user / "stages" / "ingest.json").unlink()
    del snapshot[user / "stages" / "ingest.json"]
    assert _cli("ingest", folder, "--camera", camera, "--out", user, "--force-out") == 2
    assert "camera.json was not written by arthrosplat" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in snapshot} == snapshot


def test_a_run_folder_proves_itself_by_its_marker(tmp_path):
    """24.1: a new run folder gets a marker with its format version; a garbage marker is not ours, a
    newer format is refused, and a run made before the marker (manifest + a record that verifies)
    is recognised and marked on its next write."""
    from arthrosplat.run import RUN_FORMAT_VERSION, is_run_folder

    paths = _run_folder(tmp_path)
    assert read_json(paths.marker) == {"format": "arthrosplat run folder", "version": RUN_FORMAT_VERSION}
    assert is_run_folder(paths.root)
    _fake_stage(paths, "ingest", "a.json", "one")
    paths.marker.write_text('{"format": "something else", "version": 1}')
    assert not is_run_folder(paths.root)
    paths.marker.write_text(f'{{"format": "arthrosplat run folder", "version": {RUN_FORMAT_VERSION + 1}}}')
    with pytest.raises(ArthrosplatError, match="run folder of a newer arthrosplat"):
        prepare_out(paths, [], force_out=True)
    with pytest.raises(ArthrosplatError, match="run folder of a newer arthrosplat"):
        with run_lock(paths):
            pass
    paths.marker.unlink()  # as an older version left it: manifest and verified records
    assert is_run_folder(paths.root)
    with run_lock(paths):
        pass
    assert read_json(paths.marker)["version"] == RUN_FORMAT_VERSION
    paths.marker.unlink()
    record = read_json(paths.stage_record("ingest"))
    write_json(paths.stage_record("ingest"), {**record, "digest": "0" * 32})  # a record that does not verify
    assert not is_run_folder(paths.root)


def test_a_stage_that_fails_puts_back_the_records_whose_files_it_did_not_change(tmp_path):
    """24.2 (the mechanism): a stage that raises before replacing an output leaves every record as it
    was; one that replaced an output leaves its own and every later record removed."""
    from dataclasses import dataclass

    from arthrosplat.run import run_stage

    @dataclass(frozen=True)
    class Conf:
        value: str = "new"

        def validate(self) -> None:
            pass

    paths = _run_folder(tmp_path)
    for stage, name in (("ingest", "a.json"), ("slam", "b.json"), ("depth", "c.json")):
        _fake_stage(paths, stage, name, stage)
    records = _records(paths)

    def fails_early(_):
        raise ArthrosplatError("bad input found while decoding")

    with pytest.raises(ArthrosplatError, match="while decoding"):
        run_stage("ingest", Conf(), paths, force=False, execute=fails_early)
    assert _records(paths) == records

    def fails_after_writing(_):
        write_json(paths.root / "b.json", {"value": "half-made"})
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_stage("slam", Conf(), paths, force=False, execute=fails_after_writing)
    assert sorted(_records(paths)) == ["ingest.json"]
    assert _records(paths)["ingest.json"] == records["ingest.json"]


def test_a_failing_ingest_keeps_every_finished_record(tmp_path, capsys):
    """24.2: a wrong --masks (no folder, no matching file, a mask of the wrong size found while
    writing) and an image that cannot be decoded exit 2 and leave the records byte-identical."""
    paths, folder, camera = _ingested(tmp_path)
    records = _records(paths)
    frames = {p.name: p.read_bytes() for p in paths.frames_dir.iterdir()}
    ingest = ("ingest", folder, "--camera", camera, "--out", paths.root)
    assert _cli(*ingest, "--masks", tmp_path / "nope") == 2
    assert "--masks" in capsys.readouterr().err
    unmatched = tmp_path / "unmatched"
    unmatched.mkdir()
    write_image_gray(unmatched / "other.png", (120, 160))
    assert _cli(*ingest, "--masks", unmatched) == 2
    assert "holds no PNG named like any selected frame" in capsys.readouterr().err
    small = tmp_path / "small"
    small.mkdir()
    write_image_gray(small / "frame_5.png", (10, 10))
    assert _cli(*ingest, "--masks", small) == 2
    assert "masks must have the input's native size" in capsys.readouterr().err
    assert _records(paths) == records
    broken = sorted(folder.iterdir())[5]
    broken.write_bytes(b"not a png" * 20)
    assert _cli(*ingest) == 2
    assert str(broken.name) in capsys.readouterr().err
    assert _records(paths) == records
    assert {p.name: p.read_bytes() for p in paths.frames_dir.iterdir()} == frames
    assert all(stage_problem(paths, stage) is None for stage in ("ingest", "slam"))


def write_image_gray(path: Path, shape: tuple[int, int]) -> None:
    from arthrosplat.io import write_image

    write_image(path, np.full(shape, 255, dtype=np.uint8))


def test_impossible_sizes_are_refused_before_anything_changes(tmp_path, capsys, monkeypatch):
    """24.3: --long-side beyond OpenCV's limit, or a working size whose frames cannot fit in memory,
    is exit 2 before a record is touched or a buffer allocated."""
    import arthrosplat.resources

    paths, folder, camera = _ingested(tmp_path)
    records = _records(paths)
    ingest = ("ingest", folder, "--camera", camera, "--out", paths.root)
    assert _cli(*ingest, "--long-side", "100000") == 2
    assert "at most 16384 pixels, got 100000" in capsys.readouterr().err
    monkeypatch.setattr(arthrosplat.resources, "physical_memory_bytes", lambda: 8 << 30)
    assert _cli(*ingest, "--long-side", "12000") == 2  # 8 frames at 12000x9000, 15 bytes a pixel
    err = capsys.readouterr().err
    assert "needs about 12.1 GiB of memory but this machine has 8.0 GiB; lower --long-side" in err
    assert _records(paths) == records


def test_out_inside_an_image_folder_input_is_refused(tmp_path, capsys):
    """24.7: ``ingest FRAMES --out FRAMES/sub`` is refused and creates nothing in the input folder."""
    folder, camera = _scope_input(tmp_path)
    before = sorted(p.name for p in folder.iterdir())
    assert _cli("ingest", folder, "--camera", camera, "--out", folder / "sub") == 2
    assert "holds the input" in capsys.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == before


def test_a_colmap_model_folder_as_camera_is_identified_by_its_cameras_file(tmp_path):
    """24.9: ``--camera MODEL_FOLDER`` ingests; the record identifies the cameras file it read, so an
    edit of that file reruns ingest."""
    from arthrosplat.checksums import input_identity
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.ingest.stage import main

    folder, camera = _scope_input(tmp_path)
    model = tmp_path / "sparse"
    model.mkdir()
    cameras = model / "cameras.txt"
    cameras.write_text("1 PINHOLE 160 120 140 141 80.5 60.25\n")
    paths = RunPaths(tmp_path / "run")
    summary = main(IngestConfig(str(folder), str(model)), paths)
    assert not summary["skipped"]
    assert read_json(paths.stage_record("ingest"))["config"]["camera_identity"] == input_identity([cameras])
    assert main(IngestConfig(str(folder), str(model)), paths)["skipped"]
    cameras.write_text("1 PINHOLE 160 120 150 151 80.5 60.25\n")
    assert not main(IngestConfig(str(folder), str(model)), paths)["skipped"]


def test_a_focal_length_that_cannot_be_is_refused(tmp_path):
    """24 (low): fx = 1e-300 passed ingest and SLAM died with rc 1; a focal length implying a field of
    view over 170° (pinhole) or 300° (fisheye) is refused by name."""
    from arthrosplat.camera import Camera

    good = {"width": 192, "height": 160, "fx": 93.4, "fy": 93.4, "cx": 96.0, "cy": 80.0}
    assert Camera.from_dict(good).fx == 93.4
    with pytest.raises(ArthrosplatError, match="key fx = 1e-300 gives a field of view of over 170°"):
        Camera.from_dict({**good, "fx": 1e-300})
    with pytest.raises(ArthrosplatError, match="key fy = 6.9 gives a field of view of over 170°"):
        Camera.from_dict({**good, "fy": 6.9})  # 2 atan(80 / 6.9) = 170.1°
    Camera.from_dict({**good, "fy": 7.1})  # 169.9°
    fisheye = {**good, "distortion_model": "fisheye", "distortion": [0.0, 0.0, 0.0, 0.0]}
    Camera.from_dict({**fisheye, "fx": 40.0})  # 2 x 96 / 40 rad = 275°: a very wide fisheye, still a lens
    with pytest.raises(ArthrosplatError, match="over 300°.*fisheye model"):
        Camera.from_dict({**fisheye, "fx": 30.0})


def test_a_random_cameras_bin_is_one_line_not_an_internal_error(tmp_path, capsys):
    """24 (low): random bytes as cameras.bin exited 1 with a TypeError (pycolmap's enum takes any id)."""
    import struct

    folder, _ = _scope_input(tmp_path)
    rng = np.random.default_rng(5)
    path = tmp_path / "cameras.bin"
    path.write_bytes(struct.pack("<QiiQQ", 1, 1, 1_234_567, 160, 120) + rng.bytes(64))
    assert _cli("ingest", folder, "--camera", path, "--out", tmp_path / "run") == 2
    assert "unknown COLMAP model id 1234567" in capsys.readouterr().err
    for seed in range(20):
        path.write_bytes(np.random.default_rng(seed).bytes(300))
        assert _cli("ingest", folder, "--camera", path, "--out", tmp_path / "run") == 2
        assert "error:" in capsys.readouterr().err


@pytest.mark.slow
def test_a_video_corrupt_in_the_middle_or_an_impossible_size_keeps_a_finished_run(finished, tiny_phantom_32,
                                                                                   tmp_path, capsys):
    """24.2 and 24.3 end to end: ``reconstruct`` of a video that breaks after some frames, and
    ``--long-side 100000``, exit 2 and leave all four records and the frames as they were."""
    paths = _copy(finished, tmp_path)
    records = _records(paths)
    frames = {p.name: p.read_bytes() for p in paths.frames_dir.iterdir()}
    data = bytearray((tiny_phantom_32 / "video.mp4").read_bytes())
    middle = len(data) // 2
    data[middle : middle + len(data) // 3] = np.random.default_rng(0).bytes(len(data) // 3)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(bytes(data))
    camera = tiny_phantom_32 / "camera.json"
    assert _cli("reconstruct", corrupt, "--camera", camera, "--out", paths.root, *TINY) == 2
    assert "cannot decode video" in capsys.readouterr().err
    assert _cli("reconstruct", tiny_phantom_32 / "video.mp4", "--out", paths.root, *TINY[2:],
                "--long-side", "100000") == 2
    assert "--long-side must be positive (or 0 for the native size) and at most" in capsys.readouterr().err
    assert _records(paths) == records
    assert {p.name: p.read_bytes() for p in paths.frames_dir.iterdir()} == frames
    assert all(stage_problem(paths, stage) is None for stage in PIPELINE)


def test_every_size_option_is_bounded_by_the_machine(monkeypatch):
    """24.3: the phantom's image size and frame count, and training's Gaussian counts, are refused
    up front when they cannot fit in memory (the kernel's OOM killer ended them without a word)."""
    import arthrosplat.resources
    from arthrosplat.phantom import PhantomConfig
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.strategy import DensifyStrategy

    with pytest.raises(ArthrosplatError, match="width must be an even number of pixels within 32..16384"):
        PhantomConfig(width=100000).validate()
    monkeypatch.setattr(arthrosplat.resources, "physical_memory_bytes", lambda: 4 << 30)
    PhantomConfig(frames=200, width=384, height=320).validate()
    with pytest.raises(ArthrosplatError, match="200-frame phantom at 4096x3072 needs about 27.0 GiB"):
        PhantomConfig(frames=200, width=4096, height=3072).validate()
    TrainConfig().validate()
    with pytest.raises(ArthrosplatError, match="training up to 10,000,000 Gaussians needs about 9.5 GiB"):
        TrainConfig(densify=DensifyStrategy(max_gaussians=10_000_000)).validate()


@pytest.mark.slow
def test_sigterm_during_a_stage_is_one_line_and_keeps_every_record_it_did_not_change(finished, tiny_phantom_32,
                                                                                    tmp_path):
    """24 (SIGTERM): pycolmap's glog handler printed a native stack dump and the process died by the
    signal with the records removed; now SIGTERM unwinds: one line, status 143, and a stage stopped
    before it replaced an output leaves every record as it was."""
    import signal
    import time

    paths = _copy(finished, tmp_path)
    records = _records(paths)
    proc = subprocess.Popen([sys.executable, "-m", "arthrosplat", "-q", "slam", str(tiny_phantom_32 / "video.mp4"),
                             "--out", str(paths.root), "--long-side", "0", "--max-points", "400"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while paths.stage_record("slam").is_file():  # removed once slam runs
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == ["arthrosplat slam: terminated; finished artefacts are kept, rerun to resume"]
    assert _records(paths) == records
    _honest(paths)
