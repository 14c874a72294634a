"""Aligning a run to its ground truth: the Sim(3) run → GT, the checks that say whether to believe it,
and ``eval/alignment.json``, which the AR tools read back as the run's scale.

The algorithms (Umeyama, ICP with or without scale, the global search, the flags) are in
:mod:`arthrosplat.evaluate.align`; this module chooses among them for a run and records the result.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import partial
from typing import Any

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.align import Similarity
from arthrosplat.evaluate.config import EvaluateConfig
from arthrosplat.evaluate.ground_truth import GroundTruth
from arthrosplat.io import write_json
from arthrosplat.run import RunPaths, finished_lineage


def _set_fields(record: Any) -> dict[str, Any]:
    """``record``'s fields that are not ``None``, in declaration order."""
    return {f.name: value for f in fields(record) if (value := getattr(record, f.name)) is not None}


@dataclass
class AlignmentInfo:
    """How the Sim(3) run → GT was found; ``None`` for what did not apply (and is not written).

    The field order is the key order of ``alignment`` in ``eval/evaluation.json`` and of
    ``eval/alignment.json``, whichever way the alignment went.

    Attributes:
        trajectory_alignment_failed: why the trajectories gave no similarity (the global search ran).
        initialisation: ``trajectory`` or ``global-pca-search``.
        alignment_frames: frames matched between the run's and the GT's trajectory.
        scale_trajectory: the trajectories' similarity's scale (before ICP).
        trajectory_sim3: that similarity (``Similarity.to_dict``).
        global_starts: starts of the global search.
        icp_scale_unavailable: why ``--icp-scale`` could not apply.
        method: how the final similarity was found.
        icp_camera_shift_mm: RMS distance the ICP moved the cameras from the trajectory alignment.
        icp_iterations, icp_converged, icp_inlier_rmse_mm, icp_trim_fraction, icp_points: the ICP's run.
    """

    trajectory_alignment_failed: str | None = None
    initialisation: str | None = None
    alignment_frames: int | None = None
    scale_trajectory: float | None = None
    trajectory_sim3: dict[str, Any] | None = None
    global_starts: int | None = None
    icp_scale_unavailable: str | None = None
    method: str | None = None
    icp_camera_shift_mm: float | None = None
    icp_iterations: int | None = None
    icp_converged: bool | None = None
    icp_inlier_rmse_mm: float | None = None
    icp_trim_fraction: float | None = None
    icp_points: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The fields that apply, as written to JSON."""
        return _set_fields(self)


@dataclass
class AlignmentChecks:
    """Figures that say whether an alignment can be believed (``checks`` of ``eval/alignment.json``).

    Attributes:
        alignment_camera_residual_mm: RMS distance of the aligned run cameras to the GT cameras.
        gt_median_depth_mm: the GT's median viewing depth, the yardstick of the residuals.
        scale_expected_depth: the scale the viewing depths imply (``align.depth_implied_scale``).
        flags: warnings of ``align.alignment_flags``; empty when the alignment looks sound.
    """

    alignment_camera_residual_mm: float | None = None
    gt_median_depth_mm: float | None = None
    scale_expected_depth: float | None = None
    flags: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The figures there are, then the flags, as written to JSON."""
        return _set_fields(self)


@dataclass
class RunAlignment:
    """A run aligned to its GT: the Sim(3), how it was found, its checks, and the lineage (stage
    digests) of what was aligned."""

    transform: Similarity
    info: AlignmentInfo
    checks: AlignmentChecks
    lineage: dict[str, str]

    def metrics(self) -> dict[str, Any]:
        """The alignment's figures under their ``metrics.json`` names, in report order."""
        info, checks = self.info.to_dict(), self.checks.to_dict()
        out: dict[str, Any] = {"scale": self.transform.scale}
        out.update(
            {
                k: info[k]
                for k in (
                    "scale_trajectory",
                    "icp_iterations",
                    "icp_inlier_rmse_mm",
                    "icp_camera_shift_mm",
                    "alignment_frames",
                )
                if k in info
            }
        )
        out.update({k: checks[k] for k in ("scale_expected_depth", "alignment_camera_residual_mm") if k in checks})
        out["alignment_flags"] = len(self.checks.flags)
        return out


def align_run(
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    conf: EvaluateConfig,
    rng: np.random.Generator,
    seen: np.ndarray | None = None,
) -> tuple[Similarity, AlignmentInfo]:
    """The Sim(3) run → GT.

    With a trajectory pair: the trajectories' similarity, then a rigid ICP of the cloud onto the GT
    surface at the trajectory's scale — the camera motion fixes the scale independently of the
    surface noise, which biases any ICP scale low (see ``icp_with_scale``); with ``conf.icp_scale``
    the ICP also estimates it, with the reverse pairs from the ``seen`` GT samples. The camera
    centres of both trajectories stay in the ICP as anchor pairs (weight ``conf.anchor_weight``).
    ``icp_camera_shift_mm`` says how far the ICP moved the cameras from the trajectory alignment.
    Without a trajectory: the global search, then ICP with scale.
    """
    from scipy.spatial import cKDTree

    from arthrosplat.evaluate.align import global_initialisation, icp_with_scale, sim3_from_trajectories
    from arthrosplat.evaluate.geometry import sample_surface_with_normals

    info = AlignmentInfo()
    init = None
    if run_traj is not None and gt.poses:
        gt_idx = np.array(sorted(gt.poses))
        try:
            init, matched = sim3_from_trajectories(
                run_traj[0], run_traj[1], gt_idx, np.stack([gt.poses[i] for i in gt_idx])
            )
        except ArthrosplatError as exc:
            if cloud is None or not conf.icp:
                raise
            info.trajectory_alignment_failed = str(exc)
        else:
            info.initialisation = "trajectory"
            info.alignment_frames = matched
            info.scale_trajectory = init.scale
            info.trajectory_sim3 = init.to_dict()
    if cloud is None or len(cloud) < 3 or not conf.icp:
        if init is None:
            raise ArthrosplatError(
                "cannot align: the run has no point cloud (points.ply / splat.ply) and there is "
                "no trajectory pair (RUN/trajectory.tum and GT_DIR/trajectory.tum)"
            )
        info.method = "trajectory"
        return init, info
    samples, normals = sample_surface_with_normals(gt.mesh, conf.gt_samples, seed=conf.seed)
    tree = cKDTree(samples)
    source = cloud[rng.choice(len(cloud), min(conf.icp_points, len(cloud)), replace=False)]
    icp = partial(icp_with_scale, target_normals=normals, trim_fraction=conf.trim_fraction, max_iterations=100)
    if init is None:
        init, starts = global_initialisation(source, samples, target_normals=normals, seed=conf.seed)
        result = icp(source, tree, init)
        info.initialisation = "global-pca-search"
        info.global_starts = len(starts)
        info.method = "global-search+icp-sim3"
    else:
        assert run_traj is not None, "an initialisation without the global search comes from the trajectory pair"
        common_idx, run_rows, _ = np.intersect1d(run_traj[0], gt_idx, return_indices=True)
        anchors = (run_traj[1][run_rows, :3, 3], np.stack([gt.poses[int(i)] for i in common_idx])[:, :3, 3])
        if conf.icp_scale and seen is not None:
            result = icp(source, tree, init, seen=seen, anchors=anchors, anchor_weight=conf.anchor_weight)
            info.method = "trajectory-sim3+icp-sim3-symmetric+camera-anchors"
        else:
            if conf.icp_scale:
                info.icp_scale_unavailable = "no GT depth of the registered frames: ICP kept the trajectory's scale"
            result = icp(source, tree, init, estimate_scale=False, anchors=anchors, anchor_weight=conf.anchor_weight)
            info.method = "trajectory-sim3+icp-rigid+camera-anchors"
        shift = np.linalg.norm(result.transform.apply(anchors[0]) - init.apply(anchors[0]), axis=1)
        info.icp_camera_shift_mm = float(np.sqrt(np.mean(shift**2)))
    info.icp_iterations = result.iterations
    info.icp_converged = result.converged
    info.icp_inlier_rmse_mm = result.inlier_rmse
    info.icp_trim_fraction = conf.trim_fraction
    info.icp_points = len(source)
    return result.transform, info


def check_alignment(
    alignment: Similarity,
    info: AlignmentInfo,
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt: GroundTruth,
    frames: list[int],
    paths: RunPaths,
    seed: int,
    max_frames: int = 10,
    max_points: int = 20_000,
) -> AlignmentChecks:
    """Figures that say whether the alignment can be believed, and its flags (``align.alignment_flags``).

    ``scale_expected_depth``: the scale the viewing depths imply (GT depth of up to ``max_frames``
    registered frames against the run's cloud seen from its poses); ``alignment_camera_residual_mm``:
    RMS distance of the aligned run cameras to the GT cameras; ``gt_median_depth_mm``: the yardstick.
    """
    from arthrosplat.evaluate.align import alignment_flags, depth_implied_scale

    out = AlignmentChecks()
    pose_of = {int(i): T for i, T in zip(*run_traj)} if run_traj is not None else {}
    frames = [f for f in frames if f in pose_of]
    if frames:
        run_centres = np.stack([pose_of[f][:3, 3] for f in frames])
        gt_centres = np.stack([gt.poses[f][:3, 3] for f in frames])
        out.alignment_camera_residual_mm = float(
            np.sqrt(np.mean(np.sum((alignment.apply(run_centres) - gt_centres) ** 2, axis=1)))
        )
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)]
    medians = {}
    for frame in picks:
        depth = gt.depth(frame)
        if depth is not None and np.any(depth > 0):
            medians[frame] = float(np.median(depth[depth > 0]))
    if medians:
        out.gt_median_depth_mm = float(np.median(list(medians.values())))
        if cloud is not None and len(cloud) and paths.camera.is_file():
            camera = Camera.load(paths.camera)
            rng = np.random.default_rng(seed)
            subset = cloud[rng.choice(len(cloud), min(max_points, len(cloud)), replace=False)]
            out.scale_expected_depth = depth_implied_scale(
                subset,
                np.stack([pose_of[f] for f in medians]),
                camera.K,
                (camera.width, camera.height),
                np.array(list(medians.values())),
            )
    out.flags = alignment_flags(
        alignment.scale,
        expected_scale=out.scale_expected_depth,
        scale_trajectory=info.scale_trajectory,
        camera_residual_mm=out.alignment_camera_residual_mm,
        icp_rmse_mm=info.icp_inlier_rmse_mm,
        gt_median_depth_mm=out.gt_median_depth_mm,
    )
    return out


def align_to_ground_truth(
    conf: EvaluateConfig,
    paths: RunPaths,
    gt: GroundTruth,
    cloud: np.ndarray | None,
    run_traj: tuple[np.ndarray, np.ndarray] | None,
    gt_frames: list[int],
    seen: np.ndarray | None,
    rng: np.random.Generator,
) -> RunAlignment:
    """Align the run to the GT (:func:`align_run`), check it (:func:`check_alignment`) and write
    ``eval/alignment.json`` with the lineage (stage digests) it was made from."""
    alignment, info = align_run(cloud, run_traj, gt, conf, rng, seen)
    checks = check_alignment(alignment, info, cloud, run_traj, gt, gt_frames, paths, conf.seed)
    made_from = finished_lineage(paths)
    write_json(
        paths.eval_dir / "alignment.json",
        {
            **alignment.to_dict(),
            **info.to_dict(),
            "checks": checks.to_dict(),
            "maps": "run world frame -> GT world frame (mm)",
            "lineage": made_from,
            "accepted_flagged": bool(checks.flags) and conf.accept_flagged_alignment,
        },
    )
    return RunAlignment(alignment, info, checks, made_from)
