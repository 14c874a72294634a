"""What the AR tools read and write in a run folder, made safe for readers that run beside writers.

- :func:`verified_stage`: before the AR tools use a stage's artefacts (the model, the trajectory,
  the camera), the stage's record is checked against the files (sizes, BLAKE2b; cached per process
  by ``arthrosplat.run.file_digest``), so a hand-edited pose or a corrupt ``splat.ply`` is refused
  instead of answered. A stage without a record (a folder put together by hand) has nothing to check.
- :func:`ar_lock`: the one lock every write of ``RUN/ar/`` and ``RUN/annotations/`` goes through
  (``flock`` on ``RUN/ar/.lock``, blocking, held for the read-modify-write only). It is not the run
  folder's writer lock: ``measure`` and the viewer take it while ``splat`` runs. Taking it puts
  back what a killed AR writer left half done (:func:`recover`).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import is_temp_name, jsonable, read_json, write_json
from arthrosplat.run import STAGES, RunPaths, stage_problem

log = logging.getLogger(__name__)

AR_LOCK_TIMEOUT_S = 60.0
"""How long an AR write waits for another one (a record update takes milliseconds, a label's
commit seconds) before it gives up with an error naming the holder."""

_FIX = {
    "ingest": "run `arthrosplat reconstruct INPUT --out RUN` again (it redoes the damaged stage and what follows)",
    "slam": "run `arthrosplat reconstruct INPUT --out RUN` again (it redoes the damaged stage and what follows)",
    "depth": "run `arthrosplat depth RUN --force` and `arthrosplat splat RUN --force`",
    "splat": "run `arthrosplat splat RUN --force`",
}


def verified_stage(paths: RunPaths, stage: str) -> None:
    """Refuse to read ``stage``'s artefacts unless they are the ones its record describes.

    Every pipeline stage up to ``stage`` that has a record is verified, earliest first, so the
    message names the damaged stage and file (``arthrosplat.run.stage_problem``) and the command
    that remakes it. Raises ``ArthrosplatError``; a stage without a record is not checked.
    """
    for earlier in STAGES[: STAGES.index(stage) + 1]:
        if not paths.stage_record(earlier).is_file():
            continue
        problem = stage_problem(paths, earlier)
        if problem is not None:
            fix = _FIX[earlier].replace("RUN", str(paths.root))
            raise ArthrosplatError(f"{problem}; the AR tools will not answer from it: {fix}")


# Run root -> (fd, depth), and one thread lock per root: the viewer's threads share a process, and
# an flock is per open file description, so a nested or a second thread's flock would not exclude.
_held: dict[Path, tuple[int, int]] = {}
_thread_locks: dict[Path, threading.RLock] = {}
_registry = threading.Lock()


def lock_path(paths: RunPaths) -> Path:
    """``RUN/ar/.lock``: the AR records' lock file (holds the holder's PID)."""
    return paths.ar_dir / ".lock"


@contextmanager
def ar_lock(paths: RunPaths, timeout_s: float = AR_LOCK_TIMEOUT_S) -> Iterator[None]:
    """Hold the AR records' lock for the block (re-entrant within a process, across its threads).

    Waits up to ``timeout_s`` for another process's AR write, then raises ``ArthrosplatError``
    naming the lock file and the holder's PID. On taking it, :func:`recover` runs.
    """
    key = paths.root.resolve()
    with _registry:
        thread_lock = _thread_locks.setdefault(key, threading.RLock())
    if not thread_lock.acquire(timeout=timeout_s):
        raise ArthrosplatError(f"{lock_path(paths)} is held by another thread for over {timeout_s:g} s")
    try:
        if key in _held:
            fd, depth = _held[key]
            _held[key] = (fd, depth + 1)
            try:
                yield
            finally:
                _held[key] = (fd, _held[key][1] - 1)
            return
        fd = _acquire(paths, timeout_s)
        _held[key] = (fd, 1)
        try:
            recover(paths)
            yield
        finally:
            del _held[key]
            os.close(fd)  # closing releases the flock
    finally:
        thread_lock.release()


def _acquire(paths: RunPaths, timeout_s: float) -> int:
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder {paths.root} does not exist")
    paths.ar_dir.mkdir(exist_ok=True)
    fd = os.open(lock_path(paths), os.O_RDWR | os.O_CREAT, 0o666)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            if time.monotonic() > deadline:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise ArthrosplatError(
                    f"{lock_path(paths)} is held by PID {holder} for over {timeout_s:g} s; "
                    f"wait for that AR command to finish (or end it) and try again"
                ) from None
            time.sleep(0.01)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def recover(paths: RunPaths) -> list[Path]:
    """Put back what a killed AR writer left (call only under :func:`ar_lock`); returns what was removed.

    A label's mask folder is swapped in by ``arthrosplat.io.atomic_dir`` (``NAME`` → ``.NAME.old``,
    temp → ``NAME``): killed between the two renames, ``NAME`` is missing and ``.NAME.old`` is the
    last committed folder, so it goes back. Then every temp file and folder in ``ar/`` and
    ``annotations/`` goes: only a holder of this lock writes there, and it is gone.
    """
    removed: list[Path] = []
    for folder in (paths.ar_dir, paths.annotations_dir):
        if not folder.is_dir():
            continue
        for item in sorted(folder.iterdir()):
            if item.name.startswith(".") and item.name.endswith(".old") and item.is_dir():
                committed = item.with_name(item.name[1 : -len(".old")])
                if not committed.exists():
                    os.replace(item, committed)
                    log.info("restored %s: a label's commit was interrupted", committed)
        for here, dirs, files in os.walk(folder):
            for name in [d for d in dirs if is_temp_name(d)]:
                shutil.rmtree(Path(here) / name, ignore_errors=True)
                removed.append(Path(here) / name)
                dirs.remove(name)
            for name in files:
                if is_temp_name(name):
                    (Path(here) / name).unlink(missing_ok=True)
                    removed.append(Path(here) / name)
    if removed:
        log.info("removed %d temp file(s) an interrupted AR command left in %s", len(removed), paths.root)
    _catch_up_labels(paths)
    return removed


def _catch_up_labels(paths: RunPaths) -> None:
    """Complete label commits killed after their mask folder was swapped in: a folder whose
    ``label.json`` holds a newer ``revision`` of its label than ``labels.json`` (or a label it
    lacks) puts that record into ``labels.json``."""
    if not paths.annotations_dir.is_dir():
        return
    labels_path = paths.ar_dir / "labels.json"
    labels = load_list(labels_path, "labels")
    revisions = {r.get("name"): int(r.get("revision", 0)) for r in labels}
    caught_up = []
    for folder in sorted(p for p in paths.annotations_dir.iterdir() if p.is_dir() and not is_temp_name(p.name)):
        summary_path = folder / "label.json"
        committed = read_json(summary_path, "label summary").get("label") if summary_path.is_file() else None
        if not isinstance(committed, dict) or committed.get("name") != folder.name:
            continue  # an older version's folder: its label was written before its masks
        if folder.name not in revisions or int(committed.get("revision", 0)) > revisions[folder.name]:
            labels = [r for r in labels if r.get("name") != folder.name] + [committed]
            caught_up.append(folder.name)
    if caught_up:
        write_json(labels_path, jsonable(labels, nonfinite_as_null=True))
        log.info("labels.json: completed the interrupted commit of %s", ", ".join(caught_up))


def load_list(path: Path, what: str) -> list[dict[str, Any]]:
    """The JSON list of records in ``path`` (``[]`` when there is none yet), else an error naming it."""
    if not path.is_file():
        return []
    data = read_json(path, what)
    if not isinstance(data, list):
        raise ArthrosplatError(f"{path} should hold a JSON list of {what}")
    return data


def update_list(
    paths: RunPaths, path: Path, what: str, change: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """Read-modify-write the record list ``path`` (in ``RUN/ar/``) under :func:`ar_lock`: ``change``
    gets the list as it is on disk now and returns the new one, written atomically and returned.
    Two commands appending at once both land (each sees the other's entries)."""
    with ar_lock(paths):
        records = change(load_list(path, what))
        write_json(path, jsonable(records, nonfinite_as_null=True))
    return records
