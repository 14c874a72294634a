"""``arthrosplat calibrate-camera VIDEO --board ... --out CAMERA.json``: intrinsics from a board video."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate-camera",
        help="intrinsics and lens model of a scope from a video of a ChArUco board or chessboard",
        description=(
            "Calibrate a scope (Zhang's method, OpenCV) from a video or image folder of a ChArUco board or "
            "chessboard moved through the field of view: writes CAMERA.json (our camera.json with the lens "
            "model and a 'calibration' key holding the figures) and CAMERA.residuals.png beside it, and prints "
            "the figures as JSON (rms_px, frames_used, sigma, coverage). Refuses (exit 2, with the reason) "
            "views that do not determine the camera: too few, a board only in the centre, too little tilt, a "
            "large residual. Method, thresholds and figures: docs/calibration.md."
        ),
    )
    parser.add_argument("video", metavar="VIDEO", help="the board video, or a folder of its frames (png/jpg)")
    parser.add_argument("--board", required=True, choices=("charuco", "chessboard"), help="the board's kind")
    parser.add_argument(
        "--squares", required=True, metavar="COLSxROWS", help="squares across and down the board, e.g. 9x7"
    )
    parser.add_argument("--square-mm", required=True, type=float, metavar="S", help="printed square side, mm")
    parser.add_argument(
        "--marker-mm", type=float, metavar="M", help="printed ArUco marker side, mm (--board charuco: required)"
    )
    parser.add_argument(
        "--dictionary",
        default="DICT_4X4_50",
        metavar="DICT",
        help="the ChArUco board's ArUco dictionary, an OpenCV name (default: %(default)s)",
    )
    parser.add_argument(
        "--model",
        choices=("pinhole", "fisheye"),
        default="pinhole",
        help="lens model: pinhole with OpenCV distortion k1 k2 p1 p2 k3, or OpenCV's equidistant fisheye "
        "k1..k4 for wide-angle scopes (default: %(default)s)",
    )
    parser.add_argument(
        "--out",
        required=True,
        metavar="CAMERA.json",
        help="the camera file to write (replaced if present, with its CAMERA.residuals.png)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.intrinsics.board import Board, parse_squares
    from arthrosplat.intrinsics.core import calibrate_camera
    from arthrosplat.intrinsics.output import residual_plot_path, write_calibration

    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise ArthrosplatError(f"--out {out}: give a .json file name, e.g. camera.json")
    if out.is_dir():
        raise ArthrosplatError(f"--out {out} is a folder; give the camera file's name, e.g. {out / 'camera.json'}")
    if out.resolve() == Path(args.video).resolve():
        raise ArthrosplatError(f"--out {out} is the input itself; give another file name")
    cols, rows = parse_squares(args.squares)
    board = Board(args.board, cols, rows, args.square_mm, args.marker_mm, args.dictionary)
    calibration = calibrate_camera(args.video, board, args.model)
    write_calibration(calibration, board, out, source=Path(args.video))
    print(json.dumps({"out": str(out), "residual_plot": str(residual_plot_path(out)), **calibration.summary}))
    return 0
