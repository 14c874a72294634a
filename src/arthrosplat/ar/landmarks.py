"""Landmarks: named 3D points picked on the model, kept in ``RUN/ar/landmarks.json``, and their tracks:
each landmark projected into every registered frame, visible where the rendered surface at its pixel
is not nearer (``annotate.project_landmarks``, its σ widening the depth test).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from arthrosplat.ar.annotate import PALETTE, project_landmarks
from arthrosplat.ar.context import RunContext
from arthrosplat.ar.pick_check import PickChecker
from arthrosplat.ar.store import LandmarkRecord, RecordStore, check_name
from arthrosplat.errors import ArthrosplatError


class LandmarkTools:
    """The landmarks of the run of ``context``, picked through ``picks``, kept in ``store``."""

    def __init__(self, context: RunContext, picks: PickChecker, store: RecordStore) -> None:
        self.context = context
        self.picks = picks
        self.store = store

    def landmarks(self) -> list[dict[str, Any]]:
        """The landmarks of ``landmarks.json``."""
        return self.store.read("landmarks")

    def add_landmark(
        self, name: str, point: np.ndarray, *, sigma: float | None = None, **context: Any
    ) -> dict[str, Any]:
        """Store (or replace) landmark ``name`` at world point ``point [3]`` in ``landmarks.json``
        (``context``: where it was picked, stored with it)."""
        check_name(name)
        stamp = self.store.stamp("slam")
        xyz = np.asarray(point, float).reshape(3).tolist()

        def make(others: list[dict[str, Any]], before: dict[str, Any] | None) -> dict[str, Any]:
            color = list(PALETTE[(len(others) + 2) % len(PALETTE)])
            return LandmarkRecord(name, xyz, sigma, color, stamp, context).to_json()

        return self.store.put("landmarks", name, make)

    def landmark_at(self, name: str, frame: int, uv: Sequence[float]) -> dict[str, Any]:
        """Pick the surface at input pixel ``uv`` of ``frame`` and store it as landmark ``name``."""
        self.picks.check_in_view(np.asarray(uv, dtype=np.float64).reshape(1, 2))
        picks = self.picks.pick(frame, np.asarray(uv, dtype=np.float64).reshape(1, 2))
        if not picks.valid[0]:
            raise ArthrosplatError(f"no surface at pixel {tuple(uv)} of frame {frame}")
        return self.add_landmark(
            name, picks.points[0], sigma=float(np.nan_to_num(picks.sigma[0])), frame=int(frame), uv=list(map(float, uv))
        )

    def project_landmarks(self, marks: Sequence[dict[str, Any]], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Working-pixel positions ``[F, L, 2]`` and visibility ``[F, L]`` of landmark records ``marks``
        in views ``T_world_cam [F, 4, 4]`` (:func:`arthrosplat.ar.annotate.project_landmarks`, each
        landmark's own σ widening its depth test)."""
        run = self.context
        points = np.array([m["point"] for m in marks], dtype=np.float64).reshape(-1, 3)
        sigmas = np.array([float(m.get("sigma") or 0.0) for m in marks])
        return project_landmarks(
            run.model,
            points,
            poses,
            run.camera.K,
            run.camera.width,
            run.camera.height,
            sigmas=sigmas,
        )

    def landmark_tracks(self) -> dict[str, Any]:
        """Every landmark projected into every registered frame: input pixel positions and visibility."""
        marks = self.landmarks()
        indices, poses = self.context.trajectory
        if not marks:
            return {"frames": indices.tolist(), "landmarks": {}}
        uv, visible = self.project_landmarks(marks, poses)
        tracks = {}
        for j, m in enumerate(marks):
            input_uv = self.context.mapping.to_input(uv[:, j])
            tracks[m["name"]] = {
                "uv": np.where(visible[:, j, None], input_uv, np.nan).tolist(),
                "visible": visible[:, j].tolist(),
            }
        return {"frames": indices.tolist(), "landmarks": tracks}
