"""The AR tools on one run folder: ``ArRun`` loads the model, poses and cameras once and answers
measurement, calibration, annotation and landmark requests in the input's pixel coordinates,
persisting what they produce as JSON in ``RUN/ar/`` (``calibration.json``, ``measurements.json``,
``landmarks.json``, ``labels.json``) and masks in ``RUN/annotations/NAME/``.

``ArRun`` is a facade: the run's :class:`~arthrosplat.ar.context.RunContext` (what is loaded once)
with the tools on it, each in its own module and usable alone: ``picks`` (``ar.pick_check``: checked
picking), ``measures`` (``ar.measurements``: measurements, the scale, its calibration),
``label_tools`` (``ar.labels``: labels from prompts, their masks), ``exports`` (``ar.label_export``:
a label's mask folder, overlay videos), ``landmark_tools`` (``ar.landmarks``) and ``store``
(``ar.store.RecordStore``: the one writer of the records, stamped).

The CLI, the viewer and the evaluation (``measure_points``, ``annotate_mask`` have the
signatures of ``arthrosplat.evaluate``'s ``MeasureFn`` and ``AnnotateFn``) all go through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.ar.context import RunContext
from arthrosplat.ar.label_export import LabelExport
from arthrosplat.ar.labels import LabelTools
from arthrosplat.ar.landmarks import LandmarkTools
from arthrosplat.ar.measure import Scale
from arthrosplat.ar.measurements import MeasureTools
from arthrosplat.ar.pick_check import PickChecker
from arthrosplat.ar.picking import PickSettings, SurfacePicks
from arthrosplat.ar.segment3d import SegmentSettings
from arthrosplat.ar.store import RecordStore
from arthrosplat.ar.uncertainty import CheckedPicks, ReliabilitySettings
from arthrosplat.run import RunPaths

Record = dict[str, Any]
PairRow = tuple[int, float, float, float, float]


class ArRun(RunContext):
    """AR tools bound to a finished run (``splat.ply``, trajectory, ingest artefacts); the arguments are
    :class:`~arthrosplat.ar.context.RunContext`'s (the run folder, the torch device, how picks are made
    and judged, the 3D segmentation's weights, whether label masks snap to the frames' edges)."""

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
        super().__init__(
            paths,
            device=device,
            settings=settings,
            reliability=reliability,
            segment_settings=segment_settings,
            refine_edges=refine_edges,
        )
        self.store = RecordStore(paths)
        self.picks = PickChecker(self)
        self.measures = MeasureTools(self, self.picks, self.store)
        self.label_tools = LabelTools(self, self.store)
        self.landmark_tools = LandmarkTools(self, self.picks, self.store)
        self.exports = LabelExport(self, self.label_tools, self.landmark_tools)

    def lineage(self, *stages: str) -> dict[str, str]:
        """``{stage: digest}`` of the finished ones of ``stages`` (``RecordStore.lineage``)."""
        return self.store.lineage(*stages)

    # --- checked picking (ar.pick_check) --------------------------------------------------
    def check_in_view(self, uv_input: np.ndarray) -> None:
        """Refuse input pixels outside the image or the field of view (``PickChecker.check_in_view``)."""
        self.picks.check_in_view(uv_input)

    def pick(self, frame: int, uv_input: np.ndarray) -> SurfacePicks:
        """Visible surface points at input pixels, unchecked (``PickChecker.pick``)."""
        return self.picks.pick(frame, uv_input)

    def pick_checked(self, frame: int, uv_input: np.ndarray) -> CheckedPicks:
        """Judged picks: answered (perhaps snapped) with a σ, or refused (``PickChecker.pick_checked``)."""
        return self.picks.pick_checked(frame, uv_input)

    # --- measurement and calibration (ar.measurements) ------------------------------------
    @property
    def scale(self) -> Scale:
        """The run's scale, refused when made from another SLAM result (``MeasureTools.scale``)."""
        return self.measures.scale

    def scale_variance(self, scale: Scale) -> float | None:
        """Squared relative 1σ of the run's scale (``MeasureTools.scale_variance``)."""
        return self.measures.scale_variance(scale)

    def measure_points(self, frame: int, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``arthrosplat.evaluate``'s ``MeasureFn`` (``MeasureTools.measure_points``)."""
        return self.measures.measure_points(frame, uv1, uv2)

    def measure(self, frame: int, uv1: np.ndarray, uv2: np.ndarray, *, geodesic: bool = True) -> list[Record]:
        """Measure pairs of input pixels on one frame, one JSON-ready dict each (``MeasureTools.measure``)."""
        return self.measures.measure(frame, uv1, uv2, geodesic=geodesic)

    def measure_rows(self, rows: Sequence[PairRow], *, geodesic: bool = True) -> list[Record]:
        """Measure ``[frame, u1, v1, u2, v2]`` rows, results in row order (``MeasureTools.measure_rows``)."""
        return self.measures.measure_rows(rows, geodesic=geodesic)

    def save_measurements(self, records: Sequence[Record]) -> list[Record]:
        """Append measurements to ``measurements.json`` (``MeasureTools.save_measurements``)."""
        return self.measures.save_measurements(records)

    def measurements(self) -> list[Record]:
        """The stored measurements."""
        return self.measures.measurements()

    def calibrate(self, frame: int, uv1: Sequence[float], uv2: Sequence[float], length_mm: float) -> Record:
        """Set the scale from two input pixels ``length_mm`` apart (``MeasureTools.calibrate``)."""
        return self.measures.calibrate(frame, uv1, uv2, length_mm)

    def calibrate_points(self, p1: np.ndarray, p2: np.ndarray, length_mm: float, **context: Any) -> Record:
        """Set the scale from two world points ``length_mm`` apart (``MeasureTools.calibrate_points``)."""
        return self.measures.calibrate_points(p1, p2, length_mm, **context)

    # --- labels (ar.labels, ar.label_export) ---------------------------------------------
    def labels(self) -> list[Record]:
        """The stored labels, an interrupted commit completed first (``LabelTools.labels``)."""
        return self.label_tools.labels()

    def label(self, name: str) -> Record:
        """The stored label ``name`` (``LabelTools.label``)."""
        return self.label_tools.label(name)

    def working_mask(self, mask: np.ndarray) -> np.ndarray:
        """A mask at the input's or the working size → working size (``LabelTools.working_mask``)."""
        return self.label_tools.working_mask(mask)

    def gaussians_for_mask(self, frame: int, mask_working: np.ndarray) -> np.ndarray:
        """The visible Gaussians under a mask of one frame (``LabelTools.gaussians_for_mask``)."""
        return self.label_tools.gaussians_for_mask(frame, mask_working)

    def view_constraint(
        self, frame: int, trimap: np.ndarray, kind: str, weight: float = 1.0, T_world_cam: Any = None, K: Any = None
    ) -> Record:
        """A prompt on one view, registered frame ``frame`` or any camera (``LabelTools.view_constraint``)."""
        return self.label_tools.view_constraint(frame, trimap, kind, weight, T_world_cam, K)

    def mask_trimap(self, mask_working: np.ndarray, frame: int) -> np.ndarray:
        """A whole-frame prompt from a mask (``LabelTools.mask_trimap``)."""
        return self.label_tools.mask_trimap(mask_working, frame)

    def solve_label(self, views: Sequence[Record], hard_fg: Any = (), hard_bg: Any = ()) -> np.ndarray:
        """The 3D label ``[N]`` bool from view constraints and hard seeds (``LabelTools.solve_label``)."""
        return self.label_tools.solve_label(views, hard_fg, hard_bg)

    def label_views(self, record: Record) -> list[Record]:
        """A label's stored view constraints, trimaps loaded (``LabelTools.label_views``)."""
        return self.label_tools.label_views(record)

    def segment_label(self, name: str, frame: int, **options: Any) -> Record:
        """Create or refine label ``name`` and save it (``LabelTools.segment_label``, whose keywords these are)."""
        return self.label_tools.segment_label(name, frame, **options)

    def click_edit(self, name: str, frame: int, uv_input: np.ndarray, *, add: bool, save: bool = True) -> Record:
        """``--add`` / ``--remove`` clicks on ``frame`` (``LabelTools.click_edit``)."""
        return self.label_tools.click_edit(name, frame, uv_input, add=add, save=save)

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
        prompt: Record | None = None,
        save: bool = True,
    ) -> Record:
        """:meth:`click_edit` on any view, clicks ``uv`` in its pixels (``LabelTools.click_edit_view``)."""
        return self.label_tools.click_edit_view(
            name, frame, T_world_cam, K, width, height, uv, add=add, prompt=prompt, save=save
        )

    def add_label(self, name: str, frame: int, ids: np.ndarray, **fields: Any) -> Record:
        """Store (or replace) label ``name`` = Gaussians ``ids`` (``LabelTools.add_label``)."""
        return self.label_tools.add_label(name, frame, ids, **fields)

    def label_ids(self, record: Record) -> np.ndarray:
        """A label's Gaussian ids, refused for another model (``LabelTools.label_ids``)."""
        return self.label_tools.label_ids(record)

    def render_label(
        self, ids: np.ndarray, frames: np.ndarray | None = None, *, refine: bool | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(frames [F], masks [F, h, w] bool)`` of a label (``LabelTools.render_label``)."""
        return self.label_tools.render_label(ids, frames, refine=refine)

    def label_coverage(self, ids: np.ndarray, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The label's share of each pixel's weight (``LabelTools.label_coverage``)."""
        return self.label_tools.label_coverage(ids, frames)

    def label_masks(self, indices: np.ndarray, coverage: np.ndarray, *, refine: bool | None = None) -> np.ndarray:
        """Masks from :meth:`label_coverage` (``LabelTools.label_masks``)."""
        return self.label_tools.label_masks(indices, coverage, refine=refine)

    def annotate_mask(
        self, seed_frame: int, seed_mask: np.ndarray, clicks: Sequence[Any] = ()
    ) -> dict[int, np.ndarray]:
        """``arthrosplat.evaluate``'s ``AnnotateFn`` / ``CorrectFn`` (``LabelTools.annotate_mask``)."""
        return self.label_tools.annotate_mask(seed_frame, seed_mask, clicks)

    def export_label(self, name: str, *, video: bool = True, record: Record | None = None) -> Record:
        """Commit label ``name`` with its masks in ``RUN/annotations/NAME/`` (``LabelExport.export_label``)."""
        return self.exports.export_label(name, video=video, record=record)

    def write_overlay_video(self, path: Path, label_masks_by_name: dict[str, Any], colors: Any = None) -> Path:
        """The frames with labels and landmarks drawn, as an MP4 (``LabelExport.write_overlay_video``)."""
        return self.exports.write_overlay_video(path, label_masks_by_name, colors)

    # --- landmarks (ar.landmarks) ----------------------------------------------------------
    def landmarks(self) -> list[Record]:
        """The stored landmarks."""
        return self.landmark_tools.landmarks()

    def add_landmark(self, name: str, point: np.ndarray, *, sigma: float | None = None, **context: Any) -> Record:
        """Store (or replace) landmark ``name`` at world point ``point`` (``LandmarkTools.add_landmark``)."""
        return self.landmark_tools.add_landmark(name, point, sigma=sigma, **context)

    def landmark_at(self, name: str, frame: int, uv: Sequence[float]) -> Record:
        """Pick the surface at input pixel ``uv`` and store it as a landmark (``LandmarkTools.landmark_at``)."""
        return self.landmark_tools.landmark_at(name, frame, uv)

    def project_landmarks(self, marks: Sequence[Record], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Working pixels ``[F, L, 2]`` and visibility ``[F, L]`` (``LandmarkTools.project_landmarks``)."""
        return self.landmark_tools.project_landmarks(marks, poses)

    def landmark_tracks(self) -> Record:
        """Every landmark in every registered frame (``LandmarkTools.landmark_tracks``)."""
        return self.landmark_tools.landmark_tracks()
