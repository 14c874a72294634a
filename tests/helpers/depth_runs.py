"""A run folder as ingest and slam leave it, built from a textured slanted plane (the depth stage's tests)."""

import time

import numpy as np

from arthrosplat.io import write_image, write_json
from arthrosplat.run import RunPaths, write_stage_record

from helpers.stereo_scenes import STEREO_CAMERA as CAMERA
from helpers.stereo_scenes import plane_sequence

SLAM_SCALE = 0.25  # SLAM units per mm: the map is deliberately not in millimetres


def build_run(root, count=6):
    """A run folder as ingest + slam would leave it, from a textured slanted plane seen by 6 keyframes."""
    paths = RunPaths(root)
    poses, images, depths = plane_sequence((0.3, -0.2, -1.0), count=count)
    frame_indices = np.arange(count) * 4 + 10
    for index, image in zip(frame_indices, images):
        write_image(paths.frame_png(int(index)), image)
    CAMERA.save(paths.camera)
    yy, xx = np.mgrid[:CAMERA.height, :CAMERA.width]
    mask = (xx + 0.5 - CAMERA.cx) ** 2 + (yy + 0.5 - CAMERA.cy) ** 2 < (0.55 * CAMERA.width) ** 2
    write_image(paths.mask, (mask * 255).astype(np.uint8))
    write_json(paths.frames_index, {"indices": frame_indices.tolist(), "fps": 25.0,
                                    "timestamps": (frame_indices / 25.0).tolist()})
    write_stage_record(paths, "ingest", {}, time.time())

    from arthrosplat.slam import SparseMap, save_sparse_map

    rng = np.random.default_rng(3)
    T_slam = poses.copy()
    T_slam[:, :3, 3] *= SLAM_SCALE
    points, obs_point, obs_keyframe, obs_uv = [], [], [], []
    K = CAMERA.K
    for k in range(count):
        uv = rng.uniform([20, 20], [CAMERA.width - 20, CAMERA.height - 20], (40, 2))
        z = depths[k][uv[:, 1].astype(int), uv[:, 0].astype(int)]
        uv = np.floor(uv) + 0.5  # pixel centres, where the GT depth was sampled
        X_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
        X_world = (X_cam @ poses[k, :3, :3].T + poses[k, :3, 3]) * SLAM_SCALE
        start = len(points)
        points += list(X_world)
        obs_point += list(range(start, start + len(uv)))
        obs_keyframe += [k] * len(uv)
        obs_uv += list(uv)
    smap = SparseMap(frame_indices, T_slam, np.array(points), np.full((len(points), 3), 128, np.uint8),
                     np.array(obs_point), np.array(obs_keyframe), np.array(obs_uv))
    save_sparse_map(paths, smap, CAMERA)
    write_json(paths.slam_summary, {"unit": "arbitrary"})
    write_stage_record(paths, "slam", {}, time.time())
    return paths, frame_indices, depths * SLAM_SCALE, mask
