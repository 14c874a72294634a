"""``--camera auto --auto-k1`` against the true camera on the phantom's four motions (issue 29).

For each motion (``common``, ``pivot``, ``inout``, ``roll``) two phantoms are rendered (or
reused): one through a barrel lens ``k1 = LENS_K1`` (``PhantomConfig.distortion``: every pixel's
ray is the distorted one, so the ground truth stays that of the rays) and one without a lens.
Each is run twice through ingest + slam: with its true ``camera.json`` (ingest undistorts with
the true lens) and with ``--camera auto --auto-k1`` (``slam.autok1.ingest_and_slam``: the
two passes). Reported per phantom: the self-calibrated focal length and ``k1``, their errors and
σ (``sigma_f_total``, ``sigma_k1_total``), the error over σ, the ATE (mm, after Sim(3)
alignment) with auto-k1 and with the true camera and their ratio, or the refusal's one line.
``--camera auto`` without ``--auto-k1`` on the distorted phantoms is run last, to show what the
lens costs a pinhole self-calibration.

Goals: focal error ≤ 2 % and ATE ≤ 1.5× the true camera's (as ``auto``), ``k1`` within its
σ; without a lens ``k1`` ≈ 0 within σ (``--auto-k1`` must not hurt).

Each finished run is also written to ``WORK/progress.json`` (so that a long run's figures survive).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

MOTIONS = ("common", "pivot", "inout", "roll")
#: The barrel lens of the distorted phantoms: at 384x320 it moves the field stop's rim (radius
#: ~157 px, f 186.9 px) inwards by ~17 px, a moderate arthroscope lens.
LENS_K1 = -0.15


def _phantom(work: Path, motion: str, frames: int, width: int, height: int, k1: float) -> Path:
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    lens = () if k1 == 0.0 else (k1, 0.0, 0.0, 0.0)
    out = work / f"phantom-{motion}-{frames}-{width}x{height}-k1{k1:+.3f}"
    generate_or_reuse(out, PhantomConfig(frames=frames, width=width, height=height, motion=motion, distortion=lens))
    return out


def _run(folder: Path, camera: str, run: Path, auto_k1: bool) -> tuple[dict[str, Any] | None, str | None, float]:
    """Ingest + slam of ``folder``'s frames with ``camera`` (a file or ``auto``) into ``run``;
    returns the slam summary (``None`` when refused), the refusal and the wall time (s)."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest import IngestConfig
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.autok1 import ingest_and_slam
    from arthrosplat.slam.config import SlamConfig

    fps = json.loads((folder / "phantom.json").read_text())["config"]["fps"]
    started = time.perf_counter()
    try:
        conf = IngestConfig(input=str(folder / "frames"), camera=camera, fps=fps, long_side=0)
        summary = ingest_and_slam(conf, SlamConfig(auto_k1=auto_k1), RunPaths(run), force=True)[1]
    except ArthrosplatError as exc:
        return None, str(exc), time.perf_counter() - started
    return summary, None, time.perf_counter() - started


def _entry(folder: Path, camera: str, run: Path, auto_k1: bool) -> dict[str, Any]:
    from arthrosplat.camera import Camera
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files
    from arthrosplat.run import RunPaths

    truth = Camera.load(folder / "camera.json")
    true_k1 = truth.distortion[0] if truth.distortion else 0.0
    summary, refusal, wall = _run(folder, camera, run, auto_k1)
    entry: dict[str, Any] = {"wall_s": round(wall, 1)}
    if summary is None:
        entry["refused"] = refusal
        return entry
    entry["ate_rmse_mm"] = evaluate_trajectory_files(RunPaths(run).trajectory, folder / "gt" / "trajectory.tum")[
        "ate_rmse"
    ]
    entry["frames_registered"] = summary["frames_registered"]
    intrinsics = summary["intrinsics"]
    if intrinsics.get("source") == "auto":
        entry.update(
            fx=intrinsics["fx"],
            focal_error_percent=100.0 * (intrinsics["fx"] / truth.fx - 1.0),
            sigma_f_total=intrinsics["sigma_f_total"],
            k1=intrinsics["k1"],
            k1_error=intrinsics["k1"] - true_k1,
            sigma_k1=intrinsics.get("sigma_k1"),
            sigma_k1_total=intrinsics.get("sigma_k1_total"),
            k1_rim_px=intrinsics.get("k1_rim_px"),
            sigma_k1_total_rim_px=intrinsics.get("sigma_k1_total_rim_px"),
            rounds=intrinsics["rounds"],
            k1_rounds=intrinsics.get("k1_rounds"),
        )
        if intrinsics["sigma_f_total"]:
            entry["focal_error_over_sigma_total"] = abs(intrinsics["fx"] - truth.fx) / intrinsics["sigma_f_total"]
        if intrinsics.get("sigma_k1_total"):
            entry["k1_error_over_sigma_total"] = abs(entry["k1_error"]) / intrinsics["sigma_k1_total"]
    return entry


def auto_k1_figures(
    work: Path = Path("/tmp/arthrosplat-bench-calibration-auto-k1"),
    frames: int = 120,
    width: int = 384,
    height: int = 320,
) -> dict[str, Any]:
    """The ``"auto-k1"`` section of ``benchmarks/calibration.py`` (see the module docstring)."""
    from arthrosplat.io import write_json

    work.mkdir(parents=True, exist_ok=True)
    lenses = {"distorted": LENS_K1, "pinhole": 0.0}
    phantoms: dict[str, dict[str, Any]] = {name: {} for name in lenses}
    result: dict[str, Any] = {
        "config": {"frames": frames, "resolution": f"{width}x{height}", "seed": 0, "long_side": 0, "lens_k1": LENS_K1},
        "goals": {"focal_error_percent": 2.0, "ate_ratio_auto_over_true": 1.5, "k1_error_over_sigma_total": 1.0},
        "phantoms": phantoms,
    }
    trials = [(lens, motion, name) for lens in lenses for motion in MOTIONS for name in ("true", "auto-k1")]
    trials += [("distorted", motion, "auto") for motion in MOTIONS]
    for lens, motion, name in trials:
        folder = _phantom(work, motion, frames, width, height, lenses[lens])
        figures = phantoms[lens].setdefault(motion, {"true_k1": lenses[lens]})
        camera = str(folder / "camera.json") if name == "true" else "auto"
        figures[name] = _entry(folder, camera, work / f"run-{lens}-{motion}-{name}", name == "auto-k1")
        if "ate_rmse_mm" in figures.get("auto-k1", {}) and "ate_rmse_mm" in figures.get("true", {}):
            figures["ate_ratio_auto_k1_over_true"] = figures["auto-k1"]["ate_rmse_mm"] / figures["true"]["ate_rmse_mm"]
        brief = {k: v for k, v in figures[name].items() if "rounds" not in k}
        print(f"auto-k1 {lens} {motion} {name}: {json.dumps(brief)}", file=sys.stderr)
        write_json(work / "progress.json", result)
    return result
