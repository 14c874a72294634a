"""Atomic artefact I/O: every result is written to a temporary file and renamed into place.

A reader therefore sees either the old artefact or the complete new one, never a torn file,
and an interrupted run loses nothing that was finished. Files and folders are created with the
permissions the umask allows (``mkstemp``'s 0600 would hide a shared run from colleagues).

Inside a run folder (one holding the manifest ``.written``) every file written through these
helpers is listed in that manifest, and a file that is not listed — the user's — is never
replaced or deleted: overwriting it is refused, and a folder swapped in whole keeps it.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError

MANIFEST_NAME = ".written"
# How far above a written file its run folder's manifest is looked for (RUN/splat/checkpoints/x).
_MANIFEST_DEPTH = 4
# Run root -> (manifest size, the relative paths it lists); reread when another process appended.
_manifests: dict[Path, tuple[int, set[str]]] = {}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def is_temp_name(name: str) -> bool:
    """Whether a file or folder name is one of :func:`atomic_path`'s or :func:`atomic_dir`'s temporaries."""
    return name.startswith(".") and (name.endswith(".tmp") or name.endswith(".old"))


def _run_root(path: Path) -> Path | None:
    """The run folder ``path`` lies in (the nearest parent holding a manifest), or ``None``; also
    ``None`` inside a temporary folder, whose files are listed under their final names on the swap."""
    for parent in list(path.absolute().parents)[:_MANIFEST_DEPTH]:
        if is_temp_name(parent.name):
            return None
        if (parent / MANIFEST_NAME).is_file():
            return parent
    return None


def _listed(root: Path) -> set[str]:
    manifest = root / MANIFEST_NAME
    size = manifest.stat().st_size
    if _manifests.get(root, (-1, set()))[0] != size:
        text = manifest.read_text(encoding="utf-8", errors="replace")
        _manifests[root] = (size, {line for line in text.splitlines() if line})
    return _manifests[root][1]


def register_written(root: Path, files: list[Path], *, create: bool = False) -> None:
    """Add ``files`` (inside ``root``) to ``root``'s manifest; ``create`` makes a new, empty one."""
    root = Path(root).absolute()
    manifest = root / MANIFEST_NAME
    if create and not manifest.is_file():
        manifest.touch()
        _manifests.pop(root, None)
    if not manifest.is_file():
        return
    listed = _listed(root)
    new = sorted({Path(f).absolute().relative_to(root).as_posix() for f in files} - listed)
    if new:
        # One O_APPEND write: a killed process leaves at most a torn last line, read as a harmless name.
        with open(manifest, "a", encoding="utf-8") as handle:
            handle.write("".join(f"{name}\n" for name in new))
        listed.update(new)
        _manifests[root] = (manifest.stat().st_size, listed)


def written_by_project(path: Path) -> bool:
    """Whether ``path`` may be replaced or deleted: outside any run folder, or listed in its manifest."""
    root = _run_root(path)
    return root is None or Path(path).absolute().relative_to(root).as_posix() in _listed(root)


def _refuse_foreign(path: Path) -> None:
    if path.exists() and not written_by_project(path):
        raise ArthrosplatError(f"{path} was not written by arthrosplat; refusing to replace it (move it away)")


def remove_written(path: str | os.PathLike[str]) -> None:
    """Delete ``path`` (a file, or a folder recursively) but only what the project wrote there;
    other files, and the folders holding them, stay."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        for child in path.iterdir():
            remove_written(child)
        if not any(path.iterdir()):
            path.rmdir()
    elif path.exists() or path.is_symlink():
        if written_by_project(path):
            path.unlink()
        else:
            import logging

            logging.getLogger(__name__).warning("kept %s: not written by arthrosplat", path)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    Use it for writers that insist on a file name (plyfile, PyAV, pycolmap's text writer):

    >>> with atomic_path("out/model.ply") as tmp:  # doctest: +SKIP
    ...     plydata.write(str(tmp))
    """
    path = Path(path)
    _refuse_foreign(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        root = _run_root(path)
        if root is not None:
            register_written(root, [path])  # listed before it exists: a kill in between leaves no foreign file
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; swap it into place as a whole if the block succeeds.

    For multi-file artefacts (a COLMAP model, the frames). An existing ``path`` is replaced, except
    for files in it that the project did not write: those move into the new folder.
    """
    import shutil

    path = Path(path)
    if path.exists() and not path.is_dir():
        _refuse_foreign(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        foreign = [p for p in path.rglob("*") if p.is_file() and not written_by_project(p)] if path.exists() else []
        for item in foreign:
            if (tmp / item.relative_to(path)).exists():
                raise ArthrosplatError(f"{item} was not written by arthrosplat; refusing to replace it (move it away)")
        root = _run_root(path)
        if root is not None:
            register_written(root, [path / p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file()])
        if foreign:
            # The user's files never pass through a temp folder (a kill would leave them to the clean-up):
            # the project's old files go, the new ones move in one by one beside the user's.
            remove_written(path)
            for item in sorted(p for p in tmp.rglob("*") if p.is_file()):
                target = path / item.relative_to(tmp)
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(item, target)
            shutil.rmtree(tmp, ignore_errors=True)
        elif path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented JSON (numpy scalars and arrays converted), atomically."""
    text = json.dumps(obj, indent=2, default=_json_default) + "\n"
    write_bytes_atomic(path, text.encode("utf-8"))


def jsonable(obj: Any, *, nonfinite_as_null: bool = False) -> Any:
    """``obj`` as plain JSON types (numpy scalars and arrays, paths converted): what ``write_json``
    stores and ``read_json`` gives back, so that a config compares equal to its record.

    ``nonfinite_as_null`` turns NaN and ±inf into ``None``: strict JSON, which browsers and other
    languages' parsers accept (Python's own ``NaN`` literal is not JSON)."""
    plain = json.loads(json.dumps(obj, default=_json_default))
    return _nonfinite_to_null(plain) if nonfinite_as_null else plain


def _nonfinite_to_null(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {key: _nonfinite_to_null(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_nonfinite_to_null(value) for value in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def read_json(path: str | os.PathLike[str], what: str = "JSON file") -> Any:
    """Read JSON, turning a missing or malformed file into one clear ``ArthrosplatError``."""
    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArthrosplatError(f"{what} {path} is not valid JSON: {exc}") from None


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> None:
    """Save one array as ``.npy`` atomically (no pickle: object arrays are refused)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    write_bytes_atomic(path, buffer.getvalue())


def load_npy(path: str | os.PathLike[str], what: str = "array") -> np.ndarray:
    """Load a ``.npy`` file without pickle; a missing or corrupt file is an ``ArthrosplatError``."""
    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"{what} not found: {path}")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ArthrosplatError(f"{what} {path} is unreadable ({exc}); rerun the stage with --force") from None


def save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    """Save named arrays as a compressed ``.npz`` atomically (no pickle)."""
    buffer = io.BytesIO()
    # numpy's stub lets **kwds fill its bool allow_pickle; passing allow_pickle here would save it as an
    # array on numpy before 2.1 (the floor is 2.0), which lacks that parameter.
    np.savez_compressed(buffer, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
    write_bytes_atomic(path, buffer.getvalue())


def load_npz(path: str | os.PathLike[str], what: str = "arrays") -> dict[str, np.ndarray]:
    """Load every array of a ``.npz`` file into a dict, without pickle."""
    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"{what} not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (ValueError, OSError, EOFError) as exc:
        raise ArthrosplatError(f"{what} {path} is unreadable ({exc}); rerun the stage with --force") from None


def write_image(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write an image atomically; the format follows the suffix (PNG keeps uint16).

    ``image``: ``[H, W]`` or ``[H, W, 3]`` in **RGB** order, uint8 or uint16 (PNG only).
    """
    import cv2

    path = Path(path)
    array = np.asarray(image)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(path.suffix or ".png", array)
    if not ok:
        raise ArthrosplatError(f"could not encode image for {path}")
    write_bytes_atomic(path, encoded.tobytes())


def read_image(path: str | os.PathLike[str], *, grayscale: bool = False, unchanged: bool = False) -> np.ndarray:
    """Read an image as RGB uint8 ``[H, W, 3]`` (or ``[H, W]`` with ``grayscale``).

    ``unchanged`` keeps the stored depth and channels (16-bit PNG depth, label maps).
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ArthrosplatError(f"image not found: {path}")
    flag = cv2.IMREAD_UNCHANGED if unchanged else (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    image = cv2.imread(str(path), flag)
    if image is None:
        raise ArthrosplatError(f"image {path} is unreadable or not an image")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image
