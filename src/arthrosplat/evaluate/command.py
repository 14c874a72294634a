"""``arthrosplat evaluate RUN --gt GT_DIR``: the paper's protocol on one run, written to ``RUN/eval/``.

Parts, in order (each skipped with a note when its inputs are missing or ``--skip-PART`` says so):
alignment (required: the GT mesh and a reconstruction), geometry, rendering, trajectory,
measurement, annotation (ours and the optical-flow baseline). The functional cores live in
``align``, ``geometry``, ``images``, ``measurement``, ``annotation``; ``stage.main`` only gathers the
artefacts, calls them and writes the outputs. Definitions: ``docs/evaluation.md``.
"""

from __future__ import annotations

import argparse

from arthrosplat.evaluate.config import PARTS, EvaluateConfig
from arthrosplat.options import add_config_arguments, config_from_args

#: The settings ``arthrosplat evaluate`` offers, in the order ``--help`` lists them (each field's flag,
#: help and metavar are declared on it in ``evaluate/config.py``). ``--gt`` (the input) and
#: ``--skip-PART`` (one per :data:`PARTS`) are added beside them.
FLAGS = (
    "pairs",
    "structure",
    "seed_pixels",
    "seed",
    "flow",
    "trim_fraction",
    "icp",
    "icp_scale",
    "accept_flagged_alignment",
)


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
    add_config_arguments(parser, EvaluateConfig, names=FLAGS, defaults=EvaluateConfig(gt_dir=""))
    for part in PARTS:
        parser.add_argument(f"--skip-{part}", action="store_true", help=f"do not compute the {part} part")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from arthrosplat.evaluate.stage import main
    from arthrosplat.run import RunPaths

    skip = tuple(part for part in PARTS if getattr(args, f"skip_{part.replace('-', '_')}"))
    conf = config_from_args(EvaluateConfig, args, base=EvaluateConfig(gt_dir=args.gt), skip=skip)
    metrics = main(conf, RunPaths(args.run))
    print(json.dumps(metrics, indent=2))
    return 0
