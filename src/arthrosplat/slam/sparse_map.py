"""The sparse map of the keyframes and its COLMAP binary model (``RUN/sparse/``).

The model is written with pycolmap so that COLMAP, nerfstudio and gsplat's trainers read it:
one PINHOLE camera at the working resolution (``camera_id`` 1, a trivial rig), one image per
keyframe named ``%06d.png`` after its input frame index (the names of ``RUN/frames/``), its
observations as 2D points, and the map points with their tracks. COLMAP puts pixel centres at
+0.5 like arthrosplat (``docs/conventions.md``), so pixel coordinates and ``cx, cy`` are stored
unchanged.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose, read_tum
from arthrosplat.io import atomic_dir, read_json
from arthrosplat.run import RunPaths

_CAMERA_ID = 1
_IMAGE_NAME = re.compile(r"^(\d+)\.png$")


@dataclass
class SparseMap:
    """Keyframe poses, map points and their observations.

    Attributes:
        keyframe_indices: ``[K]`` int64 input frame indices of the keyframes, increasing.
        T_world_cam: ``[K, 4, 4]`` float64 camera→world pose of each keyframe.
        points: ``[M, 3]`` float64 map points in world coordinates (SLAM units, see ``unit``).
        colors: ``[M, 3]`` uint8 RGB colour of each point.
        obs_point: ``[O]`` int64 row into ``points`` of each observation.
        obs_keyframe: ``[O]`` int64 row into ``keyframe_indices`` of each observation.
        obs_uv: ``[O, 2]`` float64 pixel position of each observation at the working resolution
            (pixel centres at +0.5).
        unit: ``"arbitrary"`` (monocular SLAM is up to scale) or ``"mm"`` once calibrated.
    """

    keyframe_indices: np.ndarray
    T_world_cam: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    obs_point: np.ndarray
    obs_keyframe: np.ndarray
    obs_uv: np.ndarray
    unit: str = "arbitrary"

    def validate(self) -> None:
        """Raise ``ValueError`` when shapes, dtypes or indices disagree."""
        K = len(self.keyframe_indices)
        M = len(self.points)
        n_obs = len(self.obs_point)
        if self.T_world_cam.shape != (K, 4, 4):
            raise ValueError(f"T_world_cam has shape {self.T_world_cam.shape}, expected ({K}, 4, 4)")
        if self.points.shape != (M, 3) or self.colors.shape != (M, 3):
            raise ValueError(f"points {self.points.shape} / colors {self.colors.shape} must be [M, 3]")
        if self.obs_keyframe.shape != (n_obs,) or self.obs_uv.shape != (n_obs, 2):
            raise ValueError("obs_point, obs_keyframe and obs_uv must have the same length")
        if n_obs and (self.obs_point.min() < 0 or self.obs_point.max() >= M):
            raise ValueError("obs_point refers to a point that does not exist")
        if n_obs and (self.obs_keyframe.min() < 0 or self.obs_keyframe.max() >= K):
            raise ValueError("obs_keyframe refers to a keyframe that does not exist")

    def reprojection_errors(self, K: np.ndarray) -> np.ndarray:
        """Pixel distance ``[O]`` between each observation and its point's projection (intrinsics ``K``)."""
        T_cam_world = invert_pose(self.T_world_cam)[self.obs_keyframe]
        X = np.einsum("oij,oj->oi", T_cam_world[:, :3, :3], self.points[self.obs_point]) + T_cam_world[:, :3, 3]
        uv = np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]], axis=1)
        return np.linalg.norm(uv - self.obs_uv, axis=1)


def _sparse_dir(paths_or_dir: RunPaths | str | os.PathLike[str]) -> Path:
    if isinstance(paths_or_dir, RunPaths):
        return paths_or_dir.sparse_dir
    return Path(paths_or_dir)


def save_sparse_map(paths_or_dir: RunPaths | str | os.PathLike[str], smap: SparseMap, camera: Camera) -> None:
    """Write ``smap`` as a COLMAP binary model, atomically (the folder is swapped in whole).

    Args:
        paths_or_dir: a run (writes ``RUN/sparse/``) or the model folder itself.
        smap: the map; a point observed twice in one keyframe keeps both observations.
        camera: the working-resolution pinhole camera (distortion must be removed).

    ``unit`` is not part of COLMAP's format; it lives in ``slam.json`` and the run's calibration.

    Raises:
        ValueError: ``smap`` is inconsistent (:meth:`SparseMap.validate`), or ``camera`` still has
            distortion (a caller's mistake: the stage saves through the undistorted camera).
    """
    import pycolmap

    smap.validate()
    if camera.has_distortion:
        raise ValueError("save_sparse_map: the camera still has distortion; the model is PINHOLE")
    recon = pycolmap.Reconstruction()
    recon.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="PINHOLE",
            width=camera.width,
            height=camera.height,
            params=[camera.fx, camera.fy, camera.cx, camera.cy],
            camera_id=_CAMERA_ID,
        )
    )
    # Stable order: per keyframe, observations in their array order become points2D 0, 1, ...
    order = np.lexsort((np.arange(len(smap.obs_keyframe)), smap.obs_keyframe))
    obs_kf = smap.obs_keyframe[order]
    starts = np.searchsorted(obs_kf, np.arange(len(smap.keyframe_indices) + 1))
    point2d_idx = np.empty(len(order), dtype=np.int64)
    T_cam_world = invert_pose(smap.T_world_cam)
    for k, frame_index in enumerate(smap.keyframe_indices):
        rows = order[starts[k] : starts[k + 1]]
        point2d_idx[rows] = np.arange(len(rows))
        image = pycolmap.Image(
            name=f"{int(frame_index):06d}.png",
            keypoints=np.ascontiguousarray(smap.obs_uv[rows], dtype=np.float64),
            camera_id=_CAMERA_ID,
            image_id=k + 1,
        )
        recon.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T_cam_world[k, :3, :]))
    # Points get ids 1..M in row order, so load_sparse_map restores the rows by sorting ids.
    by_point = np.argsort(smap.obs_point, kind="stable")
    point_starts = np.searchsorted(smap.obs_point[by_point], np.arange(len(smap.points) + 1))
    for m in range(len(smap.points)):
        rows = by_point[point_starts[m] : point_starts[m + 1]]
        track = pycolmap.Track(
            [pycolmap.TrackElement(int(smap.obs_keyframe[o]) + 1, int(point2d_idx[o])) for o in rows]
        )
        point = pycolmap.Point3D()
        point.xyz = smap.points[m].astype(np.float64)
        point.color = smap.colors[m].astype(np.uint8)
        point.track = track
        recon.add_point3D_with_id(m + 1, point)
    out = _sparse_dir(paths_or_dir)
    with atomic_dir(out) as tmp:
        recon.write_binary(str(tmp))


def load_sparse_map(paths_or_dir: RunPaths | str | os.PathLike[str], unit: str | None = None) -> SparseMap:
    """Read a COLMAP model (ours or any COLMAP/pycolmap one with ``%06d.png`` image names).

    Keyframes come back sorted by frame index, points in the order of their COLMAP ids, and
    observations grouped by keyframe. ``unit`` defaults to ``RUN/slam.json``'s ``unit`` when
    given a run, else ``"arbitrary"``.
    """
    import pycolmap

    folder = _sparse_dir(paths_or_dir)
    if not (folder / "images.bin").is_file() and not (folder / "images.txt").is_file():
        raise ArthrosplatError(f"no COLMAP model in {folder}; run `arthrosplat slam` first")
    try:
        recon = pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise ArthrosplatError(f"COLMAP model {folder} is unreadable ({exc}); rerun slam with --force") from None

    images = []
    for image_id, image in recon.images.items():
        if not image.has_pose:
            continue
        match = _IMAGE_NAME.match(image.name)
        if match is None:
            raise ArthrosplatError(f"{folder}: image name {image.name!r} is not a %06d.png frame name")
        images.append((int(match.group(1)), image_id, image))
    images.sort(key=lambda item: item[0])
    point_ids = np.array(sorted(recon.point3D_ids()), dtype=np.int64)
    row_of_point = {int(pid): row for row, pid in enumerate(point_ids)}

    keyframe_indices = np.array([item[0] for item in images], dtype=np.int64)
    T_world_cam = np.zeros((len(images), 4, 4))
    obs_point, obs_keyframe, obs_uv = [], [], []
    for k, (_, _, image) in enumerate(images):
        T_cam_world = np.eye(4)
        T_cam_world[:3, :] = image.cam_from_world().matrix()
        T_world_cam[k] = invert_pose(T_cam_world)
        for p2d in image.points2D:
            if p2d.has_point3D():
                obs_point.append(row_of_point[int(p2d.point3D_id)])
                obs_keyframe.append(k)
                obs_uv.append(p2d.xy)
    points = np.array([recon.points3D[int(pid)].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([recon.points3D[int(pid)].color for pid in point_ids], dtype=np.uint8).reshape(-1, 3)
    if unit is None:
        unit = "arbitrary"
        if isinstance(paths_or_dir, RunPaths) and paths_or_dir.slam_summary.is_file():
            unit = str(read_json(paths_or_dir.slam_summary, "slam summary").get("unit", unit))
    smap = SparseMap(
        keyframe_indices=keyframe_indices,
        T_world_cam=T_world_cam,
        points=points,
        colors=colors,
        obs_point=np.array(obs_point, dtype=np.int64),
        obs_keyframe=np.array(obs_keyframe, dtype=np.int64),
        obs_uv=np.array(obs_uv, dtype=np.float64).reshape(-1, 2),
        unit=unit,
    )
    smap.validate()
    return smap


def load_trajectory(paths: RunPaths) -> tuple[np.ndarray, np.ndarray]:
    """Every registered frame's pose from ``RUN/trajectory.tum``.

    Returns:
        ``indices [F]`` int64 input frame indices (timestamp × fps, rounded, with fps from
        ``RUN/frames.json``) and ``T_world_cam [F, 4, 4]`` float64 camera→world (SLAM units).
    """
    timestamps, T_world_cam = read_tum(paths.trajectory)
    fps = _run_fps(paths)
    indices = np.rint(timestamps * fps).astype(np.int64)
    return indices, T_world_cam


def _run_fps(paths: RunPaths) -> float:
    from arthrosplat.ingest import read_frames_index

    index = read_frames_index(paths)
    try:
        fps = float(index["fps"])
    except (KeyError, TypeError, ValueError):
        raise ArthrosplatError(f"{paths.frames_index} has no valid 'fps'; rerun `arthrosplat ingest`") from None
    if not fps > 0:
        raise ArthrosplatError(f"{paths.frames_index}: fps must be positive, got {fps}")
    return fps
