"""``arthrosplat phantom OUT``: render a synthetic knee-arthroscopy sequence with ground truth."""

from __future__ import annotations

import argparse

from arthrosplat.options import add_config_arguments, config_from_args
from arthrosplat.phantom.config import PhantomConfig

#: ``PhantomConfig``'s flags in the order ``--help`` lists them, around the hand-parsed ``--distortion``.
_BEFORE_DISTORTION = ("motion", "frames", "seed", "width", "height", "fps", "motion_blur")
_AFTER_DISTORTION = ("instruments", "speculars", "debris", "blurred_frames", "texture", "tissue_colours")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "phantom",
        help="render a synthetic knee arthroscopy sequence with full ground truth",
        description=(
            "Render a synthetic knee-arthroscopy sequence (video, frames, camera.json) and its "
            "ground truth (gt/: labelled mesh in mm, camera trajectory, depth, normals, part labels, "
            "field-stop mask, exposure). Layout: docs/formats.md, 'Phantom output'."
        ),
    )
    parser.add_argument("out", metavar="OUT", help="output folder (created; a previous phantom there is replaced)")
    add_config_arguments(parser, PhantomConfig, names=_BEFORE_DISTORTION)
    parser.add_argument(
        "--distortion",
        metavar="K1,K2,P1,P2[,K3]",
        default=None,
        help="render through OpenCV lens distortion, e.g. --distortion=-0.12,0.02,0,0 (with '=' "
        "when the first is negative); camera.json then carries it and the ground-truth maps "
        "follow the distorted pixels (default: none)",
    )
    add_config_arguments(parser, PhantomConfig, names=_AFTER_DISTORTION)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.outputs import removed_if_failed
    from arthrosplat.phantom import generate

    distortion: tuple[float, ...] = ()
    if args.distortion:
        try:
            distortion = tuple(float(c) for c in args.distortion.split(","))
        except ValueError:
            raise ArthrosplatError(f"--distortion wants comma-separated numbers, got {args.distortion!r}") from None
    conf = config_from_args(PhantomConfig, args, distortion=distortion)
    with removed_if_failed(args.out):
        summary = generate(args.out, conf)
    motion = summary["motion"]
    print(
        f"phantom: {summary['frames']} frames {args.width}x{args.height} @ {args.fps:g} fps, motion "
        f"{args.motion}, seed {args.seed}, in {summary['seconds']:.1f} s -> {summary['out']}"
    )
    print(
        f"  scope path {motion['path_length_mm']:.1f} mm, view turned {motion['view_rotation_deg']:.0f} deg, "
        f"median depth {motion['median_depth_mm']:.1f} mm, clearance >= {motion['min_clearance_mm']:.1f} mm"
    )
    for name, rel in summary["files"].items():
        print(f"  {name:12s} {summary['out']}/{rel}")
    return 0
