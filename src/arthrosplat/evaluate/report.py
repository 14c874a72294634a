"""The evaluation's outputs: ``RUN/eval/metrics.json`` (flat numbers), ``report.md`` and ``report.html``.

Metric names carry their unit (``_mm``, ``_deg``, ``_pct``); unit-free ones are PSNR (dB), SSIM,
IoU and counts. Definitions: ``docs/evaluation.md``.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from arthrosplat.io import write_bytes_atomic, write_json

#: Report sections: (title, metric keys shown in it, when present).
SECTIONS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "Alignment (Sim(3), reconstruction → GT mm)",
        (
            "scale",
            "scale_trajectory",
            "scale_expected_depth",
            "icp_iterations",
            "icp_camera_shift_mm",
            "icp_inlier_rmse_mm",
            "alignment_camera_residual_mm",
            "alignment_frames",
            "alignment_flags",
        ),
    ),
    (
        "Geometry (reconstruction → GT surface)",
        (
            "rmse_mm",
            "mean_mm",
            "median_mm",
            "p90_mm",
            "hausdorff_mm",
            "hausdorff_sym_mm",
            "completeness_mean_mm",
            "completeness_pct_2mm",
            "recon_points",
        ),
    ),
    (
        "Rendering (inside the FOV mask)",
        (
            "psnr_train",
            "ssim_train",
            "psnr_test",
            "ssim_test",
            "psnr_test_no_specular",
            "ssim_test_no_specular",
            "specular_share_test",
            "frames_train",
            "frames_test",
        ),
    ),
    ("Trajectory (evo, after Sim(3))", ("ate_mm", "rpe_mm", "rpe_deg", "trajectory_frames")),
    (
        "Measurement (random pixel pairs)",
        (
            "measure_err_mm_mean",
            "measure_err_mm_std",
            "measure_err_mm_median",
            "measure_err_mm_p95",
            "measure_share_over_2mm",
            "measure_share_over_3mm",
            "measure_refused_share",
            "measure_signed_err_mm_mean",
            "measure_rel_err_pct_median",
            "measure_point_err_mm_median",
            "measure_gt_mm_mean",
            "measure_pairs",
            "measure_pairs_requested",
            "measure_pairs_refused",
        ),
    ),
    (
        "Annotation (one seed mask, every registered frame)",
        (
            "annotation_miou",
            "annotation_iou_median",
            "annotation_frames",
            "baseline_miou",
            "baseline_iou_median",
            "baseline_frames",
            "annotation_seed_frame",
        ),
    ),
)


def format_value(value: Any) -> str:
    """Numbers for a table: integers as they are, floats with 4 significant digits, ``-`` for none."""
    if value is None:
        return "-"
    if isinstance(value, bool) or isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table; cells formatted by :func:`format_value`."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(format_value(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def write_metrics(path: str | Path, metrics: dict[str, Any]) -> None:
    """Write the flat metrics (numbers only; non-finite values as ``null``) as sorted JSON."""
    flat = {}
    for key, value in sorted(metrics.items()):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"metric {key} is not a number: {value!r}")
        flat[key] = value if isinstance(value, int) or math.isfinite(value) else None
    write_json(path, flat)


def report_figures(eval_dir: Path) -> list[tuple[str, str]]:
    """``(caption, file name)`` of the figures the parts wrote into ``eval_dir``, in report order."""
    images = [
        (caption, name)
        for caption, name in (
            ("distance to the GT surface", "error_histogram.png"),
            ("measurement: distributions, violin and box plot of errors", "measurement.png"),
            ("annotation IoU per frame", "annotation_iou.png"),
        )
        if (eval_dir / name).is_file()
    ]
    images += [
        (f"held-out frame {p.stem}: GT | render | error ×4", f"renders/{p.name}")
        for p in sorted((eval_dir / "renders").glob("*.png"))
    ]
    return images


def write_reports(
    eval_dir: str | Path, metrics: dict[str, Any], notes: Sequence[str], images: Sequence[tuple[str, str]], title: str
) -> None:
    """``report.md`` and ``report.html`` in ``eval_dir``.

    Args:
        metrics: the flat metrics.
        notes: one line per skipped part or caveat.
        images: ``(caption, file name inside eval_dir)`` pairs.
        title: the heading (names the run and the GT).
    """
    eval_dir = Path(eval_dir)
    md = [f"# {title}", ""]
    body = [f"<h1>{html.escape(title)}</h1>"]
    shown: set[str] = set()
    for section, keys in SECTIONS:
        rows = [(key, metrics[key]) for key in keys if key in metrics]
        if not rows:
            continue
        shown.update(key for key, _ in rows)
        md += [f"## {section}", "", markdown_table(("metric", "value"), rows), ""]
        body.append(f"<h2>{html.escape(section)}</h2>" + _html_table(rows))
    rest = [(key, value) for key, value in sorted(metrics.items()) if key not in shown]
    if rest:
        md += ["## Other", "", markdown_table(("metric", "value"), rest), ""]
        body.append("<h2>Other</h2>" + _html_table(rest))
    if notes:
        md += ["## Notes", ""] + [f"- {note}" for note in notes] + [""]
        body.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    if images:
        md += ["## Figures", ""] + [f"![{caption}]({name})" for caption, name in images] + [""]
        body.append(
            "<h2>Figures</h2>"
            + "".join(
                f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption)}">'
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
                for caption, name in images
            )
        )
    write_bytes_atomic(eval_dir / "report.md", "\n".join(md).encode("utf-8"))
    page = (
        '<!doctype html><html><head><meta charset="utf-8"><title>' + html.escape(title) + "</title><style>"
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}img{max-width:100%}"
        "figure{margin:1em 0}</style></head><body>" + "".join(body) + "</body></html>\n"
    )
    write_bytes_atomic(eval_dir / "report.html", page.encode("utf-8"))


def _html_table(rows: Sequence[tuple[str, Any]]) -> str:
    cells = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(format_value(v))}</td></tr>" for k, v in rows)
    return f"<table><tr><th>metric</th><th>value</th></tr>{cells}</table>"
