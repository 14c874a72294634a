"""Issue 17 case 9: operating-system errors are exit 2 with the path, not "internal error".

A read-only ``--out`` and a full disk (``ENOSPC``, injected where the artefact writer flushes to
disk, the way a full disk reports it) on a real ingest; the garbage ``mesh.ply`` given to
evaluate is in ``test_edges_evaluate.py``.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from arthrosplat.cli import main

from helpers.scope_frames import default_camera, scope_frames, write_camera, write_folder


@pytest.fixture()
def images(tmp_path: Path) -> tuple[Path, Path]:
    folder = write_folder(tmp_path / "input", scope_frames(4))
    return folder, write_camera(tmp_path / "camera.json", default_camera())


def _ingest(images, out, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["-q", "ingest", str(images[0]), "--camera", str(images[1]), "--out", str(out)])
    # tqdm was imported before `-q` could silence it in this process: drop its carriage-return lines.
    lines = [line for line in capsys.readouterr().err.split("\n") if line and "\r" not in line]
    return code, "".join(line + "\n" for line in lines)


def test_read_only_out_is_exit_2_naming_the_folder(images, tmp_path, capsys, monkeypatch):
    """The file system refuses to create the run folder (what a read-only mount answers)."""
    out = tmp_path / "readonly" / "R"
    real_mkdir = os.mkdir

    def refuse(path, *args, **kwargs):
        if Path(path).is_relative_to(tmp_path / "readonly"):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", refuse)
    code, err = _ingest(images, out, capsys)
    assert code == 2 and err.count("\n") == 1 and "internal error" not in err
    assert "Read-only file system" in err and str(tmp_path / "readonly") in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_folder_by_permissions(images, tmp_path, capsys):
    parent = tmp_path / "locked"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        code, err = _ingest(images, parent / "R", capsys)
    finally:
        parent.chmod(0o700)
    assert code == 2 and "Permission denied" in err and str(parent) in err


def test_disk_full_is_exit_2_naming_the_run_folder(images, tmp_path, capsys, monkeypatch):
    import arthrosplat.io

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))   # no file name: the path must come from us

    monkeypatch.setattr(arthrosplat.io.os, "fsync", full)
    out = tmp_path / "R"
    code, err = _ingest(images, out, capsys)
    assert code == 2 and err.count("\n") == 1 and "internal error" not in err
    assert err.strip() == f"arthrosplat ingest: error: {out}: No space left on device"
    assert not list(out.glob("**/*.tmp")), "a failed write leaves no temporary file"


def test_an_os_error_with_a_file_name_names_it(images, tmp_path, capsys, monkeypatch):
    import arthrosplat.io

    def denied(path, *args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    monkeypatch.setattr(arthrosplat.io.tempfile, "mkstemp", lambda *a, dir=None, **k: denied(Path(dir) / "x.tmp"))
    code, err = _ingest(images, tmp_path / "R", capsys)
    assert code == 2 and f"{tmp_path / 'R'}" in err and "Permission denied" in err


def test_an_error_that_is_not_the_systems_stays_internal(images, tmp_path, capsys, monkeypatch):
    """Exit 1 is kept for bugs: an ``OSError`` without an errno is not an environment problem."""
    import arthrosplat.io

    def broken(fd):
        raise OSError("a bug, not the disk")

    monkeypatch.setattr(arthrosplat.io.os, "fsync", broken)
    code, err = _ingest(images, tmp_path / "R", capsys)
    assert code == 1 and "internal error" in err
