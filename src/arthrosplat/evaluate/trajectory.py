"""Trajectory accuracy with ``evo``: ATE after a Sim(3) (Umeyama) alignment, and RPE.

A monocular trajectory is up to a similarity, so the estimate is aligned to the ground truth
with scale (Umeyama's closed form, as ``evo_ape --align --correct_scale`` does); the absolute
trajectory error (ATE) is then the RMSE of the camera-centre differences **in ground-truth
units** (mm for the phantom). The relative pose error (RPE) compares consecutive-frame motions
of the aligned trajectories (translation in ground-truth units, rotation in degrees).
Poses are associated by timestamp (input frame index / fps on both sides).

:func:`trajectory_metrics` is the stage's trajectory part; ``arthrosplat evaluate-trajectory``
(``evaluate/cli.py``) reports the same figures for any pair of TUM files.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.extras import optional_imports
from arthrosplat.geometry import read_tum

if TYPE_CHECKING:
    from arthrosplat.evaluate.ground_truth import GroundTruth
    from arthrosplat.run import RunPaths


def _evo_trajectory(stamps: np.ndarray, T: np.ndarray):
    with optional_imports("trajectory evaluation"):
        from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(T), timestamps=np.asarray(stamps, dtype=np.float64))


def evaluate_trajectory(
    est_stamps: np.ndarray,
    est_T_world_cam: np.ndarray,
    gt_stamps: np.ndarray,
    gt_T_world_cam: np.ndarray,
    *,
    max_time_diff: float = 1e-3,
    unit: str = "mm",
) -> dict[str, Any]:
    """Compare an estimated trajectory with the ground truth.

    Args:
        est_stamps, gt_stamps: ``[N]`` / ``[G]`` seconds.
        est_T_world_cam, gt_T_world_cam: ``[N, 4, 4]`` / ``[G, 4, 4]`` camera→world.
        max_time_diff: largest timestamp difference (s) for two poses to be associated.
        unit: the ground truth's length unit, reported with every length.

    Returns:
        A JSON-ready dict: ``ate_rmse``, ``ate_mean``, ``ate_median``, ``ate_max``, ``rpe_trans_rmse``,
        ``rpe_rot_rmse_deg``, ``scale`` (Sim(3) scale applied to the estimate), frame counts
        (``frames_matched``, ``frames_estimated``, ``frames_gt``, ``gt_frames_missing``) and ``unit``.
    """
    with optional_imports("trajectory evaluation"):
        from evo.core import metrics, sync
        from evo.core.units import Unit

    est = _evo_trajectory(est_stamps, est_T_world_cam)
    gt = _evo_trajectory(gt_stamps, gt_T_world_cam)
    try:
        gt_sync, est_sync = sync.associate_trajectories(gt, est, max_diff=max_time_diff)
    except sync.SyncException as exc:
        raise ArthrosplatError(f"no poses of the estimate match the ground truth by timestamp: {exc}") from None
    n = est_sync.num_poses
    _check_frame_rates(np.asarray(est_stamps, np.float64), np.asarray(gt_stamps, np.float64), n)
    if n < 3:
        raise ArthrosplatError(f"only {n} poses match the ground truth by timestamp; at least 3 are needed")
    aligned = copy.deepcopy(est_sync)
    rotation, translation, scale = aligned.align(gt_sync, correct_scale=True)

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt_sync, aligned))
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=Unit.frames, all_pairs=False)
    rpe_t.process_data((gt_sync, aligned))
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=Unit.frames, all_pairs=False)
    rpe_r.process_data((gt_sync, aligned))
    stat = metrics.StatisticsType
    gt_path = float(np.linalg.norm(np.diff(gt_sync.positions_xyz, axis=0), axis=1).sum())
    return {
        "unit": unit,
        "alignment": "sim3-umeyama",
        "ate_rmse": float(ape.get_statistic(stat.rmse)),
        "ate_mean": float(ape.get_statistic(stat.mean)),
        "ate_median": float(ape.get_statistic(stat.median)),
        "ate_max": float(ape.get_statistic(stat.max)),
        "rpe_trans_rmse": float(rpe_t.get_statistic(stat.rmse)),
        "rpe_rot_rmse_deg": float(rpe_r.get_statistic(stat.rmse)),
        "scale": float(scale),
        "gt_path_length": gt_path,
        "frames_matched": int(n),
        "frames_estimated": int(len(est_stamps)),
        "frames_gt": int(len(gt_stamps)),
        "gt_frames_missing": int(len(gt_stamps) - n),
    }


def _check_frame_rates(est_stamps: np.ndarray, gt_stamps: np.ndarray, matched: int) -> None:
    """Refuse two trajectories of about the same frames timed at different frame rates.

    Association by timestamp then pairs the wrong frames, and the ATE is silently meaningless.
    The sign: about as many poses on both sides, spans that differ, and most poses unmatched.
    """
    if min(len(est_stamps), len(gt_stamps)) < 10:
        return
    spans = float(np.ptp(est_stamps)), float(np.ptp(gt_stamps))
    similar_counts = abs(len(est_stamps) - len(gt_stamps)) <= 0.1 * max(len(est_stamps), len(gt_stamps))
    if similar_counts and abs(spans[0] - spans[1]) > 0.1 * max(spans) and matched < 0.5 * len(est_stamps):
        raise ArthrosplatError(
            f"only {matched} of the estimate's {len(est_stamps)} poses match the ground truth by timestamp, and the "
            f"estimate spans {spans[0]:.2f} s against {spans[1]:.2f} s: the two were timed at different frame rates "
            "(a run from an image folder is timed at 25 fps unless `ingest --fps` gives the rate)"
        )


def evaluate_trajectory_files(est_path: str | Path, gt_path: str | Path, **kwargs: Any) -> dict[str, Any]:
    """:func:`evaluate_trajectory` on two TUM files (camera→world)."""
    est_stamps, est_T = read_tum(est_path)
    gt_stamps, gt_T = read_tum(gt_path)
    result = evaluate_trajectory(est_stamps, est_T, gt_stamps, gt_T, **kwargs)
    return {"estimate": str(est_path), "ground_truth": str(gt_path), **result}


def trajectory_metrics(paths: RunPaths, gt: GroundTruth) -> dict[str, Any]:
    """The stage's trajectory part: ATE and RPE of the run's trajectory against the GT's (mm, degrees;
    evo after Sim(3)), under their ``metrics.json`` names."""
    result = evaluate_trajectory_files(paths.trajectory, gt.root / "trajectory.tum")
    return {
        "ate_mm": result["ate_rmse"],
        "rpe_mm": result["rpe_trans_rmse"],
        "rpe_deg": result["rpe_rot_rmse_deg"],
        "trajectory_frames": result["frames_matched"],
    }
