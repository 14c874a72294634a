"""The record list: the run's measurements, labels and landmarks in the panel, renamed, deleted
and undone through ``arthrosplat.ar.edits``, and exported (CSV / JSON, a screenshot of the
composed frame, the labels' masks and one overlay video) into ``RUN/ar/export/``.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from arthrosplat.ar.edits import Edit
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import atomic_path, jsonable, write_bytes_atomic, write_image, write_json
from arthrosplat.viewer.overlay import measurement_text
from arthrosplat.viewer.scope import ScopeView

NO_RECORD = "(no records yet)"


class RecordList(ScopeView):
    """The panel's record list with undo, and the export buttons' files."""

    def _note_added(
        self, kind: str, before: dict[str, Any] | None, record: dict[str, Any], records: list[dict[str, Any]]
    ) -> None:
        """Note a record the tools just wrote (replacing ``before``, or new) so that *undo* takes it back."""
        stored = jsonable(record, nonfinite_as_null=True)
        index = records.index(stored) if stored in records else len(records)
        self.editor.record(Edit(kind, before, stored, index))

    def refresh_records(self) -> None:
        """The record list in the panel (a table) and the choice of record to rename or delete."""
        listed: list[tuple[str, dict[str, Any]]] = []
        listed += [("measurement", r) for r in self.session.measurements()]
        listed += [("label", r) for r in self.session.labels()]
        listed += [("landmark", r) for r in self.session.landmarks()]
        self.listed = listed
        rows = [f"| {n + 1} | {kind} | {title} |" for n, (kind, title) in enumerate(self._titles(listed))]
        self.record_list.content = (
            "\n".join(["| # | kind | record |", "|---|---|---|", *rows])
            if rows
            else "*no measurements, labels or landmarks yet*"
        )
        options = tuple(f"{n + 1}. {kind}: {title}" for n, (kind, title) in enumerate(self._titles(listed)))
        self.record_choice.options = options or (NO_RECORD,)
        self.record_choice.value = options[-1] if options else NO_RECORD  # type: ignore[misc]  # viser's setter

    @staticmethod
    def _titles(listed: list[tuple[str, dict[str, Any]]]) -> list[tuple[str, str]]:
        titles = []
        for kind, record in listed:
            if kind == "measurement":
                name = f"**{record['name']}** " if record.get("name") else ""
                titles.append((kind, f"{name}{measurement_text(record)}"))
            elif kind == "label":
                titles.append((kind, f"**{record.get('name')}** ({len(record.get('gaussians', []))} Gaussians)"))
            else:
                titles.append((kind, f"**{record.get('name')}**"))
        return titles

    def chosen(self, choice: str) -> tuple[str, dict[str, Any]]:
        """The record a choice of the *record* dropdown names (``"3. measurement: …"``)."""
        number = choice.split(".", 1)[0]
        if not number.isdigit() or not 1 <= int(number) <= len(self.listed):
            raise ArthrosplatError("choose a record in the list first")
        return self.listed[int(number) - 1]

    def rename_record(self, choice: str, name: str) -> Edit:
        """Rename the chosen record (``choice``: an option of the *record* dropdown) to ``name``."""
        if not name.strip():
            raise ArthrosplatError("type the new name in *new name* first")
        kind, record = self.chosen(choice)
        edit = self.editor.rename(kind, record, name.strip())
        self.say(edit.describe())
        self._records_changed()
        return edit

    def delete_record(self, choice: str) -> Edit:
        """Delete the chosen record (``choice``: an option of the *record* dropdown); *undo* brings it back."""
        kind, record = self.chosen(choice)
        edit = self.editor.delete(kind, record)
        self.say(f"{edit.describe()} (*undo* brings it back)")
        self._records_changed()
        return edit

    def undo(self) -> Edit | None:
        """Take back the last change of the record list (an addition, rename or deletion)."""
        edit = self.editor.undo()
        self.say("nothing to undo" if edit is None else f"undone: {edit.inverse().describe()}")
        if edit is not None:
            self._records_changed()
        return edit

    def _records_changed(self) -> None:
        if any(kind == "label" for kind, _ in self.listed) or self.session.labels():
            self._draw_splats()
        self._draw_records_3d()
        self.refresh_records()
        self.show_frame(self.current_frame)

    # --- export ------------------------------------------------------------------------------
    @property
    def export_dir(self) -> Path:
        """``RUN/ar/export/``: what the viewer's export buttons write."""
        return self.paths.ar_dir / "export"

    def export_records(self) -> list[Path]:
        """The record list as ``records.csv`` (one row a record) and ``records.json`` (the records
        whole) in :attr:`export_dir`; returns their paths."""
        listed = [("measurement", r) for r in self.session.measurements()]
        listed += [("label", r) for r in self.session.labels()]
        listed += [("landmark", r) for r in self.session.landmarks()]
        columns = ["kind", "name", "text", "value", "sigma", "unit", "surface", "surface_sigma", "frame", "x", "y", "z"]
        table = io.StringIO()
        writer = csv.writer(table, lineterminator="\n")
        writer.writerow(columns)
        for kind, record in listed:
            point = record.get("point") or [None, None, None]
            if kind == "measurement":
                row = [
                    kind,
                    record.get("name", ""),
                    measurement_text(record),
                    record.get("euclidean"),
                    record.get("euclidean_sigma"),
                    "mm" if record.get("unit") == "mm" else "units",
                    record.get("geodesic"),
                    record.get("geodesic_sigma"),
                    record.get("frame"),
                ]
            else:
                text = f"{len(record.get('gaussians', []))} Gaussians" if kind == "label" else ""
                row = [kind, record.get("name", ""), text, None, None, None, None, None, record.get("frame")]
            writer.writerow(["" if value is None else value for value in row + list(point)])
        csv_path, json_path = self.export_dir / "records.csv", self.export_dir / "records.json"
        write_bytes_atomic(csv_path, table.getvalue().encode("utf-8"))
        write_json(json_path, jsonable([{"kind": k, **r} for k, r in listed], nonfinite_as_null=True))
        self.say(f"exported {len(listed)} record(s) to {csv_path} and {json_path.name}")
        return [csv_path, json_path]

    def screenshot(self) -> list[Path]:
        """The composed frame as shown (overlay, blend, side by side) as ``frame_NNNNNN.png`` in :attr:`export_dir`."""
        path = self.export_dir / f"frame_{self.current_frame:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, self.current_image)
        self.say(f"screenshot: {path}")
        return [path]

    def save(self) -> list[dict[str, Any]]:
        """Export every label's masks and overlay video (``ArRun.export_label``) and one overlay video of
        all labels and landmarks, ``overlay.mp4`` in :attr:`export_dir` (the records are saved as they change)."""
        import shutil
        import tempfile

        summaries = [self.session.export_label(record["name"]) for record in self.session.labels()]
        masks = {}
        for record in self.session.labels():
            try:
                masks[record["name"]] = self.session.render_label(self.session.label_ids(record))
            except ArthrosplatError:
                continue
        path = self.export_dir / "overlay.mp4"
        with tempfile.TemporaryDirectory(prefix="arthrosplat-overlay-") as scratch:
            # The encoder picks its container from the name: encode outside, then move in whole.
            video = self.session.write_overlay_video(Path(scratch) / "overlay.mp4", masks)
            with atomic_path(path) as tmp:
                shutil.copyfile(video, tmp)
        self.say(f"saved {len(summaries)} label(s) to {self.paths.annotations_dir}; overlay video {path}")
        return summaries
