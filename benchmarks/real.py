"""Real-sequence benchmark: field stop, SLAM against pycolmap, held-out PSNR/SSIM inside the field of view.

    .venv/bin/python benchmarks/real.py --json OUT.json [--data DIR] [--sequences a,b] [--iterations N]
        [--work DIR] [--no-reconstruct] [--no-colmap]

``--data`` holds sequences converted by ``benchmarks/real_data.py`` (one folder per name; the
committed ones are converted into ``--work`` first). Per sequence:

- ``field_stop``: ``detect_field_of_view`` on the native frames (up to 48 spread over the
  sequence, as ingest takes them) against the hand-made ``reference_mask.png``: kind, IoU;
- ``reconstruct`` (sequences with intrinsics, at least 5 frames in time order): the whole
  pipeline (``arthrosplat reconstruct``, ``--iterations`` modest on this CPU machine) from the
  converted frames; registered frames, held-out PSNR/SSIM inside the run's detected mask, and
  the saved renders re-scored inside the hand-made mask (at working resolution, as ``evaluate``
  scores images), also with the frames' specular highlights left out (``…_no_specular``);
- ``ate`` (sequences with ``reference.tum``): ATE after Sim(3) alignment as % of the reference
  path length, ours and pycolmap's (SIFT, sequential matching, incremental mapping with our
  working intrinsics held fixed, on the same ingested frames), each on its own registered frames
  and both on the frames they both registered; ``pycolmap`` (sequences without reference poses): the
  frames it registered on the same ingested frames.

Times depend on the machine's load (recorded beside them): on the shared 2-core machine they
are not meaningful.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import real_sequences, score_saved_renders, why_not_reconstructable  # noqa: E402


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def _frames(folder: Path, count: int = 48) -> np.ndarray:
    from arthrosplat.io import read_image

    files = sorted(folder.glob("*.png"))
    pick = np.linspace(0, len(files) - 1, min(count, len(files))).round().astype(int)
    return np.stack([read_image(files[i]) for i in pick])


def field_stop(sequence: Path) -> dict:
    from arthrosplat.ingest.mask import detect_field_of_view
    from arthrosplat.io import read_image

    native = sequence / "native_frames"
    frames_dir, reference = (native, sequence / "reference_mask_native.png") if native.is_dir() else (
        sequence / "frames", sequence / "reference_mask.png")
    frames = _frames(frames_dir)
    truth = read_image(reference, grayscale=True) > 127
    start = time.process_time()
    fov = detect_field_of_view(frames)
    seconds = time.process_time() - start
    mask = fov.mask()
    return {"kind": fov.kind, **fov.to_dict(), "iou": round(_iou(mask, truth), 4), "frames_used": len(frames),
            "width": int(mask.shape[1]), "height": int(mask.shape[0]), "fraction_inside": round(float(mask.mean()), 4),
            "reference_fraction_inside": round(float(truth.mean()), 4), "cpu_s": round(seconds, 2)}


def reconstruct(sequence: Path, run: Path, fps: float, iterations: int, long_side: int) -> dict:
    command = [sys.executable, "-m", "arthrosplat", "reconstruct", str(sequence / "frames"), "--camera",
               str(sequence / "camera.json"), "--out", str(run), "--fps", str(fps), "--iterations", str(iterations),
               "--long-side", str(long_side)]
    start = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    done = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        return {"ok": False, "error": (done.stderr.strip().splitlines() or ["?"])[-1], "wall_s": round(wall, 1)}
    summary = json.loads((run / "summary.json").read_text())
    return {"ok": True, "wall_s": round(wall, 1), "summary": summary}


def ate(run: Path, sequence: Path, work: Path, colmap: bool) -> dict:
    from arthrosplat.geometry import read_tum
    from arthrosplat.run import RunPaths

    gt_stamps, gt_T = read_tum(sequence / "reference.tum")
    ours_stamps, ours_T = read_tum(RunPaths(run).trajectory)
    out = {"ours": _score(ours_stamps, ours_T, gt_stamps, gt_T)}
    if colmap:
        from slam import (
            _colmap,  # benchmarks/slam.py: the same pycolmap set-up as the phantom benchmark
        )

        paths = RunPaths(run)
        colmap_stamps, colmap_T = _colmap_trajectory(_colmap, paths, sequence / "reference.tum", work)
        out["pycolmap"] = _score(colmap_stamps, colmap_T, gt_stamps, gt_T)
        common = np.intersect1d(np.round(ours_stamps, 6), np.round(colmap_stamps, 6))
        if len(common) >= 3:
            out["common_frames"] = len(common)
            out["ours_on_common"] = _score(common, ours_T[np.isin(np.round(ours_stamps, 6), common)], gt_stamps, gt_T)
            out["pycolmap_on_common"] = _score(
                common, colmap_T[np.isin(np.round(colmap_stamps, 6), common)], gt_stamps, gt_T)
    return out


def _score(stamps: np.ndarray, T: np.ndarray, gt_stamps: np.ndarray, gt_T: np.ndarray) -> dict:
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.evaluate.trajectory import evaluate_trajectory

    if len(stamps) < 3:
        return {"frames_registered": len(stamps), "error": "fewer than 3 registered frames: no ATE"}
    try:
        m = evaluate_trajectory(stamps, T, gt_stamps, gt_T)
    except ArthrosplatError as exc:
        return {"frames_registered": len(stamps), "error": str(exc)}
    return {"frames_registered": len(stamps), "ate_rmse_mm": round(m["ate_rmse"], 4),
            "path_length_mm": round(m["gt_path_length"], 3),
            "ate_percent_of_path": round(100 * m["ate_rmse"] / m["gt_path_length"], 3) if m["gt_path_length"] else None}


def _colmap_trajectory(colmap, paths, gt: Path, work: Path) -> tuple[np.ndarray, np.ndarray]:
    """Run benchmarks/slam.py's pycolmap set-up and read back its largest model's poses (camera→world)."""
    import re

    import pycolmap

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.geometry import invert_pose
    from arthrosplat.ingest import read_frames_index

    try:
        colmap(paths, gt, work)
    except ArthrosplatError:
        pass  # its own scoring needs 3 matched poses; whatever it mapped is read back and scored below
    fps = float(read_frames_index(paths)["fps"])
    models = [pycolmap.Reconstruction(str(p)) for p in sorted((work / "sparse").glob("*")) if p.is_dir()]
    if not models:
        return np.empty(0), np.empty((0, 4, 4))
    largest = max(models, key=lambda r: r.num_reg_images())
    stamps, poses = [], []
    for image in largest.images.values():
        if image.has_pose:
            T = np.eye(4)
            T[:3, :] = image.cam_from_world().matrix()
            stamps.append(int(re.match(r"(\d+)", image.name).group(1)) / fps)
            poses.append(invert_pose(T))
    order = np.argsort(stamps)
    return np.asarray(stamps)[order], np.stack(poses)[order]


def run_sequence(name: str, sequence: Path, work: Path, args: argparse.Namespace) -> dict:
    info = json.loads((sequence / "sequence.json").read_text())
    entry: dict = {"what": info["what"], "origin": f"{info['repository']} @ {info['commit']}: {info['path']}",
                   "licence": info["licence"], "frames": info["frames"], "field_stop": field_stop(sequence)}
    skipped = why_not_reconstructable(name, sequence)
    if skipped:
        entry["reconstruct"] = {"skipped": skipped}
        return entry
    if args.no_reconstruct:
        return entry
    run = work / "runs" / name
    result = reconstruct(sequence, run, info["fps"], args.iterations, args.long_side)
    if not result["ok"]:
        entry["reconstruct"] = result
        return entry
    s = result["summary"]
    slam = json.loads((run / "slam.json").read_text())
    mask = json.loads((run / "frames.json").read_text())["mask"]
    entry["reconstruct"] = {"iterations": args.iterations, "long_side": args.long_side, "wall_s": result["wall_s"],
                            "frames_registered": slam["frames_registered"], "frames_total": slam["frames_total"],
                            "lost_by_reason": slam.get("lost_by_reason"), "keyframes": s.get("keyframes"),
                            "run_mask": {k: mask.get(k) for k in ("source", "kind", "moved")},
                            "run_mask_iou_vs_reference": _run_mask_iou(run, sequence),
                            "heldout_frames": s.get("heldout_frames"), "heldout_psnr": s.get("heldout_psnr"),
                            "heldout_ssim": s.get("heldout_ssim"), "train_psnr": s.get("train_psnr"),
                            "train_ssim": s.get("train_ssim"), **inside_reference(run, sequence)}
    if (sequence / "reference.tum").is_file():
        entry["ate"] = ate(run, sequence, work / "colmap" / name, colmap=not args.no_colmap)
    elif not args.no_colmap:
        from arthrosplat.run import RunPaths
        from slam import _colmap

        # No reference poses: only pycolmap's registered count is kept (its scoring is pointed at our own
        # trajectory, which it needs to run, and dropped).
        stamps, _ = _colmap_trajectory(_colmap, RunPaths(run), RunPaths(run).trajectory, work / "colmap" / name)
        entry["pycolmap"] = {"frames_registered": len(stamps), "frames_total": slam["frames_total"]}
    return entry


def inside_reference(run: Path, sequence: Path) -> dict:
    """Held-out PSNR/SSIM of the saved renders inside the run's and the hand-made mask, with and
    without the specular highlights (``_common.score_saved_renders``)."""
    scores = score_saved_renders(run, sequence / "reference_mask.png")
    if not scores:
        return {}
    return {"heldout_psnr_inside_reference": scores["psnr"], "heldout_ssim_inside_reference": scores["ssim"],
            "heldout_psnr_inside_reference_no_specular": scores["psnr_no_specular"],
            "heldout_ssim_inside_reference_no_specular": scores["ssim_no_specular"],
            "specular_share": scores["specular_share"], "renders": scores["renders"]}


def _run_mask_iou(run: Path, sequence: Path) -> float:
    """The run's mask (working resolution) against the hand-made one brought to that size."""
    import cv2

    from arthrosplat.io import read_image

    mask = read_image(run / "mask.png", grayscale=True) > 127
    reference = read_image(sequence / "reference_mask.png", grayscale=True).astype(np.float32) / 255
    reference = cv2.resize(reference, (mask.shape[1], mask.shape[0]), interpolation=cv2.INTER_AREA) > 0.5
    return round(_iou(mask, reference), 4)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", required=True, help="results file to write")
    parser.add_argument("--data", type=Path, help="folder of converted sequences (benchmarks/real_data.py)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/arthrosplat-real"), help="runs and conversions")
    parser.add_argument("--sequences", help="comma-separated names (default: all found)")
    parser.add_argument("--iterations", type=int, default=300, help="splat iterations per sequence (default 300)")
    parser.add_argument("--long-side", type=int, default=384, help="working resolution's long side (default 384)")
    parser.add_argument("--no-reconstruct", action="store_true", help="field stop only")
    parser.add_argument("--no-colmap", action="store_true", help="skip pycolmap")
    args = parser.parse_args()
    from arthrosplat.io import write_json

    args.work.mkdir(parents=True, exist_ok=True)
    folders = real_sequences(args.data, args.work)
    wanted = args.sequences.split(",") if args.sequences else list(folders)
    results = {"iterations": args.iterations, "long_side": args.long_side, "load_average": os.getloadavg(),
               "cpus": os.cpu_count(), "sequences": {}}
    for name in wanted:
        if name not in folders:
            print(f"{name}: not converted (benchmarks/real_data.py {name} SOURCE {args.data or 'DIR'}/{name})")
            continue
        print(f"{name} ...", flush=True)
        results["sequences"][name] = run_sequence(name, folders[name], args.work, args)
        print(json.dumps(results["sequences"][name]["field_stop"]["iou"]), flush=True)
        write_json(args.json, results)
    write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
