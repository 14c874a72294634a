"""``arthrosplat phantom OUT``: render a synthetic knee-arthroscopy sequence with ground truth."""

from __future__ import annotations

import argparse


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
    parser.add_argument(
        "--motion",
        choices=("common", "pivot", "inout", "roll", "approach", "orbit", "far"),
        default="common",
        help="scope motion through the portal: common (clinical mix), pivot (about the "
        "portal), inout (along the shaft), roll (about the shaft); scripted at the ACL: approach "
        "(advancing on it), orbit (around it, looking away and back); far (withdrawn to the portal, "
        "looking across the joint at tissue 40-60 mm away for most of the pass) (default: %(default)s)",
    )
    parser.add_argument("--frames", type=int, default=200, help="number of frames (default: %(default)s)")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the motion and the sensor noise (default: %(default)s)"
    )
    parser.add_argument("--width", type=int, default=384, help="image width in pixels, even (default: %(default)s)")
    parser.add_argument("--height", type=int, default=320, help="image height in pixels, even (default: %(default)s)")
    parser.add_argument("--fps", type=float, default=25.0, help="frame rate (default: %(default)s)")
    parser.add_argument(
        "--motion-blur",
        action="store_true",
        help="blur each frame over half a frame interval of scope motion (5x slower)",
    )
    parser.add_argument(
        "--distortion",
        metavar="K1,K2,P1,P2[,K3]",
        default=None,
        help="render through OpenCV lens distortion, e.g. --distortion=-0.12,0.02,0,0 (with '=' "
        "when the first is negative); camera.json then carries it and the ground-truth maps "
        "follow the distorted pixels (default: none)",
    )
    parser.add_argument(
        "--instruments",
        action="store_true",
        help="a metal instrument enters and leaves the view in front of the tissue "
        "(gt/instrument/ masks, gt/instrument.json per-frame pose)",
    )
    parser.add_argument(
        "--speculars",
        action="store_true",
        help="a wetter film with stronger highlights, and their masks in gt/specular/",
    )
    parser.add_argument(
        "--debris",
        type=int,
        default=0,
        metavar="N",
        help="N floating debris particles and bubbles (gt/debris/ masks) (default: %(default)s)",
    )
    parser.add_argument(
        "--blurred-frames",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="blur this fraction of the frames by camera shake (gt/blurred_frames.json) (default: %(default)s)",
    )
    parser.add_argument(
        "--texture",
        choices=("none", "fine"),
        default="none",
        help="tissue detail: none (smooth base textures) or fine (high-contrast vessels, "
        "fibrillation, villi, fat lobules at 1-3 px) (default: %(default)s)",
    )
    parser.add_argument(
        "--tissue-colours",
        choices=("distinct", "similar"),
        default="distinct",
        help="distinct (each tissue its own colour) or similar: ligaments, synovium and fat pad share one "
        "texture and tone, a few CIE dE apart (a harder annotation test) (default: %(default)s)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.outputs import removed_if_failed
    from arthrosplat.phantom import PhantomConfig, generate

    distortion: tuple[float, ...] = ()
    if args.distortion:
        try:
            distortion = tuple(float(c) for c in args.distortion.split(","))
        except ValueError:
            raise ArthrosplatError(f"--distortion wants comma-separated numbers, got {args.distortion!r}") from None
    conf = PhantomConfig(
        frames=args.frames,
        width=args.width,
        height=args.height,
        fps=args.fps,
        motion=args.motion,
        seed=args.seed,
        motion_blur=args.motion_blur,
        distortion=distortion,
        instruments=args.instruments,
        speculars=args.speculars,
        debris=args.debris,
        blurred_frames=args.blurred_frames,
        texture=args.texture,
        tissue_colours=args.tissue_colours,
    )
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
