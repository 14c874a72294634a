"""``arthrosplat evaluate-trajectory``: ATE / RPE of a run's trajectory against a TUM file.

Only argparse and the light ``evaluate.config`` (the flags of :class:`TrajectoryEvalConfig`) are
imported at the top.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from arthrosplat.evaluate.config import TrajectoryEvalConfig
from arthrosplat.options import add_config_arguments, config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate-trajectory",
        help="ATE (after Sim(3) alignment) and RPE of a run's trajectory against a ground-truth TUM file",
        description=(
            "Associate RUN/trajectory.tum with a ground-truth TUM trajectory by timestamp, align it with "
            "a similarity transform (Umeyama, scale included, via evo) and report the absolute trajectory "
            "error (RMSE of camera centres) and the relative pose error between consecutive frames, in "
            "the ground truth's unit. Prints the figures and writes them as JSON."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder with a finished slam stage (its trajectory.tum)")
    parser.add_argument(
        "--gt",
        required=True,
        metavar="TUM",
        help="ground-truth trajectory, TUM format, camera->world (the phantom's gt/trajectory.tum)",
    )
    parser.add_argument("--json", metavar="OUT", help="where to write the result (default: RUN/eval/trajectory.json)")
    add_config_arguments(parser, TrajectoryEvalConfig)
    parser.set_defaults(func=run_trajectory)


def run_trajectory(args: argparse.Namespace) -> int:
    from arthrosplat.evaluate.trajectory import evaluate_trajectory_files
    from arthrosplat.io import write_json
    from arthrosplat.run import RunPaths

    paths = RunPaths(Path(args.run))
    conf = config_from_args(TrajectoryEvalConfig, args)
    result = evaluate_trajectory_files(paths.trajectory, args.gt, **asdict(conf))
    out = Path(args.json) if args.json else paths.eval_dir / "trajectory.json"
    write_json(out, result)
    unit = result["unit"]
    print(
        f"ATE {result['ate_rmse']:.4f} {unit} RMSE (Sim(3)-aligned, scale {result['scale']:.4g}; "
        f"mean {result['ate_mean']:.4f}, max {result['ate_max']:.4f}), "
        f"RPE {result['rpe_trans_rmse']:.4f} {unit} / {result['rpe_rot_rmse_deg']:.4f} deg per frame, "
        f"{result['frames_matched']} of {result['frames_gt']} ground-truth frames matched -> {out}"
    )
    return 0
