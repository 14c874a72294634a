"""Geometric accuracy: distances from the aligned reconstruction to the GT surface, in mm.

Accuracy (the paper's RMSE and one-sided Hausdorff) is measured from every reconstructed point to
its closest point on the GT *mesh* (exact point-to-triangle distance, not to surface samples as the
authors did, so the figure has no sampling floor). Completeness and the symmetric Hausdorff
distance need the other direction, from the GT surface to the reconstruction; only the GT
surface the camera saw counts there (samples back-projected from the GT depth of the evaluated
frames), since nothing can reconstruct what was never in view.

:func:`evaluate_geometry` is the stage's geometry part: those distances for an aligned cloud, with
the error PLY and histogram it writes into ``RUN/eval/``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from arthrosplat.extras import optional_imports

if TYPE_CHECKING:
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.ground_truth import GroundTruth


def sample_surface(mesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points ``[count, 3]`` drawn uniformly by area on a trimesh ``mesh`` (seeded)."""
    import trimesh

    points, _ = trimesh.sample.sample_surface(mesh, int(count), seed=seed)
    return np.asarray(points, dtype=np.float64)


def sample_surface_with_normals(mesh, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform samples on ``mesh``: points ``[count, 3]`` and their faces' unit normals
    ``[count, 3]``."""
    import trimesh

    points, faces = trimesh.sample.sample_surface(mesh, int(count), seed=seed)
    return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[faces], dtype=np.float64)


def point_to_mesh_distances(points: np.ndarray, mesh, chunk: int = 20000) -> np.ndarray:
    """Exact unsigned distance ``[N]`` from each of ``points [N, 3]`` to the closest point of ``mesh``.

    Uses trimesh's closest-point query (R-tree candidates, exact point–triangle distance); chunked
    so that memory stays bounded for large clouds.
    """
    import trimesh

    points = np.asarray(points, dtype=np.float64)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        _, distance, _ = trimesh.proximity.closest_point(mesh, points[start : start + chunk])
        out[start : start + chunk] = distance
    return out


def nearest_distances(points: np.ndarray, reference: np.ndarray | cKDTree) -> np.ndarray:
    """Distance ``[N]`` from each of ``points [N, 3]`` to its nearest neighbour in ``reference [M, 3]``."""
    tree = reference if isinstance(reference, cKDTree) else cKDTree(np.asarray(reference, dtype=np.float64))
    distances, _ = tree.query(np.asarray(points, dtype=np.float64), workers=-1)
    return distances


def hausdorff_one_sided(a: np.ndarray, b: np.ndarray) -> float:
    """``max_{x∈a} min_{y∈b} |x − y|`` for point sets ``a [N, 3]``, ``b [M, 3]``."""
    return float(nearest_distances(a, b).max())


def hausdorff_symmetric(a: np.ndarray, b: np.ndarray) -> float:
    """``max(h(a, b), h(b, a))``, the Hausdorff distance of two point sets."""
    return max(hausdorff_one_sided(a, b), hausdorff_one_sided(b, a))


@dataclass(frozen=True)
class SurfaceErrors:
    """Distances in mm: ``to_gt [N]`` per reconstructed point; ``to_recon [M]`` per seen-GT sample."""

    to_gt: np.ndarray
    to_recon: np.ndarray | None

    def summary(self, completeness_mm: float = 2.0) -> dict[str, float]:
        """Flat metrics: RMSE, mean, median, 90th percentile, one-sided and symmetric Hausdorff, completeness."""
        d = self.to_gt
        stats = {
            "rmse_mm": float(np.sqrt(np.mean(d**2))),
            "mean_mm": float(np.mean(d)),
            "median_mm": float(np.median(d)),
            "p90_mm": float(np.percentile(d, 90)),
            "hausdorff_mm": float(d.max()),
            "recon_points": int(len(d)),
        }
        if self.to_recon is not None and len(self.to_recon):
            stats["hausdorff_sym_mm"] = float(max(d.max(), self.to_recon.max()))
            stats["completeness_mean_mm"] = float(np.mean(self.to_recon))
            stats[f"completeness_pct_{completeness_mm:g}mm"] = float(100.0 * np.mean(self.to_recon <= completeness_mm))
        return stats


def surface_errors(points_gt_frame: np.ndarray, mesh, seen_gt_points: np.ndarray | None = None) -> SurfaceErrors:
    """Distances between an aligned cloud ``[N, 3]`` (mm, GT frame) and the GT ``mesh``.

    ``seen_gt_points [M, 3]``: samples of the GT surface in view (see :func:`seen_surface_samples`);
    without them only the reconstruction → GT direction is computed.
    """
    to_gt = point_to_mesh_distances(points_gt_frame, mesh)
    to_recon = None if seen_gt_points is None else nearest_distances(seen_gt_points, points_gt_frame)
    return SurfaceErrors(to_gt, to_recon)


def seen_surface_samples(
    depths: list[np.ndarray], K: np.ndarray, T_world_cam: np.ndarray, count: int, seed: int = 0
) -> np.ndarray:
    """Points of the GT surface in view of the given frames, ``[≤count, 3]`` (GT world, mm).

    Args:
        depths: per frame a GT z-depth map ``[H, W]`` (mm, 0 where there is no surface).
        K: ``[3, 3]`` intrinsics of those maps (pixel centres at +0.5).
        T_world_cam: ``[F, 4, 4]`` GT camera→world poses of the same frames.
        count: total number of samples, drawn uniformly over all valid pixels of all frames.
    """
    from arthrosplat.geometry import transform_points, unproject_depth

    rng = np.random.default_rng(seed)
    valid_counts = np.array([int(np.count_nonzero(d > 0)) for d in depths])
    total = int(valid_counts.sum())
    if total == 0:
        return np.zeros((0, 3))
    picks = np.sort(rng.choice(total, size=min(count, total), replace=False))
    offsets = np.concatenate([[0], np.cumsum(valid_counts)])
    chunks = []
    for f, depth in enumerate(depths):
        here = picks[(picks >= offsets[f]) & (picks < offsets[f + 1])] - offsets[f]
        if len(here) == 0:
            continue
        cam = unproject_depth(K, depth)[depth > 0][here]
        chunks.append(transform_points(T_world_cam[f], cam))
    return np.concatenate(chunks, axis=0)


def error_colors(errors_mm: np.ndarray, max_mm: float) -> np.ndarray:
    """Turbo colours ``[N, 3]`` uint8 for errors, saturating at ``max_mm``."""
    with optional_imports("error colouring"):
        from matplotlib import colormaps

    t = np.clip(np.asarray(errors_mm, dtype=np.float64) / max(max_mm, 1e-12), 0.0, 1.0)
    return (colormaps["turbo"](t)[:, :3] * 255.0 + 0.5).astype(np.uint8)


def write_error_ply(path: str | Path, points: np.ndarray, errors_mm: np.ndarray, max_mm: float) -> None:
    """Write ``points [N, 3]`` (mm) coloured by error (turbo, saturating at ``max_mm``) with an
    ``error_mm`` property."""
    from plyfile import PlyData, PlyElement

    from arthrosplat.io import atomic_path

    colors = error_colors(errors_mm, max_mm)
    vertex = np.empty(
        len(points),
        dtype=[
            ("x", "f4"),
            ("y", "f4"),
            ("z", "f4"),
            ("red", "u1"),
            ("green", "u1"),
            ("blue", "u1"),
            ("error_mm", "f4"),
        ],
    )
    vertex["x"], vertex["y"], vertex["z"] = np.asarray(points, dtype=np.float32).T
    vertex["red"], vertex["green"], vertex["blue"] = colors.T
    vertex["error_mm"] = errors_mm
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], byte_order="<").write(str(tmp))


def plot_error_histogram(path: str | Path, errors_mm: np.ndarray, title: str = "reconstruction → GT surface") -> None:
    """Histogram PNG of per-point errors (mm) with RMSE, median and the one-sided Hausdorff marked."""
    from arthrosplat.evaluate.plots import new_figure, save_figure

    errors_mm = np.asarray(errors_mm, dtype=np.float64)
    fig, ax = new_figure()
    upper = float(np.percentile(errors_mm, 99.5)) if len(errors_mm) else 1.0
    ax.hist(np.clip(errors_mm, 0, upper), bins=60, color="#4c72b0")
    rmse = float(np.sqrt(np.mean(errors_mm**2)))
    for value, label, style in (
        (rmse, f"RMSE {rmse:.2f} mm", "-"),
        (float(np.median(errors_mm)), f"median {np.median(errors_mm):.2f} mm", "--"),
    ):
        ax.axvline(value, color="k", linestyle=style, label=label)
    ax.set_xlabel(
        f"distance to GT surface (mm), clipped at the 99.5th percentile ({upper:.2f}); max {errors_mm.max():.2f}"
    )
    ax.set_ylabel("points")
    ax.set_title(title)
    ax.legend()
    save_figure(fig, path)


# --- the stage's geometry part -------------------------------------------------------------------


def seen_gt_samples(gt: GroundTruth, frames: list[int], conf: EvaluateConfig) -> np.ndarray | None:
    """``[S, 3]`` samples of the GT surface in view of ``frames`` (GT depth + GT poses), or ``None``."""
    if gt.camera is None or not frames:
        return None
    usable = [(f, d) for f in frames if (d := gt.depth(f)) is not None]
    if not usable:
        return None
    return seen_surface_samples(
        [d for _, d in usable], gt.camera.K, np.stack([gt.poses[f] for f, _ in usable]), conf.seen_samples, conf.seed
    )


def evaluate_geometry(
    cloud_gt: np.ndarray,
    gt: GroundTruth,
    seen: np.ndarray | None,
    conf: EvaluateConfig,
    eval_dir: Path,
    notes: list[str],
) -> dict[str, float]:
    """Surface distances of the aligned cloud ``[N, 3]`` (mm); error PLY and histogram into ``eval_dir``."""
    if seen is None:
        notes.append("geometry: no GT depth of the registered frames, so no completeness / symmetric Hausdorff")
    errors = surface_errors(cloud_gt, gt.mesh, seen)
    stats = errors.summary(conf.completeness_mm)
    saturate = max(float(np.percentile(errors.to_gt, 95)), 1e-6)
    write_error_ply(eval_dir / "error_cloud.ply", cloud_gt, errors.to_gt, saturate)
    plot_error_histogram(eval_dir / "error_histogram.png", errors.to_gt)
    return stats
