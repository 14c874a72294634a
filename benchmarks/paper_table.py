"""The paper's Table 2 (and its time, measurement and annotation results) on seven phantom trials.

Four trials shaped like the paper's A–D are rendered with ``arthrosplat.phantom``, reconstructed
with ``arthrosplat reconstruct`` and evaluated with ``arthrosplat evaluate``; the COLMAP baseline
(pycolmap: SIFT, sequential matching, incremental mapping, SIMPLE_RADIAL camera as the paper
used) runs on the same frames and its sparse cloud goes through the same alignment and surface
distances. COLMAP's dense MVS (PatchMatch stereo) is CUDA-only in COLMAP and pycolmap's wheel has
no CUDA here, so the baseline is sparse only; like the paper we give no PSNR for it, and no SSIM
either (a sparse cloud renders no image to compare).

Trials (the random motions do not aim at a given structure, so C differs from B by its seed and
length; E and F are scripted at the ACL for the annotation: it grows from small as the scope
approaches, or is seen from either side, leaves and returns as the scope orbits it):

    A  common motion       200 frames     B  pivoting           200 frames
    C  pivoting (2nd draw) 300 frames     D  forward/backward   200 frames
    E  approach (ACL)      200 frames     F  orbit (ACL)        200 frames
    G  far tissue          200 frames     (the scope withdrawn to the portal, viewing 40-60 mm away)
    Esim  E, similar colours  200 frames  Fsim  F, similar colours  200 frames

Esim and Fsim render E's and F's motions with ``--tissue-colours similar`` (ligaments, synovium
and fat pad share one texture and tone, a few ΔE apart: the annotation's harder case, issue 25).
Besides the paper's tables, the measurement error by depth band (the GT depth of a pair's farther
point) and the pseudo depth's coverage and AbsRel against the GT depth are reported per trial.

In every trial the annotation is seeded with the GT mask of the first registered frame where the
ACL covers ``min_structure_pixels`` (small and partly seen in E and F) and scored on all others.

``--texture`` picks the phantom's tissue texture: ``none`` (default; the smooth textures of the
historical table) or ``fine`` (issue 14's high-contrast 1–3 px detail, which issues 15 and 16 are
judged on). Each texture has its own phantom, run and COLMAP folders, so both are kept.

Writes into ``--out DIR``: ``results.md`` (the paper-layout Markdown tables), ``results.json``,
``measurement.png`` (Fig. 3 layout over the trials), and per trial the phantom, the run (with its
``eval/``) and the COLMAP workspace. Usage::

    python benchmarks/paper_table.py --out bench-out/paper [--trials A B] [--frames-scale 0.5]
        [--texture none|fine] [--skip-colmap] [--pairs 500] [--evaluate-only] [--json OUT.json]
        [-- RECONSTRUCT OPTIONS...]

Everything after ``--`` is passed to ``arthrosplat reconstruct`` (e.g. ``-- --iterations 3000``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("benchmarks.paper_table")


@dataclass(frozen=True)
class Trial:
    name: str
    motion: str
    frames: int
    seed: int
    description: str
    tissue_colours: str = "distinct"


TRIALS = (
    Trial("A", "common", 200, 0, "common motion"),
    Trial("B", "pivot", 200, 1, "pivoting"),
    Trial("C", "pivot", 300, 2, "pivoting, second draw"),
    Trial("D", "inout", 200, 3, "forward/backward"),
    Trial("E", "approach", 200, 4, "approach to the ACL (annotation)"),
    Trial("F", "orbit", 200, 5, "orbit around the ACL, away and back (annotation)"),
    Trial("G", "far", 200, 6, "withdrawn to the portal, far tissue 40-60 mm (the tail)"),
    Trial("Esim", "approach", 200, 4, "E with similar tissue colours (annotation)", "similar"),
    Trial("Fsim", "orbit", 200, 5, "F with similar tissue colours (annotation)", "similar"),
)

#: The paper's own figures (Table 2, Table 4 and Sec. 5), shown beside ours.
PAPER = {
    "reconstruction": {"COLMAP": (2.33, 38.54, None, 0.20), "Flowmap": (4.25, 22.29, 29.13, 0.66),
                       "Dust3R": (1.675, 7.4175, 28.95, 0.73), "Ours (paper)": (2.21, 9.7375, 32.86, 0.89)},
    "seconds": {"Ours (paper, RTX TITAN)": 424.25, "COLMAP (paper)": 872.865},
    "measurement_mm": (1.59, 1.81),
    "annotation_miou": {"ours": 0.721, "Cutie": 0.569},
}

METHODS = ("COLMAP", "Ours")


# --- tables (pure functions on the results dict, tested on fixed inputs) -----------------------

def _cell(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}"


def _mean(values: Sequence[Any]) -> float | None:
    present = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(present)) if present else None


def reconstruction_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    """Table 2's layout: per trial and method RMSE (mm), Hausdorff (mm), PSNR, SSIM; then the average.

    ``results[trial][method]`` holds ``rmse_mm``, ``hausdorff_mm``, ``psnr_test``, ``ssim_test``
    (missing or ``None`` → ``-``); methods appear in :data:`METHODS` order, then any others.
    The best value per trial (lowest error, highest PSNR/SSIM) is bold.
    """
    keys = (("rmse_mm", min), ("hausdorff_mm", min), ("psnr_test", max), ("ssim_test", max))
    lines = ["| Trials | Methods | RMSE (mm) | Hausdorff Distance (mm) | PSNR | SSIM |", "|---|---|---|---|---|---|"]
    blocks = [(trial, results[trial]) for trial in results]
    averages: dict[str, dict[str, Any]] = {}
    for method in _methods(results):
        averages[method] = {key: _mean([results[t][method].get(key) for t in results if method in results[t]])
                            for key, _ in keys}
    for trial, by_method in blocks + [("Average", averages)]:
        methods = [m for m in _methods(results) if m in by_method]
        best = {}
        for key, pick in keys:
            values = [by_method[m].get(key) for m in methods if by_method[m].get(key) is not None]
            best[key] = pick(values) if len(values) > 1 else None
        for row, method in enumerate(methods):
            cells = []
            for key, _ in keys:
                value = by_method[method].get(key)
                digits = 3 if key == "ssim_test" else 2
                text = _cell(value, digits)
                cells.append(f"**{text}**" if best[key] is not None and value == best[key] else text)
            label = trial if row == 0 else ""
            name = f"**{method}**" if method == "Ours" else method
            lines.append(f"| {label} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _methods(results: dict[str, dict[str, Any]]) -> list[str]:
    seen = [m for m in METHODS if any(m in r for r in results.values())]
    return seen + sorted({m for r in results.values() for m in r} - set(seen))


def time_table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    """The computation-time table: average total seconds per sequence for each method."""
    lines = ["| Methods | Total Time in Average (s) | Trials |", "|---|---|---|"]
    for method in _methods(results):
        seconds = [results[t][method].get("seconds") for t in results if method in results[t]]
        lines.append(f"| {method} | {_cell(_mean(seconds), 1)} | {sum(s is not None for s in seconds)} |")
    return "\n".join(lines)


def measurement_table(results: dict[str, dict[str, dict[str, Any]]], method: str = "Ours") -> str:
    """Measurement error per trial, of the answered pairs: their count, mean ± std, median, 95th
    percentile (mm), their shares over 2 mm and over 3 mm (%); then the share of refused pairs among
    the measurable ones (%); and the mean of trials."""
    lines = ["| Trial | Answered pairs | Error mean ± std (mm) | Median (mm) | 95th pct (mm) | > 2 mm (%) | "
             "> 3 mm (%) | Refused (%) |", "|---|---|---|---|---|---|---|---|"]
    rows = [(t, results[t][method]) for t in results if method in results[t]]
    percent = ("measure_share_over_2mm", "measure_share_over_3mm", "measure_refused_share")
    for trial, m in rows + [("Average", {k: _mean([r.get(k) for _, r in rows]) for k in (
            "measure_err_mm_mean", "measure_err_mm_std", "measure_err_mm_median", "measure_err_mm_p95", *percent)})]:
        pairs = m.get("measure_pairs")
        shares = [m.get(k) for k in percent]
        lines.append(f"| {trial} | {pairs if pairs is not None else '-'} | {_cell(m.get('measure_err_mm_mean'))} ± "
                     f"{_cell(m.get('measure_err_mm_std'))} | {_cell(m.get('measure_err_mm_median'))} | "
                     f"{_cell(m.get('measure_err_mm_p95'))} | "
                     + " | ".join(_cell(None if v is None else 100 * v, 1) for v in shares) + " |")
    return "\n".join(lines)


#: The depth bands of ``evaluate``'s measurement figures (``DEPTH_BANDS_MM``), as their key suffixes.
DEPTH_BANDS = (("< 15", "0_15"), ("15-20", "15_20"), ("20-30", "20_30"), ("30-40", "30_40"), ("40-60", "40_60"),
               ("> 60", "60_up"))


def depth_band_table(results: dict[str, dict[str, dict[str, Any]]], method: str = "Ours") -> str:
    """Signed and absolute mean measurement error (mm) and the pair count, per depth band of the pair's
    farther point (GT z-depth, mm), per trial: ``signed / absolute (pairs)``; ``-`` for an empty band."""
    lines = ["| Trial | " + " | ".join(f"{label} mm" for label, _ in DEPTH_BANDS) + " |",
             "|---|" + "---|" * len(DEPTH_BANDS)]
    for trial in results:
        m = results[trial].get(method)
        if m is None:
            continue
        cells = []
        for _, band in DEPTH_BANDS:
            pairs = m.get(f"measure_pairs_depth_{band}")
            cells.append("-" if not pairs else f"{_cell(m.get(f'measure_signed_err_mm_mean_depth_{band}'))} / "
                         f"{_cell(m.get(f'measure_err_mm_mean_depth_{band}'))} ({pairs})")
        lines.append(f"| {trial} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pseudo_depth_table(results: dict[str, dict[str, dict[str, Any]]], method: str = "Ours") -> str:
    """The pseudo depth against GT per trial: FOV coverage, mean and median AbsRel and the share covered with
    AbsRel ≤ 0.05, at the evaluation's scale and with each keyframe at its own (``pseudo_depth_figures``)."""
    lines = ["| Trial | Keyframes | FOV coverage | AbsRel mean | AbsRel median | coverage at AbsRel <= 0.05 | "
             "per-keyframe scale: AbsRel mean | median | coverage at AbsRel <= 0.05 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for trial in results:
        m = results[trial].get(method)
        if m is None or m.get("pseudo_depth_keyframes") is None:
            continue
        keys = ("pseudo_depth_coverage", "pseudo_depth_absrel_mean", "pseudo_depth_absrel_median",
                "pseudo_depth_coverage_absrel_05", "pseudo_depth_absrel_mean_kf_scale",
                "pseudo_depth_absrel_median_kf_scale", "pseudo_depth_coverage_absrel_05_kf_scale")
        cells = " | ".join(_cell(m.get(k), 3) for k in keys)
        lines.append(f"| {trial} | {m['pseudo_depth_keyframes']} | {cells} |")
    return "\n".join(lines)


def pseudo_depth_figures(run: Path, gt_dir: Path) -> dict[str, Any]:
    """The run's pseudo depth (``RUN/depth/depth/%06d.npy``, SLAM units) against the GT depth
    (``gt/depth/%06d.npy``, mm) over the GT field of view where GT has a surface, every keyframe
    pooled, at the scale of ``evaluate``'s Sim(3) (``RUN/eval/alignment.json``).

    Returns ``pseudo_depth_keyframes``, ``pseudo_depth_coverage`` (share of those pixels with depth),
    ``pseudo_depth_absrel_mean`` / ``_median`` (``|D·s − D_gt| / D_gt`` of the covered pixels) and
    ``pseudo_depth_coverage_absrel_05`` (share of the pixels covered with AbsRel ≤ 0.05); the same
    three with the suffix ``_kf_scale`` with each keyframe at its own scale (``s`` = the median of
    ``D_gt / D`` over its covered pixels: the relief alone, without the run's scale error); ``{}``
    without depth maps or alignment."""
    import cv2

    alignment = run / "eval" / "alignment.json"
    maps = sorted((run / "depth" / "depth").glob("*.npy"))
    if not alignment.is_file() or not maps:
        return {}
    scale = float(json.loads(alignment.read_text())["scale"])
    fov = cv2.imread(str(gt_dir / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 127
    counted = covered = good = good_kf = 0
    absrel: list[np.ndarray] = []
    absrel_kf: list[np.ndarray] = []
    for path in maps:
        gt_path = gt_dir / "depth" / path.name
        if not gt_path.is_file():
            continue
        depth = np.load(path, allow_pickle=False).astype(np.float64) * scale
        gt = np.load(gt_path, allow_pickle=False).astype(np.float64)
        if depth.shape != gt.shape:
            depth = cv2.resize(depth, gt.shape[::-1], interpolation=cv2.INTER_NEAREST)
        inside = fov & (gt > 0)
        has = inside & (depth > 0)
        rel = np.abs(depth[has] - gt[has]) / gt[has]
        own = depth[has] * float(np.median(gt[has] / depth[has])) if has.any() else depth[has]
        rel_kf = np.abs(own - gt[has]) / gt[has]
        counted += int(inside.sum())
        covered += int(has.sum())
        good += int((rel <= 0.05).sum())
        good_kf += int((rel_kf <= 0.05).sum())
        absrel.append(rel)
        absrel_kf.append(rel_kf)
    if counted == 0:
        return {}
    out: dict[str, Any] = {"pseudo_depth_keyframes": len(absrel), "pseudo_depth_coverage": covered / counted}
    for suffix, parts, share in (("", absrel, good), ("_kf_scale", absrel_kf, good_kf)):
        rel_all = np.concatenate(parts)
        out[f"pseudo_depth_absrel_mean{suffix}"] = float(rel_all.mean()) if len(rel_all) else None
        out[f"pseudo_depth_absrel_median{suffix}"] = float(np.median(rel_all)) if len(rel_all) else None
        out[f"pseudo_depth_coverage_absrel_05{suffix}"] = share / counted
    return out


def annotation_table(results: dict[str, dict[str, dict[str, Any]]], method: str = "Ours") -> str:
    """Annotation per trial: mIoU, boundary F (2 px), pixel precision and recall (summed over the frames) and the
    largest labelled share of the FOV in a frame without the structure (%) of ours (AR tool) from the seed alone;
    mIoU and boundary F after one correction click on its worst wrong frame (``evaluate``'s click simulation),
    and of the optical-flow baseline."""
    keys = ("annotation_miou", "annotation_boundary_f", "annotation_click_miou", "annotation_click_boundary_f",
            "baseline_miou", "baseline_boundary_f", "annotation_precision", "annotation_recall",
            "annotation_out_of_view_share_max")
    lines = ["| Trial | Frames | Seed frame | Ours mIoU | Ours boundary F | Ours + 1 click mIoU | "
             "Ours + 1 click boundary F | Optical-flow baseline mIoU | Baseline boundary F | Ours precision | "
             "Ours recall | Ours out of view (% FOV, max) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = [(t, results[t][method]) for t in results if method in results[t]]
    for trial, m in rows + [("Average", {k: _mean([r.get(k) for _, r in rows]) for k in keys})]:
        frames = m.get("annotation_frames", m.get("baseline_frames"))
        seed = m.get("annotation_seed_frame")
        cells = [_cell(None if m.get(k) is None else 100 * m[k], 2) if k.endswith("share_max") else _cell(m.get(k), 3)
                 for k in keys]
        lines.append(f"| {trial} | {frames if frames is not None else '-'} | {seed if seed is not None else '-'} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_reference_table() -> str:
    """The paper's averages, for comparison."""
    lines = ["| Method (paper, real phantom) | RMSE (mm) | Hausdorff (mm) | PSNR | SSIM |", "|---|---|---|---|---|"]
    for method, (rmse, haus, psnr, ssim) in PAPER["reconstruction"].items():
        lines.append(f"| {method} | {_cell(rmse)} | {_cell(haus)} | {_cell(psnr)} | {_cell(ssim)} |")
    return "\n".join(lines)


def results_markdown(results: dict[str, dict[str, dict[str, Any]]], machine: dict[str, Any],
                     notes: Sequence[str] = (), texture: str = "none") -> str:
    """The whole ``results.md``: reconstruction, time, measurement and annotation tables, notes, machine."""
    trials = ", ".join(f"{t.name}: {t.description} ({t.motion}, {t.frames} frames, seed {t.seed}"
                       + (f", tissue colours {t.tissue_colours})" if t.tissue_colours != "distinct" else ")")
                       for t in TRIALS if t.name in results)
    m, s = PAPER["measurement_mm"]
    parts = [
        "# The paper's tables on the synthetic phantom", "",
        f"Trials — {trials}. Tissue texture: `{texture}`.", "",
        "## 3D reconstruction (Table 2 layout)", "", reconstruction_table(results), "",
        "PSNR / SSIM are on held-out frames inside the FOV; COLMAP is sparse (no PSNR/SSIM, see the notes).", "",
        "The paper's averages on its real phantom:", "", paper_reference_table(), "",
        "## Computation time (Table 4 layout)", "", time_table(results), "",
        f"Paper: ours {PAPER['seconds']['Ours (paper, RTX TITAN)']} s on an RTX TITAN, COLMAP "
        f"{PAPER['seconds']['COLMAP (paper)']} s.", "",
        "## Measurement accuracy (random pixel pairs)", "", measurement_table(results), "",
        f"Paper: {m} ± {s} mm. Distributions: `measurement.png`.", "",
        "### By depth band (GT z-depth of the pair's farther point): signed / absolute mean error, mm (pairs)", "",
        depth_band_table(results), "",
        "### Pseudo depth against GT (FOV pixels with a GT surface, every keyframe, evaluation's scale)", "",
        pseudo_depth_table(results), "",
        "## Annotation accuracy (one seed mask of the ACL)", "", annotation_table(results), "",
        "Boundary F: DAVIS' contour F-score with a 2 px tolerance; the seed frame is not scored. One click: "
        "on ours' worst wrong frame (IoU < 0.85), at the pixel deepest inside its thickest error region (add "
        "where the ACL was missed, remove where something else was taken), given as `annotate --add/--remove` "
        "would; `-` where no frame is wrong by an error 3 px thick (no click needed).", "",
        f"Paper (cadaver sequence H): ours {PAPER['annotation_miou']['ours']}, "
        f"Cutie {PAPER['annotation_miou']['Cutie']}.",
        "",
    ]
    if notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    parts += ["## Machine", "", "```", json.dumps(machine, indent=2), "```", ""]
    return "\n".join(parts)


def machine_info() -> dict[str, Any]:
    import torch

    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "torch": torch.__version__, "cuda": torch.cuda.is_available(),
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


# --- running the trials ----------------------------------------------------------------------

def run_colmap(frames_dir: Path, work: Path, mask_png: Path | None) -> dict[str, Any]:
    """Sparse COLMAP on ``frames_dir`` (``%06d.png``): cloud, registered poses and seconds.

    Returns ``points [N, 3]``, ``indices [F]``, ``T_world_cam [F, 4, 4]`` (COLMAP's arbitrary
    frame), ``seconds``, ``registered`` and ``images`` counts, and why dense MVS did not run.
    """
    import pycolmap

    from arthrosplat.geometry import invert_pose

    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)
    started = time.time()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    if mask_png is not None:
        reader.camera_mask_path = str(mask_png)      # COLMAP extracts no features where the mask is black
    pycolmap.extract_features(database, frames_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              device=pycolmap.Device.cpu)
    pycolmap.match_sequential(database, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(database, frames_dir, work / "sparse")
    seconds = time.time() - started
    images = len(list(Path(frames_dir).glob("*.png")))
    if not models:
        return {"seconds": seconds, "registered": 0, "images": images, "points": None}
    model = max(models.values(), key=lambda m: m.num_reg_images())
    points = np.array([p.xyz for p in model.points3D.values()], dtype=np.float64)
    indices, poses = [], []
    for image in model.images.values():
        if not image.has_pose:
            continue
        T_cam_world = np.eye(4)
        T_cam_world[:3, :] = image.cam_from_world().matrix()
        indices.append(int(Path(image.name).stem))
        poses.append(invert_pose(T_cam_world))
    order = np.argsort(indices)
    return {"seconds": seconds, "registered": len(indices), "images": images, "points": points,
            "indices": np.asarray(indices, dtype=np.int64)[order], "T_world_cam": np.asarray(poses)[order],
            "dense": "not run: COLMAP's PatchMatch stereo needs CUDA "
                     f"(pycolmap.has_cuda = {bool(getattr(pycolmap, 'has_cuda', False))})"}


def trial_folder(out: Path, trial: str, texture: str) -> Path:
    """A trial's folder (phantom, run, COLMAP): ``OUT/TRIAL`` for ``none`` (as before the option),
    ``OUT/TRIAL-TEXTURE`` otherwise."""
    return out / (trial if texture == "none" else f"{trial}-{texture}")


def run_trial(trial: Trial, out: Path, *, frames_scale: float, width: int, height: int, pairs: int,
              colmap: bool, reconstruct_args: Sequence[str],
              texture: str = "none", evaluate_only: bool = False) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Phantom → reconstruct → evaluate, and COLMAP → evaluate, for one trial."""
    from arthrosplat.cli import main as cli
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.ground_truth import load_ground_truth
    from arthrosplat.evaluate.stage import evaluate_cloud
    from arthrosplat.evaluate.stage import main as evaluate
    from arthrosplat.io import read_json
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse
    from arthrosplat.run import RunPaths

    notes: list[str] = []
    frames = max(10, int(round(trial.frames * frames_scale)))
    # fewer frames over the same motion (same duration), so a scaled-down trial still moves as much
    conf = PhantomConfig(frames=frames, width=width, height=height, fps=25.0 * frames / trial.frames,
                         motion=trial.motion, seed=trial.seed, texture=texture, tissue_colours=trial.tissue_colours)
    folder = trial_folder(out, trial.name, texture)
    phantom = folder / "phantom"
    generate_or_reuse(phantom, conf)
    gt_dir = phantom / "gt"
    result: dict[str, dict[str, Any]] = {}

    run = folder / "run"
    started = time.time()
    errors = io.StringIO()
    if evaluate_only:
        # Score the run already there again (after a change to the evaluation alone).
        code = 0 if (run / "summary.json").is_file() else 2
        if code:
            notes.append(f"{trial.name}: no finished run in {run} to evaluate again")
    else:
        with contextlib.redirect_stderr(errors):
            code = cli(["-q", "reconstruct", str(phantom / "video.mp4"), "--out", str(run), "--long-side", "0",
                        *reconstruct_args])
        if code != 0:
            last = (errors.getvalue().strip().splitlines() or [""])[-1]
            notes.append(f"{trial.name}: reconstruct failed (exit {code}): {last}")
    if code == 0:
        seconds = time.time() - started
        summary = read_json(run / "summary.json")
        metrics = evaluate(EvaluateConfig(gt_dir=str(gt_dir), pairs=pairs), RunPaths(run))
        result["Ours"] = {**metrics, "seconds": summary.get("seconds", {}).get("total", seconds),
                          **pseudo_depth_figures(run, gt_dir)}

    if colmap:
        work = folder / "colmap"
        sparse = run_colmap(phantom / "frames", work, gt_dir / "fov_mask.png")
        entry: dict[str, Any] = {"seconds": sparse["seconds"], "registered": sparse["registered"],
                                 "images": sparse["images"]}
        if sparse["points"] is None or len(sparse["points"]) < 3 or sparse["registered"] < 3:
            notes.append(f"{trial.name}: COLMAP registered {sparse['registered']} of {sparse['images']} images; "
                         "no geometry")
        else:
            gt = load_ground_truth(gt_dir, conf.fps)
            _, metrics, cloud_notes = evaluate_cloud(sparse["points"], (sparse["indices"], sparse["T_world_cam"]), gt,
                                                     EvaluateConfig(gt_dir=str(gt_dir)), work / "eval")
            entry.update(metrics)
            notes += [f"{trial.name} COLMAP: {n}" for n in cloud_notes]
            notes.append(f"{trial.name}: COLMAP registered {sparse['registered']} of {sparse['images']} images, "
                         f"{len(sparse['points'])} points; dense MVS {sparse['dense']}")
        result["COLMAP"] = entry
    return result, notes


def measurement_figure(out: Path, trials: Sequence[str], texture: str = "none") -> None:
    """``measurement.png``: the Fig. 3 layout with one violin / box per trial (from each run's pairs)."""
    from arthrosplat.evaluate.measurement import MeasurementResult, plot_measurements

    results = {}
    for trial in trials:
        path = trial_folder(out, trial, texture) / "run" / "eval" / "measurement_pairs.json"
        if not path.is_file():
            continue
        data = json.loads(path.read_text())
        gt = np.array([np.nan if v is None else v for v in data["gt_mm"]], dtype=float)
        measured = np.array([np.nan if v is None else v for v in data["measured_mm"]], dtype=float)
        valid = np.isfinite(gt) & np.isfinite(measured)
        results[trial] = MeasurementResult(gt[valid], measured[valid], np.zeros(0), len(gt))
    if results:
        plot_measurements(out / "measurement.png", results)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        extra = argv[argv.index("--") + 1:]
        argv = argv[:argv.index("--")]
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="output folder (phantoms, runs, tables)")
    parser.add_argument("--trials", nargs="+", default=[t.name for t in TRIALS], choices=[t.name for t in TRIALS],
                        help="which trials (default all)")
    parser.add_argument("--frames-scale", type=float, default=1.0,
                        help="multiply every trial's frame count (and the fps: the motion stays the same)")
    parser.add_argument("--width", type=int, default=384, help="phantom width (default 384)")
    parser.add_argument("--height", type=int, default=320, help="phantom height (default 320)")
    parser.add_argument("--pairs", type=int, default=500, help="measurement pairs per trial (default 500)")
    parser.add_argument("--skip-colmap", action="store_true", help="do not run the COLMAP baseline")
    parser.add_argument("--texture", choices=("none", "fine"), default="none",
                        help="the phantom's tissue texture (default none, the historical table; "
                             "issues 15 and 16 are judged on fine)")
    parser.add_argument("--evaluate-only", action="store_true",
                        help="evaluate the runs already in --out again instead of reconstructing (after a change "
                             "to the evaluation alone); their timings are the ones recorded")
    parser.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    notes: list[str] = []
    for trial in TRIALS:
        if trial.name not in args.trials:
            continue
        log.info("trial %s: %s", trial.name, trial.description)
        results[trial.name], trial_notes = run_trial(
            trial, args.out, frames_scale=args.frames_scale, width=args.width, height=args.height, pairs=args.pairs,
            colmap=not args.skip_colmap, reconstruct_args=extra, texture=args.texture,
            evaluate_only=args.evaluate_only)
        notes += trial_notes
    machine = machine_info()
    measurement_figure(args.out, list(results), args.texture)
    text = results_markdown(results, machine, notes, args.texture)
    (args.out / "results.md").write_text(text)
    payload = {"results": results, "notes": notes, "machine": machine, "reconstruct_args": extra,
               "frames_scale": args.frames_scale, "texture": args.texture, "evaluate_only": args.evaluate_only}
    (args.out / "results.json").write_text(json.dumps(payload, indent=2, default=float))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
