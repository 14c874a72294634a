"""The ``arthrosplat`` command line as users run it: a separate process, exit codes, stderr."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.cli import build_parser
from arthrosplat.cli import main as cli_main
from arthrosplat.io import write_image


def arthrosplat(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the CLI in a fresh process, as a user does (the console script when installed)."""
    script = Path(sys.executable).with_name("arthrosplat")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "arthrosplat"]
    return subprocess.run([*command, *args], cwd=cwd, capture_output=True, text=True, timeout=180)


def in_process(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    """``arthrosplat ARGS`` in this process (cheap): exit code, stdout, stderr."""
    tqdm_disable = os.environ.get("TQDM_DISABLE")  # `-q` sets it; other tests keep their bars
    try:
        code = cli_main(list(args))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        if tqdm_disable is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = tqdm_disable
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def registered_commands() -> list[str]:
    parser = build_parser()
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sorted(actions[0].choices) if actions else []


def assert_one_line_error(code: int, stderr: str, *needles: str) -> None:
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


# Separate processes: what users see, exactly (a few only: each one pays the interpreter start).

def test_top_level_help() -> None:
    result = arthrosplat("--help")
    assert result.returncode == 0, result.stderr
    assert "usage: arthrosplat" in result.stdout and "ingest" in result.stdout


def test_bad_usage_in_a_process_is_one_line_and_exit_2(tmp_path: Path) -> None:
    result = arthrosplat("ingest", cwd=tmp_path)
    assert_one_line_error(result.returncode, result.stderr, "arthrosplat ingest: error:", "required")


def test_bad_input_in_a_process_is_one_line_and_exit_2(tmp_path: Path) -> None:
    Camera(64, 48, 50.0, 50.0, 32.0, 24.0).save(tmp_path / "camera.json")
    result = arthrosplat("ingest", "missing.mp4", "--camera", "camera.json", "--out", "run", cwd=tmp_path)
    assert_one_line_error(result.returncode, result.stderr, "arthrosplat ingest: error:", "input not found",
                          "missing.mp4")


def test_debug_shows_the_traceback(tmp_path: Path) -> None:
    result = arthrosplat("--debug", "ingest", "missing.mp4", "--camera", "camera.json", "--out", "run", cwd=tmp_path)
    assert result.returncode != 0
    assert "Traceback" in result.stderr and "ArthrosplatError" in result.stderr


# In this process: the same entry point, for every command and case.

def test_every_command_module_exists_and_registers_its_commands() -> None:
    """``build_parser`` skips a module it cannot find: a misspelt entry would drop commands silently."""
    import importlib
    import importlib.util

    from arthrosplat.cli import _COMMAND_MODULES

    union: set[str] = set()
    for module_name in _COMMAND_MODULES:
        assert importlib.util.find_spec(module_name) is not None, module_name
        subparsers = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module_name).register(subparsers)
        assert subparsers.choices, f"{module_name} registers no command"
        assert not union & set(subparsers.choices), f"{module_name} registers a command twice"
        union |= set(subparsers.choices)
    assert sorted(union) == registered_commands()
    assert {"ingest", "slam", "depth", "splat", "evaluate", "view", "reconstruct"} <= union


@pytest.mark.parametrize("command", registered_commands())
def test_every_command_has_help(capsys: pytest.CaptureFixture, command: str) -> None:
    code, out, err = in_process(capsys, command, "--help")
    assert code == 0, err
    assert f"usage: arthrosplat {command}" in out
    assert err == ""


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["no-such-command"], "invalid choice"),
        (["ingest", "video.mp4"], "the following arguments are required: --out"),
        (["ingest", "video.mp4", "--out", "run", "--long-side", "wide"], "--long-side"),
        (["ingest", "video.mp4", "--out", "run", "--no-such-option"], "unrecognized arguments"),
    ],
)
def test_bad_usage_is_one_line_and_exit_2(capsys: pytest.CaptureFixture, args: list[str], needle: str) -> None:
    code, _, err = in_process(capsys, *args)
    assert_one_line_error(code, err, needle)


def test_missing_camera_is_one_line(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    write_image(folder / "0.png", np.zeros((48, 64, 3), dtype=np.uint8))
    code, _, err = in_process(capsys, "ingest", str(folder), "--out", str(tmp_path / "run"))
    assert_one_line_error(code, err, "no --camera given", "camera.json")


def test_ingest_command_writes_a_run(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    folder = tmp_path / "seq" / "frames"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:48, 0:64]
    disc = (xx + 0.5 - 32) ** 2 + (yy + 0.5 - 24) ** 2 < 22**2
    for i in range(4):
        image = (rng.uniform(80, 250, (48, 64, 1)) * disc[..., None] * np.array([1.0, 0.6, 0.5])).astype(np.uint8)
        write_image(folder / f"{i:03d}.png", image)
    Camera(64, 48, 50.0, 50.0, 32.0, 24.0).save(tmp_path / "seq" / "camera.json")  # found beside the folder
    result = arthrosplat("-q", "ingest", "seq/frames", "--out", "run", "--long-side", "32", "--frames", "1:",
                         cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "ingest wrote: 3 frames (1..3) at 32x24" in result.stdout
    assert sorted(p.name for p in (tmp_path / "run" / "frames").iterdir()) == ["000001.png", "000002.png", "000003.png"]
    code, out, _ = in_process(capsys, "-q", "ingest", str(tmp_path / "seq" / "frames"), "--out", str(tmp_path / "run"),
                              "--long-side", "32", "--frames", "1:")
    assert code == 0 and "ingest already finished" in out


def _into_a_closed_pipe(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``arthrosplat ARGS | head -c 0``, made deterministic: the reader is gone before the CLI writes."""
    script = Path(sys.executable).with_name("arthrosplat")
    command = [str(script)] if script.is_file() else [sys.executable, "-m", "arthrosplat"]
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run([*command, *args], cwd=cwd, stdout=write_end, stderr=subprocess.PIPE, text=True,
                              timeout=180)
    finally:
        os.close(write_end)


def test_a_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    """`arthrosplat measure … | head` must not end in a BrokenPipeError trace or an error line (it blamed
    the --out file): the reader chose to stop. Status 141 (128 + SIGPIPE), as for any writer a pipe stopped."""
    from arthrosplat.splat.ply import write_gaussian_ply

    write_gaussian_ply(tmp_path / "run" / "splat.ply", np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)),
                       np.zeros((4, 3)), np.zeros(4), np.zeros((4, 1, 3)), np.zeros((4, 0, 3)))
    result = _into_a_closed_pipe("export", "run", "--format", "ply", "--out", "model.ply", cwd=tmp_path)
    assert result.stderr == ""
    assert result.returncode == 141
    assert (tmp_path / "model.ply").is_file()  # the work was done; only its report had no reader


@pytest.mark.parametrize("command", ["phantom", "demo"])
def test_a_failed_phantom_leaves_no_folder_behind(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch, command: str) -> None:
    """A phantom that fails after creating its output (here: its camera path cannot be planned) takes
    back the folders it made, parents included; a folder that was there before stays."""
    import arthrosplat.phantom.motion as motion
    from arthrosplat.errors import ArthrosplatError

    def cannot_plan(*args: object, **kwargs: object) -> None:
        raise ArthrosplatError("no camera path fits the knee")

    monkeypatch.setattr(motion, "plan_trajectory", cannot_plan)
    new = tmp_path / "new" / "out"
    code, _, err = in_process(capsys, command, str(new), "--frames", "4")
    assert_one_line_error(code, err, "no camera path fits the knee")
    assert not (tmp_path / "new").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    code, _, err = in_process(capsys, command, str(existing), "--frames", "4")
    assert code == 2 and existing.is_dir()
