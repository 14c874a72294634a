"""``arthrosplat export RUN --format ply|spz|colmap --out PATH``."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="write the model as PLY or SPZ, or the map as a COLMAP dataset, for other tools",
        description=(
            "Export a finished run for other tools. ply: the 3DGS PLY (a copy of RUN/splat.ply). spz: Niantic's "
            "compressed SPZ (about 10x smaller; SuperSplat, Spark), in SPZ's RUB axes. colmap: a folder OUT/images/ "
            "+ OUT/sparse/0/ (the SLAM map, PINHOLE, and its keyframes' undistorted frames) that gsplat's and "
            "nerfstudio's COLMAP loaders read as is. --out must lie outside RUN; an existing file is replaced only "
            "with --force, and a colmap export replaces only an earlier export folder. Prints a one-line summary."
        ),
    )
    parser.add_argument("run", metavar="RUN", help="run folder (splat.ply for ply/spz, sparse/ and frames/ for colmap)")
    parser.add_argument("--format", required=True, choices=("ply", "spz", "colmap"), help="what to write")
    parser.add_argument(
        "--out", required=True, metavar="PATH", help="the .ply or .spz file, or the colmap folder (outside RUN)"
    )
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from arthrosplat.export.core import ExportRequest, export

    summary = export(ExportRequest(run=Path(args.run), fmt=args.format, out=Path(args.out), force=args.force))
    counts = f"{summary['images']} images" if "images" in summary else f"{summary['gaussians']} Gaussians"
    size = f", {summary['bytes'] / 1e6:.2f} MB" if "bytes" in summary else ""
    print(f"exported {counts} as {summary['format']} to {summary['out']}{size}")
    return 0
