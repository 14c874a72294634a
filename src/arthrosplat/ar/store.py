"""The AR record store: every record the AR tools keep in ``RUN/ar/``, typed, stamped and written in one place.

The records are dataclasses (:class:`MeasurementRecord`, :class:`LandmarkRecord`,
:class:`LabelRecord`, :class:`CalibrationRecord`); each carries a :class:`Stamp` (when it was made
and the lineage of the stages it was made from) and turns into the JSON object that is stored
(``to_json``, keys in the order the files have always had). :class:`RecordStore` is the only
writer: a record list (``measurements.json``, ``landmarks.json``, ``labels.json``) is changed by
read-modify-write under the AR lock (``records.update_list``), the calibration is replaced whole,
and every write is atomic (``arthrosplat.io.write_json``) with non-finite numbers as ``null``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from arthrosplat.ar.measure import calibration_path
from arthrosplat.ar.records import ar_lock, load_list, update_list
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import jsonable, write_json
from arthrosplat.run import RunPaths, finished_lineage

RECORD_LISTS = {"measurements": "measurements.json", "landmarks": "landmarks.json", "labels": "labels.json"}
"""The record lists of ``RUN/ar/``: kind → file name."""

_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def check_name(name: str) -> str:
    """A label or landmark name usable as a folder name (letters, digits, ``_-.``), else an error."""
    if not name or not set(name) <= _NAME_CHARS or name.startswith("."):
        raise ArthrosplatError(f"name {name!r}: use letters, digits, '_', '-' or '.' (not leading)")
    return name


def utc_now() -> str:
    """The time a record is made, ``YYYY-MM-DDTHH:MM:SSZ`` (UTC)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


@dataclass(frozen=True)
class Stamp:
    """When a record was made (``created``) and from which stages' results (``lineage``:
    ``{stage: digest}``, ``arthrosplat.run.lineage``; ``{}`` in a folder without stage records)."""

    created: str
    lineage: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        return {"created": self.created, "lineage": self.lineage}


@dataclass(frozen=True)
class MeasurementRecord:
    """One stored measurement: ``answer`` is ``ArRun.measure``'s JSON object for the pair (its
    geodesic path's vertices are not stored)."""

    answer: dict[str, Any]
    stamp: Stamp

    def to_json(self) -> dict[str, Any]:
        return {**{k: v for k, v in self.answer.items() if k != "geodesic_path"}, **self.stamp.to_json()}


@dataclass(frozen=True)
class LandmarkRecord:
    """A picked world point ``point`` (run units) with its 1σ along the ray, its highlight colour and
    ``context`` (where it was picked: ``frame``, ``uv``)."""

    name: str
    point: list[float]
    sigma: float | None
    color: list[int]
    stamp: Stamp
    context: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        head = {"name": self.name, "point": self.point, "sigma": self.sigma, "color": self.color}
        return {**head, **self.context, **self.stamp.to_json()}


@dataclass(frozen=True)
class CalibrationRecord:
    """The scale: ``length_mm`` between two world points ``p1``, ``p2`` that are ``distance_units``
    apart in the model. From picked pixels it has their ``distance_sigma_units`` and
    ``relative_sigma`` and ``picked`` (``frame``, ``from``, ``to``); ``context`` is what the
    caller adds (the viewer: ``source``)."""

    mm_per_unit: float
    length_mm: float
    distance_units: float
    p1: list[float]
    p2: list[float]
    stamp: Stamp
    distance_sigma_units: float | None = None
    relative_sigma: float | None = None
    picked: dict[str, Any] = field(default_factory=dict)
    context: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "mm_per_unit": self.mm_per_unit,
            "length_mm": self.length_mm,
            "distance_units": self.distance_units,
        }
        if self.distance_sigma_units is not None:
            out.update(distance_sigma_units=self.distance_sigma_units, relative_sigma=self.relative_sigma)
        return {**out, **self.picked, "p1": self.p1, "p2": self.p2, **self.context, **self.stamp.to_json()}


@dataclass(frozen=True)
class LabelRecord:
    """A 3D label: the Gaussian ids ``gaussians`` of a model of ``n_gaussians_model``, seeded on
    ``frame`` by ``prompt``; ``solve`` holds what re-solves it (``views``, ``hard_fg``, ``hard_bg``,
    ``edits``, ``method``). ``revision`` is one above the version it replaces (``records.recover``)."""

    name: str
    color: list[int]
    frame: int
    prompt: dict[str, Any]
    mask_pixels: int | None
    n_gaussians_model: int
    gaussians: list[int]
    stamp: Stamp
    revision: int
    solve: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        head = {
            "name": self.name,
            "color": self.color,
            "frame": self.frame,
            "prompt": self.prompt,
            "mask_pixels": self.mask_pixels,
            "n_gaussians_model": self.n_gaussians_model,
            "gaussians": self.gaussians,
        }
        return {**head, **self.solve, **self.stamp.to_json(), "revision": self.revision}


class RecordStore:
    """The AR records of run folder ``paths``: the one place they are stamped, read and written."""

    def __init__(self, paths: RunPaths) -> None:
        self.paths = paths

    def path(self, kind: str) -> Path:
        """``RUN/ar/FILE`` of record list ``kind`` (one of :data:`RECORD_LISTS`)."""
        if kind not in RECORD_LISTS:
            raise ValueError(f"unknown record list {kind!r}: one of {', '.join(RECORD_LISTS)}")
        return self.paths.ar_dir / RECORD_LISTS[kind]

    def lineage(self, *stages: str) -> dict[str, str]:
        """``{stage: digest}`` of those of ``stages`` that are finished: what an artefact made now
        records it was made from (``arthrosplat.run``; a folder without records gives ``{}``)."""
        return {stage: digest for stage, digest in finished_lineage(self.paths).items() if stage in stages}

    def stamp(self, *stages: str) -> Stamp:
        """A record made now from ``stages``' current results."""
        return Stamp(utc_now(), self.lineage(*stages))

    def read(self, kind: str) -> list[dict[str, Any]]:
        """Record list ``kind`` as it is on disk (``[]`` when there is none). Labels are read under the
        AR lock, so that a commit interrupted between masks and ``labels.json`` is completed first."""
        if kind == "labels":
            with ar_lock(self.paths):
                return load_list(self.path(kind), kind)
        return load_list(self.path(kind), kind)

    def update(self, kind: str, change: Callable[[list[dict[str, Any]]], list[dict[str, Any]]]) -> list[dict[str, Any]]:
        """Read-modify-write list ``kind`` under the AR lock: ``change`` gets the list as it is on disk
        now and returns the new one, which is written (atomically) and returned."""
        return update_list(self.paths, self.path(kind), kind, change)

    def append(self, kind: str, records: Sequence[MeasurementRecord]) -> list[dict[str, Any]]:
        """Append ``records`` to list ``kind``; returns them as stored (plain JSON values, so they compare
        equal to what is read back)."""
        new = jsonable([record.to_json() for record in records], nonfinite_as_null=True)
        self.update(kind, lambda saved: saved + new)
        return new

    def put(
        self,
        kind: str,
        name: str,
        make: Callable[[list[dict[str, Any]], dict[str, Any] | None], dict[str, Any]],
        *,
        save: bool = True,
    ) -> dict[str, Any]:
        """Store (or replace) the record named ``name`` of list ``kind``, last in the list.

        ``make(others, before)`` builds its JSON from the list as it is on disk at the time (under
        the AR lock): ``others`` the records of other names, ``before`` the one it replaces or
        ``None``. ``save=False`` only builds it. Returns the record.
        """

        def change(saved: list[dict[str, Any]]) -> list[dict[str, Any]]:
            others = [r for r in saved if r.get("name") != name]
            before = next((r for r in saved if r.get("name") == name), None)
            return [*others, make(others, before)]

        if not save:
            return change(self.read(kind))[-1]
        return self.update(kind, change)[-1]

    def write_calibration(self, record: CalibrationRecord) -> dict[str, Any]:
        """Replace ``RUN/ar/calibration.json`` by ``record``; returns its JSON."""
        data = record.to_json()
        with ar_lock(self.paths):
            write_json(calibration_path(self.paths), jsonable(data, nonfinite_as_null=True))
        return data
