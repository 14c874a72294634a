"""A label's masks as files: ``RUN/annotations/NAME/`` (a mask per registered frame, ``visibility.json``,
``label.json``, ``overlay.mp4``) committed in one swap together with the label's record, and overlay
videos of the frames with the labels and landmarks drawn.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.ar.annotate import PALETTE, label_silhouettes, overlay
from arthrosplat.ar.context import RunContext
from arthrosplat.ar.label_check import frame_confidence, suggest_click_frame
from arthrosplat.ar.labels import LabelTools
from arthrosplat.ar.landmarks import LandmarkTools
from arthrosplat.ar.records import ar_lock
from arthrosplat.ar.store import check_name
from arthrosplat.io import jsonable, write_image, write_json

# The messages of the AR tools keep the logger name they have always had (log filters, output identity).
log = logging.getLogger("arthrosplat.ar.session")


class LabelExport:
    """Writes the labels of ``labels`` (with ``landmarks`` drawn on the videos) for the run of ``context``."""

    def __init__(self, context: RunContext, labels: LabelTools, landmarks: LandmarkTools) -> None:
        self.context = context
        self.labels = labels
        self.landmarks = landmarks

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

        run = self.context
        record = self.labels.label(name) if record is None else record
        ids = self.labels.label_ids(record)
        indices, coverage = self.labels.label_coverage(ids)
        masks = self.labels.label_masks(indices, coverage)
        _, poses = run.trajectory
        silhouettes = label_silhouettes(
            run.model,
            ids,
            poses,
            run.camera.K,
            run.camera.width,
            run.camera.height,
            valid=run.fov_mask,
        )
        folder = run.paths.inside(run.paths.annotations_dir.relative_to(run.paths.root) / check_name(name))
        rows = []
        for index, mask, silhouette, cov in zip(indices, masks, silhouettes, coverage):
            visible, hidden = int(mask.sum()), int((silhouette & ~mask).sum())
            state = "visible" if visible else ("occluded" if hidden else "out of view")
            row = {"frame": int(index), "visible_px": visible, "occluded_px": hidden, "state": state}
            rows.append(row | frame_confidence(run.frame_image(int(index)), cov, run.fov_mask))  # ar.label_check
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
            with ar_lock(run.paths):
                with atomic_dir(folder) as tmp:
                    for index, mask in progress_bar(
                        zip(indices, masks), total=len(indices), desc=f"masks {name}", unit="frame"
                    ):
                        write_image(tmp / f"{int(index):06d}.png", mask.astype(np.uint8) * 255)
                    write_json(tmp / "visibility.json", rows)
                    write_json(tmp / "label.json", jsonable({**summary, "label": record}, nonfinite_as_null=True))
                    if overlay is not None:
                        shutil.copyfile(overlay, tmp / "overlay.mp4")
                self.labels.store.put("labels", name, lambda others, before: record)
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

        indices, poses = self.context.trajectory
        fps = float(read_frames_index(self.context.paths).get("fps", 25.0))
        colors = {**{r["name"]: r["color"] for r in self.labels.labels()}, **(colors or {})}
        marks = self.landmarks.landmarks()
        if marks:
            uv, visible = self.landmarks.project_landmarks(marks, poses)
        lookup = {name: dict(zip(map(int, fr), ms)) for name, (fr, ms) in label_masks_by_name.items()}

        def frames():
            for row, index in enumerate(indices):
                image = self.context.frame_image(int(index))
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
