"""Depth-stage benchmark on the phantom: stereo accuracy, scale recovery, normals, per motion type.

For each motion type a phantom clip is rendered; its keyframes come from our SLAM (ingest + slam on
the clip) when available, else — stated in the output as ``"poses": "gt-scaled"`` — from the GT
trajectory with every ``--keyframe-step``-th frame as a keyframe, its translation multiplied by a
known factor and sparse points taken from GT depth at corners (so the SLAM scale is known exactly).

Measured, against GT depth after the Sim(3) alignment (Umeyama of the SLAM trajectory onto the GT one;
the known factor in the GT-pose mode):

- **stereo** (the weight-free estimator): AbsRel, RMSE (mm), δ<1.25 where confident, the share of
  field-of-view pixels that are confident, and seconds;
- a **SIMULATED MONOCULAR NETWORK (benchmark only, not a real model)**: GT inverse depth, warped by a
  smooth random field, with noise, an unknown per-frame affine scale and wrong depth in dark
  cavities; its disparity goes through the stage's scale recovery for every combination of model
  (reciprocal / affine-disparity), objective (l2 / huber / trimmed) and normalisation (on / off);
  reported: per-keyframe scale error |median(D·s / D_gt) − 1|, AbsRel, RMSE, δ<1.25;
- **depth bands and pairs** (at each keyframe's map scale): share of field-of-view pixels with depth
  (measured, and measured + filled), AbsRel and median signed error per GT depth band, and the
  random-pairs protocol on the pseudo depth (3-D distance of two random pixels against GT's);
- **normals**: mean angular error vs GT normals for D2NT (with and without refinement) and plain
  finite differences, on GT depth, stereo depth and the simulated network's depth.

Usage: ``python benchmarks/depth.py --json OUT.json [--motions common pivot] [--frames 120]
[--texture fine] [--gt-poses]``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from arthrosplat.camera import Camera
from arthrosplat.depth.config import DepthConfig
from arthrosplat.depth.estimator import DepthPrediction, KeyframeViews, sample_bilinear
from arthrosplat.depth.normals import (
    angular_error_degrees,
    d2nt_normals,
    finite_difference_normals,
    smooth_inverse_depth,
)
from arthrosplat.depth.scale import apply_scale
from arthrosplat.depth.stage import compute_depth, fit_disparity, load_keyframe_views
from arthrosplat.depth.stereo import StereoEstimator
from arthrosplat.geometry import read_tum
from arthrosplat.io import load_npy, read_image

log = logging.getLogger("benchmarks.depth")

MOTIONS = ("common", "pivot", "inout", "roll")
KNOWN_SCALE = 0.37  # SLAM units per mm in the GT-pose mode


class SimulatedMonocularNetwork:
    """SIMULATED, benchmark only: what a relative monocular depth network might output.

    From GT depth ``Z``: ``d = s · (1/Z) · (1 + warp) + t + noise``, where ``warp`` is a smooth random
    field (±``warp`` relative), ``s, t`` an unknown per-frame affine pair (``t`` up to ``shift`` of the
    mean disparity) and, in dark cavities (darkest ``dark_share`` of the field of view), the
    disparity is pulled towards the frame's median — the near-constant wrong depth networks give
    where there is nothing to see. It exercises the scale recovery as Depth Anything would.
    """

    name = "simulated-monocular-network (benchmark only)"
    output = "disparity"

    def __init__(self, gt_depth: dict[int, np.ndarray], seed: int = 0, warp: float = 0.04, noise: float = 0.01,
                 shift: float = 0.1, dark_share: float = 0.08) -> None:
        self.gt_depth = gt_depth
        self.seed = seed
        self.warp = warp
        self.noise = noise
        self.shift = shift
        self.dark_share = dark_share

    def estimate(self, views: KeyframeViews) -> list[DepthPrediction]:
        import cv2

        predictions = []
        H, W = views.mask.shape
        for frame, image in zip(views.frame_indices, views.images):
            rng = np.random.default_rng([self.seed, int(frame)])
            Z = self.gt_depth[int(frame)]
            valid = (Z > 0) & views.mask
            inverse = np.where(valid, 1.0 / np.where(valid, Z, 1.0), 0.0)
            coarse = rng.standard_normal((4, 5)).astype(np.float32)
            field = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
            field /= max(np.abs(field).max(), 1e-6)
            d = inverse * (1.0 + self.warp * field)
            # networks err smoothly, not per pixel: noise correlated over a few pixels
            grain = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 2.0)
            d = d * (1.0 + self.noise * grain / max(float(grain.std()), 1e-6))
            luminance = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float64)
            dark = valid & (luminance <= np.quantile(luminance[valid], self.dark_share)) if valid.any() else valid
            median = np.median(d[valid]) if valid.any() else 0.0
            d[dark] = 0.5 * d[dark] + 0.5 * median
            scale = rng.uniform(0.5, 5.0) / max(float(np.mean(inverse[valid])) if valid.any() else 1.0, 1e-12)
            offset = rng.uniform(0.0, self.shift) * scale * float(np.mean(inverse[valid]) if valid.any() else 0.0)
            values = np.where(valid, scale * d + offset, 0.0).astype(np.float32)
            predictions.append(DepthPrediction(values=values, confidence=views.mask.astype(np.float32)))
        return predictions


def depth_metrics(pred_mm: np.ndarray, gt_mm: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """AbsRel, RMSE (mm), δ<1.25 over ``valid`` pixels (both depths positive there)."""
    ok = valid & (pred_mm > 0) & (gt_mm > 0)
    if not ok.any():
        return {"abs_rel": float("nan"), "rmse_mm": float("nan"), "delta_1_25": float("nan"), "pixels": 0}
    p, g = pred_mm[ok].astype(np.float64), gt_mm[ok].astype(np.float64)
    ratio = np.maximum(p / g, g / p)
    return {"abs_rel": float(np.mean(np.abs(p - g) / g)), "rmse_mm": float(np.sqrt(np.mean((p - g) ** 2))),
            "delta_1_25": float(np.mean(ratio < 1.25)), "pixels": int(ok.sum())}


DEPTH_BANDS_MM = (0.0, 15.0, 20.0, 25.0, 30.0, 35.0, 50.0, np.inf)


def band_table(pred_mm: list[np.ndarray], gt_mm: list[np.ndarray], fov: list[np.ndarray]) -> list[dict]:
    """Per GT depth band: share of the band's field-of-view pixels with depth, AbsRel and median
    signed relative error (``pred / gt − 1``; negative = too near) of those pixels.

    ``pred_mm``, ``gt_mm``, ``fov``: per keyframe ``[H, W]`` (pred 0 = no depth).
    """
    p = np.concatenate([x[m] for x, m in zip(pred_mm, fov)]).astype(np.float64)
    g = np.concatenate([x[m] for x, m in zip(gt_mm, fov)]).astype(np.float64)
    rows = []
    for low, high in zip(DEPTH_BANDS_MM[:-1], DEPTH_BANDS_MM[1:]):
        in_band = (g >= low) & (g < high)
        if not in_band.any():
            continue
        has = in_band & (p > 0)
        rel = p[has] / g[has] - 1.0
        rows.append({"band_mm": [low, None if np.isinf(high) else high], "fov_pixels": int(in_band.sum()),
                     "coverage": float(has.sum() / in_band.sum()),
                     "abs_rel": float(np.mean(np.abs(rel))) if rel.size else float("nan"),
                     "median_signed_rel": float(np.median(rel)) if rel.size else float("nan")})
    return rows


def pair_errors(pred_mm: list[np.ndarray], gt_mm: list[np.ndarray], fov: list[np.ndarray], camera: Camera,
                pairs_per_frame: int, seed: int) -> dict:
    """The random-pairs protocol on the pseudo depth itself: two random field-of-view pixels per pair,
    their 3-D distance from the pseudo depth against the one from GT depth (mm, camera frame).

    A pair is answered when both pixels have depth. Returns mean ± std, median, p95, the share over
    2 and 3 mm, signed mean, answered share and the error by the far point's GT depth band.
    """
    from arthrosplat.geometry import unproject_depth

    rng = np.random.default_rng(seed)
    errors, signed, far, asked = [], [], [], 0
    for p, g, m in zip(pred_mm, gt_mm, fov):
        rows, cols = np.nonzero(m)
        if rows.size < 2:
            continue
        pick = rng.integers(0, rows.size, (pairs_per_frame, 2))
        asked += pairs_per_frame
        P, G = unproject_depth(camera.K, p.astype(np.float64)), unproject_depth(camera.K, g.astype(np.float64))
        a, b = (rows[pick[:, 0]], cols[pick[:, 0]]), (rows[pick[:, 1]], cols[pick[:, 1]])
        ok = (p[a] > 0) & (p[b] > 0)
        d_pred = np.linalg.norm(P[a] - P[b], axis=1)[ok]
        d_gt = np.linalg.norm(G[a] - G[b], axis=1)[ok]
        errors.append(np.abs(d_pred - d_gt))
        signed.append(d_pred - d_gt)
        far.append(np.maximum(g[a], g[b])[ok])
    e, s, f = np.concatenate(errors), np.concatenate(signed), np.concatenate(far)
    bands = []
    for low, high in ((0, 25), (25, 35), (35, 50), (50, np.inf)):
        sel = (f >= low) & (f < high)
        if sel.any():
            bands.append({"far_band_mm": [low, None if np.isinf(high) else high], "pairs": int(sel.sum()),
                          "mean_mm": float(e[sel].mean()), "signed_mean_mm": float(s[sel].mean()),
                          "over_3mm": float(np.mean(e[sel] > 3))})
    return {"pairs": int(e.size), "answered": float(e.size / max(asked, 1)), "mean_mm": float(e.mean()),
            "std_mm": float(e.std()), "median_mm": float(np.median(e)), "p95_mm": float(np.percentile(e, 95)),
            "over_2mm": float(np.mean(e > 2)), "over_3mm": float(np.mean(e > 3)),
            "signed_mean_mm": float(s.mean()), "by_far_band": bands}


def gt_views(phantom_dir: Path, camera: Camera, mask: np.ndarray, gt_indices: np.ndarray, T_gt: np.ndarray,
             keyframe_step: int, seed: int) -> KeyframeViews:
    """Keyframes from GT poses (translation × ``KNOWN_SCALE``) and sparse points from GT depth at corners."""
    import cv2

    rng = np.random.default_rng(seed)
    rows = np.arange(0, len(gt_indices), keyframe_step)
    frames = gt_indices[rows]
    images = np.stack([read_image(phantom_dir / "frames" / f"{int(f):06d}.png") for f in frames])
    T = T_gt[rows].copy()
    T[:, :3, 3] *= KNOWN_SCALE
    sparse_uv, sparse_depth = [], []
    for f, image in zip(frames, images):
        gt = load_npy(phantom_dir / "gt" / "depth" / f"{int(f):06d}.npy")
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        corners = cv2.goodFeaturesToTrack(gray, 300, 0.01, 7, mask=(mask & (gt > 0)).astype(np.uint8))
        uv = (corners.reshape(-1, 2) + 0.5) if corners is not None else np.zeros((0, 2))
        z = sample_bilinear(gt, uv)
        keep = np.isfinite(z) & (z > 0)
        # SLAM-like depth noise on the map points (1 %)
        sparse_uv.append(uv[keep])
        sparse_depth.append(z[keep] * KNOWN_SCALE * (1 + 0.01 * rng.standard_normal(keep.sum())))
    return KeyframeViews(frames.astype(np.int64), images, camera, mask, T, sparse_uv, sparse_depth)


def slam_views(phantom_dir: Path, run_dir: Path, gt_indices: np.ndarray, T_gt: np.ndarray,
               fps: float) -> tuple[KeyframeViews, float, dict]:
    """Ingest + SLAM the clip; keyframes from the SLAM map; SLAM→mm scale by Umeyama on trajectories."""
    from arthrosplat.evaluate.align import sim3_from_trajectories
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.ingest.stage import main as ingest_main
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_trajectory
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.stage import main as slam_main

    paths = RunPaths(run_dir)
    # native size: the GT maps are compared pixel for pixel
    ingest_main(IngestConfig(input=str(phantom_dir / "frames"), camera=str(phantom_dir / "camera.json"), fps=fps,
                             long_side=0), paths)
    t0 = time.perf_counter()
    slam_summary = slam_main(SlamConfig(), paths)
    slam_seconds = time.perf_counter() - t0
    views, _ = load_keyframe_views(paths)
    indices, T_run = load_trajectory(paths)
    sim, matched = sim3_from_trajectories(indices, T_run, gt_indices, T_gt)
    info = {"slam_seconds": round(slam_seconds, 2), "frames_matched": matched,
            "registered": slam_summary.get("registered", slam_summary.get("frames_registered"))}
    return views, float(sim.scale), info


def normals_errors(depth: np.ndarray, gt_normals: np.ndarray, camera: Camera, valid: np.ndarray,
                   smoothing: float = 0.0) -> dict[str, float]:
    """Mean angular error (degrees) of D2NT, refined D2NT and finite differences over ``valid``,
    all three on the same depth (smoothed by ``smoothing`` pixels as the stage does)."""
    masked = smooth_inverse_depth(np.where(valid, depth, 0.0).astype(np.float32), smoothing)
    out = {}
    for name, normals in (("d2nt", d2nt_normals(masked, camera)),
                          ("d2nt_refined", d2nt_normals(masked, camera, refine=True)),
                          ("finite_differences", finite_difference_normals(masked, camera))):
        errors = angular_error_degrees(normals, gt_normals, valid)
        out[name] = float(np.mean(errors)) if errors.size else float("nan")
    return out


def orient_gt_normals(normals: np.ndarray, camera: Camera) -> np.ndarray:
    """GT normals turned to face the camera (whatever the phantom's sign convention)."""
    facing = np.sum(normals * camera.pixel_rays(), axis=-1) > 0
    return np.where(facing[..., None], -normals, normals)


def run_motion(motion: str, args: argparse.Namespace, workdir: Path) -> dict:
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse

    phantom_dir = workdir / f"phantom-{motion}"
    t0 = time.perf_counter()
    pconf = PhantomConfig(frames=args.frames, width=args.width, height=args.height, motion=motion, seed=args.seed,
                          texture=args.texture)
    generate_or_reuse(phantom_dir, pconf)
    phantom_seconds = time.perf_counter() - t0
    fps = float(getattr(pconf, "fps", 25.0))
    stamps, T_gt = read_tum(phantom_dir / "gt" / "trajectory.tum")
    gt_indices = np.rint(stamps * fps).astype(np.int64)
    camera = Camera.load(phantom_dir / "camera.json")
    mask_path = phantom_dir / "gt" / "fov_mask.png"
    result: dict = {"frames": args.frames, "phantom_seconds": round(phantom_seconds, 2)}

    if args.gt_poses:
        first_gt = load_npy(phantom_dir / "gt" / "depth" / f"{int(gt_indices[0]):06d}.npy")
        mask = read_image(mask_path, grayscale=True) > 127 if mask_path.is_file() else first_gt > 0
        views = gt_views(phantom_dir, camera, mask, gt_indices, T_gt, args.keyframe_step, args.seed)
        slam_to_mm = 1.0 / KNOWN_SCALE
        result["poses"] = "gt-scaled"
    else:
        from arthrosplat.errors import ArthrosplatError

        try:
            views, slam_to_mm, info = slam_views(phantom_dir, workdir / f"run-{motion}", gt_indices, T_gt, fps)
            result["poses"] = "slam"
            result["slam"] = info
        except ArthrosplatError as exc:
            log.warning("%s: SLAM failed (%s); using GT poses scaled by %.2f", motion, exc, KNOWN_SCALE)
            result["slam_failed"] = str(exc)
            args_gt = argparse.Namespace(**{**vars(args), "gt_poses": True})
            return {**run_motion(motion, args_gt, workdir), "slam_failed": str(exc)}
    result["keyframes"] = len(views)
    result["slam_to_mm_scale"] = slam_to_mm
    gt_depth = {int(f): load_npy(phantom_dir / "gt" / "depth" / f"{int(f):06d}.npy") for f in views.frame_indices}
    gt_normals = {int(f): orient_gt_normals(load_npy(phantom_dir / "gt" / "normals" / f"{int(f):06d}.npy"), camera)
                  for f in views.frame_indices}
    fov = {f: views.mask & (g > 0) for f, g in gt_depth.items()}
    # The scale of the SLAM map at each keyframe (mm per SLAM unit, from its own points): what a
    # per-keyframe fit can at best recover. It differs from the trajectory's Sim(3) scale by SLAM's
    # own scale error, which is not the depth stage's.
    map_scale = {}
    for k, f in enumerate(views.frame_indices):
        z_gt = sample_bilinear(gt_depth[int(f)], views.sparse_uv[k])
        ok = np.isfinite(z_gt) & (z_gt > 0) & (views.sparse_depth[k] > 0)
        map_scale[int(f)] = float(np.median(z_gt[ok] / views.sparse_depth[k][ok])) if ok.any() else slam_to_mm

    # stereo
    conf = DepthConfig(estimator="stereo")
    t0, c0 = time.perf_counter(), time.process_time()
    stereo = compute_depth(views, StereoEstimator(conf.stereo), conf)
    stereo_seconds, stereo_cpu = time.perf_counter() - t0, time.process_time() - c0
    per_kf, confident_share, normal_stats = [], [], []
    pred_all, pred_map_all, gt_all = [], [], []
    for r in stereo:
        gt = gt_depth[r.frame]
        confident = fov[r.frame] & (r.depth > 0)
        confident_share.append(confident.sum() / max(fov[r.frame].sum(), 1))
        pred_all.append(r.depth[confident] * slam_to_mm)
        pred_map_all.append(r.depth[confident] * map_scale[r.frame])
        gt_all.append(gt[confident])
        m = depth_metrics(r.depth * slam_to_mm, gt, confident)
        per_kf.append({"frame": r.frame, **m, "confident_share": float(confident_share[-1]),
                       "abs_rel_map_scale": depth_metrics(r.depth * map_scale[r.frame], gt, confident)["abs_rel"],
                       "map_scale_vs_sim3": map_scale[r.frame] / slam_to_mm,
                       "fit_A": r.fit.A, "fit_B_mm": r.fit.B * slam_to_mm, "fit_flags": r.fit.flags})
        normal_stats.append(normals_errors(r.depth, gt_normals[r.frame], camera, confident, smoothing=3.0))
    p, p_map, g = np.concatenate(pred_all), np.concatenate(pred_map_all), np.concatenate(gt_all)
    frames = [r.frame for r in stereo]
    # at each keyframe's map scale: SLAM's own trajectory-vs-map scale error is not the depth stage's
    written_mm = [r.depth * map_scale[r.frame] for r in stereo]
    measured_mm = [np.where(getattr(r, "filled", np.zeros(r.depth.shape, bool)), 0.0, d)
                   for r, d in zip(stereo, written_mm)]
    gts, fovs = [gt_depth[f] for f in frames], [fov[f] for f in frames]
    result["stereo"] = {
        "fov_coverage": float(sum(((d > 0) & m).sum() for d, m in zip(written_mm, fovs)) / sum(m.sum() for m in fovs)),
        "fov_coverage_measured": float(sum(((d > 0) & m).sum() for d, m in zip(measured_mm, fovs))
                                       / sum(m.sum() for m in fovs)),
        "abs_rel_measured": depth_metrics(np.concatenate([d[m] for d, m in zip(measured_mm, fovs)]),
                                          np.concatenate([x[m] for x, m in zip(gts, fovs)]),
                                          np.ones(sum(m.sum() for m in fovs), bool))["abs_rel"],
        "by_depth_band": band_table(written_mm, gts, fovs),
        "pairs": pair_errors(written_mm, gts, fovs, camera, 200, args.seed),
        "pairs_measured_only": pair_errors(measured_mm, gts, fovs, camera, 200, args.seed),
        "by_depth_band_measured": band_table(measured_mm, gts, fovs),
        **depth_metrics(p, g, np.ones_like(p, bool)),
        "with_keyframe_map_scale": depth_metrics(p_map, g, np.ones_like(p, bool)),
        "cpu_seconds": round(stereo_cpu, 2),
        "confident_share_mean": float(np.mean(confident_share)),
        "confident_share_min": float(np.min(confident_share)),
        "seconds": round(stereo_seconds, 2),
        "seconds_per_keyframe": round(stereo_seconds / len(views), 3),
        "fit_A_median": float(np.median([r.fit.A for r in stereo])),
        "normals_mean_deg": {k: float(np.nanmean([s[k] for s in normal_stats])) for k in normal_stats[0]},
        "per_keyframe": per_kf,
    }

    # simulated monocular network through the stage's scale recovery
    network = SimulatedMonocularNetwork(gt_depth, seed=args.seed)
    predictions = network.estimate(views)
    variants = {}
    for model in ("reciprocal", "affine-disparity"):
        for loss in ("l2", "huber", "trimmed"):
            for normalise in (True, False):
                vconf = replace(DepthConfig(), scale_model=model, scale_loss=loss, normalise_disparity=normalise)
                scale_errors, map_errors, metrics = [], [], []
                for k, prediction in enumerate(predictions):
                    frame = int(views.frame_indices[k])
                    disparity, fit = fit_disparity(prediction, network.output, views.sparse_uv[k],
                                                   views.sparse_depth[k], views.mask, vconf)
                    depth_mm = apply_scale(disparity, fit.A, fit.B, model) * slam_to_mm
                    ok = fov[frame] & (depth_mm > 0)
                    ratio = depth_mm[ok] / gt_depth[frame][ok]
                    scale_errors.append(abs(float(np.median(ratio)) - 1.0) if ratio.size else float("inf"))
                    map_errors.append(abs(float(np.median(ratio)) * map_scale[frame] / slam_to_mm - 1.0)
                                      if ratio.size else float("inf"))
                    metrics.append(depth_metrics(depth_mm, gt_depth[frame], fov[frame]))
                key = f"{model}/{loss}/{'normalised' if normalise else 'raw'}"
                variants[key] = {
                    "scale_error_vs_keyframe_map_max": float(np.max(map_errors)),
                    "scale_error_vs_keyframe_map_median": float(np.median(map_errors)),
                    "keyframes_within_2pct_of_map_scale": float(np.mean(np.array(map_errors) <= 0.02)),
                    "scale_error_max": float(np.max(scale_errors)),
                    "scale_error_median": float(np.median(scale_errors)),
                    "keyframes_within_2pct": float(np.mean(np.array(scale_errors) <= 0.02)),
                    "abs_rel": float(np.nanmean([m["abs_rel"] for m in metrics])),
                    "rmse_mm": float(np.nanmean([m["rmse_mm"] for m in metrics])),
                    "delta_1_25": float(np.nanmean([m["delta_1_25"] for m in metrics])),
                }
    default = DepthConfig()
    default_key = f"{default.scale_model}/{default.scale_loss}/{'normalised' if default.normalise_disparity else 'raw'}"
    network_results = compute_depth(views, _Replay(network.name, predictions), default)
    net_normals = [normals_errors(r.depth, gt_normals[r.frame], camera, fov[r.frame] & (r.depth > 0))
                   for r in network_results]
    result["simulated_network"] = {
        "label": "SIMULATED monocular network (benchmark only; not a real model)",
        "default_variant": default_key,
        "variants": variants,
        "normals_mean_deg": {k: float(np.nanmean([s[k] for s in net_normals])) for k in net_normals[0]},
    }
    gt_normal_stats = [normals_errors(gt_depth[f], gt_normals[f], camera, fov[f]) for f in gt_depth]
    result["normals_on_gt_depth_mean_deg"] = {k: float(np.nanmean([s[k] for s in gt_normal_stats]))
                                              for k in gt_normal_stats[0]}
    return result


class _Replay:
    """Hands precomputed predictions to the stage's ``compute_depth`` (same interface as an estimator)."""

    output = "disparity"

    def __init__(self, name: str, predictions: list[DepthPrediction]) -> None:
        self.name = name
        self.predictions = predictions

    def estimate(self, views: KeyframeViews) -> list[DepthPrediction]:
        return self.predictions


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--motions", nargs="+", default=list(MOTIONS), choices=MOTIONS, help="phantom motion types")
    parser.add_argument("--frames", type=int, default=120, help="frames per phantom clip (default 120)")
    parser.add_argument("--width", type=int, default=384, help="phantom width (default 384)")
    parser.add_argument("--height", type=int, default=320, help="phantom height (default 320)")
    parser.add_argument("--seed", type=int, default=0, help="phantom and simulation seed")
    parser.add_argument("--texture", default="none", choices=("none", "fine"), help="phantom tissue detail")
    parser.add_argument("--gt-poses", action="store_true",
                        help="use GT poses scaled by a known factor instead of running ingest + SLAM")
    parser.add_argument("--keyframe-step", type=int, default=4, help="GT-pose mode: every N-th frame is a keyframe")
    parser.add_argument("--workdir", default=None, help="keep phantoms and runs here (default: a temp folder)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.gt_poses:
        try:
            import arthrosplat.ingest.stage  # noqa: F401
            import arthrosplat.slam.stage  # noqa: F401
        except ImportError as exc:
            log.warning("SLAM is not available (%s); using GT poses scaled by %.2f", exc, KNOWN_SCALE)
            args.gt_poses = True
    results = {
        "benchmark": "depth",
        "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs (shared; timings are noisy)",
        "python": sys.version.split()[0],
        "settings": {k: v for k, v in vars(args).items() if k not in ("json", "workdir")},
        "goals": {"stereo_abs_rel_max": 0.05, "stereo_confident_share_min": 0.7, "fov_coverage_min": 0.8,
                  "network_scale_error_max": 0.02, "d2nt_better_than_finite_differences": True},
        "motions": {},
    }
    with tempfile.TemporaryDirectory(prefix="arthrosplat-depth-bench-") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        for motion in args.motions:
            log.info("motion %s", motion)
            results["motions"][motion] = run_motion(motion, args, workdir)
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    for motion, r in results["motions"].items():
        s = r["stereo"]
        net = r["simulated_network"]["variants"][r["simulated_network"]["default_variant"]]
        print(f"{motion:7s} coverage {s['fov_coverage']:.3f} (measured {s['fov_coverage_measured']:.3f}, AbsRel "
              f"{s['abs_rel_measured']:.4f}) | by band (mm: coverage, AbsRel, median signed) "
              + "; ".join(f"{b['band_mm'][0]:.0f}-{b['band_mm'][1]}: {b['coverage']:.2f} {b['abs_rel']:.3f} "
                          f"{b['median_signed_rel']:+.3f}" for b in s["by_depth_band"]))
        for key in ("pairs", "pairs_measured_only"):
            q = s[key]
            print(f"{motion:7s} {key}: {q['mean_mm']:.2f} ± {q['std_mm']:.2f} mm, median {q['median_mm']:.2f}, p95 "
                  f"{q['p95_mm']:.2f}, >3 mm {q['over_3mm']:.3f}, signed {q['signed_mean_mm']:+.2f}, answered "
                  f"{q['answered']:.3f}; far band " + "; ".join(
                      f"{b['far_band_mm'][0]}-{b['far_band_mm'][1]}: {b['mean_mm']:.2f} ({b['signed_mean_mm']:+.2f})"
                      for b in q["by_far_band"]))
        print(f"{motion:7s} stereo AbsRel {s['abs_rel']:.4f} RMSE {s['rmse_mm']:.3f} mm δ {s['delta_1_25']:.3f} "
              f"confident {s['confident_share_mean']:.2f} ({s['seconds']:.1f} s) | simulated network "
              f"scale err max {net['scale_error_max']:.4f} (vs map {net['scale_error_vs_keyframe_map_max']:.4f}) | "
              f"normals on stereo D2NT "
              f"{s['normals_mean_deg']['d2nt']:.1f}° FD {s['normals_mean_deg']['finite_differences']:.1f}°")
    return 0


if __name__ == "__main__":
    sys.exit(main())
