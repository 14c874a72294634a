"""Transient content left in the model: opaque Gaussians inside the instrument's swept volume.

A static reconstruction must hold nothing where the phantom's instrument passed (``phantom
--instruments``): its swept volume is the union over frames of the capsules in
``gt/instrument.json`` (world mm). Gaussians are mapped into the GT frame by the Sim(3) of the
run's trajectory onto the GT one (the camera motion fixes the scale; the cloud itself is not
used, so a cloud full of instrument residue cannot bias its own alignment). Where the capsule
reaches the tissue (the shaft's far end near the lens plane), Gaussians within
``surface_clearance_mm`` of the GT surface are anatomy and do not count.

The figure (issue 13's done-when: ≤ 1 %) is ``share`` = opaque Gaussians (opacity > 0.5) inside
the volume / all opaque Gaussians.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from arthrosplat.errors import ArthrosplatError


def distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Smallest distance ``[N]`` from each of ``points [N, 3]`` to the segments ``a[F]``–``b[F]`` (``[F, 3]``)."""
    points = np.asarray(points, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    ab = np.asarray(b, dtype=np.float64) - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        p = points[start : start + chunk, None, :] - a[None]  # [n, F, 3]
        t = np.clip(np.einsum("nfj,fj->nf", p, ab) / ab2, 0.0, 1.0)
        d = p - t[..., None] * ab[None]
        out[start : start + chunk] = np.sqrt(np.einsum("nfj,nfj->nf", d, d).min(axis=1))
    return out


def swept_volume_share(
    means_mm: np.ndarray,
    opacities: np.ndarray,
    tips_mm: np.ndarray,
    bases_mm: np.ndarray,
    radius_mm: float,
    *,
    opacity_threshold: float = 0.5,
    mesh=None,
    surface_clearance_mm: float = 1.0,
) -> dict[str, Any]:
    """How much of a model sits where the instrument was.

    Args:
        means_mm: ``[N, 3]`` Gaussian centres in the GT world frame (mm).
        opacities: ``[N]`` opacities after the sigmoid (0..1).
        tips_mm, bases_mm: ``[F, 3]`` the instrument's axis per frame (GT world, mm); ``radius_mm`` its radius.
        mesh: the GT ``trimesh`` surface, or None: Gaussians within ``surface_clearance_mm`` of it
            are anatomy even inside the capsule.

    Returns:
        ``{"gaussians", "opaque", "inside", "opaque_inside", "share"}`` with ``share`` =
        ``opaque_inside / opaque`` (0 when nothing is opaque), ``inside`` counting every opacity.
    """
    means_mm = np.asarray(means_mm, dtype=np.float64).reshape(-1, 3)
    opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
    if len(means_mm) != len(opacities):
        raise ValueError(f"{len(means_mm)} Gaussian centres but {len(opacities)} opacities")
    inside = distance_to_segments(means_mm, tips_mm, bases_mm) <= radius_mm
    if mesh is not None and inside.any():
        from arthrosplat.evaluate.geometry import point_to_mesh_distances

        rows = np.flatnonzero(inside)
        inside[rows[point_to_mesh_distances(means_mm[rows], mesh) <= surface_clearance_mm]] = False
    opaque = opacities > opacity_threshold
    n_opaque = int(opaque.sum())
    n_in = int((opaque & inside).sum())
    return {
        "gaussians": len(means_mm),
        "opaque": n_opaque,
        "inside": int(inside.sum()),
        "opaque_inside": n_in,
        "share": n_in / n_opaque if n_opaque else 0.0,
        "opacity_threshold": opacity_threshold,
        "surface_clearance_mm": surface_clearance_mm if mesh is not None else None,
    }


def instrument_residue(
    run: str | Path, gt_dir: str | Path, *, opacity_threshold: float = 0.5, surface_clearance_mm: float = 1.0
) -> dict[str, Any]:
    """:func:`swept_volume_share` of a finished run's ``splat/splat.ply`` against a phantom's
    ``gt/`` (``instrument.json``, ``trajectory.tum``, ``mesh.ply``); also the alignment scale."""
    import json

    from arthrosplat.evaluate.align import sim3_from_trajectories
    from arthrosplat.geometry import read_tum
    from arthrosplat.ingest import read_frames_index
    from arthrosplat.phantom import load_gt_mesh
    from arthrosplat.run import RunPaths
    from arthrosplat.slam import load_trajectory
    from arthrosplat.splat.ply import read_gaussian_ply

    paths = RunPaths(Path(run))
    gt_dir = Path(gt_dir)
    record_path = gt_dir / "instrument.json"
    if not record_path.is_file():
        raise ArthrosplatError(f"{record_path} not found: the phantom was rendered without --instruments")
    record = json.loads(record_path.read_text())
    tips = np.array([row["tip"] for row in record["frames"]], dtype=np.float64)
    bases = np.array([row["base"] for row in record["frames"]], dtype=np.float64)
    model = read_gaussian_ply(paths.splat_ply)
    run_idx, run_T = load_trajectory(paths)
    gt_times, gt_T = read_tum(gt_dir / "trajectory.tum")
    # GT timestamps are frame index / fps, as the run's (frames ingested from the phantom's folder).
    gt_idx = np.rint(gt_times * float(read_frames_index(paths)["fps"])).astype(np.int64)
    sim, matched = sim3_from_trajectories(run_idx, run_T, gt_idx, gt_T)
    mesh, _, _ = load_gt_mesh(gt_dir)
    opacities = 1.0 / (1.0 + np.exp(-model["opacities"].astype(np.float64)))
    result = swept_volume_share(
        sim.apply(model["means"]),
        opacities,
        tips,
        bases,
        float(record["radius_mm"]),
        opacity_threshold=opacity_threshold,
        mesh=mesh,
        surface_clearance_mm=surface_clearance_mm,
    )
    return {**result, "alignment": {"method": "trajectory-sim3", "frames": matched, "scale": sim.scale}}
