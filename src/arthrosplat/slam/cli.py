"""``arthrosplat slam``: ingest (if needed) then SLAM into a run folder. Only argparse at the top."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_slam_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the SLAM settings (defaults from :class:`arthrosplat.slam.SlamConfig`, see ``docs/slam.md``)."""
    from arthrosplat.slam.config import SlamConfig

    d = SlamConfig()
    group = parser.add_argument_group("slam options")
    group.add_argument(
        "--max-points",
        type=int,
        default=d.max_points,
        metavar="N",
        help="points tracked per frame; new ones are sampled at keyframes (default: %(default)s)",
    )
    group.add_argument(
        "--illumination",
        choices=("local", "scope", "clahe", "none"),
        default=d.illumination,
        help="photometric normalisation before tracking: local mean/std, a per-frame model of the "
        "scope's exposure and radial fall-off, CLAHE or none "
        "(default: %(default)s)",
    )
    group.add_argument(
        "--exclude-speculars",
        action="store_true",
        default=d.exclude_speculars,
        help="keep tracks off specular highlights (they move with the light, not the tissue); "
        "off by default, see docs/slam.md",
    )
    group.add_argument(
        "--keyframe-similarity",
        type=float,
        default=d.keyframe_similarity,
        metavar="SHARE",
        help="new keyframe when less than this share of the last keyframe's points is still "
        "tracked (default: %(default)s)",
    )
    group.add_argument(
        "--keyframe-motion-px",
        type=float,
        default=d.keyframe_motion_px,
        metavar="PX",
        help="new keyframe when the shared points moved more than this on average since the "
        "last keyframe (default: %(default)s)",
    )
    group.add_argument(
        "--ba-window",
        type=int,
        default=d.ba_window,
        metavar="N",
        help="keyframes optimised by the sliding-window bundle adjustment; older ones are "
        "held fixed (default: %(default)s)",
    )
    group.add_argument(
        "--pnp-threshold-px",
        type=float,
        default=d.pnp_threshold_px,
        metavar="PX",
        help="PnP-RANSAC inlier threshold in pixels (default: %(default)s)",
    )
    group.add_argument("--seed", type=int, default=d.seed, help="seed of every random choice (default: %(default)s)")
    group.add_argument(
        "--auto-k1",
        action="store_true",
        default=d.auto_k1,
        help="with --camera auto: estimate the lens's radial distortion k1 with the focal length, then ingest "
        "again undistorting with the estimate and redo slam with it held (two passes; refused when the motion "
        "does not determine k1, docs/slam.md)",
    )


def slam_config_from_args(args: argparse.Namespace):
    """Build an :class:`arthrosplat.slam.SlamConfig` from :func:`add_slam_arguments` options."""
    from arthrosplat.slam.config import SlamConfig

    return SlamConfig(
        max_points=args.max_points,
        illumination=args.illumination,
        exclude_speculars=args.exclude_speculars,
        keyframe_similarity=args.keyframe_similarity,
        keyframe_motion_px=args.keyframe_motion_px,
        ba_window=args.ba_window,
        pnp_threshold_px=args.pnp_threshold_px,
        seed=args.seed,
        auto_k1=args.auto_k1,
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthrosplat.ingest.cli import add_ingest_arguments

    parser = subparsers.add_parser(
        "slam",
        help="monocular SLAM: tracked points, PnP poses, keyframes, bundle adjustment -> sparse map + trajectory",
        description=(
            "Run ingest on INPUT if the run folder does not have it finished, then sparse monocular SLAM: "
            "writes RUN/sparse/ (COLMAP model of the keyframes), RUN/trajectory.tum (every registered frame, "
            "camera->world), RUN/keyframes.json, RUN/tracks.npz and RUN/slam.json. A finished slam with the "
            "same options is kept; --force redoes both stages."
        ),
    )
    add_ingest_arguments(parser)
    add_slam_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arthrosplat.camera import AUTO_CAMERA
    from arthrosplat.ingest import ingest_config_from_args
    from arthrosplat.run import RunPaths, check_config, prepare_out, run_lock
    from arthrosplat.slam.autok1 import check_auto_k1, ingest_and_slam

    paths = RunPaths(Path(args.out))
    conf = slam_config_from_args(args)
    check_config(conf)  # before a possibly long ingest
    ingest_conf = ingest_config_from_args(args)
    check_auto_k1(ingest_conf, conf)
    prepare_out(
        paths,
        ingest_conf.input_paths(),
        force_out=args.force_out,
    )
    with run_lock(paths):
        summary = ingest_and_slam(ingest_conf, conf, paths, force=args.force, force_out=args.force_out)[1]
    state = "already finished" if summary["skipped"] else "wrote"
    error = summary.get("mean_reprojection_error_px")
    intrinsics = summary.get("intrinsics", {})
    if intrinsics.get("source") == AUTO_CAMERA:
        print(auto_camera_line(intrinsics))
    print(
        f"slam {state}: {summary['frames_registered']}/{summary['frames_total']} frames registered, "
        f"{summary['frames_lost']} lost, {summary['keyframes']} keyframes, {summary['points']} points, "
        f"mean reprojection error {error:.3f} px -> {args.out}"
        if error is not None
        else f"slam {state}: {summary['frames_registered']}/{summary['frames_total']} frames registered -> {args.out}"
    )
    return 0


def auto_camera_line(intrinsics: dict) -> str:
    """The printed line of a self-calibration (``slam.json``'s ``intrinsics``): ``fx ± σ``, and
    with ``--auto-k1`` ``k1 ± σ`` and its effect at the field stop's rim."""
    line = (
        f"camera auto: fx {intrinsics['fx']:.2f} ± {intrinsics['sigma_f_total'] or float('inf'):.2f} px "
        f"(pixel noise alone ± {intrinsics['sigma_f']:.2f}; {intrinsics['fov_deg']:.1f}° across the field stop)"
    )
    if intrinsics.get("sigma_k1") is None:
        return line
    total = intrinsics.get("sigma_k1_total")
    return (
        f"{line}; k1 {intrinsics['k1']:.4f} ± {total if total is not None else float('inf'):.4f} "
        f"(pixel noise alone ± {intrinsics['sigma_k1']:.4f}; {intrinsics['k1_rim_px']:+.2f} px at the rim)"
    )
