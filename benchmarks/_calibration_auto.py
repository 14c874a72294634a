"""``--camera auto`` against the true intrinsics on the phantom's four motions (issue 29's goal).

For each motion (``common``, ``pivot``, ``inout``, ``roll``) the phantom is rendered (or reused)
at a modest size, ingested twice — with its true ``camera.json`` and with ``--camera auto`` —
and SLAM run on both. Reported per motion: the self-calibrated focal length, its error (%, goal
≤ 2 %) and σ, the ATE (mm, after Sim(3) alignment: ``arthrosplat.evaluate.trajectory``) with
auto and with the true intrinsics and their ratio (goal ≤ 1.5×), or the refusal's one line.
The real clip with motion (``surgt-left``, 10 frames) is tried too; its focal length would be
quoted against its published calibration if SLAM initialised.

With ``measure`` (``benchmarks/calibration.py --measure``), each motion that is not refused is
also reconstructed in full with both cameras (``arthrosplat reconstruct --iterations
MEASURE_ITERATIONS``: a short training, the same for both) and evaluated with ``arthrosplat
evaluate --skip-images --skip-annotation --skip-baseline``; reported: the measurement protocol's
error (500 random pixel pairs, mean and p95 in mm) of each run and the ratio auto / true (goal:
within 10 % of the calibrated run).

``auto_figures()`` returns the dict that ``benchmarks/calibration.py`` stores under ``"auto"``
(``python benchmarks/calibration.py --json OUT --sections auto``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import phantom  # noqa: E402 - after the sys.path entry above

MOTIONS = ("common", "pivot", "inout", "roll")
#: Training iterations of the measurement figure's reconstructions (the default's 7000 would take
#: an hour per run on a CPU; both cameras get the same, so the ratio compares like with like).
MEASURE_ITERATIONS = 300


def _slam_run(frames: Path, camera: str, run: Path, fps: float) -> tuple[dict[str, Any] | None, str | None, float]:
    """Ingest ``frames`` with ``camera`` (a file or ``auto``) into ``run`` and run SLAM; returns
    the slam summary (``None`` when refused), the refusal's message and the wall time (s)."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest import IngestConfig
    from arthrosplat.ingest import main as ingest_main
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main as slam_main

    paths = RunPaths(run)
    started = time.perf_counter()
    try:
        ingest_main(IngestConfig(input=str(frames), camera=camera, fps=fps, long_side=0), paths, force=True)
        summary = slam_main(SlamConfig(), paths, force=True)
    except ArthrosplatError as exc:
        return None, str(exc), time.perf_counter() - started
    return summary, None, time.perf_counter() - started


def _motion(work: Path, motion: str, frames: int, width: int, height: int) -> dict[str, Any]:
    from arthrosplat.camera import Camera
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files
    from arthrosplat.run import RunPaths

    folder = phantom(work, motion, frames, width, height)
    fps = json.loads((folder / "phantom.json").read_text())["config"]["fps"]
    truth = Camera.load(folder / "camera.json")
    gt = folder / "gt" / "trajectory.tum"
    out: dict[str, Any] = {"true_fx": truth.fx}
    for name, camera in (("true", str(folder / "camera.json")), ("auto", "auto")):
        run = work / f"run-{motion}-{name}"
        summary, refusal, wall = _slam_run(folder / "frames", camera, run, fps)
        entry: dict[str, Any] = {"wall_s": round(wall, 2)}
        if summary is None:
            entry["refused"] = refusal
        else:
            entry["ate_rmse_mm"] = evaluate_trajectory_files(RunPaths(run).trajectory, gt)["ate_rmse"]
            entry["frames_registered"] = summary["frames_registered"]
            if name == "auto":
                intrinsics = summary["intrinsics"]
                entry.update(
                    fx=intrinsics["fx"],
                    sigma_f=intrinsics["sigma_f"],
                    sigma_f_blocks=intrinsics["sigma_f_blocks"],
                    sigma_f_total=intrinsics["sigma_f_total"],
                    focal_error_percent=100.0 * (intrinsics["fx"] / truth.fx - 1.0),
                    fov_deg=intrinsics["fov_deg"],
                    sweep=intrinsics["sweep"],
                    rounds=intrinsics["rounds"],
                )
        out[name] = entry
    if "ate_rmse_mm" in out["auto"] and "ate_rmse_mm" in out["true"]:
        out["ate_ratio_auto_over_true"] = out["auto"]["ate_rmse_mm"] / out["true"]["ate_rmse_mm"]
    if "fx" in out["auto"] and out["auto"]["sigma_f_total"] is not None:
        out["auto"]["error_over_sigma_total"] = abs(out["auto"]["fx"] - truth.fx) / out["auto"]["sigma_f_total"]
    return out


def _measurement(work: Path, motion: str, folder: Path) -> dict[str, Any]:
    """Reconstruct ``folder``'s frames with the true camera and with ``auto`` and evaluate both:
    the measurement protocol's error (mm) of each and their ratio."""
    out: dict[str, Any] = {"iterations": MEASURE_ITERATIONS}
    for name, camera in (("true", str(folder / "camera.json")), ("auto", "auto")):
        run = work / f"reconstruct-{motion}-{name}"
        started = time.perf_counter()
        for command in (
            ["reconstruct", str(folder / "frames"), "--camera", camera, "--out", str(run), "--force"]
            + ["--iterations", str(MEASURE_ITERATIONS)],
            ["evaluate", str(run), "--gt", str(folder / "gt"), "--skip-images", "--skip-annotation", "--skip-baseline"],
        ):
            done = subprocess.run([sys.executable, "-m", "arthrosplat", *command], capture_output=True, text=True)
            if done.returncode != 0:
                out[name] = {"error": (done.stderr.strip().splitlines() or ["(no message)"])[-1]}
                break
        else:
            metrics = json.loads((run / "eval" / "metrics.json").read_text())
            out[name] = {
                "measure_err_mm_mean": metrics["measure_err_mm_mean"],
                "measure_err_mm_p95": metrics["measure_err_mm_p95"],
                "measure_pairs": metrics["measure_pairs"],
                "wall_s": round(time.perf_counter() - started, 1),
            }
    if all("measure_err_mm_mean" in out[name] for name in ("true", "auto")):
        out["mean_ratio_auto_over_true"] = out["auto"]["measure_err_mm_mean"] / out["true"]["measure_err_mm_mean"]
        out["p95_ratio_auto_over_true"] = out["auto"]["measure_err_mm_p95"] / out["true"]["measure_err_mm_p95"]
    return out


def _real(work: Path) -> dict[str, Any]:
    """``--camera auto`` on the shipped real clip with motion; its published focal length for comparison."""
    from _common import real_sequences
    from arthrosplat.camera import Camera

    clip = real_sequences(None, work)["surgt-left"]  # the left view and its calibration (M1/D1)
    published = Camera.load(clip / "camera.json")
    summary, refusal, wall = _slam_run(clip / "frames", "auto", work / "run-surgt-left-auto", 25.0)
    entry: dict[str, Any] = {"published_fx": published.fx, "wall_s": round(wall, 2)}
    if summary is None:
        entry["refused"] = refusal
    else:
        fx = summary["intrinsics"]["fx"] * published.width / summary["intrinsics"]["width"]
        entry.update(fx_native=fx, focal_error_percent=100.0 * (fx / published.fx - 1.0))
    return entry


def auto_figures(
    work: Path = Path("/tmp/arthrosplat-bench-calibration-auto"),
    frames: int = 120,
    width: int = 384,
    height: int = 320,
    measure: bool = False,
) -> dict[str, Any]:
    """The ``"auto"`` section of ``benchmarks/calibration.py``: per motion the focal error (%),
    σ, ATE with auto and with the true intrinsics, their ratio (and with ``measure`` the
    measurement error of full reconstructions with both); the real clip; the goals."""
    work.mkdir(parents=True, exist_ok=True)
    motions = {motion: _motion(work, motion, frames, width, height) for motion in MOTIONS}
    if measure:
        for motion, figures in motions.items():
            if "fx" in figures["auto"]:
                figures["measurement"] = _measurement(work, motion, phantom(work, motion, frames, width, height))
    try:
        real = {"surgt-left": _real(work)}
    except Exception as exc:  # a clip that does not even ingest is reported, not fatal to the figures
        real = {"surgt-left": {"error": f"{type(exc).__name__}: {exc}"}}
    return {
        "config": {"frames": frames, "resolution": f"{width}x{height}", "seed": 0, "long_side": 0},
        "goals": {"focal_error_percent": 2.0, "ate_ratio_auto_over_true": 1.5, "measure_ratio_auto_over_true": 1.1},
        "motions": motions,
        "real": real,
    }
