"""The scope's photometric model in training: with and without, on the phantom's motion types.

    .venv/bin/python benchmarks/photometric.py --json OUT.json [--motions common,pivot,inout,roll]
        [--frames 60] [--width 192] [--height 160] [--iterations 300] [--work DIR] [--tracking]

For each motion: render the phantom (reused from ``--work`` when it exists with the same settings),
run ingest → slam → depth (stereo estimator; reused when finished), then train the splat stage
twice from the same initialisation with the same iterations — plain, and with
``TrainConfig.photometric`` — and record for each: held-out PSNR/SSIM (held-out keyframes and
non-keyframes; with the model, held-out frames get exposure gains interpolated from the training
frames), geometry RMSE of the opaque Gaussians' centres against the GT mesh (``arthrosplat
evaluate``'s alignment: trajectory Sim(3) + ICP), and for the model the fitted exposure against
the phantom's true auto-exposure gain (``gt/exposure.json``), both divided by their value at the
first training frame (the gauge): Pearson correlation of log gains and median / max relative error.

``--depth-cue`` replaces the stereo pseudo depth by the SIMULATED monocular network of
``benchmarks/depth.py`` (poor depth, wrong in dark cavities) before the same comparison: does
the light's fall-off, a depth cue, rescue geometry (LightNeuS's claim)?
``--tracking`` instead runs SLAM on each phantom with each illumination normalisation before
point tracking (none, the per-frame scope model ``scope``, the default ``local``) and records
registered frames and ATE against the GT trajectory.

Goal (issue 9): held-out PSNR +2 dB, RMSE not worse. Timings depend on how loaded the (shared)
machine is; the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import geometry_of, phantom  # noqa: E402


def prepare(source: Path, run: Path) -> None:
    """ingest → slam → depth into ``run`` (each stage skips itself when already finished)."""
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import main as depth_main
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main as slam_main

    paths = RunPaths(run)
    ingest_main(IngestConfig(input=str(source / "video.mp4"), camera=str(source / "camera.json"), long_side=0), paths)
    slam_main(SlamConfig(), paths)
    depth_main(DepthConfig(estimator="stereo"), paths)


def exposure_agreement(model, source: Path) -> dict:
    """Fitted vs true per-frame gain over the learned frames, both divided by the first one's."""
    truth = {int(row["index"]): float(row["gain"])
             for row in json.loads((source / "gt" / "exposure.json").read_text())["frames"]}
    fitted = model.to_json()["frames"]
    frames = [row["index"] for row in fitted if row["index"] in truth]
    g_fit = np.array([np.mean(row["gain"]) for row in fitted if row["index"] in truth])
    g_true = np.array([truth[f] for f in frames])
    g_true = g_true / g_true[0]
    g_fit = g_fit / g_fit[0]
    relative = np.abs(g_fit / g_true - 1.0)
    log_true, log_fit = np.log(g_true), np.log(g_fit)
    correlation = float(np.corrcoef(log_true, log_fit)[0, 1]) if np.std(log_true) > 0 and np.std(log_fit) > 0 else None
    return {"frames": len(frames), "log_gain_correlation": correlation,
            "median_relative_error": float(np.median(relative)), "max_relative_error": float(relative.max()),
            "true_gain_range": [float(g_true.min()), float(g_true.max())],
            "fitted_gain_range": [float(g_fit.min()), float(g_fit.max())],
            "profile": model.to_json()["profile"], "vignetting": model.to_json()["vignetting"],
            "ambient": model.to_json()["ambient"]}


TRACKING_NORMALISATIONS = ("none", "scope", "local")


def tracking_comparison(source: Path, work: Path) -> dict:
    """SLAM on the phantom's frames with each illumination normalisation before point tracking:
    registered frames, ATE / RPE against the GT trajectory (evo), seconds."""
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main as slam_main

    out = {}
    for method in TRACKING_NORMALISATIONS:
        paths = RunPaths(work / f"track-{source.name}-{method}")
        config = IngestConfig(input=str(source / "video.mp4"), camera=str(source / "camera.json"), long_side=0)
        ingest_main(config, paths)
        started = time.time()
        summary = slam_main(SlamConfig(illumination=method), paths, force=True)
        metrics = evaluate_trajectory_files(paths.trajectory, source / "gt" / "trajectory.tum")
        out[method] = {"frames_registered": summary["frames_registered"], "frames_total": summary["frames_total"],
                       "ate_mm": metrics["ate_rmse"], "rpe_mm": metrics["rpe_trans_rmse"],
                       "rpe_deg": metrics["rpe_rot_rmse_deg"], "seconds": round(time.time() - started, 1)}
        print(f"{source.name} tracking {method}: ATE {metrics['ate_rmse']:.3f} mm, "
              f"{summary['frames_registered']}/{summary['frames_total']} frames", file=sys.stderr)
    return out


def depth_cue(source: Path, run: Path, iterations: int, work: Path) -> dict:
    """Brightness as a depth cue: the prepared ``run``'s ingest and SLAM with its pseudo depth
    replaced by the SIMULATED monocular network of ``benchmarks/depth.py`` (smooth warp, noise,
    wrong depth in dark cavities) through the depth stage's scale recovery; then :func:`compare`
    (plain vs photometric training, same iterations, geometry RMSE of both)."""
    import shutil

    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.depth.stage import main as depth_main
    from arthrosplat.io import load_npy
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_sparse_map
    from depth import SimulatedMonocularNetwork

    cue = work / f"cue-{run.name}"
    if cue.exists():
        shutil.rmtree(cue)
    shutil.copytree(run, cue, ignore=shutil.ignore_patterns("depth", "splat", "splat.ply", "points.ply", "eval",
                                                           "photometric.json", "depth.json", "splat.json"))
    # The keyframes the depth stage will ask the estimator for: those of the sparse map.
    frames = [int(f) for f in load_sparse_map(RunPaths(cue)).keyframe_indices]
    gt_depth = {f: load_npy(source / "gt" / "depth" / f"{f:06d}.npy", "GT depth") for f in frames}
    depth_main(DepthConfig(), RunPaths(cue), force=True, estimator=SimulatedMonocularNetwork(gt_depth))
    return compare(source, cue, iterations, work)


def compare(source: Path, run: Path, iterations: int, work: Path) -> dict:
    """Train plain and with the photometric model on one prepared run; metrics of both."""
    import torch

    from arthrosplat.evaluate.ground_truth import load_ground_truth
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.initialisation import flat_log_scale
    from arthrosplat.splat.photometric import model_for_scene
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.scene import load_scene
    from arthrosplat.splat.train import train

    device = torch.device("cpu")
    base = TrainConfig(iterations=iterations, device="cpu", backend="cpu")
    scene = load_scene(RunPaths(run), base, device)
    held = scene.held_keyframes + scene.held_frames
    fps = json.loads((source / "phantom.json").read_text())["config"]["fps"]
    gt = load_ground_truth(source / "gt", fps)
    out = {"train_keyframes": len(scene.train), "heldout_views": len(held)}
    for name, on in (("plain", False), ("photometric", True)):
        conf = replace(base, photometric=on)
        model = model_for_scene(scene, conf.photometric_config) if on else None
        wall, cpu = time.time(), time.process_time()
        params, _ = train(scene, conf, device, photometric=model)
        flat = flat_log_scale(scene, conf)
        result = {"train_wall_s": round(time.time() - wall, 1), "train_cpu_s": round(time.process_time() - cpu, 1),
                  "gaussians": len(params["means"])}
        for split, views in (("train", scene.train), ("heldout", held)):
            metrics = evaluate_views(params, views, conf, flat, photometric=model)
            result[f"{split}_psnr"], result[f"{split}_ssim"] = metrics["psnr"], metrics["ssim"]
        print(f"{run.name} {name}: held-out PSNR {result['heldout_psnr']:.2f} SSIM {result['heldout_ssim']:.3f}",
              file=sys.stderr)
        if model is not None:
            result["exposure"] = exposure_agreement(model, source)
        result["geometry"] = geometry_of(params, flat, run, gt, work / f"eval-{run.name}-{name}")
        out[name] = result
        print(f"{run.name} {name}: RMSE {result['geometry'].get('rmse_mm', float('nan')):.3f} mm", file=sys.stderr)
    out["delta_heldout_psnr_db"] = out["photometric"]["heldout_psnr"] - out["plain"]["heldout_psnr"]
    out["delta_rmse_mm"] = out["photometric"]["geometry"]["rmse_mm"] - out["plain"]["geometry"]["rmse_mm"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", required=True, help="where to write the results ('-': stdout)")
    parser.add_argument("--motions", default="common,pivot,inout,roll", help="comma-separated phantom motions")
    parser.add_argument("--frames", type=int, default=60, help="phantom frames (default 60)")
    parser.add_argument("--width", type=int, default=192, help="phantom width (default 192)")
    parser.add_argument("--height", type=int, default=160, help="phantom height (default 160)")
    parser.add_argument(
        "--iterations", type=int, default=300, help="training iterations of both variants (default 300)"
    )
    parser.add_argument("--work", default="bench-out/photometric", help="folder for phantoms and runs")
    parser.add_argument("--depth-cue", action="store_true",
                        help="only the brightness-as-depth-cue study: plain vs photometric training on pseudo "
                             "depth from the SIMULATED monocular network")
    parser.add_argument("--tracking", action="store_true",
                        help="only compare the illumination normalisations before point tracking (SLAM ATE)")
    parser.add_argument("--threads", type=int, default=1,
                        help="PyTorch threads (default 1: on the shared 2 cores, more only spin against numba)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.tracking:
        tracking = {"frames": args.frames, "resolution": [args.width, args.height],
                    "normalisations": list(TRACKING_NORMALISATIONS), "load_average_start": os.getloadavg(),
                    "motions": {}}
        for motion in [m.strip() for m in args.motions.split(",") if m.strip()]:
            tracking["motions"][motion] = tracking_comparison(
                phantom(work, motion, args.frames, args.width, args.height), work)
        tracking["load_average_end"] = os.getloadavg()
        _write(args.json, tracking)
        return 0
    results = {"machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                           "note": "2 cores shared with other engineers: timings are noisy"},
               "frames": args.frames, "resolution": [args.width, args.height], "iterations": args.iterations,
               "load_average_start": os.getloadavg(), "motions": {},
               "pseudo_depth": ("SIMULATED monocular network (benchmarks/depth.py), benchmark only" if args.depth_cue
                                else "stereo (the depth stage's weight-free estimator)"),
               "tracking_normalisation": "benchmarks/photometric.py --tracking (its own result file)"}
    for motion in [m.strip() for m in args.motions.split(",") if m.strip()]:
        started = time.time()
        source = phantom(work, motion, args.frames, args.width, args.height)
        run = work / f"run-{motion}-{args.frames}-{args.width}x{args.height}"
        prepare(source, run)
        study = depth_cue if args.depth_cue else compare
        results["motions"][motion] = {**study(source, run, args.iterations, work),
                                      "wall_s": round(time.time() - started, 1)}
        if args.json != "-":
            _write(args.json, results)      # partial results survive an interrupted run
    deltas = [m["delta_heldout_psnr_db"] for m in results["motions"].values()]
    results["mean_delta_heldout_psnr_db"] = float(np.mean(deltas)) if deltas else None
    results["load_average_end"] = os.getloadavg()
    _write(args.json, results)
    return 0


def _write(target: str, results: dict) -> None:
    text = json.dumps(results, indent=2)
    if target == "-":
        print(text)
    else:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(text + "\n")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    os.environ.setdefault("TQDM_DISABLE", "1")
    sys.exit(main())
