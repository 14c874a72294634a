"""Rename, delete and undo of the AR records (measurements, labels, landmarks) of a run.

An edit is one record of one list changing from ``before`` to ``after`` (``None`` for "not
there": ``before=None`` is an addition, ``after=None`` a deletion); its undo is the same edit
backwards. Edits are applied to the list as it is on disk at the time, under the AR lock
(``arthrosplat.ar.store.RecordStore.update``), so what other commands appended meanwhile stays; a
record that changed on disk since it was read is refused rather than overwritten.

A label's exported mask folder (``RUN/annotations/NAME``) is derived from its record and would
bring a deleted or renamed label back (``records.recover`` completes a commit whose folder holds
a label that ``labels.json`` lacks), so deleting or renaming a label removes it too (``save``
writes it again); a label that comes back gets a ``revision`` above any folder's.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from arthrosplat.ar.records import ar_lock, load_list
from arthrosplat.ar.store import RECORD_LISTS, RecordStore, check_name
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths

KINDS = ("measurement", "label", "landmark")
"""The record lists the viewer edits, by the name of one record."""


@dataclass(frozen=True)
class Edit:
    """Record ``before`` of list ``kind`` became ``after`` (either ``None``: added / deleted);
    ``index``: its position in the list (where an undone deletion goes back)."""

    kind: str
    before: dict[str, Any] | None
    after: dict[str, Any] | None
    index: int

    def inverse(self) -> Edit:
        return Edit(self.kind, self.after, self.before, self.index)

    def describe(self) -> str:
        """One line for the status: what this edit did."""
        if self.before is None:
            return f"added {self.kind} {record_title(self.after)}"
        if self.after is None:
            return f"deleted {self.kind} {record_title(self.before)}"
        if self.before.get("name") != self.after.get("name"):
            return f"renamed {self.kind} {record_title(self.before)} to {record_title(self.after)}"
        return f"changed {self.kind} {record_title(self.after)}"


def record_title(record: dict[str, Any] | None) -> str:
    """A record's name, quoted (a measurement without one: its creation time)."""
    if record is None:
        return "(none)"
    name = record.get("name")
    return repr(name) if name else f"made {record.get('created', '?')}"


def apply_edit(records: list[dict[str, Any]], edit: Edit) -> list[dict[str, Any]]:
    """The list ``records`` with ``edit`` applied (a new list; ``records`` is not changed).

    ``edit.before`` must be in ``records`` as it is (else ``ArthrosplatError``: the list changed
    since the edit was made). A record put back goes to ``edit.index`` (clipped to the list).
    Labels and landmarks are unique by name: an ``after`` whose name another record has is refused.
    """
    out = list(records)
    if edit.before is not None:
        if edit.before not in out:
            raise ArthrosplatError(
                f"the {edit.kind} {record_title(edit.before)} changed or went since it was read "
                f"(another command edited RUN/ar/{RECORD_LISTS[edit.kind + 's']}); nothing was changed"
            )
        position = out.index(edit.before)
        del out[position]
    else:
        position = min(max(edit.index, 0), len(out))
    if edit.after is not None:
        name = edit.after.get("name")
        if edit.kind != "measurement" and any(r.get("name") == name for r in out):
            raise ArthrosplatError(f"a {edit.kind} named {name!r} exists already: choose another name")
        out.insert(position, edit.after)
    return out


class RecordEditor:
    """The edits made in one session (a viewer) on a run's AR records, with undo.

    :meth:`record` notes an edit made elsewhere (a measurement saved, a label segmented) so that
    it can be undone too; :meth:`rename`, :meth:`delete` and :meth:`undo` change the files.
    """

    def __init__(self, paths: RunPaths) -> None:
        self.paths = paths
        self.store = RecordStore(paths)
        self.history: list[Edit] = []

    def path(self, kind: str) -> Path:
        if kind not in KINDS:
            raise ValueError(f"unknown record kind {kind!r}: one of {', '.join(KINDS)}")
        return self.store.path(f"{kind}s")

    def records(self, kind: str) -> list[dict[str, Any]]:
        """The list ``kind`` as it is on disk now (read under the AR lock)."""
        with ar_lock(self.paths):
            return load_list(self.path(kind), f"{kind}s")

    def record(self, edit: Edit) -> None:
        """Note an edit already written, so that :meth:`undo` can take it back."""
        self.history.append(edit)

    def rename(self, kind: str, record: dict[str, Any], name: str) -> Edit:
        """Give ``record`` (as read from list ``kind``) the name ``name``; returns the edit."""
        renamed = {**record, "name": check_name(name)}
        if kind == "label":
            renamed["revision"] = int(record.get("revision", 0)) + 1
        return self._apply(Edit(kind, record, renamed, self._index(kind, record)))

    def delete(self, kind: str, record: dict[str, Any]) -> Edit:
        """Remove ``record`` from list ``kind``; returns the edit."""
        return self._apply(Edit(kind, record, None, self._index(kind, record)))

    def undo(self) -> Edit | None:
        """Take back the last edit (``None`` when there is none); returns the edit that undid it."""
        if not self.history:
            return None
        edit = self.history[-1].inverse()
        if edit.kind == "label" and edit.after is not None:
            # It comes back as a newer revision than any mask folder of its name (see the module doc).
            edit = Edit(edit.kind, edit.before, {**edit.after, "revision": self._next_revision(edit)}, edit.index)
        undone = self._write(edit)
        self.history.pop()
        return undone

    def _next_revision(self, edit: Edit) -> int:
        assert edit.after is not None
        revisions = [int(edit.after.get("revision", 0))]
        if edit.before is not None:
            revisions.append(int(edit.before.get("revision", 0)))
        folder = self._mask_folder(str(edit.after.get("name")))
        summary = folder / "label.json" if folder is not None else None
        if summary is not None and summary.is_file():
            from arthrosplat.io import read_json

            committed = read_json(summary, "label summary").get("label")
            if isinstance(committed, dict):
                revisions.append(int(committed.get("revision", 0)))
        return max(revisions) + 1

    def _index(self, kind: str, record: dict[str, Any]) -> int:
        records = self.records(kind)
        return records.index(record) if record in records else len(records)

    def _apply(self, edit: Edit) -> Edit:
        written = self._write(edit)
        self.history.append(written)
        return written

    def _write(self, edit: Edit) -> Edit:
        with ar_lock(self.paths):
            self.store.update(f"{edit.kind}s", lambda saved: apply_edit(saved, edit))
            if edit.kind == "label" and edit.before is not None:
                before_name = edit.before.get("name")
                if edit.after is None or edit.after.get("name") != before_name:
                    self._remove_mask_folder(str(before_name))
        return edit

    def _mask_folder(self, name: str) -> Path | None:
        try:
            folder = self.paths.annotations_dir / check_name(name)
        except ArthrosplatError:
            return None
        return folder

    def _remove_mask_folder(self, name: str) -> None:
        """Remove ``annotations/NAME`` (call under the AR lock): renamed to a temporary name first,
        so a kill in the middle leaves a temp folder ``records.recover`` removes, never half a label."""
        folder = self._mask_folder(name)
        if folder is None or not folder.is_dir():
            return
        doomed = folder.with_name(f".{folder.name}.{os.getpid()}.deleted.tmp")
        os.replace(folder, doomed)
        shutil.rmtree(doomed, ignore_errors=True)
