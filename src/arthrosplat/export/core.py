"""Write a finished run's model or map in a format other tools read (see ``docs/export.md``).

* ``ply``: the 3DGS PLY, a byte copy of ``RUN/splat.ply`` (viser, SuperSplat, gsplat, nerfstudio).
* ``spz``: Niantic's compressed SPZ (:mod:`arthrosplat.export.spz`; SuperSplat, Spark, Scaniverse).
* ``colmap``: a folder ``OUT/images/`` + ``OUT/sparse/0/`` that gsplat's and nerfstudio's COLMAP
  loaders read as is: the SLAM map (``RUN/sparse``, a PINHOLE COLMAP binary model of the
  keyframes) and each keyframe's undistorted frame under the name ``images.bin`` gives it.

The output never lands inside the run, never replaces a file unless ``force``, and never
replaces a folder that is not an earlier export (marked by :data:`EXPORT_MARKER`). Each is
written atomically: a reader sees the old output or the complete new one.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from arthrosplat.ar.records import verified_stage
from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import atomic_dir, atomic_path, write_bytes_atomic, write_json
from arthrosplat.run import FolderFormat, RunPaths, marked_folder_problem

FORMATS = ("ply", "spz", "colmap")
_SUFFIX = {"ply": ".ply", "spz": ".spz"}
EXPORT_MARKER = ".arthrosplat-export"
#: A colmap export folder, proven by its marker as a run folder is (``arthrosplat.run.FolderFormat``).
EXPORT_FOLDER = FolderFormat(EXPORT_MARKER, "arthrosplat colmap export", 1, "export")


@dataclass(frozen=True)
class ExportRequest:
    """One ``arthrosplat export``: ``run`` (a run folder), ``fmt`` (one of :data:`FORMATS`), ``out``
    (a file for ``ply``/``spz``, a folder for ``colmap``) and ``force`` (replace an existing file)."""

    run: Path
    fmt: str
    out: Path
    force: bool = False


def export(request: ExportRequest) -> dict[str, Any]:
    """Write the export and return its summary (``format``, ``out``, counts, bytes).

    Refusals of the user's run and ``--out`` are ``ArthrosplatError``; a ``fmt`` not in
    :data:`FORMATS` (the command's choices rule it out) is a ``ValueError``.
    """
    paths = RunPaths(request.run)
    if not paths.root.is_dir():
        raise ArthrosplatError(f"run folder {paths.root} not found")
    if request.fmt not in FORMATS:
        raise ValueError(f"--format {request.fmt!r} is not one of {', '.join(FORMATS)}")
    _refuse_inside_run(paths, request.out)
    if request.fmt == "colmap":
        _check_folder_target(request.out)
        return _export_colmap(paths, request.out)
    _check_file_target(request.out, request.fmt, request.force)
    if request.fmt == "ply":
        return _export_ply(paths, request.out)
    return _export_spz(paths, request.out)


def _refuse_inside_run(paths: RunPaths, out: Path) -> None:
    root, target = paths.root.resolve(), out.resolve()
    if target == root or root in target.parents:
        raise ArthrosplatError(
            f"--out {out} lies inside the run folder {paths.root}; choose a path outside it "
            f"(the run's own files stay the pipeline's)"
        )


def _check_file_target(out: Path, fmt: str, force: bool) -> None:
    if out.suffix.lower() != _SUFFIX[fmt]:
        raise ArthrosplatError(
            f"--out {out}: a {fmt} export is a {_SUFFIX[fmt]} file (viewers choose the reader by its suffix)"
        )
    if out.is_dir():
        raise ArthrosplatError(f"--out {out} is a folder; give the {_SUFFIX[fmt]} file's name")
    if out.exists() and not force:
        raise ArthrosplatError(f"--out {out} exists; choose another name (or --force to replace it)")


def _check_folder_target(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ArthrosplatError(f"--out {out} is a file; a colmap export is a folder")
    if out.is_dir() and any(out.iterdir()) and marked_folder_problem(out, EXPORT_FOLDER) is not None:
        raise ArthrosplatError(
            f"--out {out} is a non-empty folder that is not an arthrosplat export (no {EXPORT_MARKER}); "
            f"choose an empty or new folder"
        )


def _export_ply(paths: RunPaths, out: Path) -> dict[str, Any]:
    from arthrosplat.splat.ply import read_gaussian_ply

    verified_stage(paths, "splat")
    count = len(read_gaussian_ply(paths.splat_ply)["means"])  # refuses a torn or non-3DGS file
    with atomic_path(out) as tmp:
        shutil.copyfile(paths.splat_ply, tmp)
    return {"format": "ply", "out": str(out), "gaussians": count, "bytes": out.stat().st_size}


def _export_spz(paths: RunPaths, out: Path) -> dict[str, Any]:
    from arthrosplat.export.spz import encode_spz, fractional_bits_for
    from arthrosplat.splat.ply import read_gaussian_ply

    verified_stage(paths, "splat")
    gaussians = read_gaussian_ply(paths.splat_ply)
    write_bytes_atomic(out, encode_spz(gaussians))
    return {
        "format": "spz",
        "out": str(out),
        "gaussians": len(gaussians["means"]),
        "fractional_bits": fractional_bits_for(gaussians["means"]),
        "bytes": out.stat().st_size,
    }


def _export_colmap(paths: RunPaths, out: Path) -> dict[str, Any]:
    import pycolmap

    verified_stage(paths, "slam")
    sparse = paths.sparse_dir
    if not (sparse / "images.bin").is_file():
        raise ArthrosplatError(f"no COLMAP model in {sparse}; run `arthrosplat slam {paths.root}` first")
    try:
        names = sorted(image.name for image in pycolmap.Reconstruction(str(sparse)).images.values())
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise ArthrosplatError(
            f"COLMAP model {sparse} is unreadable ({exc}); rerun `arthrosplat slam {paths.root} --force`"
        ) from None
    missing = [name for name in names if not (paths.frames_dir / name).is_file()]
    if missing:
        raise ArthrosplatError(
            f"{paths.frames_dir} lacks {len(missing)} keyframe image(s) of the map (first {missing[0]}); "
            f"rerun `arthrosplat ingest {paths.root} --force`"
        )
    with atomic_dir(out) as tmp:
        (tmp / "images").mkdir()
        (tmp / "sparse" / "0").mkdir(parents=True)
        for name in names:
            shutil.copyfile(paths.frames_dir / name, tmp / "images" / name)
        for model_file in sorted(p for p in sparse.iterdir() if p.suffix == ".bin"):
            shutil.copyfile(model_file, tmp / "sparse" / "0" / model_file.name)
        marker = {"format": EXPORT_FOLDER.format, "version": EXPORT_FOLDER.version, "run": str(paths.root.resolve())}
        write_json(tmp / EXPORT_MARKER, marker)
    return {"format": "colmap", "out": str(out), "images": len(names), "camera": "PINHOLE"}
