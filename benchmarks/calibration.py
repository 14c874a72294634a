"""Camera calibration figures: ``calibrate-camera`` on synthetic board videos of known scopes.

    .venv/bin/python benchmarks/calibration.py --json OUT.json [--sections board] [--work DIR] [--measure]

Sections (each a function returning a JSON-able dict, stored under its name):

- ``board`` (:func:`board_figures`): ChArUco board videos rendered exactly through a known camera
  (``arthrosplat.intrinsics.synthetic``: every pixel's sub-samples undistorted to rays, intersected
  with the board plane, the print looked up there), 1280x1024 inside a circular field stop, 60
  views whose centres spread over the field of view and whose tilts reach 45°, optical blur and
  sensor noise; a pinhole scope with OpenCV distortion and a wide-angle fisheye. Figures: focal
  error (%), principal point error (px), RMS (px), the σ ``calibrate-camera`` reports and the
  coverage, and the lens error: the largest distance between the calibrated and the true
  projection of rays inside the field stop (px).

- ``auto`` (``_calibration_auto.auto_figures``): ``--camera auto`` against the true intrinsics on
  the phantom's four motions (focal error, σ, ATE with auto and with the true camera) and the real
  clip ``surgt-left``; with ``--measure`` also the measurement error of full reconstructions with
  both cameras (some minutes per motion, so not in ``make bench``).

- ``auto-k1`` (``_calibration_k1.auto_k1_figures``): ``--camera auto --auto-k1`` against the true
  camera on the four motions rendered through a barrel lens (``k1`` -0.15) and without a lens:
  focal and ``k1`` errors against their σ, ATE with auto-k1 and with the true camera.

An existing ``--json`` file keeps the sections this call does not run.

Goals (issue 29): focal error ≤ 0.3 %, principal point within 1 px, RMS ≤ 0.3 px, for both models
(``board``); focal error ≤ 2 %, ATE ≤ 1.5× the ATE with the true intrinsics and measurement error
within 10 % of the calibrated run's (``auto``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _calibration_auto import auto_figures  # noqa: E402 - after the sys.path entry above
from _calibration_k1 import auto_k1_figures  # noqa: E402

WIDTH, HEIGHT = 1280, 1024
FOV_RADIUS = 490.0
VIEWS = 60


def board_cases() -> dict[str, tuple[Any, Any, float]]:
    """Name → (true camera, board, board distance in mm)."""
    from arthrosplat.camera import Camera
    from arthrosplat.intrinsics.board import Board

    charuco = Board("charuco", 11, 8, 3.0, 2.2)
    return {
        "pinhole": (Camera(WIDTH, HEIGHT, 880.0, 881.5, 645.3, 508.7, (-0.31, 0.11, 0.0008, -0.0006, -0.02)),
                    charuco, 36.0),
        "fisheye": (Camera(WIDTH, HEIGHT, 540.0, 540.8, 637.6, 515.2, (0.04, -0.015, 0.003, -0.0008), "fisheye"),
                    charuco, 26.0),
    }


def lens_error_px(found, truth) -> float:
    """Largest distance (px) between the calibrated and the true projection of rays inside the field stop."""
    rays = truth.without_distortion().pixel_rays()[::16, ::16].reshape(-1, 3)
    true_uv = truth.project_rays(rays)
    inside = np.hypot(true_uv[:, 0] - truth.cx, true_uv[:, 1] - truth.cy) < FOV_RADIUS - 25
    return float(np.hypot(*(found.project_rays(rays[inside]) - true_uv[inside]).T).max())


def board_figures(work: Path) -> dict[str, Any]:
    """``calibrate-camera``'s accuracy on the :func:`board_cases` (see the module docstring)."""
    from arthrosplat.intrinsics.core import calibrate_camera
    from arthrosplat.intrinsics.synthetic import BoardRenderer, spread_poses
    from arthrosplat.io import write_image

    results: dict[str, Any] = {
        "resolution": [WIDTH, HEIGHT],
        "field_stop_radius_px": FOV_RADIUS,
        "views_rendered": VIEWS,
        "noise_grey_levels": 1.5,
        "blur_sigma_px": 0.6,
        "goal": {"focal_error_pct": 0.3, "principal_point_error_px": 1.0, "rms_px": 0.3},
        "cases": {},
    }
    for name, (truth, board, distance) in board_cases().items():
        folder = work / f"board-{name}"
        if not folder.is_dir() or len(list(folder.glob("*.png"))) != VIEWS:
            renderer = BoardRenderer(truth, board, fov_radius=FOV_RADIUS)
            poses = spread_poses(truth, board, VIEWS, fov_radius=FOV_RADIUS, distance_mm=distance, spread=0.6,
                                 max_tilt_deg=45.0)
            rng = np.random.default_rng(0)
            folder.mkdir(parents=True, exist_ok=True)
            for i, pose in enumerate(poses):
                write_image(folder / f"{i:04d}.png", renderer.render(pose, rng=rng))
        start = time.perf_counter()
        calibration = calibrate_camera(folder, board, name)
        seconds = time.perf_counter() - start
        found = calibration.camera
        focal = max(abs(found.fx / truth.fx - 1), abs(found.fy / truth.fy - 1)) * 100
        principal = float(np.hypot(found.cx - truth.cx, found.cy - truth.cy))
        results["cases"][name] = {
            "truth": {**truth.to_dict(), "distortion_model": truth.distortion_model},
            "board": f"{board.kind} {board.cols}x{board.rows}, {board.square_mm} mm squares",
            "distance_mm": distance,
            "focal_error_pct": round(focal, 4),
            "principal_point_error_px": round(principal, 3),
            "rms_px": calibration.summary["rms_px"],
            "lens_error_px": round(lens_error_px(found, truth), 3),
            "sigma": calibration.summary["sigma"],
            "coverage": calibration.summary["coverage"],
            "frames_used": calibration.summary["frames_used"],
            "calibration_seconds": round(seconds, 1),
            "meets_goal": bool(focal <= 0.3 and principal <= 1.0 and calibration.fit.rms_px <= 0.3),
            "camera": calibration.summary["camera"],
        }
        print(f"{name}: focal {focal:.3f} %, principal point {principal:.2f} px, "
              f"RMS {calibration.fit.rms_px:.3f} px", file=sys.stderr)
    return results


#: The report's sections by name, in order; each takes the work folder and the --measure flag.
SECTIONS: dict[str, Callable[[Path, bool], dict[str, Any]]] = {
    "board": lambda work, measure: board_figures(work),
    "auto": lambda work, measure: auto_figures(work / "auto", measure=measure),
    "auto-k1": lambda work, measure: auto_k1_figures(work / "auto-k1"),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", required=True, help="where to write the results ('-': stdout)")
    parser.add_argument("--sections", default=",".join(SECTIONS), help="comma-separated sections (default: all)")
    parser.add_argument("--work", default="bench-out/calibration", help="folder for the rendered board views")
    parser.add_argument("--measure", action="store_true",
                        help="auto: also reconstruct and evaluate each motion with both cameras (the "
                             "measurement figure; some minutes per motion)")
    args = parser.parse_args()
    names = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [s for s in names if s not in SECTIONS]
    if unknown:
        parser.error(f"unknown section(s) {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    work = Path(args.work)
    report: dict[str, Any] = {}
    if args.json != "-" and Path(args.json).is_file():  # the sections not run this time stay
        report = json.loads(Path(args.json).read_text())
    report.setdefault("load_average_start", os.getloadavg())  # the first call's; each section has its own
    for name in names:
        load = os.getloadavg()
        report[name] = {**SECTIONS[name](work, args.measure), "load_average_start": load}
    if args.json == "-":
        print(json.dumps(report, indent=2))
    else:
        from arthrosplat.io import write_json

        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
