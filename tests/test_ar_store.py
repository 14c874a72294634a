"""The AR record store (``arthrosplat.ar.store``): typed records round-trip through ``RUN/ar/``, every
write is atomic under the AR lock, and every record is stamped the same way."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from arthrosplat.ar import store as store_module
from arthrosplat.ar.measure import load_scale
from arthrosplat.ar.store import (
    CalibrationRecord,
    LabelRecord,
    LandmarkRecord,
    MeasurementRecord,
    RecordStore,
    Stamp,
    check_name,
)
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths

STAMP = Stamp("2026-12-24T05:00:00Z", {"slam": "abc"})


@pytest.fixture
def store(tmp_path) -> RecordStore:
    (tmp_path / "run").mkdir()
    return RecordStore(RunPaths(tmp_path / "run"))


def _landmark(name: str, others: list, before: dict | None) -> dict:
    return LandmarkRecord(name, [1.0, 2.0, 3.0], 0.5, [255, 0, 0], STAMP, {"frame": 3}).to_json()


def test_measurements_round_trip_as_plain_json_without_the_path(store):
    answer = {"frame": 1, "euclidean": np.float64(2.5), "sigma_mm": float("nan"), "geodesic_path": [[0, 0, 0]]}
    stored = store.append("measurements", [MeasurementRecord(answer, STAMP)])
    assert stored == [
        {"frame": 1, "euclidean": 2.5, "sigma_mm": None, "created": STAMP.created, "lineage": {"slam": "abc"}}
    ]
    assert store.read("measurements") == stored
    again = store.append("measurements", [MeasurementRecord({"frame": 2}, STAMP)])
    assert store.read("measurements") == stored + again  # appended, nothing lost


def test_put_replaces_by_name_and_builds_from_the_list_on_disk(store):
    seen = []

    def make(others, before):
        seen.append((len(others), before))
        return _landmark("tip", others, before)

    first = store.put("landmarks", "tip", make)
    store.put("landmarks", "base", lambda others, before: {**_landmark("base", others, before), "name": "base"})
    second = store.put("landmarks", "tip", make)
    assert seen == [(0, None), (1, first)]
    assert [r["name"] for r in store.read("landmarks")] == ["base", "tip"]
    assert store.read("landmarks")[-1] == second
    # save=False builds the record from the stored list and writes nothing
    before = store.path("landmarks").read_bytes()
    assert store.put("landmarks", "new", make, save=False)["name"] == "tip"
    assert store.path("landmarks").read_bytes() == before


def test_records_keep_the_key_order_of_the_files(store):
    label = LabelRecord("acl", [255, 64, 64], 0, {}, 12, 100, [1, 2], STAMP, 2, {"views": [], "method": "segment3d"})
    assert list(label.to_json()) == [
        "name", "color", "frame", "prompt", "mask_pixels", "n_gaussians_model", "gaussians",
        "views", "method", "created", "lineage", "revision",
    ]  # fmt: skip
    mark = LandmarkRecord("tip", [0.0, 0.0, 1.0], None, [0, 255, 0], STAMP, {"frame": 3, "uv": [1.0, 2.0]})
    assert list(mark.to_json()) == ["name", "point", "sigma", "color", "frame", "uv", "created", "lineage"]
    picked = CalibrationRecord(
        2.0, 4.0, 2.0, [0.0] * 3, [2.0, 0, 0], STAMP, 0.1, 0.05, picked={"frame": 1, "from": [0, 0], "to": [1, 1]}
    )
    assert list(picked.to_json()) == [
        "mm_per_unit", "length_mm", "distance_units", "distance_sigma_units", "relative_sigma",
        "frame", "from", "to", "p1", "p2", "created", "lineage",
    ]  # fmt: skip
    given = CalibrationRecord(2.0, 4.0, 2.0, [0.0] * 3, [2.0, 0, 0], STAMP, context={"source": "viewer"})
    assert list(given.to_json()) == [
        "mm_per_unit", "length_mm", "distance_units", "p1", "p2", "source", "created", "lineage",
    ]  # fmt: skip


def test_the_calibration_is_written_whole_and_read_by_the_scale(store):
    record = CalibrationRecord(0.5, 7.0, 14.0, [0.0] * 3, [14.0, 0, 0], STAMP, float("nan"), float("nan"))
    data = store.write_calibration(record)
    on_disk = json.loads((store.paths.ar_dir / "calibration.json").read_text())
    assert on_disk["relative_sigma"] is None and data["mm_per_unit"] == on_disk["mm_per_unit"] == 0.5
    assert load_scale(store.paths).mm_per_unit == 0.5


def test_a_failed_write_leaves_the_list_as_it_was_and_no_temp_file(store, monkeypatch):
    store.put("landmarks", "tip", lambda others, before: _landmark("tip", others, before))
    before = store.path("landmarks").read_bytes()

    def refuses(others, before):
        raise RuntimeError("killed while building")

    with pytest.raises(RuntimeError):
        store.put("landmarks", "other", refuses)
    assert store.path("landmarks").read_bytes() == before

    def rename_fails(src, dst):
        raise OSError("killed before the rename")

    monkeypatch.setattr(os, "replace", rename_fails)
    with pytest.raises(OSError):
        store.put("landmarks", "other", lambda others, before: _landmark("other", others, before))
    monkeypatch.undo()
    assert store.path("landmarks").read_bytes() == before
    store.read("labels")  # taking the AR lock removes what the killed writer left
    assert [p.name for p in store.paths.ar_dir.iterdir() if p.name.endswith(".tmp")] == []


def test_stamp_names_the_time_and_only_the_finished_stages_asked_for(store, monkeypatch):
    assert store.stamp("slam").lineage == {}  # a folder without stage records
    monkeypatch.setattr(store_module, "finished_lineage", lambda paths: {"slam": "s", "splat": "p", "depth": "d"})
    stamp = store.stamp("slam", "splat")
    assert stamp.lineage == {"slam": "s", "splat": "p"}
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", stamp.created)
    assert stamp.to_json() == {"created": stamp.created, "lineage": {"slam": "s", "splat": "p"}}


def test_misuse_and_bad_names_are_refused(store):
    with pytest.raises(ValueError, match="unknown record list"):
        store.path("notes")
    assert check_name("acl-1.v2") == "acl-1.v2"
    for bad in ("", ".hidden", "a/b", "a b"):
        with pytest.raises(ArthrosplatError):
            check_name(bad)


def test_update_changes_the_list_as_it_is_on_disk(store):
    store.append("measurements", [MeasurementRecord({"frame": 1}, STAMP)])
    changed = store.update("measurements", lambda saved: [{**r, "name": "first"} for r in saved])
    assert store.read("measurements") == changed and changed[0]["name"] == "first"
