"""The sequences of a batch: a folder of recordings or a CSV/JSON manifest (``name, input, camera[, gt]``).

A folder is read one entry at a time, sorted by name: a video file is a sequence named by its
stem (``camera.json`` beside it); a sub-folder is a sequence named by the folder, its input the one
video inside it (the phantom's ``OUT/video.mp4``, ``camera.json`` beside) or else the folder itself
as an image folder (``camera.json`` inside or beside). Hidden entries and folders with neither
are skipped. In a manifest, relative paths are relative to the manifest's folder; an empty
``camera`` means the same default lookup as ``reconstruct``.
"""

from __future__ import annotations

import csv
import logging
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from arthrosplat.errors import ArthrosplatError

log = logging.getLogger(__name__)

#: Names become folder names under ROOT; these are the batch's own files there.
RESERVED_NAMES = frozenset({"batch.json", "batch.csv", "batch.html"})
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
MANIFEST_COLUMNS = ("name", "input", "camera")


@dataclass(frozen=True)
class Sequence:
    """One recording of a batch.

    ``input``: video file or image folder (absolute path); ``camera``: its ``camera.json``,
    ``"auto"`` (``--camera auto``: the focal length self-calibrated) or ``None`` for
    ``reconstruct``'s default lookup; ``gt``: a ground-truth folder as the phantom
    writes it (``OUT/gt``) or ``None`` (no evaluation); ``auto_k1``: a manifest's ``auto_k1``
    (``--auto-k1`` for this sequence, with camera ``auto`` only).
    """

    name: str
    input: str
    camera: str | None = None
    gt: str | None = None
    auto_k1: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_sequences(inputs: str | Path, gt_root: str | Path | None = None) -> list[Sequence]:
    """Read ``inputs`` (folder, ``.csv`` or ``.json`` manifest) into sequences, in order.

    ``gt_root``: ground truth of sequence ``NAME`` is ``gt_root/NAME/gt`` when that folder exists
    (a folder of phantoms), else ``gt_root/NAME``; a manifest's own ``gt`` column wins.
    Raises ``ArthrosplatError`` for a missing ``inputs``, a malformed manifest, a bad or repeated
    name, or when no sequence is found.
    """
    from arthrosplat.video import VIDEO_SUFFIXES

    inputs = Path(inputs)
    if inputs.is_dir():
        sequences = _discover(inputs, VIDEO_SUFFIXES)
    elif inputs.is_file() and inputs.suffix.lower() == ".csv":
        sequences = _from_rows(_csv_rows(inputs), inputs)
    elif inputs.is_file() and inputs.suffix.lower() == ".json":
        sequences = _from_rows(_json_rows(inputs), inputs)
    elif inputs.exists():
        raise ArthrosplatError(f"INPUTS {inputs} is neither a folder nor a .csv or .json manifest")
    else:
        raise ArthrosplatError(f"INPUTS {inputs} does not exist")
    if not sequences:
        raise ArthrosplatError(
            f"no sequences in {inputs} (expected videos, image folders or a manifest; docs/batch.md)"
        )
    if gt_root is not None:
        gt_root = Path(gt_root).resolve()
        sequences = [seq if seq.gt else replace(seq, gt=str(_gt_of(gt_root, seq.name))) for seq in sequences]
    _check_names([seq.name for seq in sequences], inputs)
    return sequences


def _gt_of(gt_root: Path, name: str) -> Path:
    nested = gt_root / name / "gt"
    return nested if nested.is_dir() else gt_root / name


def _discover(folder: Path, video_suffixes: tuple[str, ...]) -> list[Sequence]:
    from arthrosplat.ingest.source import IMAGE_SUFFIXES

    sequences = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_file() and entry.suffix.lower() in video_suffixes:
            sequences.append(Sequence(entry.stem, str(entry.resolve()), _existing(entry.parent / "camera.json")))
        elif entry.is_dir():
            files = sorted(p for p in entry.iterdir() if p.is_file() and not p.name.startswith("."))
            videos = [p for p in files if p.suffix.lower() in video_suffixes]
            if len(videos) > 1:
                raise ArthrosplatError(
                    f"{entry} holds {len(videos)} videos ({', '.join(p.name for p in videos)}); keep one per "
                    f"sequence folder or list them in a manifest"
                )
            if videos:
                sequences.append(Sequence(entry.name, str(videos[0].resolve()), _existing(entry / "camera.json")))
            elif any(p.suffix.lower() in IMAGE_SUFFIXES for p in files):
                camera = _existing(entry / "camera.json") or _existing(entry.parent / "camera.json")
                sequences.append(Sequence(entry.name, str(entry.resolve()), camera))
            else:
                log.warning("batch: %s holds no video and no images; skipped", entry)
    return sequences


def _existing(path: Path) -> str | None:
    return str(path.resolve()) if path.is_file() else None


def _csv_rows(path: Path) -> list[dict[str, Any]]:
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle, skipinitialspace=True)
        header = [(name or "").strip() for name in (reader.fieldnames or [])]
        missing = [column for column in MANIFEST_COLUMNS if column not in header]
        if missing:
            raise ArthrosplatError(
                f"manifest {path} lacks the column(s) {', '.join(missing)} (header: name,input,camera[,gt])"
            )
        return [
            {(k or "").strip(): (v or "").strip() for k, v in row.items()}
            for row in reader
            if any((v or "").strip() for v in row.values() if isinstance(v, str))
        ]


def _json_rows(path: Path) -> list[dict[str, Any]]:
    from arthrosplat.io import read_json

    data = read_json(path, "batch manifest")
    if isinstance(data, dict) and "sequences" in data:
        data = data["sequences"]
    if not isinstance(data, list) or not all(isinstance(row, dict) for row in data):
        raise ArthrosplatError(
            f'manifest {path} must be a list of objects with name, input, camera[, gt] (or {{"sequences": [...]}})'
        )
    for number, row in enumerate(data, start=1):
        missing = [key for key in ("name", "input") if not row.get(key)]
        if missing:
            raise ArthrosplatError(f"manifest {path}: entry {number} lacks {', '.join(missing)}")
    return data


def _from_rows(rows: list[dict[str, Any]], manifest: Path) -> list[Sequence]:
    base = manifest.resolve().parent
    sequences = []
    for number, row in enumerate(rows, start=1):
        name, source = str(row.get("name") or ""), str(row.get("input") or "")
        if not name or not source:
            raise ArthrosplatError(f"manifest {manifest}: row {number} needs a name and an input")
        camera, gt = row.get("camera") or None, row.get("gt") or None
        sequences.append(
            Sequence(
                name,
                str(base / source),
                _camera_of(camera, base),
                None if gt is None else str(base / str(gt)),
                _auto_k1_of(row.get("auto_k1"), camera, manifest, number),
            )
        )
    return sequences


def _auto_k1_of(value: Any, camera: Any, manifest: Path, number: int) -> bool:
    """A manifest's ``auto_k1`` entry: empty/absent, ``true``/``false`` (JSON booleans, or in a CSV
    ``true``, ``false``, ``1``, ``0``, ``yes``, ``no``); ``true`` needs camera ``auto``.

    Raises :class:`~arthrosplat.options.ConfigError` (a bad option value, as the stages' configs do)."""
    from arthrosplat.camera import AUTO_CAMERA
    from arthrosplat.options import ConfigError

    if value is None or value == "":
        return False
    words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    flag = value if isinstance(value, bool) else words.get(str(value).strip().lower())
    if flag is None:
        raise ConfigError(f"manifest {manifest}: row {number}'s auto_k1 must be true or false, got {value!r}")
    if flag and str(camera) != AUTO_CAMERA:
        raise ConfigError(
            f"manifest {manifest}: row {number} has auto_k1 true but camera {camera or '(default)'}; "
            f"auto_k1 needs camera auto"
        )
    return flag


def _camera_of(camera: Any, base: Path) -> str | None:
    """A manifest's camera entry: ``None``, ``auto`` (self-calibration, kept as is) or a path
    relative to the manifest's folder."""
    from arthrosplat.camera import AUTO_CAMERA

    if camera is None:
        return None
    return AUTO_CAMERA if str(camera) == AUTO_CAMERA else str(base / str(camera))


def _check_names(names: list[str], inputs: Path) -> None:
    seen: set[str] = set()
    for name in names:
        if not _NAME.match(name) or name in RESERVED_NAMES:
            raise ArthrosplatError(
                f"sequence name {name!r} from {inputs} is not usable as a run folder name (letters, digits, "
                f". _ - and not batch.json/csv/html)"
            )
        if name in seen:
            raise ArthrosplatError(f"sequence name {name!r} appears twice in {inputs}; names must be unique")
        seen.add(name)


def batch_dir(root: Path) -> Path:
    """``ROOT/.batch/``: per-sequence records and logs of the batch."""
    return root / ".batch"


def sequence_record_path(root: Path, name: str) -> Path:
    """``ROOT/.batch/NAME.json``: one sequence's options, state, error and timings."""
    return batch_dir(root) / f"{name}.json"


# A batch root holds one run folder per sequence and the batch's own files; it is not a run folder.
BATCH_MARKER_NAME = ".arthrosplat-batch"
BATCH_FORMAT = "arthrosplat batch folder"
BATCH_FORMAT_VERSION = 1


def prepare_root(
    root: Path, sequences: list[Sequence], sources: tuple[Path, ...] = (), *, force_out: bool = False
) -> None:
    """Make ``root`` a batch root, by the rules of a run folder's ``--out`` (``run.prepare_out``).

    Refused unless ``force_out``: a non-empty folder that is not a batch root (no
    ``.arthrosplat-batch``), and a folder that holds an input (a sequence's input, camera or
    ground truth, or one of ``sources``: ``INPUTS`` itself) or lies inside an input folder.
    Always refused: a run folder (a batch root holds run folders), a batch root of a newer
    format, and a ``batch.json``/``batch.csv``/``batch.html`` or ``.batch/NAME.json`` there that
    arthrosplat did not write (it would be replaced). The root gets its marker and its ``.written``
    manifest, so that no file of the user's in it is ever replaced (``arthrosplat.io``).
    """
    from arthrosplat.io import written_by_project
    from arthrosplat.run import FolderFormat, is_run_folder, marked_folder_problem, prepare_owned_folder

    fmt = FolderFormat(BATCH_MARKER_NAME, BATCH_FORMAT, BATCH_FORMAT_VERSION, "batch")
    if root.is_dir() and is_run_folder(root):
        raise ArthrosplatError(
            f"--out {root} is a run folder; a batch's ROOT holds one run folder per sequence: choose another folder"
        )
    from arthrosplat.camera import AUTO_CAMERA

    inputs = [
        *sources,
        *(Path(item) for seq in sequences for item in (seq.input, seq.camera, seq.gt) if item and item != AUTO_CAMERA),
    ]
    prepare_owned_folder(root, inputs, fmt, lambda folder: marked_folder_problem(folder, fmt), force_out=force_out)
    ours = [root / name for name in sorted(RESERVED_NAMES)] + sorted(batch_dir(root).glob("*.json"))
    for path in ours:
        if path.exists() and not written_by_project(path):
            raise ArthrosplatError(
                f"{path} was not written by arthrosplat; refusing to replace it (move it away or choose another --out)"
            )
