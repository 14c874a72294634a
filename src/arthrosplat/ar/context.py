"""One run folder's data for the AR tools, loaded once: the model, the working camera, the input-pixel
mapping, the poses, the field of view and photometric model, the frames, renders kept for later picks
(expected depth, specular highlights), and the Gaussians' keyframe visibility and neighbour graph for
the 3D segmentation. Every artefact is verified against its stage's record before it is first used
(``records.verified_stage``), once per session.

:class:`RunContext` also holds how the tools are set (picking, reliability, segmentation, edge
refinement); the tools of ``ar.pick_check``, ``ar.measurements``, ``ar.labels``, ``ar.label_export``
and ``ar.landmarks`` read it, and ``ArRun`` (``ar.session``) is a context with those tools on it.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from arthrosplat.ar.model import GaussianModel, render_depth
from arthrosplat.ar.picking import PickSettings
from arthrosplat.ar.pixels import InputMapping
from arthrosplat.ar.records import verified_stage
from arthrosplat.ar.segment3d import SegmentSettings
from arthrosplat.ar.uncertainty import ReliabilitySettings
from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.options import ConfigError
from arthrosplat.run import RunPaths

VISIBILITY_VIEWS = 24
"""Most views the 3D segmentation's keyframe visibility is taken over."""

LIGHTINGS = ("as seen by the scope", "evenly lit")
"""How a render is lit: the scope's look of the frame, or the model's albedo (``RunContext.render_frame``)."""


class RunContext:
    """A finished run (``splat.ply``, trajectory, ingest artefacts) loaded for the AR tools.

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
            raise ConfigError(f"lighting must be one of {', '.join(map(repr, LIGHTINGS))}, got {lighting!r}")
        photometric = self.photometric if lighting == LIGHTINGS[0] else None
        rgb = render_as_seen(
            self.model, photometric, self.pose(frame), self.camera.K, self.camera.width, self.camera.height, frame
        )
        return np.round(rgb * 255.0).astype(np.uint8)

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

    # --- the 3D segmentation's view of the model ------------------------------------------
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
