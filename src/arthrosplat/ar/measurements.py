"""Measurements and the scale on a run: checked picks → distance records, and the calibration that sets the scale.

:class:`MeasureTools` measures pairs of input pixels on a frame (Euclidean and geodesic lengths with
their calibrated σ, refusals and snaps reported per end; ``docs/ar.md``), keeps them in
``RUN/ar/measurements.json``, and sets the run's scale from two points of a known length, picked at
pixels (``calibrate``, with the same checks as a measurement) or given as world points (the viewer's
*set scale*): one calibration record (``store.CalibrationRecord``) either way.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from arthrosplat.ar.context import RunContext
from arthrosplat.ar.geodesic import surface_geodesic
from arthrosplat.ar.measure import (
    Scale,
    calibration_path,
    euclidean_with_sigma,
    evaluation_alignment,
    geodesic_sigma,
    load_scale,
)
from arthrosplat.ar.pick_check import PickChecker
from arthrosplat.ar.store import CalibrationRecord, MeasurementRecord, RecordStore
from arthrosplat.ar.uncertainty import REASONS, CheckedPicks, alignment_scale_variance
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_json
from arthrosplat.run import lineage_problem

# The messages of the AR tools keep the logger name they have always had (log filters, output identity).
log = logging.getLogger("arthrosplat.ar.session")

CALIBRATION_MAX_RELATIVE_SIGMA = 1.0
"""``calibrate`` refuses a scale whose relative 1σ (from its two picks) is above this: its 1σ interval
then reaches zero, so the picks say nothing about the scale (two points 0.1 px apart give ≈ 200). The
calibrated σ of a short length on a small model is honestly large (38–43 % for 5 mm picks 40–80 px
apart on a 192×160 phantom), so a tighter bound would refuse calibrations that do carry a scale."""

CALIBRATION_WARN_RELATIVE_SIGMA = 0.05
"""``calibrate`` warns above this relative 1σ of the scale: pick points farther apart."""


class MeasureTools:
    """Measurement and calibration on the run of ``context``, through ``picks``' checks, kept in ``store``."""

    def __init__(self, context: RunContext, picks: PickChecker, store: RecordStore) -> None:
        self.context = context
        self.picks = picks
        self.store = store

    @property
    def scale(self) -> Scale:
        """The run's scale (see ``load_scale``), refused when the calibration or alignment it comes
        from was made against another SLAM result than the run's current one."""
        run = self.context
        for path in (calibration_path(run.paths), run.paths.eval_dir / "alignment.json"):
            if path.is_file():  # the first one present is the one load_scale uses
                data = read_json(path, "scale source")
                problem = lineage_problem(run.paths, data.get("lineage") if isinstance(data, dict) else None, str(path))
                if problem is not None:
                    raise ArthrosplatError(
                        f"{problem}; its scale does not hold for this run: calibrate again "
                        f"(`arthrosplat calibrate`) or rerun `arthrosplat evaluate`"
                    )
                break
        return load_scale(run.paths)

    def scale_variance(self, scale: Scale) -> float | None:
        """Squared relative 1σ of the run's scale: the calibration's own (``relative_sigma`` of
        ``calibration.json``, its two picks' σ) when the user calibrated; for the evaluation's scale
        the σ model's c_scale plus the alignment's own (``alignment_scale_variance``); else ``None``
        (the σ model's c_scale)."""
        if scale.source == "evaluate":
            own = alignment_scale_variance(evaluation_alignment(self.context.paths))
            return None if own is None else self.context.reliability.sigma_model.scale + own
        if scale.source != "calibration":
            return None
        relative = read_json(calibration_path(self.context.paths), "calibration").get("relative_sigma")
        return float(relative) ** 2 if isinstance(relative, (int, float)) and np.isfinite(relative) else None

    def measure_points(self, frame: int, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``arthrosplat.evaluate``'s ``MeasureFn``: points ``(p1 [P, 3], p2 [P, 3])``, run frame, nan where
        the pick was refused (``pick_checked``: the protocol goes through the same refusals)."""
        uv1 = np.asarray(uv1, dtype=np.float64).reshape(-1, 2)
        picks = self.picks.pick_checked(frame, np.concatenate([uv1, np.asarray(uv2, dtype=np.float64).reshape(-1, 2)]))
        return picks.points[: len(uv1)], picks.points[len(uv1) :]

    def _snap_report(
        self, frame: int, picks: CheckedPicks, ends: Sequence[tuple[str, int]], snapped_input: np.ndarray
    ) -> dict[str, dict[str, Any]]:
        """``measure``'s ``snapped`` entry for the pair's ends ``(name, row in picks)``: each end moved
        to a reliable pixel, or along its ray to the layer the other views agree on."""
        snaps = {
            name: {
                "to": snapped_input[j].tolist(),
                "px": float(np.hypot(*picks.snapped[j])),
                "reason": REASONS[picks.snap_code[j]],
            }
            for name, j in ends
            if np.isfinite(picks.snapped[j]).all()
        }
        centre = self.context.pose(frame)[:3, 3]
        for name, j in ends:
            if picks.relayered[j]:
                snaps[name] = {
                    "to": snapped_input[j].tolist(),
                    "px": 0.0,
                    "layer": True,
                    "depth_change": float(picks.distance[j] - np.linalg.norm(picks.raw_points[j] - centre)),
                    "reason": REASONS["views"] + "; moved along the ray to the layer they agree on",
                }
        return snaps

    def measure(self, frame: int, uv1: np.ndarray, uv2: np.ndarray, *, geodesic: bool = True) -> list[dict[str, Any]]:
        """Measure pairs on one frame: input pixels ``uv1, uv2 [P, 2]`` → one JSON-ready dict per pair.

        Keys: ``euclidean``, ``geodesic`` and their ``*_sigma`` (calibrated 1σ, in ``unit``),
        ``sigma_mm`` (the Euclidean 1σ in mm; ``None`` without a scale), ``unit`` ("mm" or
        "arbitrary"), ``scale_source``, ``p1``, ``p2`` (world frame, run units) with ``p1_sigma``,
        ``p2_sigma`` (1σ along the viewing ray, run units) and ``p1_sigma_mm``, ``p2_sigma_mm``,
        ``frame``, ``from``, ``to``; ``snapped`` ({"from"|"to": {"to": [u, v], "px": d, "reason": ...}})
        when a pick was moved to a reliable pixel; ``error`` and ``reason`` (and ``refusal``: the
        codes per end) instead of distances when a pick is refused.
        """
        run = self.context
        uv1 = np.asarray(uv1, dtype=np.float64).reshape(-1, 2)
        uv2 = np.asarray(uv2, dtype=np.float64).reshape(-1, 2)
        self.picks.check_in_view(np.concatenate([uv1, uv2]))
        picks = self.picks.pick_checked(frame, np.concatenate([uv1, uv2]))
        P = len(uv1)
        scale = self.scale
        p1, p2 = picks.points[:P], picks.points[P:]
        r1, r2 = picks.directions[:P], picks.directions[P:]
        s1, s2 = np.nan_to_num(picks.sigma_along[:P]), np.nan_to_num(picks.sigma_along[P:])
        l1, l2 = np.nan_to_num(picks.sigma_lateral[:P]), np.nan_to_num(picks.sigma_lateral[P:])
        euclid, euclid_sigma = euclidean_with_sigma(p1, p2, r1, r2, s1, s2, l1, l2)
        model = run.reliability.sigma_model
        scale_variance = self.scale_variance(scale)
        euclid_sigma = model.length_sigma(euclid_sigma, euclid, scale_variance)
        snapped_input = run.mapping.to_input(picks.uv)
        mm = scale.mm_per_unit
        results = []
        for i in range(P):
            record: dict[str, Any] = {
                "frame": int(frame),
                "from": uv1[i].tolist(),
                "to": uv2[i].tolist(),
                "unit": scale.unit,
                "scale_source": scale.source,
                "mm_per_unit": scale.mm_per_unit,
            }
            ends = (("from", i), ("to", P + i))
            snaps = self._snap_report(frame, picks, ends, snapped_input)
            if snaps:
                record["snapped"] = snaps
            refused = {name: picks.code[j] for name, j in ends if picks.code[j] is not None}
            if refused:
                record.update(
                    euclidean=None,
                    geodesic=None,
                    sigma_mm=None,
                    p1=None,
                    p2=None,
                    refusal=refused,
                    error=f"refused: no reliable surface at the {' and '.join(refused)} pixel",
                    reason="; ".join(f"{name}: {REASONS[code]}" for name, code in refused.items()),
                )
                results.append(record)
                continue
            record.update(
                euclidean=scale.apply(euclid[i]),
                euclidean_sigma=scale.apply(euclid_sigma[i]),
                sigma_mm=None if mm is None else float(euclid_sigma[i] * mm),
            )
            if geodesic:
                path = surface_geodesic(run.view_depth(frame), run.camera.K, run.pose(frame), p1[i], p2[i])
                if path is None:
                    record.update(geodesic=None, geodesic_note="the points are not joined by visible surface")
                else:
                    points_sigma = geodesic_sigma(
                        path.start_tangent, path.end_tangent, r1[i], r2[i], s1[i], s2[i], l1[i], l2[i]
                    )
                    record.update(
                        geodesic=scale.apply(path.length),
                        geodesic_sigma=scale.apply(
                            float(model.length_sigma(np.asarray(points_sigma), np.asarray(path.length), scale_variance))
                        ),
                        geodesic_path=path.points.tolist(),
                    )
            else:
                record["geodesic"] = None
            record.update(
                p1=p1[i].tolist(),
                p2=p2[i].tolist(),
                p1_sigma=float(s1[i]),
                p2_sigma=float(s2[i]),
                p1_sigma_mm=None if mm is None else float(s1[i] * mm),
                p2_sigma_mm=None if mm is None else float(s2[i] * mm),
                point_unit="run",
            )
            results.append(record)
        return results

    def measure_rows(
        self, rows: Sequence[tuple[int, float, float, float, float]], *, geodesic: bool = True
    ) -> list[dict[str, Any]]:
        """Measure ``[frame, u1, v1, u2, v2]`` rows (any order of frames); results in row order."""
        rows = list(rows)
        out: list[dict[str, Any] | None] = [None] * len(rows)
        frames = sorted({int(r[0]) for r in rows})
        for frame in frames:
            where = [i for i, r in enumerate(rows) if int(r[0]) == frame]
            uv = np.array([rows[i][1:] for i in where], dtype=np.float64)
            for i, record in zip(where, self.measure(frame, uv[:, :2], uv[:, 2:], geodesic=geodesic)):
                out[i] = record
        return [r for r in out if r is not None]

    def save_measurements(self, records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        """Append measurement answers to ``RUN/ar/measurements.json`` (path vertices left out);
        returns them as stored (plain JSON values, so they compare equal to what is read back)."""
        stamp = self.store.stamp("slam", "splat")
        return self.store.append("measurements", [MeasurementRecord(r, stamp) for r in records])

    def measurements(self) -> list[dict[str, Any]]:
        """The measurements of ``measurements.json``."""
        return self.store.read("measurements")

    # --- calibration -------------------------------------------------------------------
    def calibrate(self, frame: int, uv1: Sequence[float], uv2: Sequence[float], length_mm: float) -> dict[str, Any]:
        """Set the scale from two input pixels whose surface points are ``length_mm`` apart; saved."""
        if not (length_mm > 0 and np.isfinite(length_mm)):
            raise ArthrosplatError(f"--length-mm must be a positive length, got {length_mm}")
        self.picks.check_in_view(np.array([uv1, uv2], dtype=np.float64))
        # The same checks as a measurement: a scale taken across a depth edge would skew every length.
        picks = self.picks.pick_checked(frame, np.array([uv1, uv2], dtype=np.float64))
        refused = [f"{name}: {REASONS[code]}" for name, code in zip(("--from", "--to"), picks.code) if code]
        if refused:
            raise ArthrosplatError(f"calibration refused ({'; '.join(refused)}); pick points on a reliable surface")
        # The points' own σ only: the scale term of the σ model is what this calibration replaces.
        d, sigma = euclidean_with_sigma(
            picks.points[:1],
            picks.points[1:],
            picks.directions[:1],
            picks.directions[1:],
            picks.sigma_along[:1],
            picks.sigma_along[1:],
            picks.sigma_lateral[:1],
            picks.sigma_lateral[1:],
        )
        if not d[0] > 0:
            raise ArthrosplatError("calibration: the two points coincide on the model; pick two distinct points")
        relative_sigma = float(sigma[0] / d[0])
        if relative_sigma > CALIBRATION_MAX_RELATIVE_SIGMA:
            raise ArthrosplatError(
                f"calibration refused: its scale would be uncertain by {100 * relative_sigma:.0f} % (1σ; the most "
                f"accepted is {100 * CALIBRATION_MAX_RELATIVE_SIGMA:.0f} %); pick --from and --to farther apart"
            )
        if relative_sigma > CALIBRATION_WARN_RELATIVE_SIGMA:
            log.warning(
                "calibration: the scale is uncertain by %.0f %% (1σ); points farther apart give a better one",
                100 * relative_sigma,
            )
        picked = {"frame": int(frame), "from": list(map(float, uv1)), "to": list(map(float, uv2))}
        return self._save_calibration(
            length_mm, float(d[0]), picks.points[0], picks.points[1], float(sigma[0]), relative_sigma, picked=picked
        )

    def calibrate_points(self, p1: np.ndarray, p2: np.ndarray, length_mm: float, **context: Any) -> dict[str, Any]:
        """Set the scale from two world points (the viewer's picks) ``length_mm`` apart; saved."""
        d = float(np.linalg.norm(np.asarray(p2, float) - np.asarray(p1, float)))
        if not (length_mm > 0 and d > 0):
            raise ArthrosplatError("calibration needs a positive length and two distinct points")
        return self._save_calibration(length_mm, d, p1, p2, context=context)

    def _save_calibration(
        self,
        length_mm: float,
        distance: float,
        p1: np.ndarray,
        p2: np.ndarray,
        distance_sigma: float | None = None,
        relative_sigma: float | None = None,
        *,
        picked: dict[str, Any] | None = None,
        context: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """The one calibration path: ``length_mm`` over the model's ``distance`` between ``p1`` and ``p2``
        (with its σ when picked at pixels) becomes ``RUN/ar/calibration.json``; returns the record."""
        record = CalibrationRecord(
            mm_per_unit=float(length_mm / distance),
            length_mm=float(length_mm),
            distance_units=distance,
            p1=np.asarray(p1, float).tolist(),
            p2=np.asarray(p2, float).tolist(),
            stamp=self.store.stamp("slam"),
            distance_sigma_units=distance_sigma,
            relative_sigma=relative_sigma,
            picked=picked or {},
            context=context or {},
        )
        return self.store.write_calibration(record)
