"""``arthrosplat depth RUN``: pseudo depth, confidence and normals for every keyframe."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "depth",
        help="pseudo depth, confidence and normals for every keyframe (after `slam`)",
        description=(
            "Estimate a depth map per SLAM keyframe, bring it to the SLAM scale (1/D = A*d + B, or the "
            "paper's D = A/d + B, fitted per keyframe by Nelder-Mead to its SLAM points; stereo depth is in "
            "SLAM scale already and its fit is only reported), and compute D2NT normals. Writes "
            "RUN/depth/{depth,confidence,normals}/%%06d.npy and RUN/depth/summary.json."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder with finished ingest and slam stages")
    parser.add_argument(
        "--estimator", choices=("auto", "depth-anything", "stereo"), default="auto",
        help="auto: Depth Anything when its weights load, else weight-free plane-sweep stereo (default); "
             "depth-anything: fail when the weights are missing; stereo: multi-view plane sweep on the SLAM poses",
    )
    parser.add_argument(
        "--model", default=None, metavar="PATH_OR_ID",
        help="Depth Anything weights: a folder saved with save_pretrained (model + image processor) or a hub id "
             "already in the Hugging Face cache (default depth-anything/Depth-Anything-V2-Small-hf)",
    )
    parser.add_argument("--device", default="auto", help="torch device for Depth Anything: auto, cpu, cuda, cuda:1 ...")
    parser.add_argument("--batch-size", type=int, default=4, help="images per Depth Anything forward pass (default 4)")
    parser.add_argument("--allow-download", action="store_true",
                        help="let transformers download --model when it is not in the cache (needs internet)")
    parser.add_argument("--scale-model", choices=("affine-disparity", "reciprocal"), default="affine-disparity",
                        help="affine-disparity: 1/D = A*d + B (default, exact for an affine-invariant disparity "
                             "network); reciprocal: the paper's D = A/d + B")
    parser.add_argument("--scale-loss", choices=("trimmed", "huber", "l2"), default="trimmed",
                        help="objective of the per-keyframe fit: trimmed (best 80%% of relative residuals, default), "
                             "huber on relative residuals, or the paper's plain l2")
    parser.add_argument("--normalise", action="store_true",
                        help="normalise disparity to 0..1 before the fit, as the paper does (default off, as the "
                             "authors' fork; measured worse with the reciprocal model)")
    parser.add_argument("--min-points", type=int, default=20,
                        help="SLAM points a keyframe needs for its own scale fit (default 20)")
    parser.add_argument("--min-confidence", type=float, default=0.5,
                        help="depth below this confidence is written as 0 = invalid (default 0.5)")
    parser.add_argument("--refine-normals", action="store_true", help="apply D2NT's smallest-Laplacian refinement")
    parser.add_argument("--planes", type=int, default=64, help="stereo: depth planes swept (default 64)")
    parser.add_argument("--sources", type=int, default=4, help="stereo: neighbouring keyframes per keyframe (default 4)")
    parser.add_argument("--force", action="store_true", help="recompute even if the stage finished with these settings")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from arthrosplat.depth.anything import DEFAULT_MODEL
    from arthrosplat.depth.stage import DepthConfig, main
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.run import RunPaths

    root = Path(args.run)
    if not root.is_dir():
        raise ArthrosplatError(f"run folder {root} does not exist")
    for name, value, low in (("--batch-size", args.batch_size, 1), ("--planes", args.planes, 3),
                             ("--sources", args.sources, 1), ("--min-points", args.min_points, 3)):
        if value < low:
            raise ArthrosplatError(f"{name} must be at least {low}, got {value}")
    if not 0.0 <= args.min_confidence <= 1.0:
        raise ArthrosplatError(f"--min-confidence must be within 0..1, got {args.min_confidence}")
    defaults = DepthConfig()
    conf = DepthConfig(
        estimator=args.estimator, model=args.model or DEFAULT_MODEL, device=args.device,
        batch_size=args.batch_size, allow_download=args.allow_download, scale_model=args.scale_model,
        scale_loss=args.scale_loss, normalise_disparity=args.normalise, min_points=args.min_points,
        min_confidence=args.min_confidence, normals_refine=args.refine_normals,
        stereo=replace(defaults.stereo, planes=args.planes, sources=args.sources),
    )
    summary = main(conf, RunPaths(root), force=args.force)
    flagged = summary["flagged"]
    print(f"depth: {len(summary['keyframes'])} keyframes with {summary['estimator']} -> {root / 'depth'}"
          + (f"; flagged keyframes {flagged}" if flagged else ""))
    return 0
