"""The relief at its source (issue 26): keyframe pose-and-depth refinement, before and after.

For each trial (a finished run folder with ``slam`` and ``depth`` and its phantom), the keyframes
are refined by :func:`arthrosplat.depth.refine.refine_keyframes` and scored against GT before
and after, on two pseudo depths:

- ``stereo``: the run's own depth stage output (``RUN/depth/``, swept with the SLAM poses);
- ``network``: the SIMULATED monocular network of ``benchmarks/depth.py`` (benchmark only, not a
  real model: GT inverse depth warped ±4 %, 1 % noise, an unknown affine per frame, dark cavities
  wrong), scaled by the stage's own fit to the SLAM points — a depth independent of the poses,
  as Depth Anything's would be.

Scored (``--trial LABEL RUN PHANTOM``, repeatable):

- ATE RMSE (mm) of the keyframe positions after a Sim(3) (Umeyama) onto GT, and the mean
  relative rotation error between consecutive keyframes (degrees);
- the pseudo depth by GT depth band (the bands of ``evaluate``'s measurement tables) at the
  evaluation's scale (that Sim(3)'s) and at each keyframe's own scale (median GT / depth):
  coverage, signed median relative error, signed mean error (mm), AbsRel;
- ``after_depth_only``: the corrected depth with the SLAM poses unchanged (what the depth stage
  alone can apply without rewriting SLAM's artefacts);
- the random-pairs protocol on the pseudo depth (200 pairs per keyframe, both pixels with depth,
  3-D distance against GT's): mean ± std, p95, signed mean, by the far point's depth band.

Usage: ``python benchmarks/relief.py --trial far RUN PHANTOM [--trial ...] --json OUT.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

BANDS_MM = ((0.0, 15.0), (15.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, 60.0), (60.0, np.inf))


def band_name(low: float, high: float) -> str:
    return f"< {low + high:g}" if low == 0 else (f"> {low:g}" if np.isinf(high) else f"{low:g}-{high:g}")


def pose_scores(T_kf: np.ndarray, frames: np.ndarray, gt_indices: np.ndarray, T_gt: np.ndarray) -> dict:
    """ATE RMSE (mm) of keyframe positions after a Sim(3) onto GT, and the relative rotation error
    between consecutive keyframes (degrees, mean; independent of the alignment)."""
    from arthrosplat.evaluate.align import sim3_from_trajectories

    sim, _ = sim3_from_trajectories(frames, T_kf, gt_indices, T_gt)
    rows = np.searchsorted(gt_indices, frames)
    aligned = sim.apply_poses(T_kf)
    err = np.linalg.norm(aligned[:, :3, 3] - T_gt[rows, :3, 3], axis=1)
    R, G = T_kf[:, :3, :3], T_gt[rows, :3, :3]
    rel_est = np.einsum("kba,kbc->kac", R[:-1], R[1:])  # R_k^T R_k+1
    rel_gt = np.einsum("kba,kbc->kac", G[:-1], G[1:])
    Rd = np.einsum("kba,kbc->kac", rel_est, rel_gt)
    angle = np.degrees(np.arccos(np.clip((np.trace(Rd, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"ate_rmse_mm": float(np.sqrt(np.mean(err**2))),
            "relative_rotation_err_deg_mean": float(angle.mean()) if angle.size else float("nan"),
            "sim3_scale": float(sim.scale)}


def band_rows(pred_mm: list[np.ndarray], gt_mm: list[np.ndarray], fov: list[np.ndarray]) -> list[dict]:
    p = np.concatenate([x[m] for x, m in zip(pred_mm, fov)]).astype(np.float64)
    g = np.concatenate([x[m] for x, m in zip(gt_mm, fov)]).astype(np.float64)
    rows = []
    for low, high in BANDS_MM:
        band = (g >= low) & (g < high)
        has = band & (p > 0)
        if not has.any():
            continue
        rel = p[has] / g[has] - 1.0
        rows.append({"band_mm": band_name(low, high), "pixels": int(band.sum()),
                     "coverage": float(has.sum() / band.sum()),
                     "median_signed_rel": float(np.median(rel)), "signed_mean_mm": float(np.mean(p[has] - g[has])),
                     "abs_rel": float(np.mean(np.abs(rel)))})
    return rows


def pairs(pred_mm: list[np.ndarray], gt_mm: list[np.ndarray], fov: list[np.ndarray], K: np.ndarray,
          per_frame: int = 200, seed: int = 0) -> dict:
    """Random pixel pairs on the pseudo depth: |3-D distance − GT's| (mm), by the far point's band."""
    from arthrosplat.geometry import unproject_depth

    rng = np.random.default_rng(seed)
    errs, signed, far, asked = [], [], [], 0
    for p, g, m in zip(pred_mm, gt_mm, fov):
        rr, cc = np.nonzero(m)
        pick = rng.integers(0, rr.size, (per_frame, 2))
        asked += per_frame
        P, G = unproject_depth(K, p.astype(np.float64)), unproject_depth(K, g.astype(np.float64))
        a, b = (rr[pick[:, 0]], cc[pick[:, 0]]), (rr[pick[:, 1]], cc[pick[:, 1]])
        ok = (p[a] > 0) & (p[b] > 0)
        d = np.linalg.norm(P[a] - P[b], axis=1)[ok] - np.linalg.norm(G[a] - G[b], axis=1)[ok]
        errs.append(np.abs(d))
        signed.append(d)
        far.append(np.maximum(g[a], g[b])[ok])
    e, s, f = np.concatenate(errs), np.concatenate(signed), np.concatenate(far)
    by_band = [{"band_mm": band_name(lo, hi), "pairs": int(sel.sum()), "mean_mm": float(e[sel].mean()),
                "signed_mean_mm": float(s[sel].mean())}
               for lo, hi in BANDS_MM if (sel := (f >= lo) & (f < hi)).any()]
    return {"answered": float(e.size / max(asked, 1)), "mean_mm": float(e.mean()), "std_mm": float(e.std()),
            "median_mm": float(np.median(e)), "p95_mm": float(np.percentile(e, 95)),
            "signed_mean_mm": float(s.mean()), "by_far_band": by_band}


def scores(T_kf, depth, frames, gt_indices, T_gt, gt_depth, mask, K) -> dict:
    """Everything scored for one set of keyframe poses and depth maps (SLAM units)."""
    poses = pose_scores(T_kf, frames, gt_indices, T_gt)
    fov = [mask & (g > 0) for g in gt_depth]
    at_sim3 = [d * poses["sim3_scale"] for d in depth]
    own = []
    for d, g, m in zip(depth, gt_depth, fov):
        ok = m & (d > 0)
        own.append(d * (float(np.median(g[ok] / d[ok])) if ok.any() else poses["sim3_scale"]))
    ok_all = [m & (d > 0) for d, m in zip(at_sim3, fov)]
    rel = np.concatenate([np.abs(d[o] / g[o] - 1) for d, g, o in zip(at_sim3, gt_depth, ok_all)])
    return {**poses,
            "fov_coverage": float(sum(o.sum() for o in ok_all) / sum(m.sum() for m in fov)),
            "abs_rel": float(rel.mean()), "abs_rel_median": float(np.median(rel)),
            "coverage_at_abs_rel_0_05": float(np.sum(rel <= 0.05) / sum(m.sum() for m in fov)),
            "by_depth_band": band_rows(at_sim3, gt_depth, fov),
            "by_depth_band_own_scale": band_rows(own, gt_depth, fov),
            "pairs": pairs(at_sim3, gt_depth, fov, K)}


def run_trial(label: str, run: Path, phantom: Path, conf) -> dict:
    from arthrosplat.camera import Camera
    from arthrosplat.depth.refine import refine_keyframes
    from arthrosplat.depth.stage import DepthConfig, compute_depth, load_depth, load_keyframe_views
    from arthrosplat.geometry import read_tum
    from arthrosplat.io import load_npy
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_sparse_map
    from depth import SimulatedMonocularNetwork, _Replay

    paths = RunPaths(run)
    camera = Camera.load(paths.camera)
    smap = load_sparse_map(paths)
    views, _ = load_keyframe_views(paths)
    frames, depth, confidence, _ = load_depth(paths)
    assert np.array_equal(frames, smap.keyframe_indices)
    fps = float(json.loads((phantom / "phantom.json").read_text())["config"]["fps"])
    stamps, T_gt = read_tum(phantom / "gt" / "trajectory.tum")
    gt_indices = np.rint(stamps * fps).astype(np.int64)
    gt_depth = [load_npy(phantom / "gt" / "depth" / f"{int(f):06d}.npy") for f in frames]
    mask = views.mask
    out: dict = {"run": str(run), "phantom": str(phantom), "keyframes": int(len(frames)),
                 "points": int(len(smap.points)), "observations": int(len(smap.obs_point)),
                 "width": camera.width, "height": camera.height}

    network = SimulatedMonocularNetwork({int(f): g for f, g in zip(frames, gt_depth)})
    predictions = network.estimate(views)
    net = compute_depth(views, _Replay(network.name, predictions), DepthConfig())
    inputs = {"stereo": (depth, confidence),
              "network": (np.stack([r.depth for r in net]), np.stack([r.confidence for r in net]))}
    for name, (d, c) in inputs.items():
        before = scores(smap.T_world_cam, d, frames, gt_indices, T_gt, gt_depth, mask, camera.K)
        t0, c0 = time.perf_counter(), time.process_time()
        result = refine_keyframes(camera.K, smap.T_world_cam, d, smap.points, smap.obs_keyframe, smap.obs_point,
                                  smap.obs_uv, confidence=c, conf=conf)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        after = scores(result.T_world_cam, result.apply(d), frames, gt_indices, T_gt, gt_depth, mask, camera.K)
        # what a depth stage can use alone: the corrected depth with the SLAM poses as they were
        depth_only = scores(smap.T_world_cam, result.apply(d), frames, gt_indices, T_gt, gt_depth, mask, camera.K)
        out[name] = {"before": before, "after": after, "after_depth_only": depth_only, "refine": result.to_dict(),
                     "seconds": round(seconds, 2), "cpu_seconds": round(cpu, 2)}
        b, a = before, after
        far_b = next((r for r in b["by_depth_band"] if r["band_mm"] == "40-60"), None)
        far_a = next((r for r in a["by_depth_band"] if r["band_mm"] == "40-60"), None)
        print(f"{label} {name}: ATE {b['ate_rmse_mm']:.3f} -> {a['ate_rmse_mm']:.3f} mm, AbsRel {b['abs_rel']:.4f} "
              f"-> {a['abs_rel']:.4f}, pairs {b['pairs']['mean_mm']:.2f}/{b['pairs']['p95_mm']:.2f} -> "
              f"{a['pairs']['mean_mm']:.2f}/{a['pairs']['p95_mm']:.2f} mm, 40-60 signed "
              f"{far_b and far_b['signed_mean_mm']} -> {far_a and far_a['signed_mean_mm']}, {seconds:.1f} s",
              flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    from arthrosplat.depth.refine import RefineConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trial", nargs=3, action="append", metavar=("LABEL", "RUN", "PHANTOM"), required=True)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--samples", type=int, default=RefineConfig.samples)
    parser.add_argument("--neighbours", type=int, default=RefineConfig.neighbours)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    conf = replace(RefineConfig(), samples=args.samples, neighbours=args.neighbours)
    results = {"config": conf.__dict__, "note": args.note,
               "machine": {"platform": platform.platform(), "python": platform.python_version(),
                           "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())},
               "trials": {}}
    for label, run, phantom in args.trial:
        results["trials"][label] = run_trial(label, Path(run), Path(phantom), conf)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
