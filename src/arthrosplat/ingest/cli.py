"""``arthrosplat ingest``, and the input options every command that starts from a video shares.

``slam`` and ``reconstruct`` call :func:`add_ingest_arguments` and :func:`ingest_config_from_args`
so that all of them take the same ``INPUT --camera --out --frames ...``. The options that set the
configuration are declared once, on :class:`~arthrosplat.ingest.config.IngestConfig`'s fields;
``--out``, ``--force-out`` and ``--force`` belong to the command. Only argparse is imported here;
the stage loads in :func:`run`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from arthrosplat.options import add_config_arguments, config_from_args

#: The ingest options after ``--out`` and ``--force-out``, in the order ``--help`` lists them.
_SELECTION = ("frames", "long_side", "undistort", "mask", "fps", "masks")


def add_ingest_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``INPUT``, ``--camera``, ``--out``, ``--force-out``, ``--frames``, ``--long-side``,
    ``--no-undistort``, ``--mask``, ``--fps``, ``--masks`` and ``--force`` to ``parser`` (the
    configuration's from ``IngestConfig``'s fields, with their defaults)."""
    from arthrosplat.ingest.config import IngestConfig

    add_config_arguments(parser, IngestConfig, names=("input", "camera"))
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
    add_config_arguments(parser, IngestConfig, names=_SELECTION)
    parser.add_argument("--force", action="store_true", help="redo ingest even if the run folder has it finished")


def ingest_config_from_args(args: argparse.Namespace) -> Any:
    """Build an :class:`arthrosplat.ingest.config.IngestConfig` from options added by
    :func:`add_ingest_arguments`; without ``--camera``, the ``camera.json`` :func:`default_camera_path` finds."""
    from arthrosplat.ingest.config import IngestConfig

    return config_from_args(IngestConfig, args, camera=args.camera or str(default_camera_path(args.input)))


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
