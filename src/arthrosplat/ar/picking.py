"""Pixel → visible surface point, with an uncertainty.

For each query ray (a pixel of a camera, or a ray from the viewer) a small crop camera is
rendered whose centre pixel lies exactly on the ray; its expected depth is the unrefined
estimate. One backward pass gives every Gaussian's blending weight (its opacity times the
transmittance in front of it: hidden Gaussians get none) over the crop's window and over the
centre pixel alone. Each visible Gaussian gives the distance along the ray at which the ray meets
its own plane (centre and shortest axis; the foot of its centre on the ray when it is not flat or
seen edge-on). The surface layer that owns the pixel is the weighted median of those distances
for the Gaussians of the centre pixel — at a silhouette, expected depth would average the
occluder and the background into a point on neither. The refined point is the mean of the ``k``
visible Gaussians of that layer nearest to it, weighted by their blending weights (the paper's
"opacity-weighted nearest Gaussian neighbours", with the occlusion taken into account); its
spread σ is their weighted standard deviation along the ray.

Besides the point, a pick reports what ``arthrosplat.ar.uncertainty`` needs to judge it: the
depth spread of *all* the Gaussians blended into the centre pixel (a floater in front of the
surface, or two layers, widen it), how obliquely the surface is seen, and the expected depth and
alpha of a wider context crop (``context_px``) around the pixel, where depth edges, holes and a
reliable pixel to snap to are looked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthrosplat.ar.model import GaussianModel, blending_weights
from arthrosplat.geometry import look_at


@dataclass(frozen=True)
class PickSettings:
    """How a surface point is picked.

    ``window_px``: half-size of the pixel window whose visible Gaussians are candidates
    (a ``2·window_px + 1`` square); ``k``: nearest visible Gaussians used to refine;
    ``min_weight``: a Gaussian is visible when its mean blending weight over the window
    reaches this; ``min_alpha``: pixels less opaque than this show no surface;
    ``max_flatness``: Gaussians flatter than this (shortest/middle scale) are intersected as
    planes, others by their centre; ``min_cosine``: planes seen more edge-on are treated as centres;
    ``layer_tolerance``: neighbours must meet the ray within this fraction of the distance of the
    surface layer that owns the pixel; ``context_px``: half-size of the rendered crop (≥
    ``window_px``) whose depth and alpha are kept for the reliability checks.
    """

    window_px: int = 3
    k: int = 8
    min_weight: float = 0.01
    min_alpha: float = 0.5
    max_flatness: float = 0.5
    min_cosine: float = 0.3
    layer_tolerance: float = 0.02
    context_px: int = 5
    batch: int = 32


@dataclass(frozen=True)
class SurfacePicks:
    """Picked surface points of P rays (world frame, run units).

    ``points [P, 3]`` (nan where ``valid`` is False), ``sigma [P]`` 1σ along the ray,
    ``origins [P, 3]``, ``directions [P, 3]`` unit rays, ``distance [P]`` along the ray,
    ``rendered_distance [P]`` the unrefined expected-depth estimate along the ray,
    ``alpha [P]`` opacity at the ray, ``neighbours [P]`` Gaussians used, ``gaussians`` their ids;
    ``spread [P]`` the blending-weighted standard deviation, relative to ``distance``, of where
    every Gaussian of the centre pixel meets the ray; ``cosine [P]`` |normal · ray| of the picked
    layer (its blending-weighted mean normal; nan when its Gaussians are not flat);
    ``crop_depth``, ``crop_alpha`` ``[P, S, S]`` the expected z-depth (run units) and alpha of the
    ``S = 2·context_px + 1`` crop centred on the ray (the ray through its centre pixel);
    ``focal [P]`` the crop camera's focal length (px); ``layers`` per pick ``[L, 2]``: the surface
    layers of the centre pixel (its Gaussians grouped where they meet the ray within
    ``layer_tolerance``), each ``(distance along the ray, summed blending weight)``, nearest first.
    """

    points: np.ndarray
    sigma: np.ndarray
    origins: np.ndarray
    directions: np.ndarray
    distance: np.ndarray
    rendered_distance: np.ndarray
    alpha: np.ndarray
    neighbours: np.ndarray
    gaussians: list[np.ndarray]
    spread: np.ndarray
    cosine: np.ndarray
    crop_depth: np.ndarray
    crop_alpha: np.ndarray
    focal: np.ndarray
    layers: list[np.ndarray]

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.points).all(axis=1)


def crop_intrinsics(K: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """Intrinsics ``[P, 3, 3]`` of ``(2·half+1)²`` crops whose centre pixel centre is at each ``uv [P, 2]``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    Ks = np.repeat(np.asarray(K, dtype=np.float64)[None], len(uv), axis=0)
    Ks[:, 0, 2] -= uv[:, 0] - (half + 0.5)
    Ks[:, 1, 2] -= uv[:, 1] - (half + 0.5)
    return Ks


def pick_pixels(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    uv: np.ndarray,
    settings: PickSettings = PickSettings(),
) -> SurfacePicks:
    """The visible surface points at pixels ``uv [P, 2]`` (this camera's pixels, centres at +0.5).

    Args:
        T_world_cam: ``[4, 4]`` camera→world pose; ``K``: ``[3, 3]`` the camera's intrinsics.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    poses = np.repeat(np.asarray(T_world_cam, dtype=np.float64)[None], len(uv), axis=0)
    return pick_views(model, poses, K, uv, settings)


def pick_views(
    model: GaussianModel,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    uv: np.ndarray,
    settings: PickSettings = PickSettings(),
) -> SurfacePicks:
    """:func:`pick_pixels` with a pose per pick: pixel ``uv[p]`` (``[P, 2]``) of the camera at
    ``T_world_cam[p]`` (``[P, 4, 4]`` camera→world), all with intrinsics ``K [3, 3]``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    poses = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    if len(poses) != len(uv):
        raise ValueError(f"pick_views needs a pose per pixel, got {len(poses)} poses for {len(uv)} pixels")
    return _pick(model, poses, crop_intrinsics(K, uv, settings.context_px), settings)


def pick_rays(
    model: GaussianModel,
    origins: np.ndarray,
    directions: np.ndarray,
    focal_px: float,
    settings: PickSettings = PickSettings(),
    up: np.ndarray | None = None,
) -> SurfacePicks:
    """The first visible surface point along world rays (the viewer's clicks).

    Args:
        origins, directions: ``[P, 3]`` (directions need not be unit).
        focal_px: focal length of the view the ray came from, so the window covers the pixels
            the user saw.
        up: a world direction not parallel to the rays (defaults to one that is not).
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    poses = []
    for o, d in zip(origins, directions):
        helper = np.asarray(up, dtype=np.float64) if up is not None else np.array([0.0, 0.0, 1.0])
        if abs(float(np.dot(helper / np.linalg.norm(helper), d))) > 0.95:
            helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        poses.append(look_at(o, o + d, helper))
    half = settings.context_px
    K = np.array([[focal_px, 0.0, half + 0.5], [0.0, focal_px, half + 0.5], [0.0, 0.0, 1.0]])
    return _pick(model, np.stack(poses) if poses else np.zeros((0, 4, 4)), np.repeat(K[None], len(poses), 0), settings)


def _pick(model: GaussianModel, poses: np.ndarray, Ks: np.ndarray, settings: PickSettings) -> SurfacePicks:
    P = len(poses)
    half = max(settings.context_px, settings.window_px)
    size = 2 * half + 1
    window = slice(half - settings.window_px, half + settings.window_px + 1)
    centres, normals, flatness = None, None, None
    result = {name: np.full(P, np.nan) for name in ("sigma", "distance", "rendered", "alpha", "spread", "cosine")}
    points = np.full((P, 3), np.nan)
    neighbours = np.zeros(P, dtype=np.int64)
    gaussians: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * P
    layers: list[np.ndarray] = [np.zeros((0, 2))] * P
    crop_depth = np.full((P, size, size), np.nan)
    crop_alpha = np.zeros((P, size, size))
    # Two weight maps per crop: the candidate window (mean weight) and the centre pixel alone.
    maps = np.zeros((1, 2, size, size))
    maps[0, 0, window, window] = 1.0 / (2 * settings.window_px + 1) ** 2
    maps[0, 1, half, half] = 1.0
    # Ray through the crop's centre pixel, in world coordinates.
    d_cam = (
        np.stack(
            [(half + 0.5 - Ks[:, 0, 2]) / Ks[:, 0, 0], (half + 0.5 - Ks[:, 1, 2]) / Ks[:, 1, 1], np.ones(P)], axis=1
        )
        if P
        else np.zeros((0, 3))
    )
    ray_scale = np.linalg.norm(d_cam, axis=1)
    origins = poses[:, :3, 3].copy()
    directions = np.einsum("pij,pj->pi", poses[:, :3, :3], d_cam) / np.maximum(ray_scale[:, None], 1e-12)

    for start in range(0, P, settings.batch):
        rows = slice(start, min(P, start + settings.batch))
        n = rows.stop - rows.start
        weights, depth, alpha = blending_weights(
            model, poses[rows], Ks[rows], size, size, np.broadcast_to(maps, (n, 2, size, size)), with_depth=True
        )
        assert depth is not None  # asked for with_depth=True
        crop_alpha[rows] = alpha
        crop_depth[rows] = np.where(alpha >= settings.min_alpha, depth, np.nan)
        for local in range(n):
            p = start + local
            a = float(alpha[local, half, half])
            result["alpha"][p] = a
            if not a >= settings.min_alpha:
                continue
            t0 = float(depth[local, half, half]) * ray_scale[p]
            result["rendered"][p] = t0
            at_centre = np.nonzero(weights[local, :, 1] >= settings.min_weight)[0]
            visible = np.nonzero(weights[local, :, 0] >= settings.min_weight)[0]
            if len(at_centre) == 0:
                result["distance"][p] = t0
                result["spread"][p] = 0.0
                points[p] = origins[p] + t0 * directions[p]
                continue
            if centres is None:
                centres = model.means.detach().cpu().numpy().astype(np.float64)
                normals, flatness = model.normals()
            assert normals is not None and flatness is not None  # loaded together with the centres
            ray = (origins[p], directions[p])
            # The surface layer that owns the pixel: the weighted median of where its own
            # Gaussians meet the ray. Expected depth would average across a silhouette instead.
            t_centre = _ray_distances(*ray, centres[at_centre], normals[at_centre], flatness[at_centre], settings)
            w_centre = weights[local, at_centre, 1]
            t_layer = _weighted_median(t_centre, w_centre)
            layers[p] = _layers(t_centre, w_centre, settings.layer_tolerance)
            pool = np.union1d(visible, at_centre)
            t_pool = _ray_distances(*ray, centres[pool], normals[pool], flatness[pool], settings)
            on_layer = np.abs(t_pool - t_layer) <= settings.layer_tolerance * t_layer
            candidates = pool[on_layer]
            x_layer = origins[p] + t_layer * directions[p]
            order = np.argsort(np.linalg.norm(centres[candidates] - x_layer, axis=1))[: settings.k]
            nearest, t = candidates[order], t_pool[on_layer][order]
            w = weights[local, nearest, 0] + weights[local, nearest, 1]
            t_mean = float(np.sum(w * t) / np.sum(w))
            result["distance"][p] = t_mean
            result["sigma"][p] = float(np.sqrt(np.sum(w * (t - t_mean) ** 2) / np.sum(w)))
            # Spread of everything blended into the pixel, not just the chosen layer: a translucent
            # floater in front of the surface or a second layer behind it widens it.
            t_all_mean = float(np.sum(w_centre * t_centre) / np.sum(w_centre))
            result["spread"][p] = float(
                np.sqrt(np.sum(w_centre * (t_centre - t_all_mean) ** 2) / np.sum(w_centre)) / max(t_mean, 1e-12)
            )
            flat = flatness[nearest] <= settings.max_flatness
            if flat.any():
                n_flat = normals[nearest[flat]] * np.sign(normals[nearest[flat]] @ directions[p])[:, None]
                mean_normal = np.sum(w[flat, None] * n_flat, axis=0)
                result["cosine"][p] = float(abs(mean_normal @ directions[p]) / max(np.linalg.norm(mean_normal), 1e-12))
            points[p] = origins[p] + t_mean * directions[p]
            neighbours[p] = len(nearest)
            gaussians[p] = nearest
    return SurfacePicks(
        points,
        result["sigma"],
        origins,
        directions,
        result["distance"],
        result["rendered"],
        result["alpha"],
        neighbours,
        gaussians,
        result["spread"],
        result["cosine"],
        crop_depth,
        crop_alpha,
        Ks[:, 0, 0].copy() if P else np.zeros(0),
        layers,
    )


def _layers(t: np.ndarray, w: np.ndarray, tolerance: float) -> np.ndarray:
    """Distances ``t [M]`` grouped where consecutive ones are more than ``tolerance`` (relative) apart →
    ``[L, 2]`` rows of (weighted mean distance, summed weight), nearest first."""
    order = np.argsort(t)
    t, w = t[order], w[order]
    groups = np.split(np.arange(len(t)), np.nonzero(np.diff(t) > tolerance * t[1:])[0] + 1)
    return np.array([[np.sum(w[g] * t[g]) / max(np.sum(w[g]), 1e-300), np.sum(w[g])] for g in groups])


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def _ray_distances(
    origin: np.ndarray,
    direction: np.ndarray,
    centres: np.ndarray,
    normals: np.ndarray,
    flatness: np.ndarray,
    settings: PickSettings,
) -> np.ndarray:
    """Distance along the ray where it meets each Gaussian: its plane if flat and facing the ray, else
    the foot of its centre on the ray. ``centres, normals [M, 3]``, ``flatness [M]`` → ``[M]``."""
    offset = centres - origin
    along = offset @ direction
    cosine = normals @ direction
    planar = (flatness <= settings.max_flatness) & (np.abs(cosine) >= settings.min_cosine)
    with np.errstate(divide="ignore", invalid="ignore"):
        plane_hit = np.einsum("ij,ij->i", normals, offset) / cosine
    return np.where(planar, plane_hit, along)
