"""Held-out PSNR against training CPU seconds for splat-stage variants on finished runs (issue 27).

    PYTHONPATH=src .venv/bin/python benchmarks/splat_variants.py --run RUN [--run RUN2 ...]
        --variant NAME=PRESET[+JSON] [--variant ...] --json OUT.json [--curve-points 8] [--work DIR]
        [--parallel 2]

Each variant is a quality preset (``splat/presets.py``: fast, default, high; ``old`` = ``--init depth``,
the default, whatever the preset's init) plus optional ``TrainConfig`` field changes as JSON
(nested dataclasses as objects), e.g. ``dense=default+{"iterations": 1500}``. For every run and
variant the run's ingest, slam and depth results are copied into ``--work`` and the splat stage
is retrained from scratch in a child process with ``_common.TrainingCurve`` (held-out PSNR/SSIM
at ``--curve-points`` evenly spaced steps against the training's own CPU seconds). ``--parallel
2`` runs the variants of a run two at a time, so old and new share the machine's load (CPU
seconds are the comparison; wall time is recorded too). Writes OUT.json and OUT.curve.png.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import TrainingCurve, heldout_scores, plot_curves  # noqa: E402

OLD = {"init": "depth"}  # the default initialisation (the dense one was measured against it)


def variant_config(spec: str):
    """``PRESET[+JSON]`` → a ``TrainConfig`` (``old`` = the default with ``--init depth``)."""
    from dataclasses import replace

    from arthrosplat.splat.presets import preset_config

    preset, _, extra = spec.partition("+")
    changes = dict(OLD) if preset == "old" else {}
    conf = preset_config("default" if preset == "old" else preset)
    changes.update(json.loads(extra) if extra else {})
    for name, value in changes.items():
        current = getattr(conf, name)
        conf = replace(conf, **{name: replace(current, **value) if isinstance(value, dict) else value})
    return conf


def train_one(args: argparse.Namespace) -> None:
    """Child process: retrain the splat stage of ``--one`` with ``--spec``; prints one RESULT line."""
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.stage import main

    conf = variant_config(args.spec)
    curve = TrainingCurve(conf.iterations, heldout_scores(conf), args.curve_points)
    started = time.process_time()
    summary = main(conf, RunPaths(Path(args.one)), force=True, on_step=curve)
    print("RESULT " + json.dumps({
        "heldout_psnr": summary["heldout_psnr"], "heldout_ssim": summary["heldout_ssim"],
        "train_psnr": summary["train_psnr"], "train_ssim": summary["train_ssim"],
        "gaussians": summary["gaussians"], "iterations": conf.iterations,
        "cpu_s": round(time.process_time() - started - curve.evaluating_cpu_s, 1),
        "curve_eval_cpu_s": round(curve.evaluating_cpu_s, 1), "curve": curve.entries}))


def copy_run(source: Path, target: Path) -> None:
    """The run folder without its splat results (ingest, slam, depth and their records)."""
    if target.exists():
        shutil.rmtree(target)
    top = {"splat", "splat.ply", "points.ply", "summary.json", "photometric.json"}
    shutil.copytree(source, target,
                    ignore=lambda folder, names: [n for n in names if Path(folder) == source and n in top])
    record = target / "stages" / "splat.json"
    if record.exists():
        record.unlink()


def run_variant(args: argparse.Namespace, run: Path, name: str, spec: str) -> dict:
    work = Path(args.work) / f"{run.name}-{name}"
    copy_run(run, work)
    command = [sys.executable, __file__, "--one", str(work), "--spec", spec, "--curve-points", str(args.curve_points),
               "--json", "-"]
    started = time.time()
    child = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "TQDM_DISABLE": "1"})
    lines = [line for line in child.stdout.splitlines() if line.startswith("RESULT ")]
    if child.returncode != 0 or not lines:
        print(f"{run.name} {name}: failed\n{child.stderr[-2000:]}", file=sys.stderr)
        return {"spec": spec, "error": child.stderr[-2000:]}
    result = json.loads(lines[-1][len("RESULT "):])
    result.update(spec=spec, wall_s=round(time.time() - started, 1), load_average=os.getloadavg()[0])
    print(f"{run.name} {name}: {result['heldout_psnr']:.2f} / {result['heldout_ssim']:.3f} held out, "
          f"{result['gaussians']} Gaussians, {result['cpu_s']:.0f} CPU s", file=sys.stderr)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", default=[], help="finished run folder (repeatable)")
    parser.add_argument("--variant", action="append", default=[], help="NAME=PRESET[+JSON] (repeatable)")
    parser.add_argument("--json", required=True, help="output JSON ('-': stdout, child mode)")
    parser.add_argument("--curve-points", type=int, default=8)
    parser.add_argument("--work", default="/tmp/splat-variants")
    parser.add_argument("--parallel", type=int, default=1)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--spec", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        train_one(args)
        return
    variants = [v.partition("=")[::2] for v in args.variant]
    results: dict = {"variants": dict(variants), "runs": {}}
    for run in map(Path, args.run):
        with ThreadPoolExecutor(max_workers=max(1, args.parallel)) as pool:
            futures = {name: pool.submit(run_variant, args, run, name, spec) for name, spec in variants}
            results["runs"][str(run)] = {name: future.result() for name, future in futures.items()}
    from arthrosplat.io import write_json

    write_json(Path(args.json), results)
    curves = {f"{Path(run).name} {name}": r.get("curve", []) for run, rs in results["runs"].items()
              for name, r in rs.items()}
    plot_curves(Path(args.json).with_suffix(".curve.png"), curves)


if __name__ == "__main__":
    main()
