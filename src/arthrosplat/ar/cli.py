"""``arthrosplat measure``, ``calibrate``, ``annotate`` and ``landmark``: the AR tools on a run."""

from __future__ import annotations

import argparse


def _run_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder with a trained model (splat.ply) and trajectory")
    parser.add_argument("--device", default="cpu", help="torch device for rendering (default cpu; cuda uses gsplat)")


def register(subparsers: argparse._SubParsersAction) -> None:
    measure = subparsers.add_parser(
        "measure",
        help="measure the distance between two pixels of a frame on the model (JSON)",
        description=(
            "Pick the visible surface of the Gaussian model at two pixels of an input frame and print the "
            "Euclidean and geodesic (along the surface) distances with their 1-sigma uncertainties as JSON. "
            "Pixels are in the input's own coordinates (pixel centres at +0.5). Distances are in mm when the run "
            "has a scale (arthrosplat calibrate, or the evaluation's alignment), else in arbitrary units. "
            "A pick on a hole, a translucent floater, a depth edge, a specular highlight or a point the nearby "
            'views disagree on is moved to the nearest reliable pixel within 3 px (reported as "snapped") or '
            'refused: the JSON then holds "error" and "reason" instead of distances. A refusal is a valid '
            "answer: the exit code stays 0."
        ),
    )
    _run_argument(measure)
    measure.add_argument("--frame", type=int, help="input frame index (a registered frame)")
    measure.add_argument("--from", dest="uv_from", metavar="U,V", help="first pixel")
    measure.add_argument("--to", dest="uv_to", metavar="U,V", help="second pixel")
    measure.add_argument(
        "--pairs",
        metavar="FILE",
        help="JSON list of [frame, u1, v1, u2, v2]; prints a JSON list (instead of --frame/--from/--to)",
    )
    measure.add_argument(
        "--no-geodesic", action="store_true", help="skip the geodesic distance (faster for many pairs)"
    )
    measure.add_argument("--no-save", action="store_true", help="do not append the results to RUN/ar/measurements.json")
    measure.set_defaults(func=run_measure)

    calibrate = subparsers.add_parser(
        "calibrate",
        help="set the run's scale from two pixels a known length apart",
        description=(
            "Mark two points of known separation (e.g. the ends of a probe hook) on an input frame; the run's "
            "scale becomes length / model distance, stored in RUN/ar/calibration.json and used by measure."
        ),
    )
    _run_argument(calibrate)
    calibrate.add_argument("--frame", type=int, required=True, help="input frame index (a registered frame)")
    calibrate.add_argument("--from", dest="uv_from", metavar="U,V", required=True, help="first pixel")
    calibrate.add_argument("--to", dest="uv_to", metavar="U,V", required=True, help="second pixel")
    calibrate.add_argument("--length-mm", type=float, required=True, help="true distance between the two points, mm")
    calibrate.set_defaults(func=run_calibrate)

    annotate = subparsers.add_parser(
        "annotate",
        help="label a structure on one frame and carry it to every registered frame",
        description=(
            "Turn a prompt on one frame into a mask (your mask PNG; or a box / points segmented by SAM from local "
            "weights, or by GrabCut without them), segment the whole structure over the model's Gaussians from it "
            "(a min-cut over their neighbour graph: the far side the prompt cannot see comes too) as label NAME "
            "(RUN/ar/labels.json), and write its mask in every registered frame to RUN/annotations/NAME/%06d.png "
            "(working resolution, 255 inside; where something is in front of it, not), visibility.json and an "
            "overlay video. On an existing label a mask, box or points prompt on any frame, --add or --remove "
            "refines it: every prompt is kept and the label re-solved."
        ),
    )
    _run_argument(annotate)
    annotate.add_argument("--frame", type=int, required=True, help="input frame index of the prompt")
    prompt = annotate.add_mutually_exclusive_group(required=True)
    prompt.add_argument("--mask", metavar="M.png", help="mask PNG (input or working size, > 127 inside)")
    prompt.add_argument("--box", metavar="X0,Y0,X1,Y1", help="box around the structure, input pixels")
    prompt.add_argument("--points", metavar="U,V[,U,V...]", help="pixels on the structure, input pixels")
    prompt.add_argument(
        "--add", metavar="U,V[,U,V...]", help="refine label NAME: the surface at these pixels of --frame belongs to it"
    )
    prompt.add_argument(
        "--remove",
        metavar="U,V[,U,V...]",
        help="refine label NAME: the surface at these pixels of --frame does not belong to it",
    )
    annotate.add_argument(
        "--replace",
        action="store_true",
        help="start label NAME afresh from this prompt (default: refine it when it exists)",
    )
    annotate.add_argument(
        "--no-refine-edges",
        action="store_true",
        help="keep each frame's mask as the model renders it (default: snap it to the frame's edges "
        "with GrabCut in a 1 px band around its boundary)",
    )
    annotate.add_argument("--name", required=True, help="label name (letters, digits, _ - .)")
    annotate.add_argument(
        "--sam",
        metavar="DIR",
        help="local SAM weights (a transformers save_pretrained folder); default $ARTHROSPLAT_SAM, else GrabCut",
    )
    annotate.add_argument("--no-video", action="store_true", help="skip the overlay video")
    annotate.set_defaults(func=run_annotate)

    landmark = subparsers.add_parser(
        "landmark",
        help="anchor a named 3D landmark at a pixel and project it into every frame",
        description=(
            "Pick the visible surface at a pixel, store it as landmark NAME (RUN/ar/landmarks.json), write every "
            "landmark's input-pixel position and visibility in every registered frame to "
            "RUN/ar/landmark_tracks.json and print a one-line summary (--json: the landmark and its track as JSON)."
        ),
    )
    _run_argument(landmark)
    landmark.add_argument("--frame", type=int, required=True, help="input frame index")
    landmark.add_argument("--at", dest="uv", metavar="U,V", required=True, help="pixel of the landmark, input pixels")
    landmark.add_argument("--name", required=True, help="landmark name (letters, digits, _ - .)")
    landmark.add_argument(
        "--json", action="store_true", help="print the landmark and its track in every frame as JSON instead"
    )
    landmark.set_defaults(func=run_landmark)


def _session(args: argparse.Namespace):
    from arthrosplat.ar.session import ArRun
    from arthrosplat.run import RunPaths

    return ArRun(RunPaths(args.run), device=args.device)


def _print(obj) -> None:
    import json

    from arthrosplat.io import jsonable

    print(json.dumps(jsonable(obj, nonfinite_as_null=True), indent=2))


def run_measure(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arthrosplat.ar.measure import parse_pairs, parse_uv
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_json

    session = _session(args)
    if args.pairs:
        if any(v is not None for v in (args.frame, args.uv_from, args.uv_to)):
            raise ArthrosplatError("give either --pairs or --frame/--from/--to, not both")
        rows = parse_pairs(read_json(Path(args.pairs), "pairs file"), args.pairs)
        records = session.measure_rows(rows, geodesic=not args.no_geodesic)
        output = records
    else:
        if args.frame is None or args.uv_from is None or args.uv_to is None:
            raise ArthrosplatError("measure needs --frame K --from U,V --to U,V (or --pairs FILE)")
        records = session.measure(
            args.frame,
            [parse_uv(args.uv_from, "--from")],
            [parse_uv(args.uv_to, "--to")],
            geodesic=not args.no_geodesic,
        )
        output = records[0]
    if not args.no_save:
        session.save_measurements(records)
    _print(_without_paths(output))
    return 0


def _without_paths(obj):
    if isinstance(obj, list):
        return [_without_paths(o) for o in obj]
    return {k: v for k, v in obj.items() if k != "geodesic_path"}


def run_calibrate(args: argparse.Namespace) -> int:
    with _writer_lock(args):
        return _run_calibrate(args)


def _run_calibrate(args: argparse.Namespace) -> int:
    from arthrosplat.ar.measure import parse_uv

    session = _session(args)
    record = session.calibrate(
        args.frame, parse_uv(args.uv_from, "--from"), parse_uv(args.uv_to, "--to"), args.length_mm
    )
    _print(record)
    return 0


def run_annotate(args: argparse.Namespace) -> int:
    with _writer_lock(args):
        return _run_annotate(args)


def _run_annotate(args: argparse.Namespace) -> int:
    import os

    import numpy as np

    from arthrosplat.ar.annotate import grabcut_mask, sam_mask
    from arthrosplat.ar.labels import EDIT_WEIGHT
    from arthrosplat.ar.session import ArRun
    from arthrosplat.ar.store import check_name
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.io import read_image
    from arthrosplat.run import RunPaths

    session = ArRun(RunPaths(args.run), device=args.device, refine_edges=not args.no_refine_edges)
    check_name(args.name)
    session.pose(args.frame)
    exists = not args.replace and any(r.get("name") == args.name for r in session.labels())
    if args.add or args.remove:
        if not exists:
            raise ArthrosplatError(f"--add/--remove refine a label; there is no label {args.name!r} yet")
        text, option = (args.add, "--add") if args.add else (args.remove, "--remove")
        values = _numbers(text, option)
        if len(values) < 2 or len(values) % 2:
            raise ArthrosplatError(f"{option} expects U,V[,U,V...], got {text!r}")
        record = session.click_edit(
            args.name, args.frame, np.array(values).reshape(-1, 2), add=bool(args.add), save=False
        )
        method = "add" if args.add else "remove"
    else:
        image = session.frame_image(args.frame)
        sam = args.sam or os.environ.get("ARTHROSPLAT_SAM")
        prompt: dict = {}
        if args.mask:
            mask = session.working_mask(read_image(args.mask, grayscale=True) > 127)
            prompt = {"mask": str(args.mask), "method": "mask"}
        else:
            box = points = None
            if args.box:
                values = _numbers(args.box, "--box")
                if len(values) != 4:
                    raise ArthrosplatError(f"--box expects X0,Y0,X1,Y1, got {args.box!r}")
                corners = session.mapping.to_working(np.array(values).reshape(2, 2))
                box = corners.ravel().tolist()
                prompt["box"] = values
            else:
                values = _numbers(args.points, "--points")
                if len(values) < 2 or len(values) % 2:
                    raise ArthrosplatError(f"--points expects U,V[,U,V...], got {args.points!r}")
                points = session.mapping.to_working(np.array(values).reshape(-1, 2))
                prompt["points"] = values
            if sam:
                mask = sam_mask(image, sam, box=box, points=points, device=args.device)
                prompt["method"] = "sam"
            else:
                mask = grabcut_mask(image, box=box, points=points, valid=session.fov_mask)
                prompt["method"] = "grabcut"
        kind = ("mask" if args.mask else "box" if args.box else "points") if exists else "seed"
        view = session.view_constraint(
            args.frame, session.mask_trimap(mask, args.frame), kind, EDIT_WEIGHT if exists else 1.0
        )
        record = session.segment_label(
            args.name,
            args.frame,
            view=view,
            replace=args.replace,
            prompt=prompt,
            mask_pixels=int(np.count_nonzero(mask)),
            save=False,
        )
        method = prompt["method"]
    # The label is saved with its masks, in one commit (ArRun.export_label).
    summary = session.export_label(args.name, video=not args.no_video, record=record)
    _print(
        {
            "name": args.name,
            "frame": args.frame,
            "method": method,
            "gaussians": len(record["gaussians"]),
            "mask_pixels": record["mask_pixels"],
            "color": record["color"],
            "prompts": len(record["views"]),
            "hard_fg": len(record["hard_fg"]),
            "hard_bg": len(record["hard_bg"]),
            **summary,
        }
    )
    return 0


def _numbers(text: str, option: str) -> list[float]:
    from arthrosplat.errors import ArthrosplatError

    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ArthrosplatError(f"{option}: {text!r} is not a comma-separated list of numbers") from None


def run_landmark(args: argparse.Namespace) -> int:
    with _writer_lock(args):
        return _run_landmark(args)


def _run_landmark(args: argparse.Namespace) -> int:
    from arthrosplat.ar.measure import parse_uv
    from arthrosplat.ar.records import ar_lock
    from arthrosplat.io import write_json

    session = _session(args)
    record = session.landmark_at(args.name, args.frame, parse_uv(args.uv, "--at"))
    tracks = session.landmark_tracks()
    track = tracks["landmarks"][args.name]
    # A track is one entry per registered frame: hundreds of lines, for a file rather than the terminal.
    tracks_file = session.paths.ar_dir / LANDMARK_TRACKS_NAME
    with ar_lock(session.paths):  # taking it clears RUN/ar's temp files: write only while holding it
        write_json(tracks_file, tracks)
    if args.json:
        _print({"landmark": record, "frames": tracks["frames"], "track": track})
        return 0
    x, y, z = record["point"]
    sigma = f" ± {record['sigma']:.3g}" if record.get("sigma") else ""
    print(
        f"landmark {args.name} at ({x:.4g}, {y:.4g}, {z:.4g}){sigma} (world, run units), visible in "
        f"{sum(track['visible'])} of {len(tracks['frames'])} registered frames; tracks: {tracks_file}"
    )
    return 0


#: Every landmark's track (input pixel and visibility per registered frame), in ``RUN/ar/``.
LANDMARK_TRACKS_NAME = "landmark_tracks.json"


def _writer_lock(args: argparse.Namespace):
    """The run folder's writer lock, for the commands that change ``RUN/ar`` (``measure`` does not take it)."""
    from pathlib import Path

    from arthrosplat.run import RunPaths, run_lock

    return run_lock(RunPaths(Path(args.run)))
