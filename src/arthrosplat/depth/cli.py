"""``arthrosplat depth RUN``, and the depth options of the whole-pipeline commands.

Every option is declared once, on a field of :class:`~arthrosplat.depth.config.DepthConfig` or
:class:`~arthrosplat.depth.config.StereoConfig`; ``reconstruct`` and ``batch`` add two of them
(``--estimator``, ``--depth-model``) with :func:`add_depth_arguments`. Only argparse and the light
config are imported here; the stage loads in :func:`run`.
"""

from __future__ import annotations

import argparse
from typing import Any

from arthrosplat.options import add_config_arguments, config_from_args

#: ``DepthConfig`` fields the ``depth`` command sets (``stereo``'s below), in ``--help`` order.
_DEPTH_OPTIONS = (
    "estimator",
    "model",
    "device",
    "batch_size",
    "allow_download",
    "scale_model",
    "scale_loss",
    "normalise_disparity",
    "min_points",
    "min_confidence",
    "fill_radius",
    "normals_refine",
)
_STEREO_OPTIONS = ("planes", "sources")
#: ``DepthConfig`` fields the whole-pipeline commands set.
_PIPELINE_OPTIONS = ("estimator", "model")


def add_depth_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the depth stage's ``--estimator`` and ``--depth-model`` (a group "depth options") to a
    whole-pipeline command; defaults from ``DepthConfig``."""
    from arthrosplat.depth.config import PIPELINE, DepthConfig

    group = parser.add_argument_group("depth options")
    add_config_arguments(group, DepthConfig, names=_PIPELINE_OPTIONS, variant=PIPELINE)


def depth_config_from_args(args: argparse.Namespace, **overrides: Any) -> Any:
    """The ``DepthConfig`` of :func:`add_depth_arguments`'s options, with ``overrides`` (``device``)."""
    from arthrosplat.depth.config import PIPELINE, DepthConfig

    return config_from_args(DepthConfig, args, names=_PIPELINE_OPTIONS, variant=PIPELINE, **overrides)


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthrosplat.depth.config import DepthConfig, StereoConfig

    parser = subparsers.add_parser(
        "depth",
        help="pseudo depth, confidence and normals for every keyframe (after `slam`)",
        description=(
            "Estimate a depth map per SLAM keyframe, bring it to the SLAM scale (1/D = A*d + B, or the "
            "paper's D = A/d + B, fitted per keyframe by Nelder-Mead to its SLAM points; stereo depth is in "
            "SLAM scale already and its fit is only reported), and compute D2NT normals. Writes "
            "RUN/depth/{depth,confidence,normals}/%06d.npy and RUN/depth/summary.json."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder with finished ingest and slam stages")
    add_config_arguments(parser, DepthConfig, names=_DEPTH_OPTIONS)
    add_config_arguments(parser, StereoConfig, names=_STEREO_OPTIONS)
    parser.add_argument("--force", action="store_true", help="recompute even if the stage finished with these settings")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arthrosplat.depth.config import DepthConfig, StereoConfig
    from arthrosplat.depth.stage import main
    from arthrosplat.run import RunPaths

    root = Path(args.run)
    stereo = config_from_args(StereoConfig, args, names=_STEREO_OPTIONS)
    conf = config_from_args(DepthConfig, args, names=_DEPTH_OPTIONS, stereo=stereo)
    summary = main(conf, RunPaths(root), force=args.force)
    flagged = summary["flagged"]
    print(
        f"depth: {len(summary['keyframes'])} keyframes with {summary['estimator']} -> {root / 'depth'}"
        + (f"; flagged keyframes {flagged}" if flagged else "")
    )
    return 0
