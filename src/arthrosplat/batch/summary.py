"""The batch summary: ``ROOT/batch.json``, ``ROOT/batch.csv`` and ``ROOT/batch.html``.

One row per sequence, in the order of INPUTS, built from the files a run folder holds
(``summary.json``, ``eval/metrics.json``) and the batch's sequence record, so a sequence skipped
by a rerun has the same row as when it ran. ``batch.html`` shows a held-out render per sequence
(from ``RUN/splat/renders/``), downscaled and embedded, so the page is one self-contained file.
"""

from __future__ import annotations

import csv
import html
import io
from pathlib import Path
from typing import Any

from arthrosplat.batch.manifest import Sequence, sequence_record_path
from arthrosplat.run import STAGES

#: Columns every row has, in CSV order; the evaluate metrics (``eval/metrics.json`` keys) follow.
BASE_COLUMNS = (
    "name",
    "status",
    "skipped",
    "error",
    "failed_command",
    "input",
    "camera",
    "gt",
    "run",
    "frames",
    "keyframes",
    "gaussians",
    *(f"seconds_{stage}" for stage in STAGES),
    "seconds_evaluate",
    "seconds_total",
    "heldout_psnr",
    "heldout_ssim",
)
#: Width in pixels of the thumbnails in ``batch.html``.
THUMBNAIL_WIDTH = 240


def sequence_row(seq: Sequence, root: Path, record: dict[str, Any] | None, skipped: bool) -> dict[str, Any]:
    """One sequence's row: ``BASE_COLUMNS`` plus its evaluate metrics (flat numbers).

    ``record``: the sequence record (``ROOT/.batch/NAME.json``); ``None`` reads it from disk.
    Seconds are per stage as recorded when the stage ran (``RUN/summary.json``).
    """
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json
    from arthrosplat.run import RunPaths

    if record is None:
        path = sequence_record_path(root, seq.name)
        try:
            record = read_json(path, "batch sequence record") if path.is_file() else {}
        except ArthrosplatError:
            record = {}
    paths = RunPaths(root / seq.name)
    finished = record.get("state") == "finished"
    row: dict[str, Any] = {column: None for column in BASE_COLUMNS}
    row.update(
        name=seq.name,
        status="finished" if finished else "failed",
        skipped=skipped,
        error=None if finished else (record.get("error") or "not run"),
        failed_command=None if finished else record.get("failed_command"),
        input=seq.input,
        camera=seq.camera,
        gt=seq.gt,
        run=seq.name,
        seconds_evaluate=record.get("seconds_evaluate"),
    )
    summary = _read_optional(paths.summary) if finished else {}
    seconds = summary.get("seconds", {})
    for key in ("frames", "keyframes", "gaussians", "heldout_psnr", "heldout_ssim"):
        row[key] = summary.get(key)
    for stage in STAGES:
        row[f"seconds_{stage}"] = seconds.get(stage)
    if seconds:
        row["seconds_total"] = round(float(seconds.get("total", 0.0)) + float(row["seconds_evaluate"] or 0.0), 2)
    if finished and seq.gt:
        row.update(_read_optional(paths.eval_dir / "metrics.json"))
    return row


def write_summary(
    sequences: list[Sequence], root: Path, records: dict[str, dict[str, Any]], skipped: list[str]
) -> dict[str, Any]:
    """Write ``batch.json``, ``batch.csv`` and ``batch.html`` in ``root``; return what ``batch.json`` holds.

    ``records``: the records of the sequences run by this call, by name (others are read from
    disk); ``skipped``: names of the sequences a previous call had finished.
    """
    from arthrosplat.io import write_bytes_atomic, write_json

    rows = [sequence_row(seq, root, records.get(seq.name), seq.name in skipped) for seq in sequences]
    failed = sum(row["status"] == "failed" for row in rows)
    counts = {"total": len(rows), "finished": len(rows) - failed, "failed": failed, "skipped": len(skipped)}
    summary = {"root": str(root), "counts": counts, "sequences": rows}
    write_json(root / "batch.json", summary)
    write_bytes_atomic(root / "batch.csv", _csv(rows).encode("utf-8"))
    write_bytes_atomic(root / "batch.html", _html(rows, root, counts).encode("utf-8"))
    return summary


def columns_of(rows: list[dict[str, Any]]) -> list[str]:
    """``BASE_COLUMNS`` then every other key of ``rows`` (the metrics), sorted."""
    extra = sorted({key for row in rows for key in row} - set(BASE_COLUMNS))
    return [*BASE_COLUMNS, *extra]


def _csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns_of(rows), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: "" if value is None else value for key, value in row.items()})
    return buffer.getvalue()


def thumbnail(run: Path, width: int = THUMBNAIL_WIDTH) -> str | None:
    """The first held-out render of ``run`` (``splat/renders/*.png``) as a PNG ``data:`` URI, or ``None``."""
    import base64

    import cv2

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_image

    renders = sorted((run / "splat" / "renders").glob("*.png"))
    if not renders:
        return None
    try:
        image = read_image(renders[0])
    except ArthrosplatError:
        return None
    height = max(1, round(image.shape[0] * width / image.shape[1]))
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    return "data:image/png;base64," + base64.b64encode(encoded.tobytes()).decode("ascii") if ok else None


def _html(rows: list[dict[str, Any]], root: Path, counts: dict[str, int]) -> str:
    columns = [c for c in columns_of(rows) if c not in ("input", "camera", "gt", "run", "skipped")]
    head = "".join(f"<th>{html.escape(c)}</th>" for c in ["render", *columns])
    body = []
    for row in rows:
        uri = thumbnail(root / row["name"]) if row["status"] == "finished" else None
        image = f'<img src="{uri}" alt="held-out render of {html.escape(row["name"])}">' if uri else ""
        link = f'<a href="{html.escape(row["name"])}/">{html.escape(row["name"])}</a>'
        cells = [image] + [link if c == "name" else html.escape(_cell(row.get(c))) for c in columns]
        body.append(f'<tr class="{row["status"]}">' + "".join(f"<td>{cell}</td>" for cell in cells) + "</tr>")
    return (
        '<!doctype html>\n<html><head><meta charset="utf-8"><title>arthrosplat batch</title><style>'
        "body{font-family:sans-serif}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;"
        "font-size:12px}tr.failed{background:#fdd}</style></head><body>\n"
        f"<h1>arthrosplat batch</h1><p>{counts['finished']} of {counts['total']} finished "
        f"({counts['skipped']} by an earlier call), {counts['failed']} failed. Thumbnails: first held-out "
        f"frame, input | render.</p>\n<table><tr>{head}</tr>\n" + "\n".join(body) + "\n</table></body></html>\n"
    )


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _read_optional(path: Path) -> dict[str, Any]:
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json

    try:
        data = read_json(path) if path.is_file() else {}
    except ArthrosplatError:
        return {}
    return data if isinstance(data, dict) else {}
