"""``arthrosplat evaluate RUN --gt GT_DIR``: the paper's protocol on one run, written to ``RUN/eval/``.

Parts, in order (each skipped with a note when its inputs are missing or ``--skip-PART`` says so):
alignment (required: the GT mesh and a reconstruction), geometry, rendering, trajectory,
measurement, annotation (ours and the optical-flow baseline). The functional cores live in
``align``, ``geometry``, ``images``, ``measurement``, ``annotation``; ``main`` only gathers the
artefacts, calls them and writes the outputs. Definitions: ``docs/evaluation.md``.
"""

from __future__ import annotations

import argparse

from arthrosplat.evaluate.parts import PARTS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="accuracy of a run against a ground-truth folder: geometry, rendering, trajectory, measurement, "
        "annotation",
        description=(
            "Evaluate the run folder RUN against the ground truth GT_DIR (as `arthrosplat phantom` writes it: "
            "GT_DIR/mesh.ply required; trajectory.tum, depth/, labels/, labels.json, fov_mask.png and the "
            "phantom's frames and camera.json beside GT_DIR used when present). Aligns the reconstruction to the "
            "GT mesh with a Sim(3) (Umeyama on the trajectories, then ICP with scale; a global search without a "
            "GT trajectory), then reports surface distances (RMSE, mean, median, Hausdorff) in mm, PSNR/SSIM on "
            "training and held-out frames inside the FOV, ATE/RPE, the error of random pixel-pair measurements "
            "and the mIoU of the annotation tool and of an optical-flow propagation baseline. Writes "
            "RUN/eval/metrics.json, report.md, report.html, alignment.json, plots and an error-coloured PLY."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder of a finished reconstruction")
    parser.add_argument("--gt", required=True, metavar="GT_DIR", help="ground-truth folder (the phantom's OUT/gt)")
    parser.add_argument(
        "--pairs",
        type=int,
        default=500,
        metavar="N",
        help="random pixel pairs for the measurement protocol (default 500, as the paper)",
    )
    parser.add_argument(
        "--structure",
        default="acl",
        metavar="NAME",
        help="structure annotated from one seed mask, a name from GT_DIR/labels.json (default acl)",
    )
    parser.add_argument(
        "--seed-pixels",
        type=int,
        default=None,
        metavar="N",
        help="seed the annotation on the first registered frame where the structure covers at least N px "
        "(default: the least a frame must show to be scored, 50)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    parser.add_argument(
        "--flow",
        choices=("dis", "farneback"),
        default="dis",
        help="optical flow of the annotation baseline (default dis)",
    )
    parser.add_argument(
        "--trim",
        type=float,
        default=0.9,
        metavar="F",
        help="share of closest correspondences ICP keeps each iteration (default 0.9)",
    )
    parser.add_argument(
        "--no-icp", action="store_true", help="align with the trajectories' Sim(3) only (needs a GT trajectory)"
    )
    parser.add_argument(
        "--icp-scale",
        action="store_true",
        help="let ICP also change the trajectory's scale (symmetric ICP with the seen GT surface; "
        "biased for incomplete or noisy clouds, see docs/evaluation.md); default: rigid ICP",
    )
    parser.add_argument(
        "--accept-flagged-alignment",
        action="store_true",
        help="let measure report mm from this alignment even when its checks flag it (recorded in "
        "RUN/eval/alignment.json); default: a flagged alignment gives no scale",
    )
    for part in PARTS:
        parser.add_argument(f"--skip-{part}", action="store_true", help=f"do not compute the {part} part")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from arthrosplat.evaluate.pipeline import EvaluateConfig, main
    from arthrosplat.run import RunPaths

    conf = EvaluateConfig(
        gt_dir=args.gt,
        pairs=args.pairs,
        structure=args.structure,
        seed_pixels=args.seed_pixels,
        seed=args.seed,
        flow=args.flow,
        trim_fraction=args.trim,
        icp=not args.no_icp,
        icp_scale=args.icp_scale,
        accept_flagged_alignment=args.accept_flagged_alignment,
        skip=tuple(part for part in PARTS if getattr(args, f"skip_{part.replace('-', '_')}")),
    )
    metrics = main(conf, RunPaths(args.run))
    print(json.dumps(metrics, indent=2))
    return 0
