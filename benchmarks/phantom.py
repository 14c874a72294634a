"""Benchmark: render the default phantom (200 frames at 384×320) and time it.

Goal (issue 2): ≤ 60 s on 2 cores, with progress printed. Reports wall and CPU seconds: on a
shared machine the wall clock includes waiting for other jobs, the CPU time does not. The knee mesh
is built once per machine and cached (``$ARTHROSPLAT_CACHE``); pass ``--cold`` to time that build
too. Numba kernels are
compiled (and cached) by a warm-up render before the clock starts.

    .venv/bin/python benchmarks/phantom.py --json benchmarks/results/phantom.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path, help="write the result to this JSON file")
    parser.add_argument("--frames", type=int, default=200, help="frames to render (default: %(default)s)")
    parser.add_argument("--width", type=int, default=384, help="image width (default: %(default)s)")
    parser.add_argument("--height", type=int, default=320, help="image height (default: %(default)s)")
    parser.add_argument("--motion", default="common", help="scope motion (default: %(default)s)")
    parser.add_argument("--motion-blur", action="store_true", help="time the motion-blurred variant")
    parser.add_argument("--cold", action="store_true", help="rebuild the knee mesh (no cache) inside the timing")
    args = parser.parse_args()

    if args.cold:
        os.environ["ARTHROSPLAT_CACHE"] = ""
    from arthrosplat.phantom import PhantomConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        if not args.cold:
            generate(Path(tmp) / "warmup", PhantomConfig(frames=2, width=64, height=48))
        conf = PhantomConfig(frames=args.frames, width=args.width, height=args.height, motion=args.motion,
                             motion_blur=args.motion_blur)
        load_start = os.getloadavg()[0]
        cpu_start = time.process_time()
        start = time.perf_counter()
        summary = generate(Path(tmp) / "phantom", conf)
        seconds = time.perf_counter() - start
        cpu_seconds = time.process_time() - cpu_start
        load = os.getloadavg()
    result = {
        "benchmark": "phantom",
        "frames": args.frames,
        "size": f"{args.width}x{args.height}",
        "motion": args.motion,
        "motion_blur": args.motion_blur,
        "mesh_build_timed": args.cold,
        "seconds": round(seconds, 2),
        "frames_per_second": round(args.frames / seconds, 2),
        "cpu_seconds": round(cpu_seconds, 2),
        "goal_seconds": 60.0,
        "goal_met": seconds <= 60.0,
        # On a machine shared with other jobs the wall clock measures the queue; the process's own
        # CPU time (all its threads) bounds what an idle machine of the same cores needs, apart
        # from I/O waits (fsync of ~800 files).
        "cpu_seconds_within_goal": cpu_seconds <= 60.0,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "load_average_1m_at_start": round(load_start, 2),
                    "load_average_1m_at_end": round(load[0], 2)},
        "motion_summary": summary["motion"],
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
