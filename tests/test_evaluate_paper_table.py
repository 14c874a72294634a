"""The paper-table benchmark's writers on fixed inputs (the trials themselves need the whole pipeline)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "paper_table.py"


@pytest.fixture(scope="module")
def table():
    spec = importlib.util.spec_from_file_location("paper_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["paper_table"] = module        # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


RESULTS = {
    "A": {"Ours": {"rmse_mm": 2.0, "hausdorff_mm": 10.0, "psnr_test": 31.0, "ssim_test": 0.9, "seconds": 400.0,
                   "measure_pairs": 500, "measure_err_mm_mean": 1.5, "measure_err_mm_std": 1.0,
                   "measure_err_mm_median": 1.2, "measure_err_mm_p95": 3.5, "measure_share_over_2mm": 0.12,
                   "measure_share_over_3mm": 0.08,
                   "measure_refused_share": 0.02, "annotation_miou": 0.8,
                   "baseline_miou": 0.6, "annotation_frames": 150},
          "COLMAP": {"rmse_mm": 3.0, "hausdorff_mm": 40.0, "seconds": 800.0}},
    "B": {"Ours": {"rmse_mm": 1.0, "hausdorff_mm": 8.0, "psnr_test": 33.0, "ssim_test": 0.8, "seconds": 200.0,
                   "measure_pairs": 480, "measure_err_mm_mean": 0.5, "measure_err_mm_std": 0.4,
                   "measure_err_mm_median": 0.3, "measure_err_mm_p95": 1.5, "annotation_miou": 0.9,
                   "baseline_miou": 0.4, "annotation_frames": 120},
          "COLMAP": {"rmse_mm": 0.5, "hausdorff_mm": None, "seconds": None}},
}


def rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()[2:]]


def test_reconstruction_table_layout_average_and_bold_best(table):
    text = table.reconstruction_table(RESULTS)
    assert text.splitlines()[0] == "| Trials | Methods | RMSE (mm) | Hausdorff Distance (mm) | PSNR | SSIM |"
    body = rows(text)
    assert [r[:2] for r in body] == [["A", "COLMAP"], ["", "**Ours**"], ["B", "COLMAP"], ["", "**Ours**"],
                                     ["Average", "COLMAP"], ["", "**Ours**"]]
    assert body[0][2:] == ["3.00", "40.00", "-", "-"]
    assert body[1][2:] == ["**2.00**", "**10.00**", "31.00", "0.900"]     # single PSNR/SSIM: not bold
    assert body[2][2] == "**0.50**" and body[3][2] == "1.00"
    # averages over the trials that have the value
    assert body[4][2:] == ["1.75", "40.00", "-", "-"]
    assert body[5][2:4] == ["**1.50**", "**9.00**"] and body[5][4:] == ["32.00", "0.850"]


def test_time_measurement_and_annotation_tables(table):
    time_rows = rows(table.time_table(RESULTS))
    assert time_rows == [["COLMAP", "800.0", "1"], ["Ours", "300.0", "2"]]
    measure_rows = rows(table.measurement_table(RESULTS))
    assert measure_rows[0] == ["A", "500", "1.50 ± 1.00", "1.20", "3.50", "12.0", "8.0", "2.0"]
    assert measure_rows[1][5:] == ["-", "-", "-"]  # a trial evaluated before the tail was reported
    assert measure_rows[-1] == ["Average", "-", "1.00 ± 0.70", "0.75", "2.50", "12.0", "8.0", "2.0"]
    annotation_rows = rows(table.annotation_table(RESULTS))
    assert annotation_rows[1] == ["B", "120", "-", "0.900", "-", "-", "-", "0.400", "-", "-", "-", "-"]
    assert annotation_rows[-1] == ["Average", "-", "-", "0.850", "-", "-", "-", "0.500", "-", "-", "-", "-"]
    with_f = {"E": {"Ours": {"annotation_miou": 0.9, "annotation_boundary_f": 0.8, "baseline_miou": 0.5,
                             "baseline_boundary_f": 0.3, "annotation_frames": 50, "annotation_seed_frame": 7,
                             "annotation_click_miou": 0.95, "annotation_click_boundary_f": 0.9,
                             "annotation_precision": 0.88, "annotation_recall": 0.93,
                             "annotation_out_of_view_share_max": 0.004}},
              "F": {"Ours": {"annotation_miou": 0.7, "annotation_boundary_f": 0.6, "annotation_frames": 40}}}
    annotation_rows = rows(table.annotation_table(with_f))
    assert annotation_rows[0] == ["E", "50", "7", "0.900", "0.800", "0.950", "0.900", "0.500", "0.300", "0.880",
                                  "0.930", "0.40"]  # out of view in % of the FOV
    assert annotation_rows[-1] == ["Average", "-", "-", "0.800", "0.700", "0.950", "0.900", "0.500", "0.300",
                                   "0.880", "0.930", "0.40"]


def test_results_markdown_has_every_section(table):
    text = table.results_markdown(RESULTS, {"cpus": 2}, ["COLMAP is sparse"])
    for heading in ("## 3D reconstruction", "## Computation time", "## Measurement accuracy",
                    "## Annotation accuracy", "## Notes", "## Machine"):
        assert heading in text
    assert "Dust3R" in text and "1.59 ± 1.81" in text
