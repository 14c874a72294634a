"""Scheduling a batch on Ray: one task per sequence, each an in-process ``arthrosplat reconstruct``.

Each task calls the ordinary command line (``arthrosplat.cli.main``) on its sequence, so a batch
run folder is exactly what ``reconstruct`` makes: same stage records, same resume from the last
training checkpoint, same run-folder lock, same one-line errors (captured into the sequence's
row). Ray does the scheduling, the resources (``num_cpus``, ``num_gpus``) and the retries of a
task whose worker died (``max_retries``); a task runs in a fresh worker process (``max_calls=1``)
so no state leaks from one sequence to the next.

The batch's own book-keeping lives beside the run folders: ``ROOT/.batch/NAME.json`` (the
sequence's reconstruct options, state, error, timings) and ``ROOT/.batch/NAME.log`` (what its
commands printed). A sequence is skipped when its record says finished with the same options and
its run folder still holds every stage record and ``summary.json`` (and ``eval/metrics.json``
when it has a ground truth).
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arthrosplat.batch.manifest import Sequence, batch_dir, prepare_root, sequence_record_path
from arthrosplat.run import STAGES

log = logging.getLogger(__name__)

#: Retries of a sequence whose worker process died (killed, out of memory, node lost); each retry
#: resumes from the stage records and the last training checkpoint.
MAX_RETRIES = 2
#: Seconds between two looks at the running sequences' stage records.
POLL_SECONDS = 1.0


@dataclass(frozen=True)
class BatchOptions:
    """How to run a batch.

    ``reconstruct_options``: command-line options passed to every ``reconstruct`` (from
    ``batch.cli.reconstruct_options``); ``camera``: ``camera.json`` for sequences without one;
    ``force``: recompute every stage; ``address``: Ray cluster to join (``None``: start a local
    one, or use the one this process already joined); ``cpus_per_task`` (also the task's torch
    threads) and ``gpus_per_task``: Ray resources of one sequence; ``ray_init``: extra
    ``ray.init`` keywords for a local cluster (``num_cpus``, ``object_store_memory``...);
    ``force_out``: accept a ``ROOT`` that is a non-empty folder of other files or holds an input
    (``batch.manifest.prepare_root``); ``sources``: inputs of the batch besides the sequences'
    own files (``INPUTS``), which ``ROOT`` must not hold or lie in.
    """

    reconstruct_options: list[str] = field(default_factory=list)
    camera: str | None = None
    force: bool = False
    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    ray_init: dict[str, Any] = field(default_factory=dict)
    force_out: bool = False
    sources: tuple[Path, ...] = ()


def reconstruct_argv(seq: Sequence, root: Path, options: BatchOptions) -> list[str]:
    """``arthrosplat reconstruct`` arguments of ``seq`` (without ``--force``, which is per call)."""
    argv = ["reconstruct", seq.input, "--out", str(root / seq.name)]
    camera = seq.camera or options.camera
    if camera:
        argv += ["--camera", str(camera)]
    if seq.auto_k1 and "--auto-k1" not in options.reconstruct_options:
        argv.append("--auto-k1")
    return argv + list(options.reconstruct_options)


def is_finished(seq: Sequence, root: Path, argv: list[str]) -> bool:
    """Whether a previous call finished ``seq`` with the same ``argv`` and its artefacts are still there."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json
    from arthrosplat.run import RunPaths

    record_path = sequence_record_path(root, seq.name)
    if not record_path.is_file():
        return False
    try:
        record = read_json(record_path, "batch sequence record")
    except ArthrosplatError:
        return False
    if record.get("state") != "finished" or record.get("argv") != argv or record.get("gt") != seq.gt:
        return False
    paths = RunPaths(root / seq.name)
    needed = [paths.stage_record(stage) for stage in STAGES] + [paths.summary]
    if seq.gt:
        needed.append(paths.eval_dir / "metrics.json")
    return all(path.is_file() for path in needed)


def current_stage(run: Path) -> str:
    """The stage a running sequence is in: the first without a stage record, else ``evaluate``."""
    from arthrosplat.run import RunPaths

    paths = RunPaths(run)
    for stage in STAGES:
        if not paths.stage_record(stage).is_file():
            return stage
    return "evaluate"


def run_sequence(
    seq: dict[str, Any], root: str, argv: list[str], force: bool, threads: int, call: str
) -> dict[str, Any]:
    """The Ray task: reconstruct (then evaluate) one sequence; never raises for a bad sequence.

    ``call`` identifies the batch call: a record already carrying it means this is Ray's retry
    after a dead worker, which resumes (``--force`` applies to the first attempt only).
    Returns the sequence record (also written to ``ROOT/.batch/NAME.json``): ``state``
    (``finished`` or ``failed``), ``error`` (the command's one-line message or ``None``),
    ``failed_command``, ``seconds_evaluate``, ``attempt`` (1, 2… within the call),
    ``attempt_started``, ``host``, ``pid``.
    """
    import os
    import socket

    import torch

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json, write_json

    torch.set_num_threads(max(1, threads))
    root_path = Path(root)
    record_path = sequence_record_path(root_path, seq["name"])
    try:
        previous = read_json(record_path, "batch sequence record") if record_path.is_file() else {}
    except ArthrosplatError:
        previous = {}
    attempt = int(previous.get("attempt", 0)) + 1 if previous.get("call") == call else 1
    record = {
        "name": seq["name"],
        "input": seq["input"],
        "camera": seq["camera"],
        "gt": seq["gt"],
        "argv": argv,
        "state": "running",
        "error": None,
        "failed_command": None,
        "call": call,
        "attempt": attempt,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "attempt_started": time.time(),
        "seconds_evaluate": None,
    }
    write_json(record_path, record)
    log_path = batch_dir(root_path) / f"{seq['name']}.log"
    code, error = _command(argv + (["--force"] if force and attempt == 1 else []), log_path)
    if code == 0 and seq["gt"]:
        started = time.time()
        code, error = _command(["evaluate", str(root_path / seq["name"]), "--gt", seq["gt"]], log_path)
        record["seconds_evaluate"] = round(time.time() - started, 2)
        if code != 0:
            record["failed_command"] = "evaluate"
    elif code != 0:
        record["failed_command"] = "reconstruct"
    record.update(state="finished" if code == 0 else "failed", error=error, exit_code=code)
    write_json(record_path, record)
    return record


def _command(argv: list[str], log_path: Path) -> tuple[int, str | None]:
    """Run ``arthrosplat -q ARGV`` in this process; its exit code and its last error line.

    What the command prints is appended to ``log_path`` (stdout carries the JSON summary).
    """
    import contextlib
    import io

    from arthrosplat.cli import main as cli_main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = int(cli_main(["-q", *argv]))
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code if isinstance(exc.code, int) else 2
    text = err.getvalue()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", encoding="utf-8") as handle:
        handle.write(f"$ arthrosplat {' '.join(argv)}\n{out.getvalue()}{text}exit {code}\n")
    if code == 0:
        return 0, None
    lines = [line for line in text.splitlines() if line.strip()]
    ours = [line for line in lines if line.startswith("arthrosplat ")]
    return code, (ours or lines or [f"exit status {code}"])[-1]


def run_batch(sequences: list[Sequence], root: Path, options: BatchOptions) -> dict[str, Any]:
    """Run every sequence not already finished as a Ray task into ``root/NAME/``; write the summary.

    ``root`` must be new, empty or a batch root (see ``batch.manifest.prepare_root``); that is
    checked before Ray starts.

    Returns the summary as written to ``ROOT/batch.json``: ``counts`` (``total``, ``finished``,
    ``failed``, ``skipped``) and ``sequences`` (one row each, see ``batch.summary``).
    """
    import os
    import socket

    from arthrosplat.batch.summary import write_summary
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.progress import progress_bar

    try:
        import ray
    except ImportError:
        raise ArthrosplatError("arthrosplat batch needs Ray: pip install 'arthrosplat[batch]' (ray>=2.40)") from None

    root = Path(root).resolve()
    prepare_root(root, sequences, options.sources, force_out=options.force_out)
    argvs = {seq.name: reconstruct_argv(seq, root, options) for seq in sequences}
    skipped = [] if options.force else [seq.name for seq in sequences if is_finished(seq, root, argvs[seq.name])]
    todo = [seq for seq in sequences if seq.name not in skipped]
    results: dict[str, dict[str, Any]] = {}
    with contextlib.ExitStack() as cleanup:
        if todo and not ray.is_initialized():
            _start_ray(ray, options, cleanup)
        task = ray.remote(
            num_cpus=options.cpus_per_task, num_gpus=options.gpus_per_task, max_retries=MAX_RETRIES, max_calls=1
        )(run_sequence)
        threads = max(1, int(options.cpus_per_task))
        call_started = time.time()
        call = f"{socket.gethostname()}:{os.getpid()}:{call_started}"
        pending = {
            task.remote(seq.to_dict(), str(root), argvs[seq.name], options.force, threads, call): seq for seq in todo
        }
        with progress_bar(total=len(sequences), initial=len(skipped), unit="seq", desc="batch") as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_SECONDS)
                for ref in done:
                    seq = pending.pop(ref)
                    results[seq.name] = _result(ref, seq, root, argvs[seq.name])
                    bar.update(1)
                bar.set_postfix_str(_running(pending.values(), root, call_started), refresh=True)
    return write_summary(sequences, root, results, skipped)


def _start_ray(ray: Any, options: BatchOptions, cleanup: contextlib.ExitStack) -> None:
    """Start or join the Ray cluster for this call; ``cleanup`` shuts it down (and, for a local
    cluster, stops what is left of it, also after the driver was killed: ``batch.reaper``)."""
    import os

    from arthrosplat.batch.reaper import fate_shared_session
    from arthrosplat.errors import ArthrosplatError

    # "local": a fresh cluster of this machine even when another one runs here; joining one is
    # asked for explicitly (--address, or Ray's own RAY_ADDRESS).
    address = options.address or os.environ.get("RAY_ADDRESS") or "local"
    local: dict[str, Any] = {}
    if address == "local":  # a cluster this call starts: its processes end with it (batch.reaper)
        local = {"_temp_dir": str(cleanup.enter_context(fate_shared_session())), **options.ray_init}
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **local)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise ArthrosplatError(f"could not start or join the Ray cluster {address!r}: {exc}") from None
    cleanup.callback(ray.shutdown)


def _result(ref: Any, seq: Sequence, root: Path, argv: list[str]) -> dict[str, Any]:
    """The task's record, or a failed one when Ray gave up on it (its worker died every try)."""
    import ray

    from arthrosplat.io import write_json

    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        if isinstance(exc, ray.exceptions.RayTaskError):  # the task itself raised: not retried
            error = f"the batch task failed: {type(exc.cause).__name__}: {exc.cause}"
        else:
            first = (str(exc).strip().splitlines() or [""])[0]
            error = f"the worker was lost {MAX_RETRIES + 1} times ({type(exc).__name__}: {first})"
        record = {**seq.to_dict(), "argv": argv, "state": "failed", "failed_command": "reconstruct", "error": error}
        write_json(sequence_record_path(root, seq.name), record)
        return record


def _running(pending: Any, root: Path, since: float) -> str:
    """``NAME:stage`` of the sequences a worker started after ``since`` (their record says running)."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json

    shown = []
    for seq in pending:
        path = sequence_record_path(root, seq.name)
        try:
            record = read_json(path, "batch sequence record") if path.is_file() else {}
        except ArthrosplatError:
            record = {}
        if record.get("state") == "running" and record.get("attempt_started", 0.0) >= since:
            shown.append(f"{seq.name}:{current_stage(root / seq.name)}")
    return " ".join(shown)
