"""End-to-end reconstruction benchmark on the phantom's motion types and the real sequences, plus the loss ablation.

    .venv/bin/python benchmarks/reconstruct.py --json OUT.json [--motions common,pivot,inout,roll]
        [--texture fine|none] [--frames 200] [--width 384] [--height 320] [--work DIR] [--ablation]
        [--iterations N] [--curve-points 8] [--real DIR] [--no-real] [--long-side 384]

For each motion: render the phantom with the tissue texture ``--texture`` (default ``fine``: the
1–3 px high-contrast detail of issue 14; ``none``: the smooth textures of the earlier figures;
reused from ``--work`` when it exists with the same settings), run ``reconstruct`` from scratch in a
child process, and record seconds per stage (wall and CPU), Gaussians, train and held-out
PSNR/SSIM and the child's peak resident memory. Then the same on every real sequence with a
moving camera (``benchmarks/real_data.py``'s layout: the committed ones, converted into
``--work``, and those converted into ``--real DIR``; frames brought to ``--long-side``), scored
also inside the hand-made field-of-view mask.

Every run also records ``curve``: held-out PSNR/SSIM and Gaussians at ``--curve-points`` evenly
spaced steps of training against the training's CPU seconds so far (the curve's own evaluation
excluded; ``_common.TrainingCurve``), plotted into ``OUT.curve.png``; and the saved held-out
renders scored as ``arthrosplat evaluate`` scores images, with and without the frames' specular
highlights (``heldout_psnr_no_specular``, ``heldout_ssim_no_specular``; ``rescored``).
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
from _common import (  # noqa: E402
    TrainingCurve,
    geometry_of,
    heldout_scores,
    phantom,
    plot_curves,
    real_sequences,
    score_saved_renders,
    why_not_reconstructable,
)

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
    """Child process: one reconstruct of ``--one`` (a video or a frame folder) with ``--camera``;
    prints a JSON line with the summary, the training curve, CPU time and peak RSS."""
    from dataclasses import replace

    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.presets import preset_config

    conf = preset_config(args.quality)
    conf = conf if args.iterations is None else replace(conf, iterations=args.iterations)
    curve = TrainingCurve(conf.iterations, heldout_scores(conf), args.curve_points)
    cpu_started = time.process_time()
    try:
        summary = reconstruct(IngestConfig(input=args.one, camera=args.camera, long_side=args.long_side,
                                           fps=args.fps),
                              SlamConfig(), DepthConfig(estimator="stereo"), conf, RunPaths(Path(args.run)),
                              force=True, on_step=curve)
    except ArthrosplatError as exc:  # the pipeline's own refusal: its message, not a traceback
        print("ERROR " + json.dumps(str(exc)))
        sys.exit(2)
    summary["cpu_seconds"] = round(time.process_time() - cpu_started, 2)
    summary["curve_eval_cpu_s"] = round(curve.evaluating_cpu_s, 2)  # inside cpu_seconds and the splat stage's
    summary["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    summary["curve"] = curve.entries
    print("RESULT " + json.dumps(summary))


def reconstruct_in_child(args: argparse.Namespace, source: Path, camera: Path, run: Path, long_side: int,
                         fps: float | None) -> dict:
    """``run_one`` in a child process (a fresh peak RSS, no state shared between runs); its summary,
    the saved renders' scores, or ``{"error": ...}``."""
    command = [sys.executable, __file__, "--json", "-", "--one", str(source), "--camera", str(camera), "--run",
               str(run), "--long-side", str(long_side), "--curve-points", str(args.curve_points)]
    if fps is not None:
        command += ["--fps", str(fps)]
    if args.iterations is not None:
        command += ["--iterations", str(args.iterations)]
    command += ["--quality", args.quality]
    started = time.time()
    child = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "TQDM_DISABLE": "1"})
    wall = time.time() - started
    lines = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
    refusals = [line for line in child.stdout.splitlines() if line.startswith("ERROR ")]
    if refusals:
        message = json.loads(refusals[-1][len("ERROR "):])
        print(f"{run.name}: {message}", file=sys.stderr)
        return {"error": message, "wall_s": round(wall, 1)}
    if child.returncode != 0 or not lines:
        print(f"{run.name}: failed\n{child.stderr[-2000:]}", file=sys.stderr)
        return {"error": child.stderr[-2000:], "wall_s": round(wall, 1)}
    summary = json.loads(lines[-1][len("RESULT "):])
    summary["wall_s_with_startup"] = round(wall, 1)
    summary["rescored"] = score_saved_renders(run)
    summary["heldout_psnr_no_specular"] = summary["rescored"].get("psnr_no_specular")
    summary["heldout_ssim_no_specular"] = summary["rescored"].get("ssim_no_specular")
    print(f"{run.name}: {summary['seconds_this_call']['total']:.0f} s, {summary['gaussians']} Gaussians, held-out "
          f"PSNR {_fmt(summary['heldout_psnr'])} SSIM {_fmt(summary['heldout_ssim'], 3)} (without speculars "
          f"{_fmt(summary['heldout_psnr_no_specular'])} / {_fmt(summary['heldout_ssim_no_specular'], 3)}), peak "
          f"{summary['peak_rss_mb']:.0f} MB", file=sys.stderr)
    return summary


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def real_runs(args: argparse.Namespace, work: Path) -> dict:
    """``reconstruct`` on every real sequence that has a camera motion; the others say why not."""
    out = {}
    for name, sequence in real_sequences(args.real, work / "real").items():
        skipped = why_not_reconstructable(name, sequence)
        if skipped:
            out[name] = {"skipped": skipped}
            continue
        info = json.loads((sequence / "sequence.json").read_text())
        run = work / f"run-real-{name}-{args.long_side}"
        summary = reconstruct_in_child(args, sequence / "frames", sequence / "camera.json", run, args.long_side,
                                       float(info["fps"]))
        if "error" not in summary:
            inside = score_saved_renders(run, sequence / "reference_mask.png")
            summary["inside_reference_mask"] = inside
        out[name] = summary
    return out


def ablation(run: Path, source: Path, iterations: int | None) -> dict:
    """Retrain the splat stage of ``run`` with loss subsets, both initialisations and both depth
    renders (no export); images and geometry (``source``: its phantom) of each. Plain colours:
    ``train`` gets no light model, so the variants compare the losses alone
    (``benchmarks/photometric.py`` measures the light model)."""
    from dataclasses import replace

    import torch

    from arthrosplat.evaluate.ground_truth import load_ground_truth
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.config import TrainConfig, losses_without
    from arthrosplat.splat.initialisation import flat_log_scale
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.scene import load_scene
    from arthrosplat.splat.train import train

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
    parser.add_argument("--texture", choices=("none", "fine"), default="fine",
                        help="the phantom's tissue texture (default fine: issue 14's trial)")
    parser.add_argument("--frames", type=int, default=200, help="phantom frames (default 200)")
    parser.add_argument("--width", type=int, default=384, help="phantom width (default 384)")
    parser.add_argument("--height", type=int, default=320, help="phantom height (default 320)")
    parser.add_argument("--work", default="bench-out/reconstruct", help="folder for phantoms and runs")
    parser.add_argument("--iterations", type=int, default=None, help="training iterations (default: TrainConfig's)")
    parser.add_argument("--quality", default="default", choices=("fast", "default", "high", "gpu"),
                        help="the splat stage's preset (splat/presets.py; --iterations overrides its steps)")
    parser.add_argument("--ablation", action="store_true", help="also run the loss / initialisation ablation")
    parser.add_argument("--curve-points", type=int, default=8, help="points of the PSNR-vs-CPU curve (default 8)")
    parser.add_argument("--real", type=Path, default=None,
                        help="folder of real sequences converted by benchmarks/real_data.py (the committed ones "
                             "are found without it)")
    parser.add_argument("--no-real", action="store_true", help="skip the real sequences")
    parser.add_argument("--long-side", type=int, default=384,
                        help="working resolution's long side for the real sequences (default 384)")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--camera", help=argparse.SUPPRESS)
    parser.add_argument("--fps", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--run", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        run_one(args)
        return 0
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    results = {"machine": machine(), "frames": args.frames, "resolution": [args.width, args.height],
               "texture": args.texture, "quality": args.quality, "load_average_start": os.getloadavg(), "motions": {}}
    first_run = first_source = None
    tag = "" if args.texture == "none" else f"-{args.texture}"
    for motion in [m.strip() for m in args.motions.split(",") if m.strip()]:
        source = phantom(work, motion, args.frames, args.width, args.height, args.texture)
        run = work / f"run-{motion}-{args.frames}-{args.width}x{args.height}{tag}"
        first_run, first_source = first_run or run, first_source or source
        results["motions"][motion] = reconstruct_in_child(args, source / "video.mp4", source / "camera.json", run, 0,
                                                          None)
    if not args.no_real:
        results["real"] = {"long_side": args.long_side, "sequences": real_runs(args, work)}
    curves = {f"{name} ({args.texture})": entry.get("curve") for name, entry in results["motions"].items()}
    curves.update({f"real {name}": entry.get("curve") for name, entry in results.get("real", {}).get(
        "sequences", {}).items()})
    # a run without held-out views (a short real clip) has a curve of Gaussians only: nothing to plot
    curves = {name: c for name, c in curves.items() if c and any(p["heldout_psnr"] is not None for p in c)}
    if curves:
        plot = (work / "reconstruct.curve.png") if args.json == "-" else Path(args.json).with_suffix(".curve.png")
        plot_curves(plot, curves)
        results["curve_plot"] = str(plot)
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
