"""``arthrosplat track RUN VIDEO``: carry RUN's labels onto a new recording (docs/track.md)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "track",
        help="localise a new recording (or a live scope) in a finished run and carry its labels onto it",
        description=(
            "Localise every frame of VIDEO (a video file, an image folder or a capture device device:N) in RUN's "
            "model and world frame, by the map's points and descriptors with a render-and-compare refinement "
            "against the trained Gaussians, and write into DIR: trajectory.tum (camera->world, RUN's world and "
            "units), annotations/NAME/%%06d.png for every label (the recording's resolution, occluded by the "
            "model), landmarks.json (each landmark's pixel per frame, or null), overlay.mp4 (labels, landmarks "
            "and RUN's measurements drawn on the frames) and track.json (per frame status tracked | relocalised "
            "| lost and latency_ms; totals frames, tracked, lost, fps, latency_ms_p95). A frame that cannot be "
            "localised is reported lost, never guessed. RUN is only read."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="a finished run folder with labels (arthrosplat annotate)")
    parser.add_argument("video", metavar="VIDEO", help="video file, image folder, or device:N (OpenCV capture)")
    parser.add_argument("--camera", metavar="CAM", help="the recording's camera file (default: RUN's input camera)")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder (not inside RUN)")
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="process a file at its own frame rate, dropping frames rather than falling behind (a device always is)",
    )
    parser.add_argument("--labels", metavar="NAME,...", help="only these labels (default: every label of RUN)")
    parser.add_argument(
        "--refine-every",
        type=int,
        default=None,
        metavar="N",
        help="render-and-compare pose refinement on every N-th localised frame (default 1: every frame; 0: off)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from dataclasses import replace

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.track.command import TrackSettings, track

    labels = None
    if args.labels is not None:
        labels = [n.strip() for n in args.labels.split(",") if n.strip()]
        if not labels:
            raise ArthrosplatError("--labels: give one or more label names, comma-separated")
    settings = TrackSettings()
    if args.refine_every is not None:
        if args.refine_every < 0:
            raise ArthrosplatError(f"--refine-every must be 0 or more, got {args.refine_every}")
        settings = replace(settings, refine_every=args.refine_every)
    summary = track(
        args.run, args.video, args.out, camera=args.camera, realtime=args.realtime, labels=labels, settings=settings
    )
    print(json.dumps(summary, indent=2))
    return 0
