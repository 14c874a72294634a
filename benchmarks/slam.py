"""SLAM benchmark: our SLAM against pycolmap's sparse SfM on the phantom's motion types.

For each motion (``common``, ``pivot``, ``inout``, ``roll``; ``orbit`` on request: the scripted
swing around the ACL with its fast sweeps) a phantom sequence is rendered (once; cached in
``--work``), ingested, and reconstructed twice from the same working-resolution frames and
intrinsics:

- ours: ``arthrosplat.slam.stage.main`` with the default ``SlamConfig``;
- pycolmap 4.2.1: SIFT extraction (one PINHOLE camera with the known intrinsics), sequential
  matching, incremental mapping with the intrinsics held fixed.

Both trajectories are scored with ``arthrosplat.evaluate.trajectory`` (ATE after Sim(3)
alignment, mm). Written per motion and method: frames registered, models (COLMAP may split the
sequence; its largest model is scored), ATE, wall and CPU seconds; for ours also the
tracking + PnP rate, the relocalisations and the merged segments. ``--baseline`` runs ours without
relocalisation by descriptors and segment merging, and with the earlier ``reinit_after`` of 10
(the SLAM before issue 16). ``--ba`` adds a bundle-adjustment solver comparison (our LM/Schur against
SciPy's ``least_squares``) on a synthetic problem.

Usage::

    .venv/bin/python benchmarks/slam.py --json benchmarks/results/slam.json [--frames 150] [--work DIR]
    .venv/bin/python benchmarks/slam.py --json OUT --skip-colmap --motions orbit --frames 120 --fps 15 \
        --width 192 --height 160

Timings depend on the machine and on its load (reported in the JSON): compare the two methods
within one run of this script, not across machines.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

MOTIONS = ("common", "pivot", "inout", "roll")
EXTRA_MOTIONS = ("orbit",)


def _phantom(work: Path, motion: str, frames: int, seed: int, width: int, height: int, fps: float) -> Path:
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    out = work / f"phantom-{motion}-{frames}-s{seed}-{width}x{height}-{fps:g}fps"
    generate_or_reuse(out, PhantomConfig(frames=frames, motion=motion, seed=seed, width=width, height=height, fps=fps))
    return out


def _ingest(phantom: Path, run_dir: Path):
    from arthrosplat.ingest import IngestConfig, main
    from arthrosplat.run import RunPaths

    paths = RunPaths(run_dir)
    fps = json.loads((phantom / "phantom.json").read_text())["config"]["fps"]
    main(IngestConfig(input=str(phantom / "frames"), camera=str(phantom / "camera.json"), fps=fps), paths)
    return paths


def _ours(paths, gt: Path, baseline: bool) -> dict:
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main

    conf = SlamConfig(relocalise_descriptors=False, merge_segments=False, reinit_after=10) if baseline else SlamConfig()
    wall, cpu = time.perf_counter(), time.process_time()
    summary = main(conf, paths, force=True)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    metrics = evaluate_trajectory_files(paths.trajectory, gt)
    timings = summary["timings_s"]
    track_pose = timings["quality"] + timings["tracking"] + timings["pose"]
    return {
        "frames_registered": summary["frames_registered"],
        "frames_total": summary["frames_total"],
        "models": summary["segments"],
        "keyframes": summary["keyframes"],
        "points": summary["points"],
        "mean_reprojection_error_px": summary["mean_reprojection_error_px"],
        "segments_merged": summary.get("segments_merged", 0),
        "relocalisations": summary["relocalisations"],
        "relocalisations_by": summary.get("relocalisations_by", {}),
        "ate_rmse_mm": metrics["ate_rmse"],
        "ate_percent_of_path": 100.0 * metrics["ate_rmse"] / metrics["gt_path_length"],
        "rpe_trans_rmse_mm": metrics["rpe_trans_rmse"],
        "rpe_rot_rmse_deg": metrics["rpe_rot_rmse_deg"],
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "tracking_pose_fps_wall": round(summary["frames_total"] / track_pose, 2),
        # Frames per CPU second of quality check + tracking + PnP (all threads of the process):
        # the rate on 2 otherwise idle cores is at least this when the front end runs on one.
        "tracking_pose_fps_cpu": summary["tracking_pose_frames_per_cpu_second"],
        "timings_s": timings,
    }


def _colmap(paths, gt: Path, work: Path) -> dict:
    import pycolmap

    from arthrosplat.camera import Camera
    from arthrosplat.evaluate.trajectory import evaluate_trajectory
    from arthrosplat.geometry import invert_pose, read_tum
    from arthrosplat.ingest import read_frames_index

    camera = Camera.load(paths.camera)
    fps = float(read_frames_index(paths)["fps"])
    total = len(read_frames_index(paths)["indices"])
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    database = work / "database.db"
    wall, cpu = time.perf_counter(), time.process_time()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    # COLMAP's pixel centres are at +0.5 like ours: the intrinsics pass unchanged.
    reader.camera_params = f"{camera.fx},{camera.fy},{camera.cx},{camera.cy}"
    pycolmap.extract_features(database, paths.frames_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, device=pycolmap.Device.cpu)
    pycolmap.match_sequential(database, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    models = pycolmap.incremental_mapping(database, paths.frames_dir, work / "sparse", options=options)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    result = {"frames_total": total, "models": len(models), "wall_s": round(wall, 3), "cpu_s": round(cpu, 3)}
    if not models:
        return {**result, "frames_registered": 0, "frames_registered_all_models": 0, "ate_rmse_mm": None}
    largest = max(models.values(), key=lambda r: r.num_reg_images())
    stamps, poses = [], []
    for image in largest.images.values():
        if image.has_pose:
            T = np.eye(4)
            T[:3, :] = image.cam_from_world().matrix()
            stamps.append(int(re.match(r"(\d+)", image.name).group(1)) / fps)
            poses.append(invert_pose(T))
    order = np.argsort(stamps)
    gt_stamps, gt_T = read_tum(gt)
    metrics = evaluate_trajectory(np.array(stamps)[order], np.stack(poses)[order], gt_stamps, gt_T)
    return {
        **result,
        "frames_registered": int(largest.num_reg_images()),
        "frames_registered_all_models": int(sum(r.num_reg_images() for r in models.values())),
        "ate_rmse_mm": metrics["ate_rmse"],
        "rpe_trans_rmse_mm": metrics["rpe_trans_rmse"],
    }


def _ba_comparison() -> dict:
    """Our LM/Schur BA against SciPy's least_squares on one perturbed synthetic problem."""
    from scipy.spatial.transform import Rotation

    from arthrosplat.geometry import invert_pose, look_at, make_pose
    from arthrosplat.slam.bundle import bundle_adjust, bundle_adjust_scipy
    from arthrosplat.slam.multiview import project

    rng = np.random.default_rng(0)
    K = np.array([[190.0, 0, 192], [0, 190.0, 160], [0, 0, 1]])
    n_kf, n_pt = 10, 1500
    xy = rng.uniform(-15, 15, size=(n_pt, 2))
    points = np.column_stack([xy, 25 + 4 * np.sin(xy[:, 0] / 4)])
    T = np.stack([invert_pose(look_at([-2 + 0.4 * k, 0.3 * np.sin(k), 0.1 * k], [0, 0, 25.0], [0, -1, 0]))
                  for k in range(n_kf)])
    obs_kf, obs_pt, obs_uv = [], [], []
    for k in range(n_kf):
        uv, _ = project(K, T[k], points)
        seen = rng.random(n_pt) < 0.6
        obs_kf.append(np.full(seen.sum(), k))
        obs_pt.append(np.flatnonzero(seen))
        obs_uv.append(uv[seen] + rng.normal(scale=0.5, size=(seen.sum(), 2)))
    obs_kf, obs_pt, obs_uv = map(np.concatenate, (obs_kf, obs_pt, obs_uv))
    used = np.unique(obs_pt)
    remap = np.full(n_pt, -1)
    remap[used] = np.arange(len(used))
    obs_pt = remap[obs_pt]
    points = points[used]
    T0 = T.copy()
    for k in range(2, n_kf):
        T0[k] = make_pose(Rotation.from_rotvec(rng.normal(scale=0.005, size=3)).as_matrix() @ T[k][:3, :3],
                          T[k][:3, 3] + rng.normal(scale=0.1, size=3))
    P0 = points + rng.normal(scale=0.3, size=points.shape)
    fixed = np.zeros(n_kf, dtype=bool)
    fixed[:2] = True
    out = {"keyframes": n_kf, "points": int(len(points)), "observations": int(len(obs_kf))}
    solvers = (
        ("ours_lm_schur", bundle_adjust, 20),
        ("scipy_least_squares", bundle_adjust_scipy, 20),
        ("scipy_least_squares_200", bundle_adjust_scipy, 200),
    )
    for name, solver, iterations in solvers:
        wall = time.perf_counter()
        result = solver(K, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=2.0, max_iterations=iterations)
        out[name] = {"seconds": round(time.perf_counter() - wall, 3), "iterations": result.iterations,
                     "initial_rms_px": round(result.initial_rms_px, 4), "final_rms_px": round(result.final_rms_px, 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, metavar="OUT", help="result file to write")
    parser.add_argument("--frames", type=int, default=150, help="frames per phantom sequence (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="phantom seed (default: %(default)s)")
    parser.add_argument("--motions", nargs="+", default=list(MOTIONS), choices=MOTIONS + EXTRA_MOTIONS,
                        help="motion types to run (default: %(default)s)")
    parser.add_argument("--width", type=int, default=384, help="phantom width, px (default: %(default)s)")
    parser.add_argument("--height", type=int, default=320, help="phantom height, px (default: %(default)s)")
    parser.add_argument("--fps", type=float, default=25.0, help="phantom frame rate (default: %(default)s)")
    parser.add_argument("--baseline", action="store_true",
                        help="ours without descriptor relocalisation and segment merging (the SLAM before issue 16)")
    parser.add_argument("--work", default="/tmp/arthrosplat-bench-slam",
                        help="folder for phantoms (reused) and runs (default: %(default)s)")
    parser.add_argument("--skip-colmap", action="store_true", help="run only our SLAM")
    parser.add_argument("--ba", action="store_true", help="also compare the bundle-adjustment solvers")
    parser.add_argument("--colmap-motions", nargs="+", choices=MOTIONS + EXTRA_MOTIONS,
                        help="motions on which to run pycolmap too (default: all that are run)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("TQDM_DISABLE", "1")

    work = Path(args.work)
    results: dict = {
        "machine": {
            "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "load_average_start": os.getloadavg(),
        },
        "config": {"frames": args.frames, "seed": args.seed, "resolution": f"{args.width}x{args.height}",
                   "fps": args.fps, "baseline": args.baseline},
        "motions": {},
    }
    for motion in args.motions:
        phantom = _phantom(work, motion, args.frames, args.seed, args.width, args.height, args.fps)
        paths = _ingest(phantom, work / f"run-{phantom.name}")
        gt = phantom / "gt" / "trajectory.tum"
        entry = {"ours": _ours(paths, gt, args.baseline)}
        if not args.skip_colmap and (args.colmap_motions is None or motion in args.colmap_motions):
            entry["pycolmap"] = _colmap(paths, gt, work / f"colmap-{motion}")
            entry["speedup_wall"] = round(entry["pycolmap"]["wall_s"] / entry["ours"]["wall_s"], 2)
            entry["speedup_cpu"] = round(entry["pycolmap"]["cpu_s"] / entry["ours"]["cpu_s"], 2)
        results["motions"][motion] = entry
        print(motion, json.dumps(entry), flush=True)
        _write(args.json, results)  # after every motion: a long run keeps what it finished
    if args.ba:
        results["bundle_adjustment"] = _ba_comparison()
        print("ba", json.dumps(results["bundle_adjustment"]), flush=True)
    _write(args.json, results)
    return 0


def _write(path: str, results: dict) -> None:
    results["machine"]["load_average_end"] = os.getloadavg()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
