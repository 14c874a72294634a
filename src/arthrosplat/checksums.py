"""File checksums: what identifies an input, and the manifest of a stage's outputs.

A stage record (``arthrosplat.run``) holds :func:`outputs_manifest` of the files its stage wrote
and is finished only while :func:`outputs_problem` finds them unchanged; a stage's configuration
holds :func:`input_identity` of the user's files it read, so an edited input reruns it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from arthrosplat.io import is_temp_name, written_by_project

# Files up to this size are hashed whole; a larger input (a long video) is identified by its size,
# mtime and its first and last MiB, which changes with any re-encode or edit in practice.
FULL_HASH_BYTES = 64 << 20
_EDGE_BYTES = 1 << 20
# (path, size, mtime_ns) -> digest, so that one process verifies a file it already hashed for free.
_digest_cache: dict[tuple[str, int, int], str] = {}


def file_digest(path: Path) -> str:
    """BLAKE2b-128 hex digest of a file's content (cached per process by path, size and mtime)."""
    stat = path.stat()
    key = (str(path), stat.st_size, stat.st_mtime_ns)
    cached = _digest_cache.get(key)
    if cached is not None:
        return cached
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        if stat.st_size <= FULL_HASH_BYTES:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
        else:
            digest.update(f"partial:{stat.st_size}:{stat.st_mtime_ns}:".encode())
            digest.update(handle.read(_EDGE_BYTES))
            handle.seek(-_EDGE_BYTES, os.SEEK_END)
            digest.update(handle.read(_EDGE_BYTES))
    _digest_cache[key] = digest.hexdigest()
    return _digest_cache[key]


def input_identity(files: Sequence[Path]) -> dict[str, Any]:
    """Identity of input files (a video, the images of a folder, a camera.json): their count, total
    size, newest mtime and one content digest over all of them (see :func:`file_digest`)."""
    digest = hashlib.blake2b(digest_size=16)
    for path in files:
        digest.update(f"{Path(path).name}\0{file_digest(Path(path))}\0".encode())
    return {
        "count": len(files),
        "bytes": sum(Path(p).stat().st_size for p in files),
        "mtime_ns": max((Path(p).stat().st_mtime_ns for p in files), default=0),
        "blake2b": digest.hexdigest(),
    }


def outputs_manifest(root: Path, outputs: Sequence[Path]) -> dict[str, dict[str, Any]]:
    """``{path relative to root: {"bytes", "blake2b"}}`` of the files ``outputs`` (files or folders,
    walked) that the project wrote, temp files left out."""
    manifest: dict[str, dict[str, Any]] = {}
    for output in outputs:
        output = Path(output)
        files = sorted(p for p in output.rglob("*") if p.is_file()) if output.is_dir() else [output]
        for path in files:
            if any(is_temp_name(part) for part in path.relative_to(root).parts) or not written_by_project(path):
                continue
            manifest[path.relative_to(root).as_posix()] = {
                "bytes": path.stat().st_size,
                "blake2b": file_digest(path),
            }
    return manifest


def outputs_problem(root: Path, outputs: dict[str, dict[str, Any]]) -> str | None:
    """Why the recorded ``outputs`` (:func:`outputs_manifest` of ``root``) no longer are on disk as
    written, or ``None`` when they are."""
    for relative, expected in outputs.items():
        path = root / relative
        if not path.is_file():
            return f"{relative} is missing"
        if path.stat().st_size != expected.get("bytes"):
            return f"{relative} changed size"
        if file_digest(path) != expected.get("blake2b"):
            return f"{relative} changed content"
    return None
