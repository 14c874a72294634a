"""Whole-pipeline commands: ``reconstruct`` (ingest → slam → depth → splat) and ``demo``.

``reconstruct`` runs each stage's ``main`` in turn; a stage finished with the same configuration
is kept (resume), an interrupted training continues from its last checkpoint, ``--force``
recomputes everything. It ends with ``RUN/summary.json``: frames, keyframes, Gaussians, seconds
per stage, train and held-out PSNR/SSIM.
"""

from __future__ import annotations

import argparse
from typing import Any

STAGE_ORDER = ("ingest", "slam", "depth", "splat")


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthrosplat.ingest.cli import add_ingest_arguments
    from arthrosplat.slam.cli import add_slam_arguments
    from arthrosplat.splat.cli import add_train_arguments

    reconstruct = subparsers.add_parser(
        "reconstruct",
        help="video + camera.json -> dense 3D Gaussian model: ingest, slam, depth and splat in one go",
        description=(
            "Run the whole pipeline on INPUT into the run folder RUN: ingest (frames, camera, FOV mask), "
            "slam (keyframes, sparse map, trajectory), depth (pseudo depth and normals per keyframe) and splat "
            "(3D Gaussians trained with the paper's losses; RUN/splat.ply, RUN/points.ply, held-out renders). "
            "Stages already finished in RUN with the same options are kept and an interrupted training continues "
            "from its last checkpoint; --force recomputes everything. Writes RUN/summary.json."
        ),
    )
    add_ingest_arguments(reconstruct)
    for action in reconstruct._actions:  # reuse ingest's --force, but it means every stage here
        if "--force" in action.option_strings:
            action.help = "recompute every stage even if RUN has it finished (discards training checkpoints)"
    reconstruct.add_argument("--resume", action="store_true",
                             help="keep finished stages and continue training from the last checkpoint "
                                  "(the default; cannot be combined with --force)")
    add_slam_arguments(reconstruct)
    add_depth_arguments(reconstruct)
    add_train_arguments(reconstruct)
    reconstruct.set_defaults(func=run_reconstruct)

    demo = subparsers.add_parser(
        "demo",
        help="render the bundled synthetic knee phantom and reconstruct it",
        description=(
            "Render the default synthetic knee phantom (200 frames, 384x320, common scope motion) into "
            "DIR/phantom, run `reconstruct` on it into DIR/run and print the summary. An existing phantom "
            "with the same settings is reused, and finished stages in DIR/run are kept."
        ),
    )
    demo.add_argument("dir", metavar="DIR", help="output folder (created)")
    demo.add_argument("--frames", type=int, default=200, help="phantom frames (default 200)")
    demo.add_argument("--seed", type=int, default=0, help="phantom seed (default 0)")
    demo.add_argument("--motion", default="common", choices=("common", "pivot", "inout", "roll"),
                      help="phantom scope motion (default common)")
    demo.add_argument("--force", action="store_true", help="re-render the phantom and recompute every stage")
    demo.set_defaults(func=run_demo)


def add_depth_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the depth stage's ``--estimator`` and ``--depth-model`` (read by ``_depth_config``)."""
    depth = parser.add_argument_group("depth options")
    depth.add_argument("--estimator", choices=("auto", "depth-anything", "stereo"), default="auto",
                       help="pseudo-depth estimator: auto = Depth Anything when its weights load, else weight-free "
                            "plane-sweep stereo (default)")
    depth.add_argument("--depth-model", default=None, metavar="PATH_OR_ID",
                       help="Depth Anything weights: a save_pretrained folder or a cached hub id")


def reconstruct(ingest_conf: Any, slam_conf: Any, depth_conf: Any, train_conf: Any, paths: Any, *,
                force: bool = False) -> dict[str, Any]:
    """Run ingest → slam → depth → splat on ``paths`` and write ``RUN/summary.json``.

    Args:
        ingest_conf, slam_conf, depth_conf, train_conf: the stages' configurations
            (``IngestConfig``, ``SlamConfig``, ``DepthConfig``, ``TrainConfig``).
        paths: the run folder (``RunPaths``).
        force: recompute every stage.

    Returns:
        The summary (as written): ``frames``, ``keyframes``, ``gaussians``, ``seconds`` (per stage
        as recorded when it ran, and ``total``), ``seconds_this_call``, ``train_psnr``,
        ``train_ssim``, ``heldout_psnr``, ``heldout_ssim``, ``outputs``.
    """
    import dataclasses
    import logging
    import time

    from arthrosplat.depth.stage import main as depth_main
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.io import read_json, write_json
    from arthrosplat.slam.stage import main as slam_main
    from arthrosplat.splat.train import main as splat_main

    log = logging.getLogger(__name__)
    ingest_conf = dataclasses.replace(ingest_conf, force=force)
    steps = (
        ("ingest", lambda: ingest_main(ingest_conf, paths)),
        ("slam", lambda: slam_main(slam_conf, paths, force=force)),
        ("depth", lambda: depth_main(depth_conf, paths, force=force)),
        ("splat", lambda: splat_main(train_conf, paths, force=force)),
    )
    this_call: dict[str, float] = {}
    results: dict[str, Any] = {}
    for number, (stage, run_stage) in enumerate(steps, start=1):
        log.info("reconstruct [%d/%d] %s", number, len(steps), stage)
        started = time.time()
        results[stage] = run_stage()
        this_call[stage] = round(time.time() - started, 2)
    recorded = {stage: float(read_json(paths.stage_record(stage), f"{stage} stage record").get("seconds", 0.0))
                for stage in STAGE_ORDER}
    splat = results["splat"]
    summary = {
        "frames": splat["frames"],
        "keyframes": splat["keyframes"],
        "train_keyframes": splat["train_keyframes"],
        "gaussians": splat["gaussians"],
        "seconds": {**recorded, "total": round(sum(recorded.values()), 2)},
        "seconds_this_call": {**this_call, "total": round(sum(this_call.values()), 2)},
        "train_psnr": splat["train_psnr"],
        "train_ssim": splat["train_ssim"],
        "heldout_psnr": splat["heldout_psnr"],
        "heldout_ssim": splat["heldout_ssim"],
        "heldout_frames": splat["metrics"]["heldout"]["count"],
        "depth_estimator": results["depth"].get("estimator"),
        "outputs": {"splat": str(paths.splat_ply), "points": str(paths.points_ply),
                    "renders": str(paths.splat_dir / "renders")},
    }
    write_json(paths.summary, summary)
    return summary


def _depth_config(args: argparse.Namespace) -> Any:
    from arthrosplat.depth.anything import DEFAULT_MODEL
    from arthrosplat.depth.stage import DepthConfig

    device = getattr(args, "train_device", None) or "auto"
    return DepthConfig(estimator=args.estimator, model=args.depth_model or DEFAULT_MODEL, device=device)


def run_reconstruct(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.cli import ingest_config_from_args
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.cli import slam_config_from_args
    from arthrosplat.splat.cli import train_config_from_args

    if args.resume and args.force:
        raise ArthrosplatError("--resume and --force contradict each other; give one")
    paths = RunPaths(Path(args.out))
    summary = reconstruct(ingest_config_from_args(args), slam_config_from_args(args), _depth_config(args),
                          train_config_from_args(args), paths, force=args.force)
    print(json.dumps(summary, indent=2))
    return 0


def run_demo(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from arthrosplat.depth.stage import DepthConfig
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.stage import IngestConfig
    from arthrosplat.phantom import PhantomConfig, generate, generate_or_reuse
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.train import TrainConfig

    if args.frames < 2:
        raise ArthrosplatError(f"--frames must be at least 2, got {args.frames}")
    out = Path(args.dir)
    phantom_dir = out / "phantom"
    conf = PhantomConfig(frames=args.frames, seed=args.seed, motion=args.motion)
    if args.force:
        generate(phantom_dir, conf)
    elif generate_or_reuse(phantom_dir, conf)[1]:
        print(f"demo: reusing the phantom in {phantom_dir}")
    ingest_conf = IngestConfig(input=str(phantom_dir / "video.mp4"), camera=str(phantom_dir / "camera.json"))
    summary = reconstruct(ingest_conf, SlamConfig(), DepthConfig(), TrainConfig(), RunPaths(out / "run"),
                          force=args.force)
    print(json.dumps(summary, indent=2))
    return 0
