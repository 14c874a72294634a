"""Distances between picked points, their uncertainties, and the run's scale.

A picked point is uncertain along its viewing ray (σ_along) and, less, across it (σ_lateral: the
pose), both from the calibrated model of ``arthrosplat.ar.uncertainty``; a distance's 1σ follows
by first-order propagation: moving p₁ by δ along its ray r₁ changes the Euclidean distance by
−(u·r₁)δ, u the unit vector p₁→p₂, and the geodesic by −(t₁·r₁)δ, t₁ the path's tangent at p₁
(likewise at p₂); a lateral move changes it by the component of u across the ray; the terms add
in quadrature.

Scale: a monocular model has no unit. ``calibration.json`` (``arthrosplat calibrate``: two
points of a known length) wins, as the user's explicit statement; otherwise the similarity the
evaluation fitted against the ground truth (``RUN/eval/alignment.json``, or the ``alignment``
entry of ``RUN/eval/metrics.json``), unless its checks flagged it (``checks.flags``, e.g. a GT of
another scene) and ``evaluate --accept-flagged-alignment`` did not accept it; otherwise distances
are in arbitrary run units.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_json
from arthrosplat.run import RunPaths

log = logging.getLogger(__name__)
# (alignment file, flag count) already warned about: measure asks for the scale once per frame.
_warned: set[tuple[str, int]] = set()


@dataclass(frozen=True)
class Scale:
    """Millimetres per run unit (``None``: unknown) and where it came from."""

    mm_per_unit: float | None = None
    source: str = "none"

    @property
    def unit(self) -> str:
        return "mm" if self.mm_per_unit is not None else "arbitrary"

    def apply(self, length_units: float) -> float:
        """A length in run units → the reported unit (mm, or run units when unscaled)."""
        return float(length_units) * (self.mm_per_unit if self.mm_per_unit is not None else 1.0)


def calibration_path(paths: RunPaths):
    return paths.ar_dir / "calibration.json"


def load_scale(paths: RunPaths) -> Scale:
    """The run's scale: calibration, then the evaluation's alignment, else none (see the module doc)."""
    calibration = calibration_path(paths)
    if calibration.is_file():
        data = read_json(calibration, "calibration")
        value = _positive(data.get("mm_per_unit"), calibration)
        return Scale(value, "calibration")
    for candidate, key in ((paths.eval_dir / "alignment.json", None), (paths.eval_dir / "metrics.json", "alignment")):
        if not candidate.is_file():
            continue
        data = read_json(candidate, "evaluation alignment")
        if key is not None:
            data = data.get(key) if isinstance(data, dict) else None
        if isinstance(data, dict) and "scale" in data:
            flags = (data.get("checks") or {}).get("flags") or []
            if flags and not data.get("accepted_flagged"):
                if (str(candidate), len(flags)) not in _warned:  # once per process, not once per frame
                    _warned.add((str(candidate), len(flags)))
                    log.warning(
                        "%s is flagged (%s): its scale is not used, lengths are in arbitrary units; rerun "
                        "`arthrosplat evaluate` with the right ground truth, or with --accept-flagged-alignment "
                        "to use it anyway",
                        candidate,
                        "; ".join(map(str, flags)),
                    )
                return Scale()
            return Scale(_positive(data["scale"], candidate), "evaluate")
    return Scale()


def evaluation_alignment(paths: RunPaths) -> dict[str, Any]:
    """The evaluation's alignment record that :func:`load_scale` takes its scale from: ``alignment.json``,
    else the ``alignment`` entry of ``metrics.json`` (its checks' ``scale_expected_depth`` then from the
    metrics' top level); ``{}`` when there is none."""
    alignment = paths.eval_dir / "alignment.json"
    if alignment.is_file():
        data = read_json(alignment, "evaluation alignment")
        if isinstance(data, dict) and "scale" in data:
            return data
    metrics_path = paths.eval_dir / "metrics.json"
    metrics = read_json(metrics_path, "evaluation metrics") if metrics_path.is_file() else None
    entry = metrics.get("alignment") if isinstance(metrics, dict) else None
    if not isinstance(entry, dict) or "scale" not in entry:
        return {}
    checks = dict(entry.get("checks") or {})
    checks.setdefault("scale_expected_depth", metrics.get("scale_expected_depth"))  # type: ignore[union-attr]
    return {**entry, "checks": checks}


def _positive(value: Any, source) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ArthrosplatError(f"{source}: scale {value!r} is not a number") from None
    if not (number > 0 and math.isfinite(number)):
        raise ArthrosplatError(f"{source}: scale must be positive and finite, got {number}")
    return number


def euclidean_with_sigma(
    p1: np.ndarray,
    p2: np.ndarray,
    r1: np.ndarray,
    r2: np.ndarray,
    s1: np.ndarray,
    s2: np.ndarray,
    l1: np.ndarray | float = 0.0,
    l2: np.ndarray | float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``|p2 − p1|`` ``[P]`` and their 1σ ``[P]``.

    Args:
        p1, p2: ``[P, 3]`` points; r1, r2: ``[P, 3]`` unit rays they were picked along;
        s1, s2: ``[P]`` their 1σ along those rays; l1, l2: ``[P]`` their 1σ across them (same unit
        as the points).
    """
    chord = np.asarray(p2, float) - np.asarray(p1, float)
    d = np.linalg.norm(chord, axis=-1)
    u = chord / np.maximum(d, 1e-300)[..., None]
    return d, _propagate(np.einsum("...i,...i", u, r1), np.einsum("...i,...i", u, r2), s1, s2, l1, l2)


def geodesic_sigma(
    start_tangent: np.ndarray,
    end_tangent: np.ndarray,
    r1: np.ndarray,
    r2: np.ndarray,
    s1: float,
    s2: float,
    l1: float = 0.0,
    l2: float = 0.0,
) -> float:
    """1σ of a geodesic length from its end tangents ``[3]`` and the picks' rays and σ (along, across)."""
    return float(_propagate(float(start_tangent @ r1), float(end_tangent @ r2), s1, s2, l1, l2))


def _propagate(c1, c2, s1, s2, l1, l2):
    c1, c2 = np.asarray(c1, float), np.asarray(c2, float)
    return np.sqrt((c1 * s1) ** 2 + (c2 * s2) ** 2 + (1.0 - c1**2) * np.square(l1) + (1.0 - c2**2) * np.square(l2))


def parse_uv(text: str, option: str) -> tuple[float, float]:
    """``"U,V"`` → ``(u, v)`` floats, or an ``ArthrosplatError`` naming ``option``."""
    parts = text.split(",")
    try:
        u, v = (float(p) for p in parts)
    except ValueError:
        raise ArthrosplatError(f"{option} expects U,V (two numbers, input pixel coordinates), got {text!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ArthrosplatError(f"{option}: {text!r} is not finite")
    return u, v


def parse_pairs(data: Any, source: str) -> list[tuple[int, float, float, float, float]]:
    """A JSON list of ``[frame, u1, v1, u2, v2]`` rows, validated."""
    if not isinstance(data, list):
        raise ArthrosplatError(f"{source}: expected a JSON list of [frame, u1, v1, u2, v2]")
    rows: list[tuple[int, float, float, float, float]] = []
    for number, row in enumerate(data):
        if not (isinstance(row, (list, tuple)) and len(row) == 5):
            raise ArthrosplatError(f"{source}: entry {number} is not [frame, u1, v1, u2, v2]: {row!r}")
        # JSON types, strictly: true is no frame 1 (bool is an int in Python) and "12" no pixel.
        frame_ok = isinstance(row[0], int) and not isinstance(row[0], bool)
        pixels_ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row[1:])
        if not (frame_ok and pixels_ok and all(math.isfinite(v) for v in row[1:])):
            raise ArthrosplatError(
                f"{source}: entry {number} needs an integer frame and four finite pixel numbers "
                f"[frame, u1, v1, u2, v2], got {json.dumps(row)}"
            )
        rows.append((row[0], float(row[1]), float(row[2]), float(row[3]), float(row[4])))
    return rows
