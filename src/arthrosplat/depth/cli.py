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
            "RUN/depth/{depth,confidence,normals}/%06d.npy and RUN/depth/summary.json."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder with finished ingest and slam stages")
    from arthrosplat.depth.config import ESTIMATORS, SCALE_LOSSES, SCALE_MODELS, DepthConfig

    d = DepthConfig()
    parser.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default=d.estimator,
        help="auto: Depth Anything when its weights load, else weight-free plane-sweep stereo; "
        "depth-anything: fail when the weights are missing; stereo: multi-view plane sweep on the SLAM poses "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--model",
        default=d.model,
        metavar="PATH_OR_ID",
        help="Depth Anything weights: a folder saved with save_pretrained (model + image processor) or a hub id "
        "already in the Hugging Face cache (default: %(default)s)",
    )
    parser.add_argument(
        "--device",
        default=d.device,
        help="torch device for Depth Anything: auto, cpu, cuda, cuda:1 ... (default: %(default)s)",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=d.batch_size,
        help="images per Depth Anything forward pass (default: %(default)s)",
    )
    parser.add_argument(
        "--allow-download",
        action="store_true",
        help="let transformers download --model when it is not in the cache (needs internet)",
    )
    parser.add_argument(
        "--scale-model",
        choices=SCALE_MODELS,
        default=d.scale_model,
        help="affine-disparity: 1/D = A*d + B (exact for an affine-invariant disparity "
        "network); reciprocal: the paper's D = A/d + B (default: %(default)s)",
    )
    parser.add_argument(
        "--scale-loss",
        choices=SCALE_LOSSES,
        default=d.scale_loss,
        help="objective of the per-keyframe fit: trimmed (best 80%% of relative residuals), "
        "huber on relative residuals, or the paper's plain l2 (default: %(default)s)",
    )
    parser.add_argument(
        "--normalise",
        action="store_true",
        help="normalise disparity to 0..1 before the fit, as the paper does (default off, as the "
        "authors' fork; measured worse with the reciprocal model)",
    )
    parser.add_argument(
        "--min-points",
        type=int,
        default=d.min_points,
        help="SLAM points a keyframe needs for its own scale fit (default: %(default)s)",
    )
    parser.add_argument(
        "--min-confidence",
        type=float,
        default=d.min_confidence,
        help="depth below this confidence is not measured: written as 0 = invalid unless filled (default: %(default)s)",
    )
    parser.add_argument(
        "--fill-radius",
        type=float,
        default=d.fill_radius,
        help="fill holes from measured depth up to this share of the image width away (image-guided "
        "plane fit; filled pixels get a confidence below --min-confidence); 0: no filling "
        "(default: %(default)s)",
    )
    parser.add_argument("--refine-normals", action="store_true", help="apply D2NT's smallest-Laplacian refinement")
    parser.add_argument(
        "--planes", type=int, default=d.stereo.planes, help="stereo: depth planes swept (default: %(default)s)"
    )
    parser.add_argument(
        "--sources",
        type=int,
        default=d.stereo.sources,
        help="stereo: neighbouring keyframes per keyframe (default: %(default)s)",
    )
    parser.add_argument("--force", action="store_true", help="recompute even if the stage finished with these settings")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from arthrosplat.depth.stage import DepthConfig, main
    from arthrosplat.run import RunPaths

    root = Path(args.run)
    defaults = DepthConfig()
    conf = DepthConfig(
        estimator=args.estimator,
        model=args.model,
        device=args.device,
        batch_size=args.batch_size,
        allow_download=args.allow_download,
        scale_model=args.scale_model,
        scale_loss=args.scale_loss,
        normalise_disparity=args.normalise,
        min_points=args.min_points,
        min_confidence=args.min_confidence,
        fill_radius=args.fill_radius,
        normals_refine=args.refine_normals,
        stereo=replace(defaults.stereo, planes=args.planes, sources=args.sources),
    )
    summary = main(conf, RunPaths(root), force=args.force)
    flagged = summary["flagged"]
    print(
        f"depth: {len(summary['keyframes'])} keyframes with {summary['estimator']} -> {root / 'depth'}"
        + (f"; flagged keyframes {flagged}" if flagged else "")
    )
    return 0
