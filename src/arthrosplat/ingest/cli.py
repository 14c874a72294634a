"""``arthrosplat ingest``, and the input options every command that starts from a video shares.

``slam`` and ``reconstruct`` call :func:`add_ingest_arguments` and :func:`ingest_config_from_args`
so that all of them take the same ``INPUT --camera --out --frames ...``. Only argparse is
imported here; the stage loads in :func:`run`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_ingest_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``INPUT``, ``--camera``, ``--out``, ``--force-out``, ``--frames``, ``--long-side``,
    ``--no-undistort``, ``--mask``, ``--fps``, ``--masks`` and ``--force`` to ``parser`` (defaults from
    ``IngestConfig``)."""
    from arthrosplat.ingest.stage import IngestConfig

    d = IngestConfig(input="", camera="")
    parser.add_argument(
        "input",
        metavar="INPUT",
        help="video file (mp4, mov, avi, mkv) or folder of png/jpg images sorted by name",
    )
    parser.add_argument(
        "--camera",
        metavar="CAMERA_FILE",
        help="the intrinsics at the input's native resolution: camera.json, an OpenCV calibration "
        "(.yaml/.yml/.xml: camera_matrix, distortion_coefficients, image_width, image_height) or COLMAP "
        "cameras.txt/cameras.bin (docs/formats.md); default: camera.json beside the video, or inside or "
        "beside the image folder; `auto`: no calibration, the slam stage estimates the focal length from the "
        "video (principal point at the field-stop centre; refused when the motion cannot determine it, "
        "docs/slam.md)",
    )
    parser.add_argument(
        "--out",
        metavar="RUN",
        required=True,
        help="run folder to write (created if needed); an existing folder must be empty or a run "
        "folder, and must not hold the input",
    )
    parser.add_argument(
        "--force-out",
        action="store_true",
        help="write into --out even if it is a non-empty folder of other files or holds the input; "
        "files arthrosplat did not write are never replaced or deleted",
    )
    parser.add_argument(
        "--frames",
        metavar="START:STOP[:STEP]",
        help="input frames to use, Python slice semantics over input frame indices, STOP exclusive, "
        "either end may be empty, negatives count from the end (e.g. 100:300, 0:400:2, 50:, "
        "--frames=-100:); default: all",
    )
    parser.add_argument(
        "--long-side",
        type=int,
        default=d.long_side,
        metavar="PX",
        help="long side of the working resolution in pixels, intrinsics scaled to match; 0 keeps the "
        "native size (default: %(default)s)",
    )
    parser.add_argument(
        "--no-undistort",
        dest="undistort",
        action="store_false",
        help="keep the lens distortion of the camera file instead of removing it (for frames that are "
        "already undistorted)",
    )
    parser.add_argument(
        "--mask",
        metavar="PNG",
        help="field-of-view mask at the native resolution (white = inside) instead of detecting the "
        "arthroscope's field stop",
    )
    parser.add_argument(
        "--fps",
        type=_fps,
        metavar="HZ",
        help="frame rate for timestamps (index / fps); default: the video's own, 25 for an image folder",
    )
    parser.add_argument(
        "--masks",
        metavar="DIR",
        help="per-frame masks of what no stage may learn from (instruments, overlays): PNGs at the native "
        "resolution named like the frames (%%06d.png by input index, or the image's name), black = ignore",
    )
    parser.add_argument("--force", action="store_true", help="redo ingest even if the run folder has it finished")


def _fps(text: str) -> float:
    """``--fps``: finite and positive, or a one-line usage error."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.source import check_fps

    try:
        return check_fps(text, what="value")
    except ArthrosplatError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def ingest_config_from_args(args: argparse.Namespace) -> Any:
    """Build an :class:`arthrosplat.ingest.IngestConfig` from options added by :func:`add_ingest_arguments`."""
    from arthrosplat.ingest.stage import IngestConfig

    return IngestConfig(
        input=args.input,
        camera=args.camera or str(default_camera_path(args.input)),
        frames=args.frames,
        long_side=args.long_side,
        undistort=args.undistort,
        mask=args.mask,
        fps=args.fps,
        masks=args.masks,
    )


def default_camera_path(input_path: str) -> Path:
    """Where ``camera.json`` is looked for when ``--camera`` is not given.

    Beside a video; inside an image folder, else beside it (the phantom's ``OUT/frames/`` has
    ``OUT/camera.json``). Returns the first candidate that exists; ``ArthrosplatError`` if none does.
    """
    from arthrosplat.errors import ArthrosplatError

    path = Path(input_path)
    candidates = [path / "camera.json", path.parent / "camera.json"] if path.is_dir() else [path.parent / "camera.json"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ArthrosplatError(
        f"no --camera given and no camera.json found at {' or '.join(str(c) for c in candidates)}; "
        f"pass --camera CAMERA_FILE (formats: docs/formats.md)"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ingest",
        help="video or image folder + camera.json -> working-resolution frames, camera and FOV mask",
        description=(
            "Read a video or an image folder with its camera.json, select frames, resize them to the "
            "working resolution (intrinsics scaled), undistort them, detect the arthroscope's circular "
            "field stop, and write RUN/frames/NNNNNN.png (named by input frame index), RUN/frames.json, "
            "RUN/camera.json and RUN/mask.png. A finished ingest with the same options is skipped."
        ),
    )
    add_ingest_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from arthrosplat.ingest.stage import main
    from arthrosplat.run import RunPaths

    summary = main(ingest_config_from_args(args), RunPaths(Path(args.out)), force=args.force, force_out=args.force_out)
    state = "already finished" if summary["skipped"] else "wrote"
    print(
        f"ingest {state}: {summary['frames']} frames ({summary['first']}..{summary['last']}) at "
        f"{summary['width']}x{summary['height']}, {summary['fps']:g} fps, "
        f"{'undistorted' if summary['undistorted'] else 'not undistorted'}, mask {summary['mask']} "
        f"({100 * summary['mask_fraction']:.1f}% inside) -> {args.out}"
    )
    return 0
