"""End-to-end reconstruction benchmark on the phantom's motion types, plus the loss ablation.

    .venv/bin/python benchmarks/reconstruct.py --json OUT.json [--motions common,pivot,inout,roll]
        [--frames 200] [--width 384] [--height 320] [--work DIR] [--ablation] [--iterations N]

For each motion: render the phantom (reused from ``--work`` when it exists with the same
settings), run ``reconstruct`` from scratch in a child process, and record seconds per stage
(wall and CPU), Gaussians, train and held-out PSNR/SSIM and the child's peak resident memory.
``--ablation`` then retrains the splat stage on the first motion's run with loss subsets
(photometric only, + depth, + normals, + opacity = all), with both initialisations and with
plane depth; held-out PSNR/SSIM and geometry (RMSE of the opaque centres, mm) of each.
Goals (issue 6): end to end ≤ 600 s (target 300 s) on 2 cores at 200 frames, 384×320;
held-out PSNR ≥ 30, SSIM ≥ 0.88; peak memory ≤ 4 GB. Wall times depend on how loaded the
machine is; the CPU seconds and the load average are recorded beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import geometry_of, phantom  # noqa: E402

ABLATION = {
    "photometric loss only": "none",
    "+depth": "depth",
    "+normals": "depth,consistency,normal,smoothness",
    "+opacity (all)": "depth,consistency,normal,smoothness,opacity",   # at the paper's weight 0.01
}


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "cuda": torch.cuda.is_available()}


def run_one(args: argparse.Namespace) -> None:
    """Child process: one reconstruct; prints a JSON line with the summary, CPU time and peak RSS."""
    from arthrosplat.depth.stage import DepthConfig
    from arthrosplat.ingest.stage import IngestConfig
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.train import TrainConfig

    source = Path(args.one)
    conf = TrainConfig() if args.iterations is None else TrainConfig(iterations=args.iterations)
    cpu_started = time.process_time()
    summary = reconstruct(IngestConfig(input=str(source / "video.mp4"), camera=str(source / "camera.json"),
                                       long_side=0),
                          SlamConfig(), DepthConfig(estimator="stereo"), conf, RunPaths(Path(args.run)), force=True)
    summary["cpu_seconds"] = round(time.process_time() - cpu_started, 2)
    summary["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    print("RESULT " + json.dumps(summary))


def ablation(run: Path, source: Path, iterations: int | None) -> dict:
    """Retrain the splat stage of ``run`` with loss subsets, both initialisations and both depth
    renders (no export); images and geometry (``source``: its phantom) of each. Plain colours:
    ``train`` gets no light model, so the variants compare the losses alone
    (``benchmarks/photometric.py`` measures the light model)."""
    from dataclasses import replace

    import torch

    from arthrosplat.evaluate.pipeline import load_ground_truth
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.cli import losses_without
    from arthrosplat.splat.train import TrainConfig, evaluate_views, flat_log_scale, load_scene, train

    base = TrainConfig() if iterations is None else TrainConfig(iterations=iterations)
    device = torch.device("cpu")
    scene = load_scene(RunPaths(run), base, device)
    held = scene.held_keyframes + scene.held_frames
    variants = {name: replace(base, losses=replace(base.losses, **losses_without(
        set() if terms == "none" else set(terms.split(","))))) for name, terms in ABLATION.items()}
    # The opacity term is off by default (measured, docs/training.md): its row uses the paper's weight.
    opacity = variants["+opacity (all)"]
    variants["+opacity (all)"] = replace(opacity, losses=replace(opacity.losses, opacity=0.01))
    variants["init sparse (all losses)"] = replace(base, init="sparse")
    variants["plane depth (all losses)"] = replace(base, depth_render="plane")
    gt = load_ground_truth(source / "gt", json.loads((source / "phantom.json").read_text())["config"]["fps"])
    results = {}
    for name, conf in variants.items():
        wall, cpu = time.time(), time.process_time()
        params, history = train(scene, conf, device)
        flat = flat_log_scale(scene, conf)
        train_metrics = evaluate_views(params, scene.train, conf, flat)
        held_metrics = evaluate_views(params, held, conf, flat)
        results[name] = {
            "train_psnr": train_metrics["psnr"], "train_ssim": train_metrics["ssim"],
            "heldout_psnr": held_metrics["psnr"], "heldout_ssim": held_metrics["ssim"],
            "gaussians": len(params["means"]), "initial_gaussians": history["initial_gaussians"],
            "train_wall_s": round(time.time() - wall, 1), "train_cpu_s": round(time.process_time() - cpu, 1),
            "loss_curve": [(s["step"], round(s["photometric"], 5)) for s in history["steps"][::4]],
            "geometry": geometry_of(params, flat, run, gt, run.parent / f"ablation-eval-{len(results)}"),
        }
        print(f"ablation {name}: held-out PSNR {held_metrics['psnr']:.2f} SSIM {held_metrics['ssim']:.3f}",
              file=sys.stderr)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--motions", default="common,pivot,inout,roll", help="comma-separated phantom motions")
    parser.add_argument("--frames", type=int, default=200, help="phantom frames (default 200)")
    parser.add_argument("--width", type=int, default=384, help="phantom width (default 384)")
    parser.add_argument("--height", type=int, default=320, help="phantom height (default 320)")
    parser.add_argument("--work", default="bench-out/reconstruct", help="folder for phantoms and runs")
    parser.add_argument("--iterations", type=int, default=None, help="training iterations (default: TrainConfig's)")
    parser.add_argument("--ablation", action="store_true", help="also run the loss / initialisation ablation")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--run", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        run_one(args)
        return 0
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results = {"machine": machine(), "frames": args.frames, "resolution": [args.width, args.height],
               "load_average_start": os.getloadavg(), "motions": {}}
    first_run = first_source = None
    for motion in [m.strip() for m in args.motions.split(",") if m.strip()]:
        source = phantom(work, motion, args.frames, args.width, args.height)
        run = work / f"run-{motion}-{args.frames}-{args.width}x{args.height}"
        first_run, first_source = first_run or run, first_source or source
        command = [sys.executable, __file__, "--json", "-", "--one", str(source), "--run", str(run)]
        if args.iterations is not None:
            command += ["--iterations", str(args.iterations)]
        started = time.time()
        child = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "TQDM_DISABLE": "1"})
        wall = time.time() - started
        lines = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
        if child.returncode != 0 or not lines:
            results["motions"][motion] = {"error": child.stderr[-2000:], "wall_s": round(wall, 1)}
            print(f"{motion}: failed\n{child.stderr[-2000:]}", file=sys.stderr)
            continue
        summary = json.loads(lines[-1][len("RESULT "):])
        summary["wall_s_with_startup"] = round(wall, 1)
        results["motions"][motion] = summary
        print(f"{motion}: {summary['seconds_this_call']['total']:.0f} s, {summary['gaussians']} Gaussians, held-out "
              f"PSNR {summary['heldout_psnr']:.2f} SSIM {summary['heldout_ssim']:.3f}, peak "
              f"{summary['peak_rss_mb']:.0f} MB", file=sys.stderr)
    if args.ablation and first_run is not None and (first_run / "stages" / "depth.json").is_file():
        results["ablation"] = {"run": str(first_run), "variants": ablation(first_run, first_source, args.iterations)}
    results["load_average_end"] = os.getloadavg()
    text = json.dumps(results, indent=2)
    if args.json == "-":
        print(text)
    else:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "src"))
    os.environ.setdefault("TQDM_DISABLE", "1")
    sys.exit(main())
