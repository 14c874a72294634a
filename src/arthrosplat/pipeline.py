"""Whole-pipeline commands: ``reconstruct`` (ingest → slam → depth → splat) and ``demo``.

``reconstruct`` runs each stage's ``main`` in turn under the run folder's lock; a stage finished
with the same configuration from the same upstream results is kept (resume), an interrupted
training continues from its last checkpoint, ``--force`` recomputes everything. It ends with
``RUN/summary.json``: frames, keyframes, Gaussians, seconds per stage, train and held-out
PSNR/SSIM, and the lineage (stage digests) it summarises.
"""

from __future__ import annotations

import argparse
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthrosplat.depth.cli import add_depth_arguments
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
    for action in reconstruct._actions:  # ingest's --force means every stage here
        if "--force" in action.option_strings:
            action.help = "recompute every stage even if RUN has it finished (discards training checkpoints)"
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
    demo.add_argument(
        "--motion",
        default="common",
        choices=("common", "pivot", "inout", "roll"),
        help="phantom scope motion (default common)",
    )
    demo.add_argument("--force", action="store_true", help="re-render the phantom and recompute every stage")
    demo.set_defaults(func=run_demo)


def reconstruct(
    ingest_conf: Any,
    slam_conf: Any,
    depth_conf: Any,
    train_conf: Any,
    paths: Any,
    *,
    force: bool = False,
    force_out: bool = False,
    on_step: Any = None,
) -> dict[str, Any]:
    """Run ingest → slam → depth → splat on ``paths`` and write ``RUN/summary.json``.

    Args:
        ingest_conf, slam_conf, depth_conf, train_conf: the stages' configurations
            (``IngestConfig``, ``SlamConfig``, ``DepthConfig``, ``TrainConfig``).
        paths: the run folder (``RunPaths``); held with :func:`arthrosplat.run.run_lock` throughout.
        force: recompute every stage.
        force_out: accept a ``paths`` that is a foreign non-empty folder or holds the input.
        on_step: the splat stage's per-step hook (``splat.train.train``'s ``on_step``), or None.

    Returns:
        The summary (as written): ``frames``, ``keyframes``, ``gaussians``, ``seconds`` (per stage
        as recorded when it ran, and ``total``), ``seconds_this_call``, ``train_psnr``,
        ``train_ssim``, ``heldout_psnr``, ``heldout_ssim``, ``outputs``, ``lineage``.
    """
    import logging
    import time

    from arthrosplat.depth.stage import main as depth_main
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.io import write_json
    from arthrosplat.run import STAGES, check_config, lineage, prepare_out, require_stage, run_lock
    from arthrosplat.slam.autok1 import auto_camera_entry
    from arthrosplat.slam.stage import main as slam_main
    from arthrosplat.splat.stage import main as splat_main

    log = logging.getLogger(__name__)
    for conf in (ingest_conf, slam_conf, depth_conf, train_conf):
        check_config(conf)  # every stage's options before the first one changes anything
    mains = {
        "ingest": lambda: ingest_main(ingest_conf, paths, force=force, force_out=force_out),
        "slam": lambda: slam_main(slam_conf, paths, force=force),
        "depth": lambda: depth_main(depth_conf, paths, force=force, model_flag="--depth-model"),
        "splat": lambda: splat_main(train_conf, paths, force=force, on_step=on_step),
    }
    if slam_conf.auto_k1:  # ingest + slam in two passes (slam/autok1.py); the loop keeps its order
        from arthrosplat.slam.autok1 import two_pass_mains

        mains.update(two_pass_mains(ingest_conf, slam_conf, paths, force=force, force_out=force_out))
    prepare_out(paths, ingest_conf.input_paths(), force_out=force_out)
    this_call: dict[str, float] = {}
    results: dict[str, Any] = {}
    with run_lock(paths):
        for number, stage in enumerate(STAGES, start=1):
            log.info("reconstruct [%d/%d] %s", number, len(STAGES), stage)
            started = time.time()
            results[stage] = mains[stage]()
            this_call[stage] = round(time.time() - started, 2)
        recorded = {stage: float(require_stage(paths, stage).get("seconds", 0.0)) for stage in STAGES}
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
            **auto_camera_entry(results["slam"]),
            "outputs": {
                "splat": str(paths.splat_ply),
                "points": str(paths.points_ply),
                "renders": str(paths.renders_dir),
            },
            "lineage": lineage(paths),
        }
        write_json(paths.summary, summary)
    return summary


def _depth_config(args: argparse.Namespace) -> Any:
    from arthrosplat.depth.cli import depth_config_from_args
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.options import given

    # the depth network runs where training does
    return depth_config_from_args(args, device=given(args.train_device) or DepthConfig.device)


def run_reconstruct(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from arthrosplat.ingest.cli import ingest_config_from_args
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.cli import slam_config_from_args
    from arthrosplat.splat.cli import train_config_from_args

    paths = RunPaths(Path(args.out))
    summary = reconstruct(
        ingest_config_from_args(args),
        slam_config_from_args(args),
        _depth_config(args),
        train_config_from_args(args),
        paths,
        force=args.force,
        force_out=args.force_out,
    )
    print(json.dumps(summary, indent=2))
    return 0


def run_demo(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.outputs import removed_if_failed
    from arthrosplat.phantom import PhantomConfig, generate, generate_or_reuse
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.config import TrainConfig

    if args.frames < 2:
        raise ArthrosplatError(f"--frames must be at least 2, got {args.frames}")
    out = Path(args.dir)
    phantom_dir = out / "phantom"
    conf = PhantomConfig(frames=args.frames, seed=args.seed, motion=args.motion)
    # A phantom that fails takes back the folders it made; a finished one stays for the run to resume.
    with removed_if_failed(out), removed_if_failed(phantom_dir):
        if args.force:
            generate(phantom_dir, conf)
        elif generate_or_reuse(phantom_dir, conf)[1]:
            print(f"demo: reusing the phantom in {phantom_dir}")
    ingest_conf = IngestConfig(input=str(phantom_dir / "video.mp4"), camera=str(phantom_dir / "camera.json"))
    summary = reconstruct(
        ingest_conf, SlamConfig(), DepthConfig(), TrainConfig(), RunPaths(out / "run"), force=args.force
    )
    print(json.dumps(summary, indent=2))
    return 0
