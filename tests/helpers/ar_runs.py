"""Analytic Gaussian scenes and the run folders the AR tools read (test_ar*.py, test_viewer*.py,
test_measure_cli.py, test_uncertainty.py, test_photometric.py, test_track.py, ...): a grey floor with a
red patch, poses around it, a run folder as ingest, SLAM and splat leave it, its stage records,
the CLI run in-process, and the check that labels and their masks agree."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from arthrosplat.ar.model import GaussianModel, render
from arthrosplat.camera import Camera
from arthrosplat.geometry import look_at, write_tum
from arthrosplat.io import read_image, write_image, write_json
from arthrosplat.run import RunPaths


def plane_gaussians(
    z: float, extent: float, spacing: float, rgb, opacity: float = 0.95, centre=(0.0, 0.0)
) -> dict[str, np.ndarray]:
    """Flat Gaussians (surfels) on a regular grid of the plane ``z`` facing the z axis."""
    xs = np.arange(-extent, extent + 1e-9, spacing)
    gx, gy = np.meshgrid(xs + centre[0], xs + centre[1])
    n = gx.size
    return {
        "means": np.stack([gx.ravel(), gy.ravel(), np.full(n, z)], axis=1),
        "quats": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "scales": np.tile([0.7 * spacing, 0.7 * spacing, 0.02 * spacing], (n, 1)),
        "opacities": np.full(n, opacity),
        "rgb": np.tile(np.asarray(rgb, dtype=np.float64), (n, 1)),
    }


def combine(*parts: dict[str, np.ndarray]) -> GaussianModel:
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return GaussianModel.from_arrays(
        merged["means"], merged["quats"], merged["scales"], merged["opacities"], merged["rgb"]
    )


AR_CAMERA = Camera(96, 80, 80.0, 80.0, 48.0, 40.0)
NATIVE = Camera(192, 160, 160.0, 160.0, 96.0, 80.0)


def scene_poses(count: int = 5) -> np.ndarray:
    """Camera→world poses looking at the scene from slightly different places."""
    poses = []
    for i in range(count):
        angle = 2 * np.pi * i / count
        eye = np.array([0.6 * np.cos(angle), 0.4 * np.sin(angle), 0.0])
        poses.append(look_at(eye, np.array([0.0, 0.0, 6.0]), np.array([0.0, -1.0, 0.0])))
    return np.stack(poses)


def ligament_scene() -> tuple[GaussianModel, np.ndarray]:
    """A grey floor (z = 6) with a red patch in front of it (z = 4.5): the structure to annotate.

    Returns the model and the membership ``[N]`` bool of the patch's Gaussians.
    """
    floor = plane_gaussians(6.0, 3.0, 0.1, (0.6, 0.6, 0.6))
    patch = plane_gaussians(4.5, 0.7, 0.05, (0.9, 0.1, 0.1), centre=(0.2, -0.1))
    member = np.concatenate([np.zeros(len(floor["means"]), bool), np.ones(len(patch["means"]), bool)])
    return combine(floor, patch), member


def save_model_ply(model: GaussianModel, path: Path) -> None:
    from arthrosplat.splat.gaussians import rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply

    opac = model.opacities.numpy().astype(np.float64)
    write_gaussian_ply(
        path,
        model.means.numpy(),
        model.quats.numpy(),
        np.log(model.scales.numpy()),
        np.log(opac / (1 - opac)),
        rgb_to_sh0(model.rgb())[:, None, :],
        np.zeros((len(model), 0, 3)),
    )
def make_run(
    root: Path,
    model: GaussianModel,
    poses: np.ndarray,
    indices=None,
    fps: float = 10.0,
    camera: Camera = AR_CAMERA,
    native: Camera = NATIVE,
) -> RunPaths:
    """A run folder as ingest, SLAM and splat leave it, for a known model and poses."""
    paths = RunPaths(root)
    indices = np.arange(0, 2 * len(poses), 2) if indices is None else np.asarray(indices)
    camera.save(paths.camera)
    write_json(
        paths.frames_index,
        {
            "indices": indices.tolist(),
            "timestamps": (indices / fps).tolist(),
            "fps": fps,
            "count": len(indices),
            "native_camera": native.to_dict(),
            "working": {
                "width": camera.width,
                "height": camera.height,
                "scale_x": camera.width / native.width,
                "scale_y": camera.height / native.height,
                "undistorted": False,
            },
        },
    )
    write_image(paths.mask, np.full((camera.height, camera.width), 255, np.uint8))
    write_tum(paths.trajectory, indices / fps, poses)
    save_model_ply(model, paths.splat_ply)
    out, _ = render(model, poses, camera.K, camera.width, camera.height, mode="RGB")
    for index, image in zip(indices, out.numpy()):
        write_image(paths.frame_png(int(index)), np.round(np.clip(image, 0, 1) * 255).astype(np.uint8))
    return paths


def record_stages(paths: RunPaths) -> None:
    """Stage records for a :func:`make_run` folder, as the pipeline writes them: ingest (frames,
    camera, mask), slam (trajectory), depth (no outputs) and splat (``splat.ply``), each with its
    lineage and output checksums, so the readers' verification has something to check."""
    import time

    from arthrosplat.run import write_stage_record

    outputs = {
        "ingest": [paths.frames_dir, paths.frames_index, paths.camera, paths.mask],
        "slam": [paths.trajectory],
        "depth": [],
        "splat": [paths.splat_ply],
    }
    for stage, files in outputs.items():
        write_stage_record(paths, stage, {"made_by": "tests"}, time.time(), outputs=files)


def labels_agree(paths: RunPaths) -> None:
    """Assert that ``labels.json`` and ``RUN/annotations/`` agree: every label listed has a mask for
    every registered frame, equal to its Gaussians rendered again (labels made with
    ``--no-refine-edges``), and every mask folder is a listed label."""
    from arthrosplat.ar.session import ArRun

    labels_path = paths.ar_dir / "labels.json"
    labels = json.loads(labels_path.read_text()) if labels_path.is_file() else []
    folders = {p.name for p in paths.annotations_dir.glob("*") if p.is_dir() and not p.name.startswith(".")}
    assert {r["name"] for r in labels} == folders
    session = ArRun(paths, refine_edges=False)
    for record in labels:
        indices, masks = session.render_label(np.asarray(record["gaussians"]))
        for index, mask in zip(indices, masks):
            png = paths.annotations_dir / record["name"] / f"{int(index):06d}.png"
            assert png.is_file(), png
            assert np.array_equal(read_image(png, grayscale=True) > 127, mask), png


def run_cli(*argv: str) -> tuple[int, str, str]:
    """``arthrosplat ARGV`` in this process: its exit code, stdout and stderr."""
    import contextlib
    import io

    from arthrosplat.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()
