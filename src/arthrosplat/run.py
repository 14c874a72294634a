"""The run folder: where every stage reads and writes its artefacts, and the one stage protocol.

One run folder holds one reconstruction. Each stage writes its outputs atomically, then a
*stage record* ``RUN/stages/<stage>.json`` holding the configuration that made them, the
digests of the upstream records it read (its *lineage*) and the size and checksum of every
file it wrote. A stage is finished exactly when its record exists, its configuration matches
the one asked for, its upstream records are the ones it was made from and its files are still
the ones it wrote; so an interrupted run resumes from the first unfinished stage, a stage can be
rerun alone, and a changed or damaged upstream artefact reruns everything after it.

Every stage runs through :func:`run_stage` under the folder's exclusive :func:`run_lock`. The
checksums a record holds (its outputs, the inputs' identity) are made by ``arthrosplat.checksums``.
The layout is documented in ``docs/architecture.md``; paths here are the only place it is spelled.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from arthrosplat.checksums import outputs_manifest, outputs_problem
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import (
    MANIFEST_NAME,
    is_temp_name,
    jsonable,
    read_json,
    register_written,
    write_bytes_atomic,
    write_json,
    written_by_project,
)

log = logging.getLogger(__name__)

STAGES = ("ingest", "slam", "depth", "splat")
DEPTH_KINDS = ("depth", "confidence", "normals")
# The run marker: a folder is a run folder only when it holds this file with this format, so a
# user's folder that merely looks like one (``stages/``, ``frames/``) is never taken for ours.
RUN_MARKER_NAME = ".arthrosplat-run"
RUN_FORMAT = "arthrosplat run folder"
RUN_FORMAT_VERSION = 1


@dataclass(frozen=True)
class FolderFormat:
    """A kind of folder the project owns, proven by a marker file ``marker_name`` holding
    ``{"format": format, "version": N}``; ``noun`` names it in messages (``"run"``: "run folder")."""

    marker_name: str
    format: str
    version: int
    noun: str

    @property
    def what(self) -> str:
        return f"{self.noun} folder"


RUN_FOLDER = FolderFormat(RUN_MARKER_NAME, RUN_FORMAT, RUN_FORMAT_VERSION, "run")


@dataclass(frozen=True)
class RunPaths:
    """Paths of one run folder (``root``). Nothing here touches the disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # ingest
    @property
    def frames_dir(self) -> Path:
        """Working-resolution, undistorted RGB frames ``%06d.png`` named by input frame index."""
        return self.root / "frames"

    @property
    def frames_index(self) -> Path:
        """``frames.json``: input frame indices, fps, timestamps, input description."""
        return self.root / "frames.json"

    @property
    def camera(self) -> Path:
        """``camera.json`` of the working resolution (pinhole, distortion removed)."""
        return self.root / "camera.json"

    @property
    def native_camera(self) -> Path:
        """``camera_native.json``: ``--auto-k1``'s self-calibrated camera of the input at its native
        size, lens included (a ``--camera`` file for other videos of the same scope; slam writes it)."""
        return self.root / "camera_native.json"

    @property
    def mask(self) -> Path:
        """Field-of-view mask PNG at working resolution, 255 inside the scope's disc."""
        return self.root / "mask.png"

    # slam
    @property
    def sparse_dir(self) -> Path:
        """COLMAP model (``cameras.bin``, ``images.bin``, ``points3D.bin``) of the keyframes."""
        return self.root / "sparse"

    @property
    def trajectory(self) -> Path:
        """TUM trajectory, camera→world, every registered frame; timestamp = input index / fps."""
        return self.root / "trajectory.tum"

    @property
    def keyframes(self) -> Path:
        return self.root / "keyframes.json"

    @property
    def tracks(self) -> Path:
        return self.root / "tracks.npz"

    @property
    def slam_summary(self) -> Path:
        return self.root / "slam.json"

    # depth
    @property
    def depth_dir(self) -> Path:
        """Per keyframe: ``depth/%06d.npy`` (z-depth, SLAM units), ``confidence/``, ``normals/``."""
        return self.root / "depth"

    @property
    def depth_summary(self) -> Path:
        """``depth/summary.json``: estimator, scale fits and flags per keyframe."""
        return self.depth_dir / "summary.json"

    def depth_array(self, kind: str, frame: int, root: Path | None = None) -> Path:
        """``depth/<kind>/%06d.npy`` of keyframe ``frame``; ``kind`` is ``depth``, ``confidence`` or
        ``normals``. ``root`` replaces ``depth_dir`` (the stage's temporary folder while it writes)."""
        if kind not in DEPTH_KINDS:
            raise ValueError(f"unknown depth array {kind!r}")
        return (self.depth_dir if root is None else root) / kind / f"{frame:06d}.npy"

    # splat
    @property
    def splat_dir(self) -> Path:
        """Training state: ``checkpoints/``, ``renders/``, ``train.json``."""
        return self.root / "splat"

    @property
    def splat_ply(self) -> Path:
        """Standard 3DGS PLY of the trained model."""
        return self.root / "splat.ply"

    @property
    def points_ply(self) -> Path:
        return self.root / "points.ply"

    @property
    def photometric(self) -> Path:
        return self.root / "photometric.json"

    @property
    def checkpoints_dir(self) -> Path:
        """Training checkpoints ``step_%06d.pt`` and their ``config.json`` (options + lineage)."""
        return self.splat_dir / "checkpoints"

    @property
    def train_summary(self) -> Path:
        return self.splat_dir / "train.json"

    @property
    def renders_dir(self) -> Path:
        return self.splat_dir / "renders"

    # ar / evaluate
    @property
    def ar_dir(self) -> Path:
        """AR state as JSON: ``calibration.json``, ``measurements.json``, ``landmarks.json``, ``labels.json``."""
        return self.root / "ar"

    @property
    def annotations_dir(self) -> Path:
        """Per label ``NAME/%06d.png`` masks (working resolution, 255 inside) and ``NAME/overlay.mp4``."""
        return self.root / "annotations"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def frame_png(self, index: int) -> Path:
        return self.frames_dir / f"{index:06d}.png"

    def stage_record(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json"

    def timed_outputs(self, stage: str) -> tuple[Path, ...]:
        """Outputs of ``stage`` that hold wall-clock times: verified like the others, but left out
        of the stage's digest, so an identical rerun keeps everything made from it valid."""
        return {"slam": (self.slam_summary,), "splat": (self.train_summary,)}.get(stage, ())

    @property
    def lock_file(self) -> Path:
        """``.lock``: held with ``flock`` by the one process writing the folder."""
        return self.root / ".lock"

    @property
    def manifest(self) -> Path:
        """``.written``: every file the project wrote here (relative paths)."""
        return self.root / MANIFEST_NAME

    @property
    def marker(self) -> Path:
        """``.arthrosplat-run``: JSON naming the run-folder format and its version; it marks a run folder."""
        return self.root / RUN_MARKER_NAME

    def inside(self, relative: str | Path) -> Path:
        """Resolve a path from a browser or a config against the run folder, refusing escapes."""
        root = self.root.resolve()
        candidate = (root / relative).resolve()
        if candidate != root and root not in candidate.parents:
            raise ArthrosplatError(f"path {relative!s} leaves the run folder {self.root}")
        return candidate


def _text_digest(obj: Any) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True).encode(), digest_size=16).hexdigest()


# --- stage records and lineage --------------------------------------------------------------------
def upstream_of(stage: str) -> tuple[str, ...]:
    """The stages whose artefacts ``stage`` reads: every earlier pipeline stage (all of them for
    a stage outside the pipeline such as ``evaluate``)."""
    return STAGES[: STAGES.index(stage)] if stage in STAGES else STAGES


def _read_record(paths: RunPaths, stage: str) -> dict[str, Any] | None:
    path = paths.stage_record(stage)
    if not path.is_file():
        return None
    try:
        record = read_json(path, f"{stage} stage record")
    except ArthrosplatError:
        return None
    return record if isinstance(record, dict) else None


def stage_problem(paths: RunPaths, stage: str, config: dict[str, Any] | None = None) -> str | None:
    """Why ``stage`` does not count as finished in ``paths``, or ``None`` when it does.

    Finished means: a readable record, made with ``config`` (JSON-equal; ``None`` accepts any),
    whose upstream digests are those of the upstream stages now (each finished in turn), whose
    own digest is intact and whose every output file has its recorded size and checksum.
    """
    record = _read_record(paths, stage)
    if record is None:
        return f"{paths.root} has no finished {stage} stage"
    if config is not None and record.get("config") != jsonable(config):
        return f"the {stage} stage in {paths.root} was made with other options"
    if "digest" not in record or record["digest"] != _record_digest(record):
        return f"the {stage} stage record in {paths.root} is not one this version wrote or it was edited"
    for upstream, digest in record.get("inputs", {}).items():
        problem = stage_problem(paths, upstream)
        if problem is not None:
            return f"the {stage} stage in {paths.root} needs its {upstream} stage again ({problem})"
        if (_read_record(paths, upstream) or {}).get("digest") != digest:
            return f"the {stage} stage in {paths.root} was made from another {upstream} result"
    if set(record.get("inputs", {})) != set(upstream_of(stage)) and stage in STAGES:
        return f"the {stage} stage record in {paths.root} lacks its lineage"
    problem = outputs_problem(paths.root, record.get("outputs", {}))
    if problem is not None:
        return f"the {stage} stage in {paths.root} is damaged: {problem}"
    return None


def stage_finished(paths: RunPaths, stage: str, config: dict[str, Any]) -> bool:
    """True when ``stage`` is finished with exactly ``config`` (see :func:`stage_problem`)."""
    return stage_problem(paths, stage, config) is None


def _record_digest(record: dict[str, Any]) -> str:
    timed = set(record.get("timed", []))
    outputs = {name: entry for name, entry in (record.get("outputs") or {}).items() if name not in timed}
    return _text_digest(
        {
            "stage": record.get("stage"),
            "config": record.get("config"),
            "inputs": record.get("inputs"),
            "outputs": outputs,
            "timed": sorted(timed),
        }
    )


def stage_digest(paths: RunPaths, stage: str) -> str:
    """The digest of the finished ``stage`` (verified), for the lineage of what is made from it."""
    require_stage(paths, stage)
    return _read_record(paths, stage)["digest"]  # type: ignore[index]


def lineage(paths: RunPaths, stages: Sequence[str] = STAGES) -> dict[str, str]:
    """``{stage: digest}`` of the finished ``stages``: what a derived artefact records it was made from."""
    return {stage: stage_digest(paths, stage) for stage in stages}


def finished_lineage(paths: RunPaths) -> dict[str, str]:
    """:func:`lineage` of the pipeline stages that are finished (for artefacts of a partial run)."""
    return {
        stage: _read_record(paths, stage)["digest"]  # type: ignore[index]
        for stage in STAGES
        if stage_problem(paths, stage) is None
    }


def lineage_problem(paths: RunPaths, recorded: Any, what: str) -> str | None:
    """Why an artefact with lineage ``recorded`` (from :func:`lineage`) is stale, or ``None``.

    An artefact without lineage is stale in a folder with stage records (an older version made
    it); in a folder without any (assembled by hand, as tests do) nothing can be checked.
    """
    if not isinstance(recorded, dict) or not recorded:
        if any(paths.stage_record(stage).is_file() for stage in STAGES):
            return f"{what} records no lineage (made by an older version)"
        return None
    for stage, digest in recorded.items():
        record = _read_record(paths, stage)
        if record is None or stage_problem(paths, stage) is not None:
            return f"{what} was made from a {stage} stage that is no longer finished"
        if record.get("digest") != digest:
            return f"{what} was made from another {stage} result (it was rerun since)"
    return None


def write_stage_record(
    paths: RunPaths, stage: str, config: dict[str, Any], started: float, *, outputs: Sequence[Path] = (), **extra: Any
) -> None:
    """Mark ``stage`` finished with ``config``; call it after every artefact is in place.

    ``started`` is the ``time.time()`` at which the stage began; ``outputs`` are the files and
    folders the stage wrote (sizes and checksums go into the record); ``extra`` goes into it as is.
    """
    record: dict[str, Any] = {
        "stage": stage,
        "config": jsonable(config),
        "inputs": {
            upstream: _read_record(paths, upstream)["digest"]  # type: ignore[index]
            for upstream in upstream_of(stage)
            if _read_record(paths, upstream) is not None
        },
        "outputs": outputs_manifest(paths.root, outputs),
        "timed": sorted(p.relative_to(paths.root).as_posix() for p in paths.timed_outputs(stage)),
    }
    record["digest"] = _record_digest(record)
    write_json(paths.stage_record(stage), {**record, "seconds": round(time.time() - started, 3), **jsonable(extra)})


def invalidate_from(paths: RunPaths, stage: str) -> dict[str, bytes]:
    """Remove the records of ``stage`` and every later stage (their inputs are about to change).

    Returns the removed records' bytes by stage, for :func:`restore_records` should the change fail.
    """
    removed: dict[str, bytes] = {}
    if stage not in STAGES:
        return removed
    records = [paths.stage_record(later) for later in STAGES[STAGES.index(stage) :]]
    for record in records:
        if record.exists() and not written_by_project(record):
            raise ArthrosplatError(f"{record} was not written by arthrosplat; refusing to replace it (move it away)")
    for later, record in zip(STAGES[STAGES.index(stage) :], records):
        if record.is_file():
            removed[later] = record.read_bytes()
            record.unlink()
    return removed


def restore_records(paths: RunPaths, removed: dict[str, bytes]) -> list[str]:
    """Put back the records :func:`invalidate_from` removed, keeping only those that still verify.

    A stage that failed before it replaced an output (bad input found while decoding, a crash, an
    interrupt) leaves every earlier result intact, so its record is true again; one whose outputs
    were replaced or damaged on the way fails :func:`stage_problem` and stays removed. Returns
    the stages restored.
    """
    for stage, content in removed.items():
        write_bytes_atomic(paths.stage_record(stage), content)
    restored = []
    for stage in removed:  # pipeline order: a later record verifies against the earlier ones kept
        if stage_problem(paths, stage) is None:
            restored.append(stage)
        else:
            paths.stage_record(stage).unlink(missing_ok=True)
    if restored:
        log.info(
            "kept the finished %s record(s) of %s: the failed step changed none of their files",
            ", ".join(restored),
            paths.root,
        )
    return restored


def require_stage(paths: RunPaths, stage: str) -> dict[str, Any]:
    """Return the record of a finished ``stage`` or explain what is wrong and which command fixes it."""
    problem = stage_problem(paths, stage)
    if problem is not None:
        raise ArthrosplatError(f"{problem}; run `arthrosplat {stage}` (or `arthrosplat reconstruct`) first")
    return _read_record(paths, stage)  # type: ignore[return-value]


# --- the run folder: safe --out, lock, temp files -------------------------------------------------
def run_folder_problem(root: Path) -> str | None:
    """Why ``root`` is not a run folder this version may write, or ``None`` when it is.

    A run folder proves itself: either its marker names our format at a version this code reads,
    or (made before the marker existed) it has the manifest and a stage record whose digest
    verifies. Folders that merely look like a run (``stages/``, ``frames/``) are the user's.
    """
    if (Path(root) / RUN_MARKER_NAME).is_file():
        return marked_folder_problem(root, RUN_FOLDER)
    paths = RunPaths(Path(root))
    if paths.manifest.is_file() and any(_verified_record(paths, stage) for stage in STAGES):
        return None
    return marked_folder_problem(root, RUN_FOLDER)


def marked_folder_problem(root: Path, fmt: FolderFormat) -> str | None:
    """Why ``root`` is not a folder of ``fmt`` this version may write by its marker, or ``None``."""
    marker = Path(root) / fmt.marker_name
    if not marker.is_file():
        return f"{root} is not an arthrosplat {fmt.what} (no {fmt.marker_name})"
    version = _marker_version(marker, fmt)
    if version is None:
        return f"{marker} is not a {fmt.noun} marker arthrosplat wrote"
    if version > fmt.version:
        return f"{root} is a {fmt.what} of a newer arthrosplat (format {version}); update arthrosplat to use it"
    return None


def _marker_version(marker: Path, fmt: FolderFormat) -> int | None:
    """The format version a marker of ``fmt`` names, or ``None`` for a file that is not our marker."""
    try:
        content = json.loads(marker.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    version = content.get("version") if isinstance(content, dict) and content.get("format") == fmt.format else None
    return version if isinstance(version, int) and not isinstance(version, bool) and version >= 1 else None


def is_run_folder(root: Path) -> bool:
    """Whether ``root`` is a run folder this version may write (see :func:`run_folder_problem`)."""
    return run_folder_problem(root) is None


def _verified_record(paths: RunPaths, stage: str) -> bool:
    """Whether ``stage``'s record is one the project wrote (its own digest verifies; outputs unchecked)."""
    record = _read_record(paths, stage)
    return record is not None and "digest" in record and record["digest"] == _record_digest(record)


def prepare_out(paths: RunPaths, inputs: Sequence[Path], *, force_out: bool = False) -> None:
    """Make ``paths.root`` a run folder for ``inputs``, refusing a folder the user's data lives in.

    Refused unless ``force_out``: a non-empty folder that is not a run folder, and a folder that
    holds an input or lies inside an input folder. Even with ``force_out`` no file the project did
    not write is ever replaced or deleted (see ``arthrosplat.io``): the files already in a folder
    that was not a run folder stay the user's. A run folder of a newer format is always refused.
    """
    prepare_owned_folder(paths.root, inputs, RUN_FOLDER, run_folder_problem, force_out=force_out)


def prepare_owned_folder(
    root: Path,
    inputs: Sequence[Path],
    fmt: FolderFormat,
    folder_problem: Callable[[Path], str | None],
    *,
    force_out: bool = False,
) -> None:
    """Make ``root`` a folder of ``fmt`` (marker + manifest) by the rules of :func:`prepare_out`.

    ``folder_problem(root)`` says why ``root`` is not (yet) such a folder, or ``None`` when it is.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ArthrosplatError(f"{fmt.what} {root} exists and is not a folder")
    resolved = root.resolve()
    for item in inputs:
        item = Path(item).resolve()
        holds = resolved == item or resolved in item.parents
        inside = item.is_dir() and item in resolved.parents
        if (holds or inside) and not force_out:
            raise ArthrosplatError(
                f"--out {root} holds the input {item} (or lies inside its folder); choose another {fmt.what} "
                f"(or --force-out to write beside the input; no input file is ever replaced)"
            )
    marker = root / fmt.marker_name
    version = _marker_version(marker, fmt) if marker.is_file() else None
    if version is not None and version > fmt.version:
        raise ArthrosplatError(str(folder_problem(root)))
    if root.is_dir() and folder_problem(root) is not None and any(root.iterdir()) and not force_out:
        raise ArthrosplatError(
            f"--out {root} is a non-empty folder that is not an arthrosplat {fmt.what} (no {fmt.marker_name}); "
            f"choose an empty or new folder (or --force-out to add a {fmt.noun} to it; its files are kept)"
        )
    root.mkdir(parents=True, exist_ok=True)
    mark_folder(root, fmt)


def mark_folder(root: Path, fmt: FolderFormat) -> None:
    """Give a folder of ``fmt`` its manifest and marker. The files already in a folder that had no
    manifest stay the user's (never replaced or deleted): only what the project writes from now on is listed."""
    if (root / fmt.marker_name).is_file() and (root / MANIFEST_NAME).is_file():
        return
    register_written(root, [], create=True)
    write_json(root / fmt.marker_name, {"format": fmt.format, "version": fmt.version})


# Roots whose lock this process holds, with their nesting depth (``reconstruct`` holds it around the stages).
_held_locks: dict[Path, tuple[int, int]] = {}


@contextmanager
def run_lock(paths: RunPaths) -> Iterator[None]:
    """Hold the run folder's exclusive writer lock (``flock`` on ``RUN/.lock``) for the block.

    A second writer gets ``ArthrosplatError("RUN is in use by PID N")`` at once. Re-entrant within
    one process. Readers (``measure``, ``view``) do not take it. On taking it, temp files that a
    killed writer left behind are removed (no other writer can own them).
    """
    key = paths.root.resolve()
    if key in _held_locks:
        fd, depth = _held_locks[key]
        _held_locks[key] = (fd, depth + 1)
        try:
            yield
        finally:
            fd, depth = _held_locks[key]
            _held_locks[key] = (fd, depth - 1)
        return
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder {paths.root} does not exist")
    if paths.marker.is_file() and (problem := run_folder_problem(paths.root)) is not None:
        raise ArthrosplatError(problem)
    fd = os.open(paths.lock_file, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            raise ArthrosplatError(f"{paths.root} is in use by PID {holder}") from None
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held_locks[key] = (fd, 1)
    try:
        if paths.manifest.is_file() and run_folder_problem(paths.root) is None:
            mark_folder(paths.root, RUN_FOLDER)  # a run folder made before the marker existed gets one
        clean_temp(paths)
        yield
    finally:
        del _held_locks[key]
        os.ftruncate(fd, 0)
        os.close(fd)  # closing releases the flock


def clean_temp(paths: RunPaths) -> list[Path]:
    """Remove the temp files and folders (``.NAME.*.tmp``, ``.NAME.old``) an interrupted writer left.

    Call only under :func:`run_lock`. ``ar/`` and ``annotations/`` are left alone: readers write there
    without the lock. Returns what was removed.
    """
    removed: list[Path] = []
    for folder, dirs, files in os.walk(paths.root):
        here = Path(folder)
        if here == paths.root:
            dirs[:] = [d for d in dirs if d not in (paths.ar_dir.name, paths.annotations_dir.name)]
        for name in [d for d in dirs if is_temp_name(d)]:
            shutil.rmtree(here / name, ignore_errors=True)
            removed.append(here / name)
            dirs.remove(name)
        for name in files:
            if is_temp_name(name):
                (here / name).unlink(missing_ok=True)
                removed.append(here / name)
    if removed:
        log.info("removed %d temp file(s) left by an interrupted run in %s", len(removed), paths.root)
    return removed


# --- the one stage protocol -----------------------------------------------------------------------
class StageConfig(Protocol):
    """What every stage's configuration is: a frozen dataclass that validates itself."""

    def validate(self) -> None:
        """Raise ``ArthrosplatError`` for options (and devices) that cannot work; touches no file."""


def check_config(conf: StageConfig) -> None:
    """``conf.validate()`` plus the checks every stage shares (seeds in range: fields named ``seed`` or
    ``*_seed``; ``seed_pixels`` is a count, not a seed)."""
    conf.validate()
    for field in dataclasses.fields(conf):  # type: ignore[arg-type]
        if field.name == "seed" or field.name.endswith("_seed"):
            value = getattr(conf, field.name)
            if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < 2**32:
                raise ArthrosplatError(f"{field.name} must be an integer in 0..2^32-1, got {value!r}")


def run_stage(
    stage: str,
    conf: StageConfig,
    paths: RunPaths,
    *,
    force: bool,
    execute: Callable[[Any], tuple[dict[str, Any], Sequence[Path]]],
    record_config: dict[str, Any] | None = None,
    prepare: Callable[[], Any] | None = None,
) -> dict[str, Any]:
    """Run one stage by the protocol every stage follows; returns its summary with ``skipped``.

    1. ``check_config(conf)``: options and devices, before anything on disk changes;
    2. under :func:`run_lock`: every upstream stage must be finished (verified);
    3. unless ``force``, a stage finished with ``record_config`` (default ``asdict(conf)``) is
       kept: its recorded summary comes back with ``skipped=True``;
    4. ``prepare()`` (e.g. load a model's weights) may still refuse; only then are this stage's
       and every later stage's records removed;
    5. ``execute(prepared) -> (summary, outputs)`` writes the artefacts; the record (config,
       lineage, output checksums, summary) is written last, and ``{**summary, "skipped": False}``
       returned. Should ``execute`` raise (bad input found on the way, an interrupt), every
       removed record whose files are still the ones it lists is put back (:func:`restore_records`).
    """
    check_config(conf)
    config = dataclasses.asdict(conf) if record_config is None else record_config  # type: ignore[call-overload]
    with run_lock(paths):
        for upstream in upstream_of(stage):
            require_stage(paths, upstream)
        if not force:
            problem = stage_problem(paths, stage, config)
            if problem is None:
                log.info("%s already finished in %s (use --force to redo it)", stage, paths.root)
                return {**_read_record(paths, stage).get("summary", {}), "skipped": True}  # type: ignore[union-attr]
            log.info("%s: running (%s)", stage, problem)
        prepared = prepare() if prepare is not None else None
        started = time.time()
        removed = invalidate_from(paths, stage)
        try:
            summary, outputs = execute(prepared)
        except BaseException:
            restore_records(paths, removed)
            raise
        write_stage_record(paths, stage, config, started, outputs=outputs, summary=summary)
        return {**summary, "skipped": False}
