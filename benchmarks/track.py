"""Benchmark of ``arthrosplat track`` (issue 28) on the phantom: the goal figures.

RUN is built from one recording (``common`` motion, seed 0), evaluated against its ground truth
(the Sim(3) that ``arthrosplat evaluate`` finds for RUN is the alignment used below), and given a
label ``acl`` from the ground-truth ligament mask of one frame (``arthrosplat annotate --mask``).
A second recording of the same anatomy — another motion and seed, the probe (``--instruments``)
and speculars on — is tracked against RUN, and the same recording with a 1 s blackout (black
frames) in the middle. Figures per trial:

- ``tracked_fraction``: frames not lost / frames;
- ``ate_mm``: RMSE of the tracked camera centres mapped by RUN's own alignment against the new
  recording's ground-truth trajectory (no new fit);
- ``acl_miou``: mean IoU of ``annotations/acl/%06d.png`` against the new recording's ground-truth
  ligament mask, over every frame where the ligament is in view (a lost frame's empty mask counts);
- ``fps`` and ``latency_ms_p95`` from ``track.json``;
- blackout: the frames of the blackout that are lost, and how many frames after the view returns
  the first one is localised again.

Usage::

    python benchmarks/track.py --work /tmp/track-bench [--frames 200] [--size 384x320] [--refine 0,5]

Writes ``benchmarks/results/track.json`` (``--out``). The machine's other load is not controlled:
the fps figures are wall-clock on whatever the two cores are doing.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from arthrosplat.io import read_image, write_image, write_json  # noqa: E402 - after the sys.path entry

ACL_ID = 7  # gt/labels.json
GOALS = {
    "tracked_fraction": 0.95,
    "ate_mm": 0.3,
    "acl_miou": 0.85,
    "fps": 25.0,
    "latency_ms_p95": 60.0,
    "relocalised_within": 5,
}


def cli(*argv: Any) -> None:
    """Run ``arthrosplat -q ARGV`` (a fresh process: the figures of each command are its own)."""
    subprocess.run(
        [sys.executable, "-m", "arthrosplat", "-q", *map(str, argv)],
        check=True,
        cwd=ROOT,
        env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"},
        stdout=subprocess.DEVNULL,
    )


def phantom(out: Path, motion: str, seed: int, frames: int, size: tuple[int, int], extra: tuple[str, ...] = ()) -> Path:
    if not (out / "gt" / "trajectory.tum").is_file():
        cli(
            "phantom",
            out,
            "--motion",
            motion,
            "--seed",
            seed,
            "--frames",
            frames,
            "--width",
            size[0],
            "--height",
            size[1],
            *extra,
        )
    return out


def build_run(work: Path, ph: Path, seed_frame: int) -> Path:
    """Reconstruct, evaluate (RUN's alignment) and label the ACL from the GT mask of ``seed_frame``."""
    run = work / "run"
    if not (run / "splat.ply").is_file():
        cli("reconstruct", ph / "video.mp4", "--camera", ph / "camera.json", "--out", run)
    if not (run / "eval" / "alignment.json").is_file():
        cli("evaluate", run, "--gt", ph / "gt", "--skip-measurement", "--skip-annotation", "--skip-baseline")
    if not (run / "ar" / "labels.json").is_file():
        mask = read_image(ph / "gt" / "labels" / f"{seed_frame:06d}.png", unchanged=True) == ACL_ID
        write_image(work / "acl-seed.png", mask.astype(np.uint8) * 255)
        cli("annotate", run, "--frame", seed_frame, "--mask", work / "acl-seed.png", "--name", "acl", "--no-video")
    return run


def blackout_copy(ph: Path, out: Path, start: int, count: int) -> Path:
    """The frames of ``ph`` as an image folder with ``count`` black frames from ``start``."""
    if not out.is_dir():
        out.mkdir(parents=True)
        for path in sorted((ph / "frames").glob("*.png")):
            index = int(path.stem)
            image = read_image(path)
            if start <= index < start + count:
                image = np.zeros_like(image)
            write_image(out / path.name, image)
    return out


def score(run: Path, ph: Path, out: Path, skip: range = range(0)) -> dict[str, Any]:
    """The goal figures of one track output ``out`` of recording ``ph`` against RUN (``skip``: frames
    left out of the mask IoU: a blackout's, whose ground truth shows what the black frame hides)."""
    from arthrosplat.evaluate.align import Similarity
    from arthrosplat.geometry import read_tum

    summary = json.loads((out / "track.json").read_text())
    rows = summary["per_frame"]
    fps_src = json.loads((ph / "phantom.json").read_text())["config"]["fps"]
    align = Similarity.from_dict(json.loads((run / "eval" / "alignment.json").read_text()))
    _, T_gt = read_tum(ph / "gt" / "trajectory.tum")
    ate = None
    if (out / "trajectory.tum").stat().st_size > 60:
        stamps, T = read_tum(out / "trajectory.tum")
        idx = np.round(stamps * fps_src).astype(int)
        centres = align.apply_poses(T)[:, :3, 3]
        err = np.linalg.norm(centres - T_gt[idx, :3, 3], axis=1)
        ate = float(np.sqrt(np.mean(err**2)))
    ious = []
    for row in rows:
        if row["frame"] in skip:
            continue
        gt = read_image(ph / "gt" / "labels" / f"{row['frame']:06d}.png", unchanged=True) == ACL_ID
        if not gt.any():
            continue
        pred = read_image(out / "annotations" / "acl" / f"{row['frame']:06d}.png", grayscale=True) > 127
        ious.append((pred & gt).sum() / max((pred | gt).sum(), 1))
    return {
        "frames": summary["frames"],
        "tracked": summary["tracked"],
        "relocalised": summary["relocalised"],
        "lost": summary["lost"],
        "tracked_fraction": round(summary["tracked"] / max(summary["frames"], 1), 4),
        "ate_mm": None if ate is None else round(ate, 4),
        "acl_miou": round(float(np.mean(ious)), 4) if ious else None,
        "fps": summary["fps"],
        "latency_ms_p95": summary["latency_ms_p95"],
        "latency_ms_median": summary["latency_ms_median"],
        "cpu_ms_median": summary.get("cpu_ms_median"),
        "cpu_ms_p95": summary.get("cpu_ms_p95"),
        "process_cpu_ms_per_frame": round(1000 * summary["cpu_s"] / max(summary["frames"], 1), 2),
        "render_cpu_ms_per_frame": round(1000 * summary.get("render_cpu_s", 0.0) / max(summary["frames"], 1), 2),
        "load_average": summary.get("load_average"),
        "startup_s": summary["startup_s"],
    }


def blackout_figures(out: Path, start: int, count: int) -> dict[str, Any]:
    rows = {r["frame"]: r["status"] for r in json.loads((out / "track.json").read_text())["per_frame"]}
    during = [rows[i] for i in range(start, start + count) if i in rows]
    back = None
    for i in range(start + count, max(rows) + 1):
        if rows.get(i, "lost") != "lost":
            back = i - (start + count)
            break
    return {
        "blackout_frames": count,
        "blackout_start": start,
        "lost_during_blackout": during.count("lost"),
        "relocalised_after_frames": back,
    }


def track(run: Path, video: Path, out: Path, refine: int) -> None:
    cli("track", run, video, "--out", out, "--refine-every", refine)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--size", default="384x320")
    parser.add_argument("--second-motion", default="pivot")
    parser.add_argument("--refine", default="1,0", help="comma-separated --refine-every values to compare")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "track.json")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    ph_a = phantom(work / "phantom-a", "common", 0, args.frames, size)
    run = build_run(work, ph_a, seed_frame=args.frames // 3)
    ph_b = phantom(work / "phantom-b", args.second_motion, 1, args.frames, size, ("--instruments", "--speculars"))
    fps_src = json.loads((ph_b / "phantom.json").read_text())["config"]["fps"]
    count = int(round(fps_src))  # 1 s
    start = args.frames // 2
    dark = blackout_copy(ph_b, work / "phantom-b-blackout", start, count)
    trials: dict[str, Any] = {}
    for refine in (int(v) for v in args.refine.split(",")):
        out = work / f"track-b-refine{refine}"
        track(run, ph_b / "video.mp4", out, refine)
        trials[f"second_recording_refine{refine}"] = score(run, ph_b, out)
        out_dark = work / f"track-b-blackout-refine{refine}"
        track(run, dark, out_dark, refine)
        trials[f"blackout_refine{refine}"] = {
            **score(run, ph_b, out_dark, range(start, start + count)),
            **blackout_figures(out_dark, start, count),
        }
    run_eval = json.loads((run / "eval" / "metrics.json").read_text())
    result = {
        "benchmark": "track",
        "issue": 28,
        "run": {
            "phantom": "common, seed 0",
            "frames": args.frames,
            "size": args.size,
            "slam_ate_mm": run_eval.get("ate_rmse_mm", run_eval.get("trajectory", {}).get("ate_rmse_mm")),
            "gaussians": json.loads((run / "summary.json").read_text()).get("gaussians"),
        },
        "second_recording": f"{args.second_motion}, seed 1, --instruments --speculars, {args.frames} frames",
        "goals": GOALS,
        "trials": trials,
        "real_clip": None,
        "real_clip_note": (
            "no usable real clip: benchmarks/data/real holds open-cas-liver (a single frame) and "
            "surgt-left (10 frames on which SLAM does not initialise: the camera barely moves), so "
            "no model can be built from a first half to track a second half"
        ),
        "machine": {"cpus": 2, "shared": True, "python": platform.python_version()},
        "seconds": round(time.time() - t0, 1),
    }
    if args.out.is_file():
        # The real clip is measured by hand (its data cannot be committed): a rerun keeps its figures.
        previous = json.loads(args.out.read_text())
        if previous.get("real_clip") is not None:
            result["real_clip"], result["real_clip_note"] = previous["real_clip"], previous.get("real_clip_note")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, result)
    print(json.dumps(trials, indent=2))


if __name__ == "__main__":
    main()
