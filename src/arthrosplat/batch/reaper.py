"""The processes of a local Ray cluster a batch started end with the batch's driver.

Ray ties the processes it starts from Python (GCS, raylet, dashboard, monitors) to the driver
with ``PR_SET_PDEATHSIG``, but the raylet starts the dashboard and runtime-env agents itself, and
those, on noticing their raylet is gone, first report it to the GCS, which died with the driver:
they hang there for the report's 60 s timeout (``ray._private.utils.publish_error_to_driver``);
the workers run on for a few seconds. So :func:`fate_shared_session` gives the cluster a Ray temp
folder of its own and starts a watchdog (this file run as a script: standard library only) in a
session of its own. The watchdog waits for the driver's end (its stdin closes, however the driver
ends, SIGKILL included), then stops every process that holds a file in that folder (all of Ray's
hold their logs there) or names it on its command line, and removes the folder. Another Ray
session never uses the folder, and another user's process cannot be inspected at all.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

#: Seconds the session's processes get to end on SIGTERM before SIGKILL.
TERM_GRACE_SECONDS = 2.0
#: Seconds the watchdog keeps stopping processes before it gives up (one stuck in the kernel).
REAP_LIMIT_SECONDS = 30.0
#: Seconds the driver waits for the watchdog after a normal end (it then runs on by itself).
WAIT_SECONDS = 10.0


def session_processes(temp_dir: Path, spare: frozenset[int] = frozenset()) -> dict[int, int]:
    """``{pid: start time}`` of this user's processes that hold a file under ``temp_dir`` or name it on
    their command line, less ``spare`` (start times in clock ticks since boot, from ``/proc/PID/stat``,
    so that a reused PID is told apart). Ray's agents overwrite their command line and environment
    (``setproctitle``), so their open log files are what gives them away."""
    prefix = str(temp_dir).rstrip("/") + "/"
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in spare:
            continue
        try:
            named = prefix.encode() in (entry / "cmdline").read_bytes()
            holds = named or any(os.readlink(fd).startswith(prefix) for fd in (entry / "fd").iterdir())
        except OSError:  # gone, or another user's
            continue
        start = _start_time(int(entry.name))
        if holds and start is not None:
            found[int(entry.name)] = start
    return found


def _start_time(pid: int) -> int | None:
    """Start time of ``pid`` (field 22 of ``/proc/PID/stat``), or ``None`` when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[19])


def running(pid: int, start: int) -> bool:
    """Whether the process ``pid`` that started at ``start`` still runs: it exists and one of its
    threads is not a zombie (a process whose main thread has exited can run on in other threads,
    and then its environment can no longer be read: it is tracked by PID from the first look)."""
    if _start_time(pid) != start:
        return False
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return False
    for task in tasks:
        try:
            if task.joinpath("stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                return True
        except (OSError, IndexError):
            continue
    return False


def reap(temp_dir: Path, spare: frozenset[int] = frozenset()) -> set[int]:
    """Stop every process of the Ray session in ``temp_dir`` (SIGTERM, then SIGKILL after the grace)
    and return their PIDs; each is tracked from the first look (once its main thread has exited,
    its files can no longer be listed)."""
    began = time.monotonic()
    seen: dict[int, int] = {}
    while time.monotonic() - began < REAP_LIMIT_SECONDS:
        seen.update(session_processes(temp_dir, spare))
        alive = [pid for pid, start in seen.items() if running(pid, start)]
        if not alive:
            break
        sig = signal.SIGTERM if time.monotonic() - began < TERM_GRACE_SECONDS else signal.SIGKILL
        for pid in alive:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        time.sleep(0.2)
    return set(seen)


@contextmanager
def fate_shared_session() -> Iterator[Path]:
    """A Ray temp folder (``ray.init(_temp_dir=...)``) whose processes end with this process.

    Yields the folder. After a normal end the watchdog stops what is left (Ray's agents linger
    after ``ray.shutdown()`` too) and removes the folder; the call waits for it up to ``WAIT_SECONDS``.
    """
    temp_dir = Path(tempfile.mkdtemp(prefix="arthrosplat-ray-"))
    watchdog = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), str(temp_dir)],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # a kill of the driver's process group or a terminal's Ctrl-C spares it
    )
    try:
        yield temp_dir
    finally:
        assert watchdog.stdin is not None
        watchdog.stdin.close()
        try:
            watchdog.wait(timeout=WAIT_SECONDS)
        except subprocess.TimeoutExpired:
            pass


def main(argv: list[str]) -> int:
    """``python reaper.py TEMP_DIR``: wait for stdin to close (the driver's end), then reap the session."""
    (temp_dir,) = argv
    driver = os.getppid()  # recorded now: once the driver is gone the parent is another process
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    while sys.stdin.buffer.read(1 << 16):
        pass
    reap(Path(temp_dir), spare=frozenset({os.getpid(), driver}))
    shutil.rmtree(temp_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
