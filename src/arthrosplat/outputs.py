"""Output folders that a failed command takes back: nothing is left behind by a command that
failed before it finished (an empty or half-written folder would be refused by the next run as
"not empty")."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _first_missing(folder: Path) -> Path | None:
    """The outermost of ``folder`` and its parents that does not exist yet (what ``mkdir(parents=True)``
    would create first), or ``None`` when ``folder`` exists."""
    folder = folder.absolute()
    if folder.exists():
        return None
    missing = folder
    while not missing.parent.exists():
        missing = missing.parent
    return missing


@contextmanager
def removed_if_failed(folder: str | Path) -> Iterator[None]:
    """Run the block; should it raise (an error, Ctrl-C, SIGTERM), remove what it created of ``folder``
    and its parents. A folder that existed before the block is never removed."""
    created = _first_missing(Path(folder))
    try:
        yield
    except BaseException:
        if created is not None and created.is_dir():
            shutil.rmtree(created, ignore_errors=True)
        raise
