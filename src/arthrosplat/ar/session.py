"""The AR tools on one run folder: ``ArRun`` loads the model, poses and cameras once and answers
measurement, calibration, annotation and landmark requests in the input's pixel coordinates,
persisting what they produce as JSON in ``RUN/ar/`` (``calibration.json``, ``measurements.json``,
``landmarks.json``, ``labels.json``) and masks in ``RUN/annotations/NAME/``.

The CLI, the viewer and the evaluation (``measure_points``, ``annotate_mask`` have the
signatures of ``arthrosplat.evaluate``'s ``MeasureFn`` and ``AnnotateFn``) all go through it.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.ar.annotate import (
    PALETTE,
    gaussians_under_mask,
    label_silhouettes,
    overlay,
    project_landmarks,
    refine_edges,
)
from arthrosplat.ar.geodesic import surface_geodesic
from arthrosplat.ar.label_check import frame_confidence, suggest_click_frame
from arthrosplat.ar.measure import (
    Scale,
    calibration_path,
    euclidean_with_sigma,
    evaluation_alignment,
    geodesic_sigma,
    load_scale,
)
from arthrosplat.ar.model import GaussianModel, render_coverage, render_depth
from arthrosplat.ar.picking import PickSettings, SurfacePicks, pick_pixels
from arthrosplat.ar.pixels import InputMapping
from arthrosplat.ar.records import ar_lock, load_list, update_list, verified_stage
from arthrosplat.ar.segment3d import SegmentSettings
from arthrosplat.ar.uncertainty import (
    REASONS,
    CheckedPicks,
    ReliabilitySettings,
    alignment_scale_variance,
    local_reason,
    pick_features,
    reliable_pixels,
    snap_offsets,
    view_disagreement,
    window_range,
)
from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import jsonable, read_json, write_image, write_json
from arthrosplat.run import RunPaths, finished_lineage, lineage_problem

log = logging.getLogger(__name__)

VISIBILITY_VIEWS = 24
"""Most views the 3D segmentation's keyframe visibility is taken over."""

EDIT_WEIGHT = 4.0
"""Weight of an edit's view constraint against the seed prompt's 1: the later word wins where they differ."""

LIGHTINGS = ("as seen by the scope", "evenly lit")
"""How a render is lit: the scope's look of the frame, or the model's albedo (``ArRun.render_frame``)."""

CALIBRATION_MAX_RELATIVE_SIGMA = 1.0
"""``calibrate`` refuses a scale whose relative 1σ (from its two picks) is above this: its 1σ interval
then reaches zero, so the picks say nothing about the scale (two points 0.1 px apart give ≈ 200). The
calibrated σ of a short length on a small model is honestly large (38–43 % for 5 mm picks 40–80 px
apart on a 192×160 phantom), so a tighter bound would refuse calibrations that do carry a scale."""

CALIBRATION_WARN_RELATIVE_SIGMA = 0.05
"""``calibrate`` warns above this relative 1σ of the scale: pick points farther apart."""

_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def check_name(name: str) -> str:
    """A label or landmark name usable as a folder name (letters, digits, ``_-.``), else an error."""
    if not name or not set(name) <= _NAME_CHARS or name.startswith("."):
        raise ArthrosplatError(f"name {name!r}: use letters, digits, '_', '-' or '.' (not leading)")
    return name


class ArRun:
    """AR tools bound to a finished run (``splat.ply``, trajectory, ingest artefacts).

    Args:
        paths: the run folder.
        device: torch device for rendering (``"cpu"``; a CUDA device uses gsplat when installed).
        settings: how surface points are picked.
        reliability: how picks are judged, snapped and given a calibrated σ (``ar.uncertainty``).
        segment_settings: the 3D segmentation's weights (``ar.segment3d``).
        refine_edges: snap every label mask to its frame's edges (``annotate.refine_edges``).
    """

    def __init__(
        self,
        paths: RunPaths,
        *,
        device: str = "cpu",
        settings: PickSettings = PickSettings(),
        reliability: ReliabilitySettings = ReliabilitySettings(),
        segment_settings: SegmentSettings = SegmentSettings(),
        refine_edges: bool = True,
    ) -> None:
        self.paths = paths
        self.device = device
        self.settings = settings
        self.reliability = reliability
        self.segment_settings = segment_settings
        self.refine_edges = refine_edges
        self._view_depths: dict[int, np.ndarray] = {}
        self._speculars: dict[int, np.ndarray] = {}
        self._verified: set[str] = set()

    def _verify(self, stage: str) -> None:
        """Refuse ``stage``'s artefacts unless its record vouches for them (``records.verified_stage``),
        checked once per session: the files are read once too."""
        if stage not in self._verified:
            verified_stage(self.paths, stage)
            self._verified.add(stage)

    # --- loaded once -------------------------------------------------------------------
    @cached_property
    def model(self) -> GaussianModel:
        if not self.paths.splat_ply.is_file():
            raise ArthrosplatError(
                f"{self.paths.root} has no splat.ply; run `arthrosplat splat` (or reconstruct) first"
            )
        self._verify("splat")
        return GaussianModel.from_ply(self.paths.splat_ply, device=self.device)

    @cached_property
    def camera(self) -> Camera:
        """The working camera (``RUN/camera.json``)."""
        self._verify("ingest")
        return Camera.load(self.paths.camera)

    @cached_property
    def mapping(self) -> InputMapping:
        self._verify("ingest")
        return InputMapping.load(self.paths)

    @cached_property
    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``(indices [F] int64, T_world_cam [F, 4, 4])`` of every registered frame."""
        from arthrosplat.slam import load_trajectory

        self._verify("slam")
        return load_trajectory(self.paths)

    @cached_property
    def fov_mask(self) -> np.ndarray:
        """Field of view at working resolution ``[H, W]`` bool (all True when the run has none)."""
        if not self.paths.mask.is_file():
            return np.ones((self.camera.height, self.camera.width), dtype=bool)
        from arthrosplat.ingest import load_mask

        self._verify("ingest")
        return load_mask(self.paths)

    @cached_property
    def photometric(self) -> Any:
        """The scope's light, vignetting and exposure (``RUN/photometric.json``) of a run trained
        with ``--photometric`` (a ``PhotometricModel``), else ``None``."""
        if not self.paths.photometric.is_file():
            return None
        self._verify("splat")
        from arthrosplat.splat.photometric import PhotometricModel

        return PhotometricModel.load(self.paths.photometric)

    @property
    def scale(self) -> Scale:
        """The run's scale (see ``load_scale``), refused when the calibration or alignment it comes
        from was made against another SLAM result than the run's current one."""
        for path in (calibration_path(self.paths), self.paths.eval_dir / "alignment.json"):
            if path.is_file():  # the first one present is the one load_scale uses
                data = read_json(path, "scale source")
                problem = lineage_problem(
                    self.paths, data.get("lineage") if isinstance(data, dict) else None, str(path)
                )
                if problem is not None:
                    raise ArthrosplatError(
                        f"{problem}; its scale does not hold for this run: calibrate again "
                        f"(`arthrosplat calibrate`) or rerun `arthrosplat evaluate`"
                    )
                break
        return load_scale(self.paths)

    def lineage(self, *stages: str) -> dict[str, str]:
        """``{stage: digest}`` of those of ``stages`` that are finished: what an artefact made now
        records it was made from (``arthrosplat.run``; a folder without records gives ``{}``)."""
        return {stage: digest for stage, digest in finished_lineage(self.paths).items() if stage in stages}

    def pose(self, frame: int) -> np.ndarray:
        """``T_world_cam [4, 4]`` of registered input frame ``frame``."""
        indices, poses = self.trajectory
        rows = np.nonzero(indices == int(frame))[0]
        if len(rows) == 0:
            raise ArthrosplatError(
                f"frame {frame} is not registered in {self.paths.trajectory} "
                f"(registered: {indices.min()}..{indices.max()}, {len(indices)} frames)"
            )
        return poses[rows[0]]

    def frame_image(self, frame: int) -> np.ndarray:
        """The working-resolution RGB frame ``[H, W, 3]`` uint8."""
        from arthrosplat.io import read_image

        self._verify("ingest")
        return read_image(self.paths.frame_png(int(frame)))

    def render_frame(self, frame: int, lighting: str = LIGHTINGS[0]) -> np.ndarray:
        """The model rendered at registered frame ``frame``'s pose ``[H, W, 3]`` uint8 (working size).

        ``lighting``: ``"as seen by the scope"`` (the frame's light, vignetting and exposure when
        the run has a photometric model) or ``"evenly lit"`` (the albedo the PLY holds); the
        same image for a run trained without the model.
        """
        from arthrosplat.ar.model import render_as_seen

        if lighting not in LIGHTINGS:
            raise ArthrosplatError(f"lighting must be one of {', '.join(map(repr, LIGHTINGS))}, got {lighting!r}")
        photometric = self.photometric if lighting == LIGHTINGS[0] else None
        rgb = render_as_seen(
            self.model, photometric, self.pose(frame), self.camera.K, self.camera.width, self.camera.height, frame
        )
        return np.round(rgb * 255.0).astype(np.uint8)

    # --- measurement ---------------------------------------------------------------------
    def check_in_view(self, uv_input: np.ndarray) -> None:
        """Refuse input pixels ``uv_input [P, 2]`` outside the image or the scope's field of view,
        saying so (they are what the user gave, not a hole in the model)."""
        native = self.mapping.native
        uv = self.mapping.to_working(uv_input)
        for (u, v), (x, y) in zip(np.asarray(uv_input, np.float64).reshape(-1, 2), uv):
            if not (0 <= u < native.width and 0 <= v < native.height):
                raise ArthrosplatError(f"pixel ({u:g}, {v:g}) is outside the image ({native.width}×{native.height})")
            col, row = int(np.floor(x)), int(np.floor(y))
            H, W = self.fov_mask.shape
            if not (0 <= col < W and 0 <= row < H and self.fov_mask[row, col]):
                raise ArthrosplatError(f"pixel ({u:g}, {v:g}) is outside the field of view (the scope's disc)")

    def pick(self, frame: int, uv_input: np.ndarray) -> SurfacePicks:
        """Visible surface points at input pixels ``uv_input [P, 2]`` of input frame ``frame``."""
        uv = self.mapping.to_working(uv_input)
        return pick_pixels(self.model, self.pose(frame), self.camera.K, uv, self.settings)

    def view_depth(self, frame: int) -> np.ndarray:
        """Rendered expected z-depth ``[H, W]`` of registered frame ``frame`` (nan outside the field of
        view or without surface), kept for the multi-view checks of later picks."""
        if frame not in self._view_depths:
            if len(self._view_depths) >= 64:
                self._view_depths.pop(next(iter(self._view_depths)))
            depth, _ = render_depth(
                self.model,
                self.pose(frame),
                self.camera.K,
                self.camera.width,
                self.camera.height,
                self.settings.min_alpha,
            )
            depth[~self.fov_mask] = np.nan
            self._view_depths[frame] = depth
        return self._view_depths[frame]

    def specular(self, frame: int) -> np.ndarray:
        """Specular highlights ``[H, W]`` bool of input frame ``frame`` (working resolution)."""
        if frame not in self._speculars:
            from arthrosplat.ingest.specular import specular_mask

            if len(self._speculars) >= 64:
                self._speculars.pop(next(iter(self._speculars)))
            self._speculars[frame] = specular_mask(self.frame_image(frame), self.fov_mask)
        return self._speculars[frame]

    def nearby_frames(self, frame: int) -> list[int]:
        """The registered frames the multi-view check compares with (``ReliabilitySettings.view_offsets``)."""
        indices, _ = self.trajectory
        row = int(np.nonzero(indices == int(frame))[0][0])
        rows = {row + o for o in self.reliability.view_offsets if 0 <= row + o < len(indices)} - {row}
        return [int(indices[r]) for r in sorted(rows)]

    def pick_checked(self, frame: int, uv_input: np.ndarray) -> CheckedPicks:
        """Judged picks at input pixels ``uv_input [P, 2]`` of ``frame``: each answered (perhaps snapped
        to a reliable pixel within ``snap_px``) with its calibrated σ, or refused with a reason code."""
        rel = self.reliability
        uv = self.mapping.to_working(np.asarray(uv_input, dtype=np.float64).reshape(-1, 2))
        pose = self.pose(frame)
        picks = pick_pixels(self.model, pose, self.camera.K, uv, self.settings)
        # What the tool would answer without the checks (the evaluation's "before").
        raw = picks.points.copy()
        outside = self._crop_outside(frame, uv)
        centre = self.settings.context_px
        codes = local_reason(
            picks.crop_depth, picks.crop_alpha, self.settings.min_alpha, rel, outside[:, centre, centre]
        )
        snapped = np.full((len(uv), 2), np.nan)
        snap_code: list[str | None] = [None] * len(uv)
        refused = [p for p, c in enumerate(codes) if c is not None]
        if refused:
            reliable = reliable_pixels(picks.crop_depth[refused], picks.crop_alpha[refused], rel, outside[refused])
            offsets = snap_offsets(reliable, rel.snap_px)
            movable = [p for p, o in zip(refused, offsets) if np.isfinite(o).all()]
            if movable:
                snapped[movable] = offsets[np.isfinite(offsets).all(axis=1)]
                again = pick_pixels(self.model, pose, self.camera.K, uv[movable] + snapped[movable], self.settings)
                again_codes = local_reason(
                    again.crop_depth,
                    again.crop_alpha,
                    self.settings.min_alpha,
                    rel,
                    self._crop_outside(frame, uv[movable] + snapped[movable])[:, centre, centre],
                )
                for j, p in enumerate(movable):
                    if again_codes[j] is None:
                        snap_code[p], codes[p] = codes[p], None
                        _replace(picks, p, again, j)
                    else:
                        snapped[p] = np.nan
        views = np.full(len(uv), np.nan)
        free_space = np.full(len(uv), np.nan)
        others = self.nearby_frames(frame)
        depths, poses = np.zeros((0, 1, 1)), np.zeros((0, 4, 4))
        if others and picks.valid.any():
            depths = np.stack([self.view_depth(f) for f in others])
            poses = np.stack([self.pose(f) for f in others])
            views, free_space = view_disagreement(picks.points, poses, self.camera.K, depths, rel.max_views_px_margin)
        relayered = np.zeros(len(uv), dtype=bool)
        for p in range(len(uv)):
            if codes[p] is None and views[p] > rel.max_views:
                # A floater (or a second layer) owns the pixel in this view only: take the other
                # layer of the pixel that the nearby views do agree on, if there is one.
                alternative = self._agreeing_layer(picks, p, others, depths, poses)
                if alternative is None:
                    codes[p] = "views"
                    continue
                t, views[p] = alternative
                picks.points[p] = picks.origins[p] + t * picks.directions[p]
                picks.distance[p] = t
                relayered[p] = True
                snap_code[p] = "views"
        points = picks.points.copy()
        span = window_range(picks.crop_depth, rel.edge_px)[:, centre, centre]
        # Depth relative to the frame's typical depth (the expected-depth map's median, along the ray).
        typical = float(np.nanmedian(self.view_depth(frame))) if np.isfinite(self.view_depth(frame)).any() else np.nan
        far = (
            picks.distance
            * (picks.crop_depth[:, centre, centre] / np.maximum(picks.rendered_distance, 1e-12))
            / typical
        )
        features = pick_features(picks.spread, views, span, picks.cosine, picks.focal, far)
        along, lateral = rel.sigma_model.relative_sigmas(features)
        refused_rows = np.array([c is not None for c in codes], dtype=bool)
        points[refused_rows] = np.nan
        return CheckedPicks(
            points,
            raw,
            picks.directions,
            picks.distance,
            along * picks.distance,
            lateral * picks.distance,
            features,
            codes,
            snapped,
            uv + np.nan_to_num(snapped),
            snap_code,
            picks.alpha,
            free_space,
            relayered,
        )

    def _agreeing_layer(
        self, picks: SurfacePicks, p: int, frames: list[int], depths: np.ndarray, poses: np.ndarray
    ) -> tuple[float, float] | None:
        """``(distance, disagreement)`` of the layer of pick ``p`` other than its own that the nearby
        views agree on best (within ``max_views``; layers of ≥ 0.05 weight), else ``None``."""
        rel = self.reliability
        own = picks.distance[p]
        layers = [t for t, w in picks.layers[p] if w >= 0.05 and abs(t - own) > self.settings.layer_tolerance * own]
        if not layers or not frames:
            return None
        t = np.array(layers)
        candidates = picks.origins[p] + t[:, None] * picks.directions[p]
        disagreement, _ = view_disagreement(candidates, poses, self.camera.K, depths, rel.max_views_px_margin)
        if not np.isfinite(disagreement).any():
            return None
        best = int(np.nanargmin(disagreement))
        return (float(t[best]), float(disagreement[best])) if disagreement[best] <= rel.max_views else None

    def _crop_outside(self, frame: int, uv: np.ndarray) -> np.ndarray:
        """``[P, S, S]`` bool: the crop pixels that are specular or outside the field of view."""
        half = self.settings.context_px
        bad = self.specular(frame) | ~self.fov_mask
        H, W = bad.shape
        cols = np.floor(uv[:, 0]).astype(np.int64)[:, None] + np.arange(-half, half + 1)[None]
        rows = np.floor(uv[:, 1]).astype(np.int64)[:, None] + np.arange(-half, half + 1)[None]
        inside = ((rows >= 0) & (rows < H))[:, :, None] & ((cols >= 0) & (cols < W))[:, None, :]
        out = bad[np.clip(rows, 0, H - 1)[:, :, None], np.clip(cols, 0, W - 1)[:, None, :]]
        return out | ~inside

    def scale_variance(self, scale: Scale) -> float | None:
        """Squared relative 1σ of the run's scale: the calibration's own (``relative_sigma`` of
        ``calibration.json``, its two picks' σ) when the user calibrated; for the evaluation's scale
        the σ model's c_scale plus the alignment's own (``alignment_scale_variance``); else ``None``
        (the σ model's c_scale)."""
        if scale.source == "evaluate":
            own = alignment_scale_variance(evaluation_alignment(self.paths))
            return None if own is None else self.reliability.sigma_model.scale + own
        if scale.source != "calibration":
            return None
        relative = read_json(calibration_path(self.paths), "calibration").get("relative_sigma")
        return float(relative) ** 2 if isinstance(relative, (int, float)) and np.isfinite(relative) else None

    def measure_points(self, frame: int, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``arthrosplat.evaluate``'s ``MeasureFn``: points ``(p1 [P, 3], p2 [P, 3])``, run frame, nan where
        the pick was refused (``pick_checked``: the protocol goes through the same refusals)."""
        uv1 = np.asarray(uv1, dtype=np.float64).reshape(-1, 2)
        picks = self.pick_checked(frame, np.concatenate([uv1, np.asarray(uv2, dtype=np.float64).reshape(-1, 2)]))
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
        centre = self.pose(frame)[:3, 3]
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
        uv1 = np.asarray(uv1, dtype=np.float64).reshape(-1, 2)
        uv2 = np.asarray(uv2, dtype=np.float64).reshape(-1, 2)
        self.check_in_view(np.concatenate([uv1, uv2]))
        picks = self.pick_checked(frame, np.concatenate([uv1, uv2]))
        P = len(uv1)
        scale = self.scale
        p1, p2 = picks.points[:P], picks.points[P:]
        r1, r2 = picks.directions[:P], picks.directions[P:]
        s1, s2 = np.nan_to_num(picks.sigma_along[:P]), np.nan_to_num(picks.sigma_along[P:])
        l1, l2 = np.nan_to_num(picks.sigma_lateral[:P]), np.nan_to_num(picks.sigma_lateral[P:])
        euclid, euclid_sigma = euclidean_with_sigma(p1, p2, r1, r2, s1, s2, l1, l2)
        model = self.reliability.sigma_model
        scale_variance = self.scale_variance(scale)
        euclid_sigma = model.length_sigma(euclid_sigma, euclid, scale_variance)
        snapped_input = self.mapping.to_input(picks.uv)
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
                path = surface_geodesic(self.view_depth(frame), self.camera.K, self.pose(frame), p1[i], p2[i])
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
        """Append measurement records to ``RUN/ar/measurements.json`` (path vertices left out);
        returns them as stored (plain JSON values, so they compare equal to what is read back)."""
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        made_from = self.lineage("slam", "splat")
        new = jsonable(
            [
                {**{k: v for k, v in r.items() if k != "geodesic_path"}, "created": stamp, "lineage": made_from}
                for r in records
            ],
            nonfinite_as_null=True,
        )
        update_list(self.paths, self.paths.ar_dir / "measurements.json", "measurements", lambda saved: saved + new)
        return new

    def measurements(self) -> list[dict[str, Any]]:
        return load_list(self.paths.ar_dir / "measurements.json", "measurements")

    # --- calibration -------------------------------------------------------------------
    def calibrate(self, frame: int, uv1: Sequence[float], uv2: Sequence[float], length_mm: float) -> dict[str, Any]:
        """Set the scale from two input pixels whose surface points are ``length_mm`` apart; saved."""
        if not (length_mm > 0 and np.isfinite(length_mm)):
            raise ArthrosplatError(f"--length-mm must be a positive length, got {length_mm}")
        self.check_in_view(np.array([uv1, uv2], dtype=np.float64))
        # The same checks as a measurement: a scale taken across a depth edge would skew every length.
        picks = self.pick_checked(frame, np.array([uv1, uv2], dtype=np.float64))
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
        record = {
            "mm_per_unit": float(length_mm / d[0]),
            "length_mm": float(length_mm),
            "distance_units": float(d[0]),
            "distance_sigma_units": float(sigma[0]),
            "relative_sigma": relative_sigma,
            "frame": int(frame),
            "from": list(map(float, uv1)),
            "to": list(map(float, uv2)),
            "p1": picks.points[0].tolist(),
            "p2": picks.points[1].tolist(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "lineage": self.lineage("slam"),
        }
        with ar_lock(self.paths):
            write_json(calibration_path(self.paths), jsonable(record, nonfinite_as_null=True))
        return record

    def calibrate_points(self, p1: np.ndarray, p2: np.ndarray, length_mm: float, **context: Any) -> dict[str, Any]:
        """Set the scale from two world points (the viewer's picks) ``length_mm`` apart; saved."""
        d = float(np.linalg.norm(np.asarray(p2, float) - np.asarray(p1, float)))
        if not (length_mm > 0 and d > 0):
            raise ArthrosplatError("calibration needs a positive length and two distinct points")
        record = {
            "mm_per_unit": float(length_mm / d),
            "length_mm": float(length_mm),
            "distance_units": d,
            "p1": np.asarray(p1, float).tolist(),
            "p2": np.asarray(p2, float).tolist(),
            **context,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "lineage": self.lineage("slam"),
        }
        with ar_lock(self.paths):
            write_json(calibration_path(self.paths), jsonable(record, nonfinite_as_null=True))
        return record

    # --- labels --------------------------------------------------------------------------
    def labels(self) -> list[dict[str, Any]]:
        """The labels of ``labels.json``, after any interrupted commit was completed (``records.recover``)."""
        with ar_lock(self.paths):
            return load_list(self.paths.ar_dir / "labels.json", "labels")

    def label(self, name: str) -> dict[str, Any]:
        for record in self.labels():
            if record.get("name") == name:
                return record
        raise ArthrosplatError(f"no label {name!r} in {self.paths.ar_dir / 'labels.json'}")

    def working_mask(self, mask: np.ndarray) -> np.ndarray:
        """A user mask at the input's or the working resolution → working resolution ``[h, w]`` bool."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape == (self.mapping.native.height, self.mapping.native.width):
            return self.mapping.mask_to_working(mask)
        if mask.shape == (self.camera.height, self.camera.width):
            return mask
        raise ArthrosplatError(
            f"mask is {mask.shape[1]}x{mask.shape[0]}; expected the input's size "
            f"{self.mapping.native.width}x{self.mapping.native.height} or the working size "
            f"{self.camera.width}x{self.camera.height}"
        )

    def gaussians_for_mask(self, frame: int, mask_working: np.ndarray) -> np.ndarray:
        """Ids ``[M]`` of the visible Gaussians under a working-resolution mask of input frame ``frame``
        (the seed view's own selection, without 3D propagation)."""
        mask = self._prompt_mask(frame, mask_working)
        ids, _ = gaussians_under_mask(
            self.model, self.pose(frame), self.camera.K, self.camera.width, self.camera.height, mask
        )
        if len(ids) == 0:
            raise ArthrosplatError(f"no visible Gaussian lies under the mask on frame {frame}")
        return ids

    def _prompt_mask(self, frame: int, mask_working: np.ndarray) -> np.ndarray:
        mask = np.asarray(mask_working, dtype=bool) & self.fov_mask
        if not mask.any():
            raise ArthrosplatError(f"the annotation mask on frame {frame} is empty inside the field of view")
        return mask

    # --- 3D segmentation -------------------------------------------------------------------
    @cached_property
    def gaussian_graph(self):
        """The Gaussians' neighbour graph (``ar.segment3d.neighbour_graph``)."""
        from arthrosplat.ar.segment3d import neighbour_graph

        return neighbour_graph(self.model, self.segment_settings, self.gaussian_visibility[1])

    @cached_property
    def gaussian_visibility(self) -> tuple[np.ndarray, np.ndarray]:
        """``ar.segment3d.visibility`` from the keyframes (every registered frame, at most
        ``VISIBILITY_VIEWS`` of them evenly spaced, when the run has no sparse map):
        ``(seen [N], eye [N, 3])``."""
        from arthrosplat.ar.segment3d import visibility

        poses = None
        self._verify("slam")
        if (self.paths.sparse_dir / "images.bin").is_file():
            from arthrosplat.slam import load_sparse_map

            poses = load_sparse_map(self.paths).T_world_cam
        if poses is None or len(poses) == 0:
            poses = self.trajectory[1]
        if len(poses) > VISIBILITY_VIEWS:
            poses = poses[np.round(np.linspace(0, len(poses) - 1, VISIBILITY_VIEWS)).astype(int)]
        return visibility(self.model, poses, self.camera.K, self.camera.width, self.camera.height, self.fov_mask)

    def view_constraint(
        self,
        frame: int,
        trimap: np.ndarray,
        kind: str,
        weight: float = 1.0,
        T_world_cam: np.ndarray | None = None,
        K: np.ndarray | None = None,
    ) -> dict[str, Any]:
        """A prompt on one view: ``trimap [h, w]`` uint8 (255 the structure, 0 not it, 128 no word).

        The view is registered frame ``frame`` at working resolution, or any camera
        (``T_world_cam``, ``K`` of the trimap's size: the viewer's browser view).
        """
        T = self.pose(frame) if T_world_cam is None else np.asarray(T_world_cam, np.float64)
        K = self.camera.K if K is None else np.asarray(K, np.float64)
        return {
            "frame": int(frame),
            "kind": kind,
            "weight": float(weight),
            "T_world_cam": T,
            "K": K,
            "trimap": np.asarray(trimap, np.uint8),
        }

    def mask_trimap(self, mask_working: np.ndarray, frame: int) -> np.ndarray:
        """A whole-frame prompt: the mask is the structure, the rest of the field of view is not."""
        mask = self._prompt_mask(frame, mask_working)
        return np.where(mask, 255, np.where(self.fov_mask, 0, 128)).astype(np.uint8)

    def solve_label(
        self,
        views: Sequence[dict[str, Any]],
        hard_fg: np.ndarray | Sequence[int] = (),
        hard_bg: np.ndarray | Sequence[int] = (),
    ) -> np.ndarray:
        """The 3D label ``[N]`` bool from view constraints and hard seeds (Gaussian ids)."""
        from arthrosplat.ar.segment3d import Evidence, segment, view_evidence

        evidence = Evidence.empty(len(self.model))
        for view in views:
            trimap = view["trimap"]
            h, w = trimap.shape
            fg, bg = view_evidence(
                self.model,
                view["T_world_cam"][None],
                view["K"],
                w,
                h,
                (trimap == 255)[None],
                (trimap == 0)[None],
                np.array([view["weight"]]),
            )
            evidence.fg += fg
            evidence.bg += bg
        evidence.hard_fg[np.asarray(hard_fg, dtype=np.int64)] = True
        evidence.hard_bg[np.asarray(hard_bg, dtype=np.int64)] = True
        evidence.hard_fg &= ~evidence.hard_bg  # the later word (a removal) wins
        return segment(
            self.model, evidence, self.gaussian_visibility[0], graph=self.gaussian_graph, settings=self.segment_settings
        )

    def label_views(self, record: dict[str, Any]) -> list[dict[str, Any]]:
        """The stored view constraints of a label, trimaps loaded."""
        from arthrosplat.io import read_image

        views = []
        for view in record.get("views", []):
            trimap = read_image(self.paths.inside(view["trimap"]), grayscale=True)
            views.append(
                {
                    **view,
                    "T_world_cam": np.asarray(view["T_world_cam"], np.float64),
                    "K": np.asarray(view["K"], np.float64),
                    "trimap": trimap,
                }
            )
        return views

    def segment_label(
        self,
        name: str,
        frame: int,
        *,
        view: dict[str, Any] | None = None,
        add_ids: np.ndarray | Sequence[int] = (),
        remove_ids: np.ndarray | Sequence[int] = (),
        replace: bool = False,
        prompt: dict[str, Any] | None = None,
        mask_pixels: int | None = None,
        save: bool = True,
    ) -> dict[str, Any]:
        """Create or refine label ``name``: its stored prompts plus ``view`` (a :meth:`view_constraint`)
        and hard seeds ``add_ids`` / ``remove_ids``, segmented in 3D and saved in ``labels.json``.

        Trimaps go to ``RUN/ar/prompts/NAME/``, named by their content (a killed edit leaves the
        stored label's own trimaps untouched); the label keeps every prompt, so each edit re-solves
        the whole label (``replace`` starts afresh). ``save=False`` returns the record without
        writing ``labels.json``: :meth:`export_label` commits it together with its masks.
        """
        check_name(name)
        existing = None if replace else next((r for r in self.labels() if r.get("name") == name), None)
        if existing is not None:
            self.label_ids(existing)
        views = self.label_views(existing) if existing is not None else []
        stored = list(existing.get("views", [])) if existing is not None else []
        hard_fg = set(existing.get("hard_fg", [])) if existing is not None else set()
        hard_bg = set(existing.get("hard_bg", [])) if existing is not None else set()
        hard_fg = (hard_fg - set(map(int, remove_ids))) | set(map(int, add_ids))
        hard_bg = (hard_bg - set(map(int, add_ids))) | set(map(int, remove_ids))
        if view is not None:
            folder = self.paths.ar_dir / "prompts" / name
            number = len(stored) if existing is not None else 0
            content = hashlib.blake2b(np.ascontiguousarray(view["trimap"]).tobytes(), digest_size=4).hexdigest()
            relative = (folder / f"{number:03d}_{view['kind']}_{int(view['frame']):06d}_{content}.png").relative_to(
                self.paths.root
            )
            with ar_lock(self.paths):
                write_image(self.paths.inside(relative), view["trimap"])
            views.append(view)
            stored.append({k: v for k, v in view.items() if k != "trimap"} | {"trimap": str(relative)})
        if not views and not hard_fg:
            raise ArthrosplatError(f"label {name!r} has no prompt yet: give --mask, --box or --points first")
        label = self.solve_label(views, np.array(sorted(hard_fg), np.int64), np.array(sorted(hard_bg), np.int64))
        ids = np.nonzero(label)[0]
        if len(ids) == 0:
            raise ArthrosplatError(f"label {name!r} came out empty: the prompts select nothing")
        edits = list(existing.get("edits", [])) if existing is not None else []
        if existing is not None and prompt:
            edits.append({"frame": int(frame), **prompt})
        record = self.add_label(
            name,
            existing["frame"] if existing is not None else frame,
            ids,
            prompt=existing["prompt"] if existing is not None else prompt,
            color=existing.get("color") if existing is not None else None,
            mask_pixels=existing.get("mask_pixels") if existing is not None else mask_pixels,
            views=stored,
            hard_fg=sorted(hard_fg),
            hard_bg=sorted(hard_bg),
            edits=edits,
            method="segment3d",
            save=save,
        )
        return record

    def click_edit(
        self, name: str, frame: int, uv_input: np.ndarray, *, add: bool, save: bool = True
    ) -> dict[str, Any]:
        """``--add`` / ``--remove`` clicks on ``frame``: the visible Gaussians under them become hard
        foreground / background seeds of label ``name``, which is re-solved with all its prompts (the
        cut carries the click over the part it lies on, up to the part's creases)."""
        uv = self.mapping.to_working(np.asarray(uv_input, np.float64).reshape(-1, 2))
        prompt = {"add" if add else "remove": np.asarray(uv_input, float).reshape(-1, 2).tolist()}
        return self.click_edit_view(
            name,
            frame,
            self.pose(frame),
            self.camera.K,
            self.camera.width,
            self.camera.height,
            uv,
            add=add,
            prompt=prompt,
            save=save,
        )

    def click_edit_view(
        self,
        name: str,
        frame: int,
        T_world_cam: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        uv: np.ndarray,
        *,
        add: bool,
        prompt: dict[str, Any] | None = None,
        save: bool = True,
    ) -> dict[str, Any]:
        """:meth:`click_edit` on any view (the viewer's browser camera): clicks ``uv [P, 2]`` in its pixels."""
        from arthrosplat.ar.segment3d import click_gaussians

        self.label(name)
        ids = click_gaussians(self.model, T_world_cam, K, width, height, uv)
        prompt = prompt or {"add" if add else "remove": np.asarray(uv, float).reshape(-1, 2).tolist(), "view": "viewer"}
        return self.segment_label(
            name, frame, add_ids=ids if add else (), remove_ids=() if add else ids, prompt=prompt, save=save
        )

    def add_label(
        self,
        name: str,
        frame: int,
        ids: np.ndarray,
        *,
        prompt: dict[str, Any] | None = None,
        color: Sequence[int] | None = None,
        mask_pixels: int | None = None,
        save: bool = True,
        **extra: Any,
    ) -> dict[str, Any]:
        """Store (or replace) label ``name`` = Gaussians ``ids`` in ``labels.json`` (``extra``: the
        3D segmentation's stored prompts); ``save=False`` only makes the record (see :meth:`export_label`).

        Each version of a label has a ``revision`` one above the one it replaces: the newer of the
        label in ``labels.json`` and the one committed with its masks wins (``records.recover``).
        """
        check_name(name)
        fields = {
            "name": name,
            "frame": int(frame),
            "prompt": prompt or {},
            "mask_pixels": mask_pixels,
            "n_gaussians_model": len(self.model),
            "gaussians": np.asarray(ids, dtype=np.int64).tolist(),
            **extra,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "lineage": self.lineage("splat"),
        }

        def replace(saved: list[dict[str, Any]]) -> list[dict[str, Any]]:
            labels = [r for r in saved if r.get("name") != name]
            before = next((r for r in saved if r.get("name") == name), {})
            chosen = color
            if chosen is None:
                used = {tuple(r.get("color", ())) for r in labels}
                chosen = next((c for c in PALETTE if c not in used), PALETTE[len(labels) % len(PALETTE)])
            revision = int(before.get("revision", 0)) + 1
            return [*labels, {"name": name, "color": [int(c) for c in chosen], **fields, "revision": revision}]

        if not save:
            return replace(self.labels())[-1]
        return update_list(self.paths, self.paths.ar_dir / "labels.json", "labels", replace)[-1]

    def label_ids(self, record: dict[str, Any]) -> np.ndarray:
        """The Gaussian ids ``[M]`` of a label, refused when the model was retrained since it was made."""
        ids = np.asarray(record.get("gaussians", []), dtype=np.int64)
        problem = lineage_problem(self.paths, record.get("lineage"), f"label {record.get('name')!r}")
        if problem is not None:
            raise ArthrosplatError(f"{problem}: its Gaussian ids do not name the same surface; annotate it again")
        if record.get("n_gaussians_model") not in (None, len(self.model)) or (
            len(ids) and ids.max() >= len(self.model)
        ):
            raise ArthrosplatError(
                f"label {record.get('name')!r} was made on a model with {record.get('n_gaussians_model')} Gaussians; "
                f"splat.ply now has {len(self.model)}: annotate it again"
            )
        return ids

    def render_label(
        self, ids: np.ndarray, frames: np.ndarray | None = None, *, refine: bool | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Masks of a label (Gaussian ``ids``) in registered frames: ``(frames [F], masks [F, h, w] bool)``.

        A pixel is the label's where most of its rendered weight is (so a structure or instrument
        of the model in front hides it); ``refine`` (default ``self.refine_edges``) snaps each mask
        to its frame's edges (``annotate.refine_edges``).
        """
        indices, coverage = self.label_coverage(ids, frames)
        return indices, self.label_masks(indices, coverage, refine=refine)

    def label_coverage(self, ids: np.ndarray, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The label's share of each pixel's rendered weight: ``(frames [F], coverage [F, h, w] float 0..1)``
        in the registered frames ``frames`` (default all); where it is neither near 0 nor near 1 the
        model is unsure (``annotate.uncertain_band``)."""
        indices, poses = self.trajectory
        if frames is not None:
            keep = np.isin(indices, np.asarray(frames, dtype=np.int64))
            indices, poses = indices[keep], poses[keep]
        member = np.zeros(len(self.model), dtype=np.float32)
        member[np.asarray(ids, dtype=np.int64)] = 1.0
        coverage = render_coverage(self.model, member, poses, self.camera.K, self.camera.width, self.camera.height)
        return indices, coverage

    def label_masks(self, indices: np.ndarray, coverage: np.ndarray, *, refine: bool | None = None) -> np.ndarray:
        """:meth:`render_label`'s masks ``[F, h, w]`` bool from :meth:`label_coverage`'s ``(indices, coverage)``."""
        if self.refine_edges if refine is None else refine:
            masks = (
                np.stack(
                    [refine_edges(self.frame_image(int(i)), c, valid=self.fov_mask) for i, c in zip(indices, coverage)]
                )
                if len(indices)
                else coverage > 0.5
            )
        else:
            masks = coverage >= 0.5
        return masks & self.fov_mask[None]

    def export_label(self, name: str, *, video: bool = True, record: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write ``RUN/annotations/NAME/%06d.png`` for every registered frame, ``visibility.json`` and ``overlay.mp4``.

        ``visibility.json``: per frame the label's visible pixels and the pixels where it lies behind
        something else (its own silhouette minus its mask), and ``state``: ``visible``,
        ``occluded`` (in view but wholly hidden) or ``out of view``; ``confidence``, ``image_agreement``,
        ``uncertain_px`` (``ar.label_check.frame_confidence``); the summary names ``suggested_click_frame``.

        ``record``: a label not saved yet (``segment_label(save=False)``), default the stored one.
        Everything is computed first (the video encoded outside the run folder); then, under the AR
        lock, the folder is swapped in whole (its ``label.json`` holds the record) and the record
        goes into ``labels.json``: the swap is the commit, and ``records.recover`` completes a
        commit killed before ``labels.json`` caught up, so the label and its masks always agree.
        """
        import shutil
        import tempfile

        from arthrosplat.io import atomic_dir
        from arthrosplat.progress import progress_bar

        record = self.label(name) if record is None else record
        ids = self.label_ids(record)
        indices, coverage = self.label_coverage(ids)
        masks = self.label_masks(indices, coverage)
        _, poses = self.trajectory
        silhouettes = label_silhouettes(
            self.model, ids, poses, self.camera.K, self.camera.width, self.camera.height, valid=self.fov_mask
        )
        folder = self.paths.inside(self.paths.annotations_dir.relative_to(self.paths.root) / check_name(name))
        rows = []
        for index, mask, silhouette, cov in zip(indices, masks, silhouettes, coverage):
            visible, hidden = int(mask.sum()), int((silhouette & ~mask).sum())
            state = "visible" if visible else ("occluded" if hidden else "out of view")
            row = {"frame": int(index), "visible_px": visible, "occluded_px": hidden, "state": state}
            rows.append(row | frame_confidence(self.frame_image(int(index)), cov, self.fov_mask))  # ar.label_check
        summary = {
            "name": name,
            "frames": int(len(indices)),
            "folder": str(folder),
            "mean_coverage": float(masks.mean()) if len(masks) else 0.0,
            "frames_visible": sum(r["state"] == "visible" for r in rows),
            "frames_occluded": sum(r["state"] == "occluded" for r in rows),
            "suggested_click_frame": (suggest_click_frame(rows) or {}).get("frame"),
            "lineage": record.get("lineage"),
        }
        with tempfile.TemporaryDirectory(prefix="arthrosplat-overlay-") as scratch:
            overlay = None
            if video and len(indices):
                overlay = self.write_overlay_video(
                    Path(scratch) / "overlay.mp4", {name: (indices, masks)}, {name: record["color"]}
                )
            with ar_lock(self.paths):
                with atomic_dir(folder) as tmp:
                    for index, mask in progress_bar(
                        zip(indices, masks), total=len(indices), desc=f"masks {name}", unit="frame"
                    ):
                        write_image(tmp / f"{int(index):06d}.png", mask.astype(np.uint8) * 255)
                    write_json(tmp / "visibility.json", rows)
                    write_json(tmp / "label.json", jsonable({**summary, "label": record}, nonfinite_as_null=True))
                    if overlay is not None:
                        shutil.copyfile(overlay, tmp / "overlay.mp4")
                update_list(
                    self.paths,
                    self.paths.ar_dir / "labels.json",
                    "labels",
                    lambda saved: [r for r in saved if r.get("name") != name] + [record],
                )
        if overlay is not None:
            summary["overlay"] = str(folder / "overlay.mp4")
        log.info("label %s: %d masks in %s", name, len(indices), folder)
        return summary

    def write_overlay_video(
        self,
        path: Path,
        label_masks_by_name: dict[str, tuple[np.ndarray, np.ndarray]],
        colors: dict[str, Sequence[int]] | None = None,
    ) -> Path:
        """The input frames with the labels' masks and the landmarks drawn, as an MP4 at the run's fps
        (``colors``: a label's colour by name, for labels not in ``labels.json`` yet)."""
        from arthrosplat.ingest import read_frames_index
        from arthrosplat.video import write_video

        indices, poses = self.trajectory
        fps = float(read_frames_index(self.paths).get("fps", 25.0))
        colors = {**{r["name"]: r["color"] for r in self.labels()}, **(colors or {})}
        marks = self.landmarks()
        if marks:
            uv, visible = self.project_landmarks(marks, poses)
        lookup = {name: dict(zip(map(int, fr), ms)) for name, (fr, ms) in label_masks_by_name.items()}

        def frames():
            for row, index in enumerate(indices):
                image = self.frame_image(int(index))
                layers = [(lookup[n][int(index)], colors.get(n, PALETTE[0])) for n in lookup if int(index) in lookup[n]]
                markers = (
                    [
                        (uv[row, j, 0], uv[row, j, 1], m.get("color", (255, 255, 0)), m["name"])
                        for j, m in enumerate(marks)
                        if visible[row, j]
                    ]
                    if marks
                    else []
                )
                out = overlay(image, layers, markers)
                H, W = out.shape[:2]
                yield np.pad(out, ((0, H % 2), (0, W % 2), (0, 0)))

        write_video(path, frames(), fps)
        return path

    def annotate_mask(
        self, seed_frame: int, seed_mask: np.ndarray, clicks: Sequence[tuple[int, float, float, bool]] = ()
    ) -> dict[int, np.ndarray]:
        """``arthrosplat.evaluate``'s ``AnnotateFn`` (and, with ``clicks``, its ``CorrectFn``): seed
        mask (input resolution) → masks of every registered frame at the input resolution.

        ``clicks``: ``(frame, u, v, add)`` in input pixels, applied as ``--add`` / ``--remove``
        would be (hard seeds on the visible Gaussians under them). Nothing is saved.
        """
        from arthrosplat.ar.segment3d import click_gaussians

        mask = self.working_mask(seed_mask)
        view = self.view_constraint(seed_frame, self.mask_trimap(mask, seed_frame), "seed")
        seeds: dict[bool, list[np.ndarray]] = {True: [np.zeros(0, np.int64)], False: [np.zeros(0, np.int64)]}
        for frame, u, v, add in clicks:
            uv = self.mapping.to_working(np.array([[u, v]], dtype=np.float64))
            seeds[bool(add)].append(
                click_gaussians(self.model, self.pose(frame), self.camera.K, self.camera.width, self.camera.height, uv)
            )
        ids = np.nonzero(self.solve_label([view], np.concatenate(seeds[True]), np.concatenate(seeds[False])))[0]
        indices, masks = self.render_label(ids)
        return {int(i): self.mapping.mask_to_input(m) for i, m in zip(indices, masks)}

    # --- landmarks -----------------------------------------------------------------------
    def landmarks(self) -> list[dict[str, Any]]:
        return load_list(self.paths.ar_dir / "landmarks.json", "landmarks")

    def add_landmark(
        self, name: str, point: np.ndarray, *, sigma: float | None = None, **context: Any
    ) -> dict[str, Any]:
        """Store (or replace) landmark ``name`` at world point ``point [3]`` in ``landmarks.json``."""
        check_name(name)
        made_from = self.lineage("slam")
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

        def replace(saved: list[dict[str, Any]]) -> list[dict[str, Any]]:
            marks = [m for m in saved if m.get("name") != name]
            record = {
                "name": name,
                "point": np.asarray(point, float).reshape(3).tolist(),
                "sigma": sigma,
                "color": list(PALETTE[(len(marks) + 2) % len(PALETTE)]),
                **context,
                "created": stamp,
                "lineage": made_from,
            }
            return [*marks, record]

        marks = update_list(self.paths, self.paths.ar_dir / "landmarks.json", "landmarks", replace)
        return marks[-1]

    def landmark_at(self, name: str, frame: int, uv: Sequence[float]) -> dict[str, Any]:
        """Pick the surface at input pixel ``uv`` of ``frame`` and store it as landmark ``name``."""
        self.check_in_view(np.asarray(uv, dtype=np.float64).reshape(1, 2))
        picks = self.pick(frame, np.asarray(uv, dtype=np.float64).reshape(1, 2))
        if not picks.valid[0]:
            raise ArthrosplatError(f"no surface at pixel {tuple(uv)} of frame {frame}")
        return self.add_landmark(
            name, picks.points[0], sigma=float(np.nan_to_num(picks.sigma[0])), frame=int(frame), uv=list(map(float, uv))
        )

    def project_landmarks(self, marks: Sequence[dict[str, Any]], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Working-pixel positions ``[F, L, 2]`` and visibility ``[F, L]`` of landmark records ``marks``
        in views ``T_world_cam [F, 4, 4]`` (:func:`arthrosplat.ar.annotate.project_landmarks`, each
        landmark's own σ widening its depth test)."""
        points = np.array([m["point"] for m in marks], dtype=np.float64).reshape(-1, 3)
        sigmas = np.array([float(m.get("sigma") or 0.0) for m in marks])
        return project_landmarks(
            self.model, points, poses, self.camera.K, self.camera.width, self.camera.height, sigmas=sigmas
        )

    def landmark_tracks(self) -> dict[str, Any]:
        """Every landmark projected into every registered frame: input pixel positions and visibility."""
        marks = self.landmarks()
        indices, poses = self.trajectory
        if not marks:
            return {"frames": indices.tolist(), "landmarks": {}}
        uv, visible = self.project_landmarks(marks, poses)
        tracks = {}
        for j, m in enumerate(marks):
            input_uv = self.mapping.to_input(uv[:, j])
            tracks[m["name"]] = {
                "uv": np.where(visible[:, j, None], input_uv, np.nan).tolist(),
                "visible": visible[:, j].tolist(),
            }
        return {"frames": indices.tolist(), "landmarks": tracks}


def _replace(picks: SurfacePicks, row: int, other: SurfacePicks, other_row: int) -> None:
    """Put ``other``'s pick ``other_row`` into ``picks`` at ``row`` (a snap), array by array."""
    for name in (
        "points",
        "sigma",
        "origins",
        "directions",
        "distance",
        "rendered_distance",
        "alpha",
        "neighbours",
        "spread",
        "cosine",
        "crop_depth",
        "crop_alpha",
        "focal",
    ):
        getattr(picks, name)[row] = getattr(other, name)[other_row]
    picks.gaussians[row] = other.gaussians[other_row]
    picks.layers[row] = other.layers[other_row]
