"""What ``arthrosplat track`` needs from RUN, read once and verified (``TrackModel``).

Everything is in RUN's working camera (``RUN/camera.json``) and RUN's world frame and units. The
map's points are described as SLAM describes them for its own relocalisation
(``slam.relocalise.describe`` of each keyframe's observations on the normalised grey keyframe),
so a frame of a new recording matches them the same way; SLAM keeps those descriptors in memory
only, so they are computed again here at start-up, from ``RUN/frames/``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.run import RunPaths, stage_problem

log = logging.getLogger(__name__)

#: Relative difference of focal lengths / principal point (after scaling to RUN's working size)
#: up to which the new recording's camera counts as RUN's camera.
CAMERA_TOLERANCE = 0.02


@dataclass
class TrackLabel:
    """One label of RUN: ``name``, RGB ``color`` and its Gaussians as a ``member [N]`` float32 indicator."""

    name: str
    color: tuple[int, int, int]
    member: np.ndarray


@dataclass
class TrackModel:
    """RUN as the tracker sees it.

    Attributes:
        camera: RUN's working pinhole camera (``K``, ``width``, ``height``).
        fov: ``[h, w]`` bool field of view at the working size.
        points: ``[M, 3]`` float64 map points (world, RUN units).
        kf_indices: ``[K]`` input frame indices of the keyframes; ``kf_T_world_cam`` ``[K, 4, 4]``.
        kf_gray: ``[K, h, w]`` uint8 normalised grey keyframes (``slam.tracking.normalise_illumination``).
        kf_obs: per keyframe ``(point rows [m] int64, uv [m, 2] float64)`` of its observations.
        database, database_points: ``[B, 128]`` float32 SIFT descriptors of the map points and
            ``[B]`` int64 their point rows.
        gaussians: the trained model (``ar.model.GaussianModel``).
        labels: the labels carried over; ``landmarks``: RUN's landmark records (``point`` in world);
        measurements: RUN's saved measurement records.
        unit: ``"mm"`` or ``"arbitrary"`` (RUN's map).
    """

    paths: RunPaths
    camera: Camera
    fov: np.ndarray
    points: np.ndarray
    kf_indices: np.ndarray
    kf_T_world_cam: np.ndarray
    kf_gray: np.ndarray
    kf_obs: list[tuple[np.ndarray, np.ndarray]]
    database: np.ndarray
    database_points: np.ndarray
    gaussians: Any
    labels: list[TrackLabel]
    landmarks: list[dict[str, Any]]
    measurements: list[dict[str, Any]]
    unit: str
    native: Camera
    undistorted: bool


def run_problem(paths: RunPaths) -> str | None:
    """Why ``paths`` is not a finished run the tracker can use (``None`` when it is)."""
    if not paths.root.is_dir():
        return f"{paths.root} is not a folder"
    for stage in ("ingest", "slam", "splat"):
        problem = stage_problem(paths, stage)
        if problem is not None:
            return f"RUN {paths.root} is incomplete: {problem}; finish it with `arthrosplat reconstruct`"
    if not (paths.sparse_dir / "points3D.bin").is_file():
        return f"RUN {paths.root} has no sparse map (sparse/points3D.bin); rerun `arthrosplat slam`"
    return None


def check_camera(camera: Camera, working: Camera) -> None:
    """Refuse a camera that is not RUN's scope: its intrinsics, scaled to RUN's working size, must
    match RUN's working camera within :data:`CAMERA_TOLERANCE` (another resolution of the same scope
    is fine)."""
    if (
        abs(camera.width / camera.height - working.width / working.height)
        > CAMERA_TOLERANCE * working.width / working.height
    ):
        raise ArthrosplatError(
            f"camera mismatch: the recording's camera is {camera.width}x{camera.height}, RUN's is "
            f"{working.width}x{working.height} (another aspect ratio): give RUN's scope with --camera"
        )
    scaled = camera.resized(working.width, working.height)
    mine = np.array([scaled.fx, scaled.fy, scaled.cx, scaled.cy])
    theirs = np.array([working.fx, working.fy, working.cx, working.cy])
    reference = np.array([working.fx, working.fy, working.width, working.height])
    if np.any(np.abs(mine - theirs) > CAMERA_TOLERANCE * reference):
        raise ArthrosplatError(
            "camera mismatch: the recording's intrinsics (fx, fy, cx, cy at RUN's working size "
            f"{np.round(mine, 1).tolist()}) are not RUN's ({np.round(theirs, 1).tolist()}); "
            "the labels can only be carried to a recording of the same scope"
        )


def select_labels(saved: list[dict[str, Any]], names: list[str] | None, paths: RunPaths) -> list[dict[str, Any]]:
    """The label records to carry: every one of RUN's, or those named by ``--labels``."""
    if not saved:
        raise ArthrosplatError(
            f"RUN {paths.root} has no labels ({paths.ar_dir / 'labels.json'}): "
            "annotate one first (`arthrosplat annotate`)"
        )
    if names is None:
        return saved
    by_name = {r.get("name"): r for r in saved}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ArthrosplatError(
            f"--labels: RUN has no label {', '.join(map(repr, missing))} (it has {', '.join(map(str, by_name))})"
        )
    return [by_name[n] for n in names]


def load_track_model(
    paths: RunPaths, label_names: list[str] | None = None, *, descriptor_size_px: float = 8.0, device: str = "cpu"
) -> TrackModel:
    """Load and verify everything the tracker needs from the finished run ``paths``.

    Raises ``ArthrosplatError`` for an incomplete run, a run without labels, a label made on
    another model or a name ``label_names`` that RUN does not have.
    """
    from arthrosplat.ar.session import ArRun
    from arthrosplat.ingest import load_frames
    from arthrosplat.slam import load_sparse_map
    from arthrosplat.slam.relocalise import describe
    from arthrosplat.slam.tracking import normalise_illumination, to_gray

    problem = run_problem(paths)
    if problem is not None:
        raise ArthrosplatError(problem)
    ar = ArRun(paths)
    records = select_labels(ar.labels(), label_names, paths)
    model = ar.model
    labels = []
    for record in records:
        member = np.zeros(len(model), dtype=np.float32)
        member[ar.label_ids(record)] = 1.0
        r, g, b = (int(c) for c in record.get("color", (255, 64, 64)))
        labels.append(TrackLabel(str(record["name"]), (r, g, b), member))
    smap = load_sparse_map(paths)
    fov = ar.fov_mask
    _, images = load_frames(paths, smap.keyframe_indices)
    grays, obs, descs, owners = [], [], [], []
    for k, image in enumerate(images):
        gray = normalise_illumination(to_gray(image), fov)
        rows = smap.obs_keyframe == k
        pts, uv = smap.obs_point[rows], smap.obs_uv[rows]
        grays.append(gray)
        obs.append((pts, uv))
        descs.append(describe(gray, uv, descriptor_size_px))
        owners.append(pts)
    log.info("track: %d keyframes, %d map points, %d descriptors", len(grays), len(smap.points), sum(map(len, owners)))
    mapping = ar.mapping
    return TrackModel(
        paths=paths,
        camera=ar.camera,
        fov=fov,
        points=smap.points,
        kf_indices=smap.keyframe_indices,
        kf_T_world_cam=smap.T_world_cam,
        kf_gray=np.stack(grays),
        kf_obs=obs,
        database=np.concatenate(descs) if descs else np.zeros((0, 128), np.float32),
        database_points=np.concatenate(owners).astype(np.int64) if owners else np.zeros(0, np.int64),
        gaussians=model,
        labels=labels,
        landmarks=ar.landmarks(),
        measurements=ar.measurements(),
        unit=smap.unit,
        native=mapping.native,
        undistorted=mapping.undistorted,
    )


def label_path(out: Path, name: str, frame: int) -> Path:
    """``DIR/annotations/NAME/%06d.png``."""
    return out / "annotations" / name / f"{int(frame):06d}.png"
