"""The evaluation stage: gather a run's artefacts and the ground truth, run every part, write ``RUN/eval/``.

``main(conf, paths)`` is what ``arthrosplat evaluate`` calls. Each part reads only what it needs
and is skipped with a note when that is missing, so a partial run (no splat yet, no GT labels)
still gets the parts it can. The parts live with their metrics: ``geometry.evaluate_geometry``,
``images.evaluate_images``, ``trajectory.trajectory_metrics``, ``measurement.evaluate_measurement``
and ``annotation.evaluate_annotation``; the alignment they share is ``run_alignment``. Our side of
measurement and annotation goes through ``arthrosplat.ar.session.ArRun`` (``measure_points``,
``annotate_mask``); other tools can be evaluated by calling ``evaluate_measurement`` /
``evaluate_annotation`` with their own callables, and other reconstructions (baselines) by
:func:`evaluate_cloud`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.align import Similarity
from arthrosplat.evaluate.config import EvaluateConfig
from arthrosplat.evaluate.ground_truth import GroundTruth, check_ground_truth, load_ground_truth
from arthrosplat.io import read_image, write_json
from arthrosplat.run import RunPaths, run_lock, write_stage_record

log = logging.getLogger(__name__)

STAGE = "evaluate"


def main(conf: EvaluateConfig, paths: RunPaths) -> dict[str, Any]:
    """Evaluate ``paths`` against ``conf.gt_dir``; writes ``RUN/eval/`` and returns the flat metrics.

    Holds the run folder's lock; ``eval/alignment.json`` and ``eval/evaluation.json`` record the
    lineage (stage digests) of what was evaluated, so a scale from a rerun SLAM is not trusted.
    """
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder not found: {paths.root}")
    with run_lock(paths):
        return _evaluate(conf, paths)


def reconstruction_cloud(paths: RunPaths) -> np.ndarray | None:
    """The run's dense cloud ``[N, 3]`` (run units): ``points.ply``, else the opaque Gaussians of ``splat.ply``."""
    from plyfile import PlyData

    if paths.points_ply.is_file():
        vertex = PlyData.read(str(paths.points_ply))["vertex"].data
        return np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    if paths.splat_ply.is_file():
        from arthrosplat.splat.ply import dense_points, read_gaussian_ply

        return dense_points(read_gaussian_ply(paths.splat_ply))[0].astype(np.float64)
    return None


def evaluate_cloud(
    cloud: np.ndarray,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    conf: EvaluateConfig,
    eval_dir: Path,
) -> tuple[Similarity, dict[str, Any], list[str]]:
    """Alignment and geometry of any reconstruction: a cloud ``[N, 3]`` and its camera path (run units).

    For baselines (COLMAP's sparse points and its registered images' poses) evaluated exactly like
    our model. Returns the similarity, the flat metrics and the notes.
    """
    from arthrosplat.evaluate.geometry import evaluate_geometry, seen_gt_samples
    from arthrosplat.evaluate.run_alignment import align_run

    notes: list[str] = []
    rng = np.random.default_rng(conf.seed)
    eval_dir.mkdir(parents=True, exist_ok=True)
    frames = [int(f) for f in run_traj[0] if int(f) in gt.poses] if run_traj is not None else []
    seen = seen_gt_samples(gt, frames, conf)
    alignment, info = align_run(cloud, run_traj, gt, conf, rng, seen)
    write_json(eval_dir / "alignment.json", {**alignment.to_dict(), **info.to_dict()})
    subset = cloud[rng.choice(len(cloud), min(conf.max_points, len(cloud)), replace=False)]
    metrics = {"scale": alignment.scale, **evaluate_geometry(alignment.apply(subset), gt, seen, conf, eval_dir, notes)}
    return alignment, metrics, notes


def _annotation_metrics(
    conf: EvaluateConfig,
    paths: RunPaths,
    gt: GroundTruth,
    ar_run: Any,
    ar_why: str | None,
    registered: list[int],
    ingested: list[int],
    notes: list[str],
) -> dict[str, Any]:
    """The annotation part: the run's own labels (unless skipped, or without an AR session) beside
    the optical-flow baseline, against the GT label masks."""
    from arthrosplat.evaluate.annotation import evaluate_annotation

    annotate = None
    if "annotation" in conf.skip:
        notes.append("annotation: skipped (--skip-annotation)")
    elif ar_run is None:
        notes.append(f"annotation: skipped, {ar_why}")
    else:
        annotate = ar_run.annotate_mask
    return evaluate_annotation(
        annotate,
        gt,
        registered,
        ingested,
        conf,
        paths.eval_dir,
        notes,
        run_images=lambda f: read_image(paths.frame_png(f)),
        correct=None if annotate is None else ar_run.annotate_mask,
    )


def _evaluate(conf: EvaluateConfig, paths: RunPaths) -> dict[str, Any]:
    from arthrosplat.evaluate.geometry import evaluate_geometry, seen_gt_samples
    from arthrosplat.evaluate.images import evaluate_images, training_split
    from arthrosplat.evaluate.measurement import evaluate_measurement
    from arthrosplat.evaluate.report import report_figures, write_metrics, write_reports
    from arthrosplat.evaluate.run_alignment import align_to_ground_truth
    from arthrosplat.evaluate.trajectory import trajectory_metrics
    from arthrosplat.ingest import read_frames_index

    started = time.time()
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder not found: {paths.root}")
    index = read_frames_index(paths)
    fps = float(index["fps"])
    ingested = [int(i) for i in index["indices"]]
    gt = load_ground_truth(conf.gt_dir, fps)
    gt_notes = check_ground_truth(gt, index, paths)
    wants_annotation = "annotation" not in conf.skip or "baseline" not in conf.skip
    if wants_annotation and gt.names:
        from arthrosplat.evaluate.annotation import structure_label

        structure_label(gt.names, conf.structure)  # an unknown name fails now, not after the other parts
    eval_dir = paths.eval_dir
    eval_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(conf.seed)
    notes: list[str] = list(gt_notes)
    metrics: dict[str, Any] = {}
    timings: dict[str, float] = {}

    run_traj = None
    if paths.trajectory.is_file():
        from arthrosplat.slam import load_trajectory

        run_traj = load_trajectory(paths)
    else:
        notes.append("the run has no trajectory.tum: no trajectory, measurement or annotation parts")
    registered = [int(i) for i in run_traj[0]] if run_traj is not None else []
    gt_frames = [f for f in registered if f in gt.poses]

    t0 = time.time()
    cloud = reconstruction_cloud(paths)
    seen = seen_gt_samples(gt, gt_frames, conf)
    aligned = align_to_ground_truth(conf, paths, gt, cloud, run_traj, gt_frames, seen, rng)
    metrics.update(aligned.metrics())
    for flag in aligned.checks.flags:
        log.warning("evaluate: %s", flag)
        notes.append(f"WARNING alignment: {flag}")
    alignment = aligned.transform
    timings["alignment"] = time.time() - t0

    def part(name: str, ready: bool, why: str) -> bool:
        if name in conf.skip:
            notes.append(f"{name}: skipped (--skip-{name})")
            return False
        if not ready:
            notes.append(f"{name}: skipped, {why}")
        return ready

    if part("geometry", cloud is not None, "the run has no points.ply or splat.ply"):
        assert cloud is not None, "part() is ready only with a cloud"
        t0 = time.time()
        subset = cloud[rng.choice(len(cloud), min(conf.max_points, len(cloud)), replace=False)]
        metrics.update(evaluate_geometry(alignment.apply(subset), gt, seen, conf, eval_dir, notes))
        timings["geometry"] = time.time() - t0

    ar_run, ar_why = _ar_session(paths)
    split = training_split(paths)
    if part(
        "images",
        ar_run is not None and split is not None and run_traj is not None,
        ar_why or "the run has no splat/train.json (train / held-out split)",
    ):
        assert split is not None, "part() is ready only with a split"
        t0 = time.time()
        metrics.update(evaluate_images(ar_run, split, conf, eval_dir))
        timings["images"] = time.time() - t0

    if part("trajectory", run_traj is not None and gt.poses != {}, "no trajectory pair (run and GT)"):
        metrics.update(trajectory_metrics(paths, gt))

    if part(
        "measurement",
        ar_run is not None and gt.camera is not None and bool(gt_frames),
        ar_why or "no GT camera.json or no registered frame with a GT pose",
    ):
        t0 = time.time()
        metrics.update(evaluate_measurement(ar_run.measure_points, gt, np.array(gt_frames), alignment, conf, eval_dir))
        timings["measurement"] = time.time() - t0

    if wants_annotation and gt.names and bool(registered) and (gt.root / "labels").is_dir():
        t0 = time.time()
        metrics.update(_annotation_metrics(conf, paths, gt, ar_run, ar_why, registered, ingested, notes))
        timings["annotation"] = time.time() - t0
    elif wants_annotation:
        notes.append("annotation: skipped, no GT labels/ + labels.json or no registered frame")

    metrics.update({f"seconds_{k}": round(v, 3) for k, v in timings.items()})
    write_metrics(eval_dir / "metrics.json", metrics)
    title = f"Evaluation of {paths.root.name} against {gt.root}"
    write_reports(eval_dir, metrics, notes, report_figures(eval_dir), title)
    write_json(
        eval_dir / "evaluation.json",
        {"config": asdict(conf), "notes": notes, "alignment": aligned.info.to_dict(), "lineage": aligned.lineage},
    )
    write_stage_record(paths, STAGE, asdict(conf), started, notes=notes)
    for note in notes:
        if not note.startswith("WARNING"):  # the warnings were logged as such when they arose
            log.info("evaluate: %s", note)
    return metrics


def _ar_session(paths: RunPaths) -> tuple[Any, str]:
    """An ``ArRun`` on the run when the AR tools and a trained model are there, else ``(None, why)``."""
    if not paths.splat_ply.is_file():
        return None, "the run has no splat.ply"
    try:
        from arthrosplat.ar.session import ArRun
    except ImportError as exc:
        return None, f"the AR tools are not available ({exc})"
    return ArRun(paths), ""
