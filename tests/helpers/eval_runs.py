"""A run with a known answer for the evaluation: the phantom's ground truth seen through a known
similarity (test_evaluate_command.py, test_edges_evaluate.py, docs/img/viewer_screenshots.py)."""

from __future__ import annotations

import json

import numpy as np
from scipy.spatial.transform import Rotation

from arthrosplat.evaluate.align import Similarity
from arthrosplat.geometry import read_tum, transform_points, unproject_depth, write_tum
from arthrosplat.io import load_npy, read_image, write_json
from arthrosplat.run import RunPaths

#: run frame → GT millimetres
TRUTH = Similarity(
    2.5, Rotation.from_euler("xyz", [30, -20, 110], degrees=True).as_matrix(), np.array([4.0, -7.0, 11.0])
)


def make_phantom(out, frames=16, width=96, height=80, fps=25.0):
    from arthrosplat.phantom import PhantomConfig, generate

    generate(out, PhantomConfig(frames=frames, width=width, height=height, fps=fps, voxel_mm=1.0, seed=1))
    return out


def synthetic_run(phantom, root, model_frames=(0, 5, 10, 15), gaussians=6000, seed=0) -> RunPaths:
    """A run whose trajectory and model are the GT's, seen through ``TRUTH.inverse()``."""
    from arthrosplat.camera import Camera
    from arthrosplat.ingest import IngestConfig
    from arthrosplat.ingest import main as ingest_main
    from arthrosplat.splat.gaussians import quats_from_normals, rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply, write_point_ply

    paths = RunPaths(root)
    fps = json.loads((phantom / "phantom.json").read_text())["config"]["fps"]
    ingest_main(IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), long_side=0,
                             fps=fps), paths)
    to_run = TRUTH.inverse()
    stamps, T_gt = read_tum(phantom / "gt" / "trajectory.tum")
    write_tum(paths.trajectory, stamps, to_run.apply_poses(T_gt))
    camera = Camera.load(phantom / "camera.json")
    points, normals, colors = [], [], []
    for frame in model_frames:
        depth = load_npy(phantom / "gt" / "depth" / f"{frame:06d}.npy")
        normal = load_npy(phantom / "gt" / "normals" / f"{frame:06d}.npy")
        image = read_image(phantom / "frames" / f"{frame:06d}.png")
        valid = depth > 0
        T = T_gt[frame]
        points.append(transform_points(T, unproject_depth(camera.K, depth)[valid]))
        normals.append(normal[valid] @ T[:3, :3].T)
        colors.append(image[valid])
    rng = np.random.default_rng(seed)
    pick = rng.choice(sum(len(p) for p in points), gaussians, replace=False)
    points, normals, colors = (np.concatenate(a)[pick] for a in (points, normals, colors))
    means = to_run.apply(points)
    normals_run = normals @ to_run.rotation.T
    sigma = 0.35 / TRUTH.scale                                    # 0.35 mm in run units
    scales = np.log(np.tile([sigma, sigma, sigma * 0.05], (gaussians, 1)))
    write_gaussian_ply(paths.splat_ply, means.astype(np.float32), quats_from_normals(normals_run).astype(np.float32),
                       scales.astype(np.float32), np.full(gaussians, 4.0, np.float32),
                       rgb_to_sh0(colors / 255.0)[:, None, :].astype(np.float32),
                       np.zeros((gaussians, 0, 3), np.float32))
    write_point_ply(paths.points_ply, means, colors, normals_run)
    held = [3, 11]
    write_json(paths.splat_dir / "train.json", {"metrics": {
        "train": {"frames": [{"frame": f} for f in model_frames]},
        "heldout_keyframes": {"frames": [{"frame": f} for f in held]},
        "heldout_frames": {"frames": []}}})
    return paths
