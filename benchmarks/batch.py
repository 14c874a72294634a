"""Throughput of ``arthrosplat batch`` (sequences per minute) for 1 vs 2 concurrent tasks.

    .venv/bin/python benchmarks/batch.py --json OUT.json [--sequences 4] [--frames 200] [--width 384]
        [--height 320] [--iterations N] [--settings 1x1,1x2,2x1] [--work DIR]

Renders one phantom (reused from ``--work``), copies it as ``--sequences`` sequences and runs the
batch once per setting ``CONCURRENTxCPUS``: a fresh local Ray cluster with ``CONCURRENT * CPUS``
CPUs and ``--cpus-per-task CPUS`` (also each task's torch threads), every stage recomputed
(``--force``). Records the wall seconds, sequences per minute, the load average before and after
and which setting gives the best total. Wall times mean something only on an otherwise idle
machine; the load average says how idle it was.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import phantom  # noqa: E402


def parse_settings(text: str) -> list[tuple[int, int]]:
    settings = []
    for item in text.split(","):
        concurrent, cpus = item.lower().split("x")
        settings.append((int(concurrent), int(cpus)))
    return settings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, type=Path, help="where to write the results")
    parser.add_argument("--sequences", type=int, default=4, help="sequences per batch (default 4)")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--height", type=int, default=320)
    parser.add_argument("--iterations", type=int, default=None, help="training steps (default: reconstruct's)")
    parser.add_argument("--settings", default="1x1,1x2,2x1",
                        help="CONCURRENTxCPUS_PER_TASK settings, comma-separated (default 1x1,1x2,2x1)")
    parser.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "work" / "batch")
    args = parser.parse_args()

    import ray

    from arthrosplat.batch.cli import reconstruct_options
    from arthrosplat.batch.core import BatchOptions, run_batch
    from arthrosplat.batch.manifest import load_sequences
    from arthrosplat.cli import build_parser

    source = phantom(args.work, "common", args.frames, args.width, args.height)
    inputs = args.work / f"inputs-{args.sequences}-{source.name}"
    for number in range(args.sequences):
        folder = inputs / f"seq{number:02d}"
        if not (folder / "video.mp4").is_file():
            folder.mkdir(parents=True, exist_ok=True)
            shutil.copy(source / "video.mp4", folder / "video.mp4")
            shutil.copy(source / "camera.json", folder / "camera.json")
    sequences = load_sequences(inputs)
    flags = ["--estimator", "stereo", "--long-side", "0"]
    if args.iterations is not None:
        flags += ["--iterations", str(args.iterations)]
    forwarded = reconstruct_options(build_parser().parse_args(["batch", str(inputs), "--out", "ROOT", *flags]))

    results = []
    for concurrent, cpus in parse_settings(args.settings):
        root = args.work / f"root-{concurrent}x{cpus}"
        shutil.rmtree(root, ignore_errors=True)
        load_before = os.getloadavg()
        ray.init(address="local", num_cpus=concurrent * cpus, object_store_memory=100 * 1024 ** 2,
                 include_dashboard=False, log_to_driver=False)
        started = time.time()
        try:
            summary = run_batch(sequences, root, BatchOptions(reconstruct_options=forwarded, force=True,
                                                              cpus_per_task=cpus))
        finally:
            ray.shutdown()
        seconds = time.time() - started
        row = {"concurrent": concurrent, "cpus_per_task": cpus, "torch_threads": cpus,
               "sequences": len(sequences), "finished": summary["counts"]["finished"],
               "seconds": round(seconds, 1), "sequences_per_minute": round(60.0 * len(sequences) / seconds, 3),
               "loadavg_before": [round(x, 2) for x in load_before],
               "loadavg_after": [round(x, 2) for x in os.getloadavg()]}
        print(json.dumps(row), flush=True)
        results.append(row)
    best = max(results, key=lambda r: r["sequences_per_minute"])
    out = {"cores": os.cpu_count(), "frames": args.frames, "width": args.width, "height": args.height,
           "iterations": args.iterations, "results": results,
           "best": {k: best[k] for k in ("concurrent", "cpus_per_task", "sequences_per_minute")}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["best"]))


if __name__ == "__main__":
    main()
