"""``arthrosplat slam``: ingest (if needed) then SLAM into a run folder. Only argparse at the top."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

#: The :class:`~arthrosplat.slam.SlamConfig` fields that are options, in the order ``--help`` lists them
#: (their flags, help and metavars are declared on the fields, ``slam/config.py``).
SLAM_OPTIONS = (
    "max_points",
    "illumination",
    "exclude_speculars",
    "keyframe_similarity",
    "keyframe_motion_px",
    "ba_window",
    "pnp_threshold_px",
    "seed",
    "auto_k1",
)


def add_slam_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the SLAM settings (defaults from :class:`arthrosplat.slam.SlamConfig`, see ``docs/slam.md``)."""
    from arthrosplat.options import add_config_arguments
    from arthrosplat.slam.config import SlamConfig

    add_config_arguments(parser.add_argument_group("slam options"), SlamConfig, names=SLAM_OPTIONS)


def slam_config_from_args(args: argparse.Namespace) -> Any:
    """Build an :class:`arthrosplat.slam.SlamConfig` from :func:`add_slam_arguments` options."""
    from arthrosplat.options import config_from_args
    from arthrosplat.slam.config import SlamConfig

    return config_from_args(SlamConfig, args)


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
