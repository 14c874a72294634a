"""Atomic artefact I/O: every result is written to a temporary file and renamed into place.

A reader therefore sees either the old artefact or the complete new one, never a torn file,
and an interrupted run loses nothing that was finished.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from arthrosplat.errors import ArthrosplatError


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    Use it for writers that insist on a file name (plyfile, PyAV, pycolmap's text writer):

    >>> with atomic_path("out/model.ply") as tmp:  # doctest: +SKIP
    ...     plydata.write(str(tmp))
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def atomic_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; swap it into place as a whole if the block succeeds.

    For multi-file artefacts (a COLMAP model). An existing ``path`` is replaced.
    """
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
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
    np.savez_compressed(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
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
