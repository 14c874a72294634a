"""How far to trust a picked point: reliability checks, snapping and a calibrated 1σ.

A pick (``arthrosplat.ar.picking``) is judged on what the model itself shows around it:

- **hole**: the pixel's accumulated alpha is below ``PickSettings.min_alpha`` (no surface);
- **translucent**: the alpha is below ``reliable_alpha`` (a floater, or the fringe of a surface);
- **depth discontinuity**: the rendered depth in the ``(2·edge_px + 1)²`` window around the pixel
  spans more than ``max_edge`` of its median (a silhouette: the pixel decides between surfaces
  that may be centimetres apart). Holes in the window do not count: against empty space there is
  no second surface to confuse the pixel with, and its own opacity is checked above;
- **specular**: the frame shows a specular highlight there (``arthrosplat.ingest.specular``): the
  mirrored light, not the tissue, is what the model fitted;
- **multi-view disagreement**: the point, reprojected into nearby registered frames, is off the
  surface those frames render there by more than ``max_views`` (median relative depth difference):
  a floater of this view (the others see through it) or a surface the views do not agree on.

The first four are local to the frame; for them the pick is *snapped* to the nearest pixel within
``snap_px`` whose own window passes (the snap is reported), and refused when there is none. A
refusal carries its reason; a wrong number is worse than none.

The 1σ of an answered point is a small model whose features are dimensionless (relative to the
distance t along the ray, so the calibration does not depend on the run's unit)::

    σ_along² = t² · Σ_k c_k f_k²,   f = (1, spread, views, edge, angle, far)
    σ_lateral² = t² · c_lat

and a length L between two picks adds c_scale·L² (the run's scale is itself uncertain: a
calibration or alignment error stretches every length of the run by the same factor, which no
per-point feature sees). The run's own figure replaces or adds to it where the run has one: a
user calibration's ``relative_sigma`` (its two picks' σ) replaces c_scale, and an evaluation's
alignment adds :func:`alignment_scale_variance` (the disagreement of its two scale estimates) to
the fitted c_scale (``ArRun.scale_variance``).

``spread``: the blending-weighted standard deviation of the centre pixel's Gaussian depths along the
ray (relative); ``views``: the median relative depth disagreement with the nearby frames;
``edge``: the relative depth range in the edge window; ``angle``: tan(θ) / f, θ between the
surface normal and the ray, f the focal length in pixels (the depth change across one pixel);
``far``: t over the median rendered depth of the frame (the pseudo depth that trained the model
is relatively worse far away, so the relative error grows with depth). A
distance's σ follows by first-order propagation (``arthrosplat.ar.measure``). The coefficients are
fitted by maximum likelihood of the measured distance errors on phantoms
(``benchmarks/measure_calibration.py``), so that the σ is calibrated: ~68 % of the errors within
1σ, ~95 % within 2σ.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

FEATURES = ("constant", "spread", "views", "edge", "angle", "far")
"""Names of the along-ray features, in the order of ``SigmaModel.along``."""

REASONS = {
    "hole": "no opaque surface at the pixel (a hole in the model)",
    "translucent": "only a translucent layer at the pixel (a floater or a surface fringe)",
    "edge": "the pixel is on a depth discontinuity",
    "specular": "the pixel is on a specular highlight",
    "views": "nearby views disagree with the point's depth (a floater of this view, or an unsure surface)",
}
"""Refusal codes and the reason each states."""


@dataclass(frozen=True)
class SigmaModel:
    """Calibrated 1σ of a picked point (see the module doc): ``along`` the coefficients c_k of
    ``FEATURES`` (squared relative σ per squared feature), ``lateral`` c_lat, ``scale`` c_scale
    (squared relative σ of every length)."""

    along: tuple[float, ...]
    lateral: float
    scale: float = 0.0
    source: str = ""

    def length_sigma(
        self, sigma_points: np.ndarray, length: np.ndarray, scale_variance: float | None = None
    ) -> np.ndarray:
        """A length's 1σ ``[P]`` from the points' part (propagated, ``[P]``) and the scale term
        (``scale_variance``: the squared relative σ of the run's scale when it is known, e.g. from a
        calibration; default the fitted c_scale)."""
        c = self.scale if scale_variance is None else scale_variance
        return np.sqrt(np.square(sigma_points) + max(c, 0.0) * np.square(length))

    @property
    def coefficients(self) -> np.ndarray:
        """``(c_1..c_F, c_lat, c_scale)`` in :func:`pair_design`'s column order."""
        return np.array([*self.along, self.lateral, self.scale], dtype=np.float64)

    def relative_sigmas(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``features [P, F]`` → relative σ along the ray and across it, each ``[P]`` (σ / t)."""
        f = np.nan_to_num(np.asarray(features, dtype=np.float64))
        along = np.sqrt(np.maximum(f**2 @ np.asarray(self.along, dtype=np.float64), 0.0))
        return along, np.full(len(f), np.sqrt(max(self.lateral, 0.0)))


# Fitted by `benchmarks/measure_calibration.py` (maximum likelihood of the answered distance errors of
# the random-pairs protocol, 500 pairs each) on the phantoms common seed 0, pivot seed 1 and inout seed 2
# (80 frames, 192x160, `arthrosplat reconstruct --iterations 400 --long-side 192`); coverage on
# the other seeds and motions is in benchmarks/results/measure_calibration.json and docs/ar.md.
DEFAULT_SIGMA_MODEL = SigmaModel(
    along=(4.592e-08, 2.885, 1.727e-06, 7.704, 34.78, 0.05298),
    lateral=0.005902,
    scale=0.04114,
    source="benchmarks/measure_calibration.py: common0, pivot1, inout2",
)


@dataclass(frozen=True)
class ReliabilitySettings:
    """Thresholds of the checks (module doc). ``view_offsets``: the nearby frames, as offsets in
    the registered-frame order; ``max_views_px_margin``: reprojections closer than this to the
    image border are not compared."""

    reliable_alpha: float = 0.9
    edge_px: int = 2
    max_edge: float = 0.2
    snap_px: int = 3
    max_views: float = 0.1
    view_offsets: tuple[int, ...] = (-6, -3, 3, 6)
    max_views_px_margin: float = 1.0
    sigma_model: SigmaModel = field(default=DEFAULT_SIGMA_MODEL)


def alignment_scale_variance(alignment: dict) -> float | None:
    """Squared relative 1σ of an evaluation's scale from its own checks (``RUN/eval/alignment.json``).

    The evaluation's scale (run units → mm) comes from the camera trajectories (then ICP); its
    checks also record the scale the viewing depths alone imply (``checks.scale_expected_depth``,
    :func:`arthrosplat.evaluate.align.depth_implied_scale`). The two are independent estimates of
    the same factor, so their disagreement is a sample of the scale's own error:
    ``ln(scale / scale_expected_depth)²`` (squared relative difference, symmetric in the two).
    A trajectory that barely moves (a scope held at the portal) conditions its Sim(3) poorly and
    the two then part by tens of per cent, which no per-point feature and no run-independent
    c_scale sees.

    Args:
        alignment: the JSON object of ``alignment.json`` (``scale`` and ``checks``).

    Returns:
        The variance (dimensionless), or ``None`` when either scale is missing or not positive.
    """
    checks = alignment.get("checks") if isinstance(alignment, dict) else None
    scale = alignment.get("scale") if isinstance(alignment, dict) else None
    expected = checks.get("scale_expected_depth") if isinstance(checks, dict) else None
    if not all(isinstance(v, (int, float)) and np.isfinite(v) and v > 0 for v in (scale, expected)):
        return None
    return float(np.log(float(scale) / float(expected)) ** 2)  # type: ignore[arg-type]


def window_range(crop_depth: np.ndarray, radius: int) -> np.ndarray:
    """Relative depth range ``(max − min) / median`` of the surface in every pixel's ``(2r+1)²`` window.

    Args:
        crop_depth: ``[P, S, S]`` depth (nan where no surface: left out of the window).

    Returns:
        ``[P, S, S]``: inf where the window leaves the crop or holds no surface.
    """
    d = np.asarray(crop_depth, dtype=np.float64)
    P, S, _ = d.shape
    out = np.full((P, S, S), np.inf)
    k = 2 * radius + 1
    if S < k:
        return out
    windows = sliding_window_view(d, (k, k), axis=(1, 2)).reshape(P, S - k + 1, S - k + 1, k * k)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-nan windows: inf below
        span = (np.nanmax(windows, axis=-1) - np.nanmin(windows, axis=-1)) / np.nanmedian(windows, axis=-1)
    out[:, radius : S - radius, radius : S - radius] = np.where(np.isfinite(span), span, np.inf)
    return out


def reliable_pixels(
    crop_depth: np.ndarray, crop_alpha: np.ndarray, settings: ReliabilitySettings, exclude: np.ndarray | None = None
) -> np.ndarray:
    """Pixels of each crop ``[P, S, S]`` (bool) that pass the local checks: opaque
    (alpha ≥ ``reliable_alpha``), with a hole-free window whose depth range is ≤ ``max_edge``, and
    not in ``exclude [P, S, S]`` (a specular highlight, outside the field of view)."""
    ok = (np.asarray(crop_alpha) >= settings.reliable_alpha) & (
        window_range(crop_depth, settings.edge_px) <= settings.max_edge
    )
    return ok if exclude is None else ok & ~np.asarray(exclude, dtype=bool)


def local_reason(
    crop_depth: np.ndarray,
    crop_alpha: np.ndarray,
    min_alpha: float,
    settings: ReliabilitySettings,
    specular: np.ndarray | None = None,
) -> list[str | None]:
    """The refusal code (``REASONS``) of each crop's centre pixel by the local checks, or ``None``.

    Args:
        crop_depth, crop_alpha: ``[P, S, S]`` (``SurfacePicks``); specular: ``[P]`` bool.
    """
    P, S, _ = np.shape(crop_depth)
    c = S // 2
    alpha = np.asarray(crop_alpha)[:, c, c]
    span = window_range(crop_depth, settings.edge_px)[:, c, c]
    codes: list[str | None] = []
    for p in range(P):
        if not alpha[p] >= min_alpha:
            codes.append("hole")
        elif not alpha[p] >= settings.reliable_alpha:
            codes.append("translucent")
        elif not span[p] <= settings.max_edge:
            codes.append("edge")
        elif specular is not None and specular[p]:
            codes.append("specular")
        else:
            codes.append(None)
    return codes


def snap_offsets(reliable: np.ndarray, radius: float) -> np.ndarray:
    """Offset ``[P, 2]`` (du, dv pixels, float) from each crop's centre to its nearest reliable pixel
    within ``radius`` (ties: the first in row order); nan rows where there is none."""
    reliable = np.asarray(reliable, dtype=bool)
    P, S, _ = reliable.shape
    c = S // 2
    dv, du = np.mgrid[-c : S - c, -c : S - c]
    dist = np.hypot(du, dv).ravel()
    order = np.argsort(dist, kind="stable")
    order = order[dist[order] <= radius]
    out = np.full((P, 2), np.nan)
    flat = reliable.reshape(P, -1)[:, order]
    found = flat.any(axis=1)
    first = order[np.argmax(flat, axis=1)]
    out[found] = np.stack([du.ravel()[first], dv.ravel()[first]], axis=1)[found]
    return out


def view_disagreement(
    points: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, depths: np.ndarray, margin_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """How the other views' rendered surface agrees with points ``[P, 3]`` (world, run units).

    Args:
        T_world_cam: ``[V, 4, 4]`` poses of the other views; K: ``[3, 3]``;
        depths: ``[V, H, W]`` their rendered z-depth (nan where none or outside the field of view).

    Returns:
        ``(disagreement [P], free_space [P])``: the median over the views that see the point's
        pixel of |z − d| / d, and of max(0, (d − z) / d) (the point in front of what the view
        sees), z the point's depth in that view and d the view's rendered depth there; nan where
        no view sees it.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    V = len(depths)
    rel = np.full((V, len(points)), np.nan)
    if V == 0 or len(points) == 0:
        return np.full(len(points), np.nan), np.full(len(points), np.nan)
    H, W = depths.shape[1:]
    for v in range(V):
        R, t = T_world_cam[v, :3, :3], T_world_cam[v, :3, 3]
        cam = (points - t) @ R
        z = cam[:, 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = K[0, 0] * cam[:, 0] / z + K[0, 2]
            w = K[1, 1] * cam[:, 1] / z + K[1, 2]
        inside = (z > 0) & (u >= margin_px) & (u < W - margin_px) & (w >= margin_px) & (w < H - margin_px)
        inside &= np.isfinite(u) & np.isfinite(w)
        col = np.clip(np.nan_to_num(u).astype(np.int64), 0, W - 1)
        row = np.clip(np.nan_to_num(w).astype(np.int64), 0, H - 1)
        d = depths[v, row, col]
        ok = inside & np.isfinite(d) & (d > 0)
        rel[v, ok] = (z[ok] - d[ok]) / d[ok]
    seen = np.isfinite(rel).any(axis=0)
    disagreement = np.full(len(points), np.nan)
    free_space = np.full(len(points), np.nan)
    if seen.any():
        disagreement[seen] = np.nanmedian(np.abs(rel[:, seen]), axis=0)
        free_space[seen] = np.nanmedian(np.maximum(-rel[:, seen], 0.0), axis=0)
    return disagreement, free_space


def pick_features(
    spread: np.ndarray, views: np.ndarray, edge: np.ndarray, cosine: np.ndarray, focal: np.ndarray, far: np.ndarray
) -> np.ndarray:
    """The ``FEATURES`` matrix ``[P, 6]`` (dimensionless; nan inputs count as 0)."""
    cosine = np.clip(np.nan_to_num(np.asarray(cosine, dtype=np.float64), nan=1.0), 1e-3, 1.0)
    tangent = np.minimum(np.sqrt(1.0 - cosine**2) / cosine, 10.0)
    edge = np.minimum(np.nan_to_num(np.asarray(edge, dtype=np.float64), posinf=1.0), 1.0)
    columns = [
        np.ones(len(cosine)),
        np.nan_to_num(spread),
        np.minimum(np.nan_to_num(views), 1.0),
        edge,
        tangent / np.asarray(focal, dtype=np.float64),
        np.minimum(np.nan_to_num(far), 10.0),
    ]
    return np.stack(columns, axis=1)


def pair_design(
    u1: np.ndarray,
    u2: np.ndarray,
    r1: np.ndarray,
    r2: np.ndarray,
    t1: np.ndarray,
    t2: np.ndarray,
    f1: np.ndarray,
    f2: np.ndarray,
    length: np.ndarray,
) -> np.ndarray:
    """Design matrix ``[P, F + 2]`` with σ_L² = design @ ``SigmaModel.coefficients`` for lengths
    ``length [P]`` between two picks.

    Args:
        u1, u2: ``[P, 3]`` unit directions in which moving p₁ / p₂ changes the length (the chord,
            or a geodesic's end tangents); r1, r2: ``[P, 3]`` unit rays; t1, t2: ``[P]`` distances
            along the rays (the length's unit); f1, f2: ``[P, F]`` features.
    """
    c1 = np.einsum("pi,pi->p", u1, r1) ** 2
    c2 = np.einsum("pi,pi->p", u2, r2) ** 2
    f1, f2 = np.nan_to_num(f1), np.nan_to_num(f2)
    along = (c1 * t1**2)[:, None] * f1**2 + (c2 * t2**2)[:, None] * f2**2
    lateral = (1.0 - c1) * t1**2 + (1.0 - c2) * t2**2
    return np.concatenate([along, lateral[:, None], np.square(length)[:, None]], axis=1)


def negative_log_likelihood(coefficients: np.ndarray, design: np.ndarray, errors: np.ndarray) -> float:
    """Gaussian NLL (up to a constant) of ``errors [P]`` under variances ``design @ coefficients``."""
    variance = np.maximum(design @ coefficients, 1e-300)
    return float(0.5 * np.sum(np.log(variance) + errors**2 / variance))


def fit_variance_coefficients(design: np.ndarray, errors: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """Maximum-likelihood coefficients ``[K]`` (all ≥ 0) of the variance model
    ``design [P, K] @ c + offset [P]`` for zero-mean Gaussian ``errors [P]`` (``offset``: a known part
    of each variance, e.g. the run's own scale variance times L²; default none)."""
    from scipy.optimize import minimize

    design = np.asarray(design, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    known = np.zeros(len(errors)) if offset is None else np.asarray(offset, dtype=np.float64)
    # Start from the constant fit of each column alone, shared out; optimise in log space (c > 0).
    scale = np.mean(errors**2) / np.maximum(np.mean(design, axis=0), 1e-300) / design.shape[1]
    scale = np.maximum(scale, 1e-300)

    def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
        c = np.exp(z) * scale
        variance = np.maximum(design @ c + known, 1e-300)
        value = 0.5 * np.sum(np.log(variance) + errors**2 / variance)
        gradient = 0.5 * ((1.0 / variance - errors**2 / variance**2) @ design) * c
        return float(value), gradient

    best = minimize(
        objective,
        np.zeros(design.shape[1]),
        jac=True,
        method="L-BFGS-B",
        bounds=[(-40.0, 40.0)] * design.shape[1],
        options={"maxiter": 2000},
    )
    return np.exp(best.x) * scale


def fit_sigma_model(
    design: np.ndarray, errors: np.ndarray, source: str = "", offset: np.ndarray | None = None
) -> SigmaModel:
    """The ``SigmaModel`` of largest likelihood for length ``errors [P]`` with ``design [P, F + 2]``
    from :func:`pair_design` and a known variance ``offset [P]`` (:func:`fit_variance_coefficients`)."""
    c = fit_variance_coefficients(design, errors, offset)
    return SigmaModel(tuple(float(v) for v in c[:-2]), float(c[-2]), float(c[-1]), source)


def coverage(errors: np.ndarray, sigma: np.ndarray, multiples: np.ndarray) -> np.ndarray:
    """Share ``[M]`` of ``|errors| ≤ k·sigma`` for each multiple k of ``multiples [M]``."""
    e = np.abs(np.asarray(errors, dtype=np.float64))[None, :]
    s = np.asarray(sigma, dtype=np.float64)[None, :]
    k = np.asarray(multiples, dtype=np.float64)[:, None]
    return np.mean(e <= k * s, axis=1) if e.size else np.full(len(multiples), np.nan)


@dataclass(frozen=True)
class CheckedPicks:
    """Judged picks of P pixels of one frame (world frame, run units).

    ``points [P, 3]`` the answer (nan where refused; the snapped pick where snapped);
    ``raw_points [P, 3]`` the unjudged pick at the pixel itself (nan without surface);
    ``directions [P, 3]`` unit rays of the answer; ``distance [P]`` along them;
    ``sigma_along``, ``sigma_lateral`` ``[P]`` calibrated 1σ (run units); ``features [P, F]``;
    ``code`` refusal codes (``REASONS``; ``None`` when answered); ``snapped [P, 2]`` the snap
    offset in working pixels (nan when not snapped); ``uv [P, 2]`` working pixel of the answer;
    ``snap_code`` why a snapped pick was moved (the code its own pixel got); ``alpha [P]`` and
    ``free_space [P]`` (``view_disagreement``) of the answer's pixel, for the checks' statistics;
    ``relayered [P]`` where the answer was moved along its ray to the pixel's other surface layer
    that the nearby views agree on (its own layer was a floater of this view).
    """

    points: np.ndarray
    raw_points: np.ndarray
    directions: np.ndarray
    distance: np.ndarray
    sigma_along: np.ndarray
    sigma_lateral: np.ndarray
    features: np.ndarray
    code: list
    snapped: np.ndarray
    uv: np.ndarray
    snap_code: list
    alpha: np.ndarray
    free_space: np.ndarray
    relayered: np.ndarray

    @property
    def answered(self) -> np.ndarray:
        return np.isfinite(self.points).all(axis=1)
