"""The run folder: where every stage reads and writes its artefacts.

One run folder holds one reconstruction. Each stage writes its outputs atomically, then a
*stage record* ``RUN/stages/<stage>.json`` holding the configuration that made them. A stage
is finished exactly when its record exists and its configuration matches the one asked for,
so an interrupted run resumes from the first unfinished stage and a stage can be rerun alone.
The layout is documented in ``docs/architecture.md``; paths here are the only place it is spelled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_json, write_json

STAGES = ("ingest", "slam", "depth", "splat")


@dataclass(frozen=True)
class RunPaths:
    """Paths of one run folder (``root``). Nothing here touches the disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # ingest
    @property
    def frames_dir(self) -> Path:
        """Working-resolution, undistorted RGB frames ``%06d.png`` named by input frame index."""
        return self.root / "frames"

    @property
    def frames_index(self) -> Path:
        """``frames.json``: input frame indices, fps, timestamps, input description."""
        return self.root / "frames.json"

    @property
    def camera(self) -> Path:
        """``camera.json`` of the working resolution (pinhole, distortion removed)."""
        return self.root / "camera.json"

    @property
    def mask(self) -> Path:
        """Field-of-view mask PNG at working resolution, 255 inside the scope's disc."""
        return self.root / "mask.png"

    # slam
    @property
    def sparse_dir(self) -> Path:
        """COLMAP model (``cameras.bin``, ``images.bin``, ``points3D.bin``) of the keyframes."""
        return self.root / "sparse"

    @property
    def trajectory(self) -> Path:
        """TUM trajectory, camera→world, every registered frame; timestamp = input index / fps."""
        return self.root / "trajectory.tum"

    @property
    def keyframes(self) -> Path:
        return self.root / "keyframes.json"

    @property
    def tracks(self) -> Path:
        return self.root / "tracks.npz"

    @property
    def slam_summary(self) -> Path:
        return self.root / "slam.json"

    # depth
    @property
    def depth_dir(self) -> Path:
        """Per keyframe: ``depth/%06d.npy`` (z-depth, SLAM units), ``confidence/``, ``normals/``."""
        return self.root / "depth"

    # splat
    @property
    def splat_dir(self) -> Path:
        """Training state: ``checkpoints/``, ``renders/``, ``train.json``."""
        return self.root / "splat"

    @property
    def splat_ply(self) -> Path:
        """Standard 3DGS PLY of the trained model."""
        return self.root / "splat.ply"

    @property
    def points_ply(self) -> Path:
        return self.root / "points.ply"

    @property
    def photometric(self) -> Path:
        return self.root / "photometric.json"

    # ar / evaluate
    @property
    def ar_dir(self) -> Path:
        """AR state as JSON: ``calibration.json``, ``measurements.json``, ``landmarks.json``, ``labels.json``."""
        return self.root / "ar"

    @property
    def annotations_dir(self) -> Path:
        """Per label ``NAME/%06d.png`` masks (working resolution, 255 inside) and ``NAME/overlay.mp4``."""
        return self.root / "annotations"

    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def frame_png(self, index: int) -> Path:
        return self.frames_dir / f"{index:06d}.png"

    def stage_record(self, stage: str) -> Path:
        return self.root / "stages" / f"{stage}.json"

    def inside(self, relative: str | Path) -> Path:
        """Resolve a path from a browser or a config against the run folder, refusing escapes."""
        root = self.root.resolve()
        candidate = (root / relative).resolve()
        if candidate != root and root not in candidate.parents:
            raise ArthrosplatError(f"path {relative!s} leaves the run folder {self.root}")
        return candidate


def stage_finished(paths: RunPaths, stage: str, config: dict[str, Any]) -> bool:
    """True when ``stage`` has a record made with exactly ``config`` (JSON-equal)."""
    record_path = paths.stage_record(stage)
    if not record_path.is_file():
        return False
    try:
        record = read_json(record_path, f"{stage} stage record")
    except ArthrosplatError:
        return False
    return record.get("config") == _jsonable(config)


def write_stage_record(paths: RunPaths, stage: str, config: dict[str, Any], started: float, **extra: Any) -> None:
    """Mark ``stage`` finished with ``config``; call it after every artefact is in place.

    ``started`` is the ``time.time()`` at which the stage began; ``extra`` goes into the record.
    """
    write_json(
        paths.stage_record(stage),
        {"stage": stage, "config": _jsonable(config), "seconds": round(time.time() - started, 3), **extra},
    )


def invalidate_from(paths: RunPaths, stage: str) -> None:
    """Remove the records of ``stage`` and every later stage (their inputs are about to change)."""
    if stage not in STAGES:
        return
    for later in STAGES[STAGES.index(stage):]:
        paths.stage_record(later).unlink(missing_ok=True)


def require_stage(paths: RunPaths, stage: str) -> dict[str, Any]:
    """Return the record of a finished ``stage`` or explain which command produces it."""
    record_path = paths.stage_record(stage)
    if not record_path.is_file():
        raise ArthrosplatError(
            f"{paths.root} has no finished {stage} stage; run `arthrosplat {stage}` "
            f"(or `arthrosplat reconstruct`) first"
        )
    return read_json(record_path, f"{stage} stage record")


def _jsonable(config: dict[str, Any]) -> Any:
    import json

    from arthrosplat.io import _json_default

    return json.loads(json.dumps(config, default=_json_default))
