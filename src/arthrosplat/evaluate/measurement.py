"""The paper's measurement protocol: random pixel pairs, our 3D distance against the GT one.

For each pair the two pixels lie in the same registered frame, inside the field of view. The GT
distance is between the surface points those pixels see in the GT mesh (a ray cast from the GT
camera pose); ours comes from a ``measure(frame, uv1, uv2)`` callable — the AR measurement tool
on the reconstruction — whose points are mapped into millimetres with the evaluation's Sim(3).

Pixel coordinates are continuous (a pixel's centre at +0.5, ``docs/conventions.md``) in the
resolution of the GT images, which is the input's own resolution.

:func:`evaluate_measurement` is the stage's measurement part, with any tool's ``measure`` as our
side (the stage passes the AR session's ``measure_points``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from arthrosplat.errors import ArthrosplatError
from arthrosplat.evaluate.align import Similarity
from arthrosplat.io import write_json

if TYPE_CHECKING:
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.ground_truth import GroundTruth

MeasureFn = Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``measure(frame, uv1 [P, 2], uv2 [P, 2]) -> (p1 [P, 3], p2 [P, 3])``: the 3D points (run world frame,
run units) the tool picks at those pixels of input frame ``frame``; ``nan`` rows where it finds no surface."""


@dataclass(frozen=True)
class PixelPairs:
    """``frame [P]`` int64 input frame indices; ``uv1``, ``uv2`` ``[P, 2]`` float64 pixel positions."""

    frame: np.ndarray
    uv1: np.ndarray
    uv2: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)


def sample_pixel_pairs(
    frames: np.ndarray, fov_mask: np.ndarray, count: int, seed: int = 0, min_separation_px: float = 1.0
) -> PixelPairs:
    """``count`` random pairs: a random frame from ``frames``, two distinct random pixels inside ``fov_mask``.

    Args:
        frames: ``[F]`` candidate input frame indices (the registered ones).
        fov_mask: ``[H, W]`` bool, True inside the field of view.
        min_separation_px: pairs closer than this (pixels) are redrawn.
    """
    rng = np.random.default_rng(seed)
    rows, cols = np.nonzero(np.asarray(fov_mask, dtype=bool))
    if len(rows) < 2 or len(frames) == 0:
        raise ValueError("need at least one frame and two pixels inside the field of view")
    centres = np.stack([cols, rows], axis=1).astype(np.float64) + 0.5
    chosen_frames: list[np.ndarray] = []
    uv1: list[np.ndarray] = []
    uv2: list[np.ndarray] = []
    while sum(len(f) for f in chosen_frames) < count:
        need = count - sum(len(f) for f in chosen_frames)
        a = centres[rng.integers(0, len(centres), need)]
        b = centres[rng.integers(0, len(centres), need)]
        ok = np.linalg.norm(a - b, axis=1) >= max(min_separation_px, 1e-9)
        chosen_frames.append(np.asarray(frames)[rng.integers(0, len(frames), need)][ok])
        uv1.append(a[ok])
        uv2.append(b[ok])
    return PixelPairs(np.concatenate(chosen_frames).astype(np.int64), np.concatenate(uv1), np.concatenate(uv2))


def pixel_rays(K: np.ndarray, T_world_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rays through pixels ``uv [P, 2]``: origins ``[P, 3]`` and unit directions ``[P, 3]``."""
    uv = np.asarray(uv, dtype=np.float64)
    d_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)
    d_world = d_cam @ T_world_cam[:3, :3].T
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    return np.broadcast_to(T_world_cam[:3, 3], d_world.shape).copy(), d_world


def ray_cast_first_hit(mesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """First intersection ``[P, 3]`` of each ray with ``mesh`` (embree when installed); ``nan`` on a miss."""
    hits = np.full(origins.shape, np.nan)
    locations, index_ray, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    hits[index_ray] = locations
    return hits


def gt_surface_points(mesh, K: np.ndarray, T_world_cam: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The GT surface points ``[P, 3]`` (mm) seen at pixels ``uv [P, 2]`` from GT pose ``T_world_cam [4, 4]``."""
    origins, directions = pixel_rays(K, T_world_cam, uv)
    return ray_cast_first_hit(mesh, origins, directions)


def gt_pair_points(
    mesh, K: np.ndarray, gt_poses: dict[int, np.ndarray], pairs: PixelPairs
) -> tuple[np.ndarray, np.ndarray]:
    """GT surface points ``(g1 [P, 3], g2 [P, 3])`` of every pair, ray cast frame by frame."""
    g1 = np.full((len(pairs), 3), np.nan)
    g2 = np.full((len(pairs), 3), np.nan)
    for frame in np.unique(pairs.frame):
        rows = np.nonzero(pairs.frame == frame)[0]
        hits = gt_surface_points(mesh, K, gt_poses[int(frame)], np.concatenate([pairs.uv1[rows], pairs.uv2[rows]]))
        g1[rows], g2[rows] = hits[: len(rows)], hits[len(rows) :]
    return g1, g2


def measured_pair_points(measure: MeasureFn, pairs: PixelPairs) -> tuple[np.ndarray, np.ndarray]:
    """Our points ``(p1 [P, 3], p2 [P, 3])`` (run frame) from ``measure``, called once per frame."""
    p1 = np.full((len(pairs), 3), np.nan)
    p2 = np.full((len(pairs), 3), np.nan)
    for frame in np.unique(pairs.frame):
        rows = np.nonzero(pairs.frame == frame)[0]
        a, b = measure(int(frame), pairs.uv1[rows], pairs.uv2[rows])
        p1[rows], p2[rows] = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return p1, p2


DEPTH_BANDS_MM = (0.0, 15.0, 20.0, 30.0, 40.0, 60.0, np.inf)
"""Edges of the depth bands (GT z-depth of a pair's farther point, mm) the tail is reported by."""


def pair_far_depth(gt_poses: dict[int, np.ndarray], pairs: PixelPairs, g1: np.ndarray, g2: np.ndarray) -> np.ndarray:
    """GT z-depth ``[P]`` (mm) of the farther point of each pair in its frame's GT camera (nan on a miss)."""
    depth = np.full(len(pairs), np.nan)
    for frame in np.unique(pairs.frame):
        rows = np.nonzero(pairs.frame == frame)[0]
        T = np.linalg.inv(gt_poses[int(frame)])
        z1 = g1[rows] @ T[2, :3] + T[2, 3]
        z2 = g2[rows] @ T[2, :3] + T[2, 3]
        depth[rows] = np.maximum(z1, z2)
    return depth


@dataclass(frozen=True)
class MeasurementResult:
    """Per answered pair (mm): ``gt`` and ``measured`` distances, the 3D error of each picked point,
    and the GT ``far_depth`` of the pair's farther point (empty when unknown). ``requested``: pairs
    asked; ``refused``: pairs with a GT surface at both pixels that our tool declined to measure."""

    gt: np.ndarray
    measured: np.ndarray
    point_error: np.ndarray
    requested: int
    refused: int = 0
    far_depth: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def error(self) -> np.ndarray:
        """``|measured − gt|`` per pair, mm."""
        return np.abs(self.measured - self.gt)

    def summary(self) -> dict[str, float]:
        """The protocol's figures: error statistics of the answered pairs, their tail (p95, share
        over 2 and 3 mm, by depth band) and the share of refusals among the measurable pairs."""
        e = self.error
        measurable = len(e) + self.refused
        share = {
            "measure_refused_share": float(self.refused / measurable) if measurable else float("nan"),
            "measure_pairs_refused": int(self.refused),
        }
        if len(e) == 0:
            return {"measure_pairs": 0, "measure_pairs_requested": self.requested, **share}
        out = {
            "measure_err_mm_mean": float(np.mean(e)),
            "measure_err_mm_std": float(np.std(e)),
            "measure_err_mm_median": float(np.median(e)),
            "measure_err_mm_p95": float(np.percentile(e, 95)),
            "measure_share_over_2mm": float(np.mean(e > 2.0)),
            "measure_share_over_3mm": float(np.mean(e > 3.0)),
            "measure_signed_err_mm_mean": float(np.mean(self.measured - self.gt)),
            "measure_rel_err_pct_median": float(100.0 * np.median(e / np.maximum(self.gt, 1e-9))),
            "measure_point_err_mm_median": float(np.median(self.point_error)),
            "measure_gt_mm_mean": float(np.mean(self.gt)),
            "measure_pairs": int(len(e)),
            "measure_pairs_requested": int(self.requested),
            **share,
        }
        if len(self.far_depth) == len(e):
            out.update(self.by_depth())
        return out

    def by_depth(self) -> dict[str, float]:
        """Error of the answered pairs per band of ``DEPTH_BANDS_MM`` (the farther point's GT depth),
        as flat metrics ``measure_{pairs,err_mm_mean,err_mm_median,signed_err_mm_mean,share_over_3mm}_depth_LO_HI``."""
        e, signed = self.error, self.measured - self.gt
        out: dict[str, float] = {}
        for low, high in zip(DEPTH_BANDS_MM[:-1], DEPTH_BANDS_MM[1:]):
            inside = (self.far_depth >= low) & (self.far_depth < high)
            if not inside.any():
                continue
            band = f"depth_{low:.0f}_{high:.0f}" if np.isfinite(high) else f"depth_{low:.0f}_up"
            out[f"measure_pairs_{band}"] = int(inside.sum())
            out[f"measure_err_mm_mean_{band}"] = float(np.mean(e[inside]))
            out[f"measure_err_mm_median_{band}"] = float(np.median(e[inside]))
            out[f"measure_signed_err_mm_mean_{band}"] = float(np.mean(signed[inside]))
            out[f"measure_share_over_3mm_{band}"] = float(np.mean(e[inside] > 3.0))
        return out


def compare_pairs(
    g1: np.ndarray,
    g2: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray,
    alignment: Similarity,
    far_depth: np.ndarray | None = None,
) -> MeasurementResult:
    """Errors of our pairs ``p1, p2 [P, 3]`` (run frame) against the GT pairs ``g1, g2 [P, 3]`` (mm).

    Pairs where either side found no surface (``nan``) are left out; ``requested`` keeps the count,
    and ``refused`` counts the pairs with a GT surface at both pixels that our side left out.
    ``far_depth [P]``: the GT depth of each pair's farther point (``pair_far_depth``), for the bands.
    """
    q1, q2 = alignment.apply(p1), alignment.apply(p2)
    gt_ok = np.all(np.isfinite(np.concatenate([g1, g2], axis=1)), axis=1)
    valid = gt_ok & np.all(np.isfinite(np.concatenate([q1, q2], axis=1)), axis=1)
    gt = np.linalg.norm(g1[valid] - g2[valid], axis=1)
    measured = np.linalg.norm(q1[valid] - q2[valid], axis=1)
    point_error = np.concatenate(
        [np.linalg.norm(q1[valid] - g1[valid], axis=1), np.linalg.norm(q2[valid] - g2[valid], axis=1)]
    )
    depth = np.zeros(0) if far_depth is None else np.asarray(far_depth, dtype=np.float64)[valid]
    return MeasurementResult(gt, measured, point_error, int(len(g1)), int(np.sum(gt_ok & ~valid)), depth)


def plot_measurements(path: str | Path, results: dict[str, MeasurementResult]) -> None:
    """The paper's Fig. 3 layout: (a) measured vs GT distance distributions, (b) violin, (c) box plot of errors.

    ``results``: one entry per trial or method (the label on the x axis).
    """
    from arthrosplat.evaluate.plots import new_figure, save_figure

    labels = [label for label, r in results.items() if len(r.gt)]
    fig, (ax_dist, ax_violin, ax_box) = new_figure(ncols=3, width=4.8, height=4.0)
    for label in labels:
        r = results[label]
        bins = np.linspace(0, max(r.gt.max(), r.measured.max()) * 1.05, 30)
        prefix = f"{label}: " if len(labels) > 1 else ""
        ax_dist.hist(r.gt, bins=bins, alpha=0.5, label=f"{prefix}ground truth")
        ax_dist.hist(r.measured, bins=bins, alpha=0.5, label=f"{prefix}ours")
    ax_dist.set_xlabel("distance (mm)")
    ax_dist.set_ylabel("pairs")
    ax_dist.set_title("(a) measured vs GT distance")
    ax_dist.legend(fontsize="small")
    errors = [results[label].error for label in labels]
    if errors:
        ax_violin.violinplot(errors, showmedians=True)
        ax_box.boxplot(errors, showfliers=True)
    for ax, title in ((ax_violin, "(b) error distribution"), (ax_box, "(c) error statistics")):
        ax.set_xticks(np.arange(1, len(labels) + 1), labels)
        ax.set_ylabel("|measured − GT| (mm)")
        ax.set_title(title)
    save_figure(fig, path)


# --- the stage's measurement part ----------------------------------------------------------------


def evaluate_measurement(
    measure: MeasureFn, gt: GroundTruth, frames: np.ndarray, alignment: Similarity, conf: EvaluateConfig, eval_dir: Path
) -> dict[str, float]:
    """The pixel-pair protocol with ``measure`` as our side (pixels in GT resolution = input resolution)."""
    if gt.camera is None:
        raise ArthrosplatError(f"{gt.root}: no camera.json beside the GT; the pixel pairs cannot be ray cast")
    fov = gt.fov_mask if gt.fov_mask is not None else np.ones((gt.camera.height, gt.camera.width), bool)
    pairs = sample_pixel_pairs(frames, fov, conf.pairs, seed=conf.seed)
    g1, g2 = gt_pair_points(gt.mesh, gt.camera.K, gt.poses, pairs)
    p1, p2 = measured_pair_points(measure, pairs)
    result = compare_pairs(g1, g2, p1, p2, alignment, pair_far_depth(gt.poses, pairs, g1, g2))
    plot_measurements(eval_dir / "measurement.png", {"ours": result})

    def finite_or_none(values: np.ndarray) -> list[float | None]:
        return [float(v) if np.isfinite(v) else None for v in values]

    write_json(
        eval_dir / "measurement_pairs.json",
        {
            "unit": "mm",
            "frame": pairs.frame,
            "uv1": pairs.uv1,
            "uv2": pairs.uv2,
            "gt_mm": finite_or_none(np.linalg.norm(g1 - g2, axis=1)),
            "measured_mm": finite_or_none(alignment.scale * np.linalg.norm(p1 - p2, axis=1)),
        },
    )
    return result.summary()
