"""Annotation from one prompt on phantom trials: the seed view's Gaussians (the old rule) against
the 3D segmentation without (``segment3d_plain``) and with (``segment3d``, the default) edge
refinement, and the optical-flow baseline; mIoU and boundary F (2 px) for each.

To measure the annotation tool apart from the reconstruction, each trial's model is an *ideal*
one: flat Gaussians sampled on the GT mesh where some frame sees it (GT depth test), coloured
with the mean of the frames' pixels that see them, on the GT poses (the "ideal model" of
``docs/ar.md``). A reconstructed run can be scored the same way with ``arthrosplat evaluate``.
The seed is the GT mask of the first frame where the structure covers ``--min-pixels`` (small
and partly seen in the approach and orbit trials); every other frame showing it is scored.

    python benchmarks/annotation.py --out bench-out/annotation [--motions approach orbit]
        [--frames 60] [--width 192] [--height 160] [--gaussians 120000]
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("benchmarks.annotation")


def ideal_run(phantom: Path, run: Path, count: int, seed: int = 0, every: int = 2) -> dict[str, Any]:
    """A run folder on ``phantom``'s GT: frames, camera, FOV mask, GT trajectory and an ideal ``splat.ply``."""
    import trimesh

    from arthrosplat.camera import Camera
    from arthrosplat.geometry import invert_pose, project_points, read_tum
    from arthrosplat.io import read_image, write_json
    from arthrosplat.phantom import load_gt_mesh
    from arthrosplat.run import RunPaths
    from arthrosplat.splat.gaussians import rgb_to_sh0
    from arthrosplat.splat.ply import write_gaussian_ply

    paths = RunPaths(run)
    camera = Camera.load(phantom / "camera.json")
    config = json.loads((phantom / "phantom.json").read_text())["config"]
    fps = float(config["fps"])
    stamps, poses = read_tum(phantom / "gt" / "trajectory.tum")
    indices = np.round(np.asarray(stamps) * fps).astype(np.int64)
    camera.save(paths.camera)
    write_json(paths.frames_index, {
        "indices": indices.tolist(), "timestamps": (indices / fps).tolist(), "fps": fps, "count": len(indices),
        "native_camera": camera.to_dict(),
        "working": {"width": camera.width, "height": camera.height, "scale_x": 1.0, "scale_y": 1.0,
                    "undistorted": False}})
    shutil.copyfile(phantom / "gt" / "fov_mask.png", paths.mask)
    paths.frames_dir.mkdir(parents=True, exist_ok=True)
    for index in indices:
        shutil.copyfile(phantom / "frames" / f"{index:06d}.png", paths.frame_png(int(index)))
    shutil.copyfile(phantom / "gt" / "trajectory.tum", paths.trajectory)

    mesh, _, _ = load_gt_mesh(phantom / "gt")
    points, faces = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    normals = mesh.face_normals[faces]
    colour_sum = np.zeros((len(points), 3))
    seen = np.zeros(len(points))
    for row in range(0, len(indices), every):
        index = int(indices[row])
        uv, z = project_points(camera.K, invert_pose(poses[row]), points)
        depth = np.load(phantom / "gt" / "depth" / f"{index:06d}.npy")
        image = read_image(phantom / "frames" / f"{index:06d}.png").astype(np.float64) / 255.0
        ok = np.isfinite(uv).all(axis=1) & (z > 0)
        uv = np.where(ok[:, None], uv, -1.0)
        c = np.clip(np.floor(uv[:, 0]), 0, camera.width - 1).astype(int)
        r = np.clip(np.floor(uv[:, 1]), 0, camera.height - 1).astype(int)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        d = depth[r, c]
        ok &= (d > 0) & (np.abs(z - d) < 0.02 * d + 0.1)
        colour_sum[ok] += image[r[ok], c[ok]]
        seen[ok] += 1
    keep = seen > 0
    points, normals = points[keep], normals[keep]
    rgb = colour_sum[keep] / seen[keep, None]
    spacing = float(np.sqrt(mesh.area / count))
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(np.broadcast_to(z, normals.shape), normals)
    s = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(s, normals @ z)
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0.0, 0.0]))
    quats = np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], axis=1)
    scales = np.log(np.tile([0.7 * spacing, 0.7 * spacing, 0.05 * spacing], (len(points), 1)))
    opac = np.full(len(points), np.log(0.95 / 0.05))
    write_gaussian_ply(paths.splat_ply, points, quats, scales, opac, rgb_to_sh0(rgb)[:, None, :],
                       np.zeros((len(points), 0, 3)))
    return {"gaussians": len(points), "spacing_mm": spacing, "frames": len(indices)}


def score_trial(phantom: Path, run: Path, min_pixels: int) -> dict[str, Any]:
    """mIoU and boundary F of every method on one trial."""
    from arthrosplat.ar.session import ArRun
    from arthrosplat.evaluate.annotation import (
        boundary_f,
        evaluate_masks,
        first_visible,
        pixel_scores,
        propagate_by_flow,
        summarise,
    )
    from arthrosplat.io import read_image
    from arthrosplat.run import RunPaths

    paths = RunPaths(run)
    session = ArRun(paths)
    indices = [int(i) for i in session.trajectory[0]]
    gt = {i: read_image(phantom / "gt" / "labels" / f"{i:06d}.png", grayscale=True) == 7 for i in indices}
    seed = first_visible(gt, min_pixels)
    scored = {f: m for f, m in gt.items() if f != seed}
    out: dict[str, Any] = {"seed_frame": seed, "seed_pixels": int(gt[seed].sum()),
                           "gt_pixels_max": int(max(m.sum() for m in gt.values()))}

    def summary(predicted: dict[int, np.ndarray], prefix: str) -> dict[str, Any]:
        iou_scores = evaluate_masks(predicted, scored, min_pixels)
        result = summarise(iou_scores, prefix, evaluate_masks(predicted, scored, min_pixels, boundary_f))
        result.update(pixel_scores(predicted, scored, prefix, session.fov_mask))
        result[f"{prefix}_per_frame"] = {str(k): round(v, 4) for k, v in iou_scores.items()}
        return result

    plain = ArRun(paths, refine_edges=False)
    ids = plain.gaussians_for_mask(seed, gt[seed])
    frames, masks = plain.render_label(ids)
    out.update(summary(dict(zip(map(int, frames), masks)), "seed_view"))
    out.update(summary(plain.annotate_mask(seed, gt[seed]), "segment3d_plain"))
    session.gaussian_graph, session.gaussian_visibility = plain.gaussian_graph, plain.gaussian_visibility
    out.update(summary(session.annotate_mask(seed, gt[seed]), "segment3d"))
    images = [read_image(phantom / "frames" / f"{i:06d}.png") for i in indices]
    flow = propagate_by_flow(images, indices.index(seed), gt[seed], session.fov_mask)
    out.update(summary(dict(zip(indices, flow)), "flow"))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--motions", nargs="+", default=["approach", "orbit"])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--width", type=int, default=192)
    parser.add_argument("--height", type=int, default=160)
    parser.add_argument("--seconds", type=float, default=8.0, help="duration of each trial (fps = frames / seconds)")
    parser.add_argument("--gaussians", type=int, default=120000, help="Gaussians sampled on the GT mesh")
    parser.add_argument("--min-pixels", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tissue-colours", choices=("distinct", "similar"), default="distinct",
                        help="the phantom's tissue colours (similar: ligaments, synovium and fat pad alike)")
    parser.add_argument("--texture", choices=("none", "fine"), default="none", help="the phantom's tissue texture")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    results = {}
    for motion in args.motions:
        phantom = args.out / motion / "phantom"
        generate_or_reuse(phantom, PhantomConfig(frames=args.frames, width=args.width, height=args.height,
                                                 fps=args.frames / args.seconds, motion=motion, seed=args.seed,
                                                 tissue_colours=args.tissue_colours, texture=args.texture))
        run = args.out / motion / "run"
        if run.exists():
            shutil.rmtree(run)
        model = ideal_run(phantom, run, args.gaussians, seed=args.seed)
        results[motion] = {**model, **score_trial(phantom, run, args.min_pixels)}
        log.info("%s: %s", motion, {k: v for k, v in results[motion].items() if not k.endswith("per_frame")})
    (args.out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                       "results": results}, indent=2))
    for motion, r in results.items():
        nan = float("nan")
        scores = (f"{m}: mIoU {r.get(m + '_miou', nan):.3f} F {r.get(m + '_boundary_f', nan):.3f} "
                  f"P {r.get(m + '_precision', nan):.3f} R {r.get(m + '_recall', nan):.3f} "
                  f"out-of-view {100 * r.get(m + '_out_of_view_share_max', nan):.2f} %"
                  for m in ("seed_view", "segment3d_plain", "segment3d", "flow"))
        print(motion, " ".join(scores))
    return 0


if __name__ == "__main__":
    sys.exit(main())
