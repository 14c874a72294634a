"""What the SLAM loop reads, carries from frame to frame and returns.

:class:`SlamInputs` (the sequence, the camera, the tracker and the settings: read by every phase,
changed by none), :class:`TrackingState` (the segments, the tracks, the anchor and the counters the
loop carries), :class:`Located` (a frame localised against the map), and the run's outcome:
:class:`SlamResult`, or :class:`NoMapError` when no map could be initialised.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.slam.config import SlamConfig
from arthrosplat.slam.segment import Segment
from arthrosplat.slam.sparse_map import SparseMap
from arthrosplat.slam.tracking import PointTracker


@dataclass
class SlamInputs:
    """What every phase reads and none changes: the sequence, the camera, the tracker, the settings."""

    indices: np.ndarray  # [N] int64 input frame indices
    images: np.ndarray  # [N, H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool field of view
    fov_track_mask: np.ndarray  # [H, W] bool field of view less its border: tracks end outside it
    camera: Camera
    conf: SlamConfig
    tracker: PointTracker
    bad_frames: frozenset[int]  # input indices of blurred or turbulent frames: never keyframes
    ignore: np.ndarray | None  # [N, H, W] bool, True where the user's masks say ignore


@dataclass
class TrackingState:
    """What the SLAM loop carries from one frame to the next.

    Tracks are followed from their *anchor*, the last keyframe (or the initialisation
    reference), with the previous frame's position as the starting guess: tracking error then
    does not accumulate frame by frame between keyframes.
    """

    seg: Segment  # the segment (map) being built
    track_mask: np.ndarray  # [H, W] bool this frame's trackable pixels: fov_track_mask less masks (and speculars)
    segments: list[Segment]
    timings: dict[str, float]  # wall seconds per phase
    lost: dict[int, str] = field(default_factory=dict)
    prev: Any = None  # prepared previous good frame
    prev_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    prev_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    prev_frame: int = -1
    ref_frame: int = -1  # initialisation reference of the current segment
    ref_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    ref_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    anchor: Any = None
    anchor_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    anchor_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    sharpness: deque = field(default_factory=deque)  # Laplacian variance of recent good frames
    consecutive_lost: int = 0
    last_kf_frame: int = -1
    relocalisations: int = 0
    relocalisation_kinds: dict[str, int] = field(default_factory=dict)  # "tracks" / "descriptors" → count
    reinitialisations: int = 0
    keyframe_reasons: dict[str, int] = field(default_factory=dict)
    cpu_front_end: float = 0.0  # process CPU seconds of quality check, tracking and PnP (all threads)

    def set_previous(self, prepared: Any, ids: np.ndarray, uv: np.ndarray, frame: int) -> None:
        self.prev, self.prev_ids, self.prev_uv, self.prev_frame = prepared, ids, uv, frame

    def set_anchor(self, prepared: Any, ids: np.ndarray, uv: np.ndarray) -> None:
        self.anchor, self.anchor_ids, self.anchor_uv = prepared, ids, uv

    def count_keyframes(self, reason: str, count: int = 1) -> None:
        self.keyframe_reasons[reason] = self.keyframe_reasons.get(reason, 0) + count

    def add_time(self, phase: str, wall_start: float, cpu_start: float | None = None) -> None:
        """Add the wall time since ``wall_start`` to ``phase``, and the CPU time since ``cpu_start``
        (front-end phases only) to :attr:`cpu_front_end`."""
        self.timings[phase] += time.perf_counter() - wall_start
        if cpu_start is not None:
            self.cpu_front_end += time.process_time() - cpu_start


class Located(NamedTuple):
    """A frame localised against the map: its pose, its surviving tracks and how it was found."""

    est: Any  # multiview.PoseEstimate
    ids: np.ndarray  # [n] track ids (PnP outliers removed)
    uv: np.ndarray  # [n, 2] their pixels
    n_map: int  # tracks with a map point used for the pose
    relocalised: bool


@dataclass
class SlamResult:
    """What :func:`~arthrosplat.slam.system.run_slam` found.

    Attributes:
        registered: frame index → ``T_world_cam [4, 4]`` for every frame with a pose.
        lost: frame index → reason (``dark``, ``blurred``, ``tracking``, ``initialising``,
            ``other-segment``) for every input frame without one.
        sparse_map: the keyframes, points and observations of the kept segment.
        keyframe_reasons: per keyframe, the criterion that made it (``init``, ``similarity``,
            ``motion``, ``few-points``, ``relocalised``).
        tracks: ``frame [T]``, ``track [T]``, ``uv [T, 2]`` float32, ``point [T]`` (row of the map
            point or −1) for every tracked position in the kept segment.
        stats: counts and timings (seconds) for ``slam.json``.
    """

    registered: dict[int, np.ndarray]
    lost: dict[int, str]
    sparse_map: SparseMap
    keyframe_reasons: list[str]
    tracks: dict[str, np.ndarray]
    stats: dict[str, Any] = field(default_factory=dict)


class NoMapError(Exception):
    """No map could be initialised from any frame pair (the stage turns it into an ``ArthrosplatError``)."""

    def __init__(self, total: int, lost: dict[int, str]) -> None:
        super().__init__(f"no map could be initialised from {total} frames")
        self.lost = lost
