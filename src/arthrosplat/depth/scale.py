"""Scale recovery: map a relative disparity map to depth in SLAM units, per keyframe.

The paper (Sec. 3.2) models the pseudo depth as ``D = A / d + B`` and fits ``A, B`` per keyframe by
Nelder–Mead to the depths of the SLAM points seen in that keyframe. Two models are offered:

- ``"reciprocal"`` — the paper's ``D = A / d + B``.
- ``"affine-disparity"`` — ``1 / D = A · d + B``, the model under which an affine-invariant
  disparity network (Depth Anything's relative head) is exact.

and three objectives on the SLAM depths ``z``: ``"l2"`` (the paper: squared absolute residuals),
``"huber"`` (Huber on relative residuals ``(D − z) / z``) and ``"trimmed"`` (squared relative
residuals of the best ``1 − trim`` share). Nelder–Mead starts from the closed-form least-squares
solution of the (linear-in-parameters) model instead of the paper's ``A = 1, B = 0``: in arbitrary
SLAM units that start can lie orders of magnitude away and the simplex then stops early.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

MODELS = ("reciprocal", "affine-disparity")
LOSSES = ("l2", "huber", "trimmed")


@dataclass(frozen=True)
class ScaleFit:
    """Result of one keyframe's fit.

    ``A, B``: model parameters (meaning depends on ``model``); ``points``: SLAM points used;
    ``median_rel_residual`` / ``rms_rel_residual``: of ``|D − z| / z`` over those points;
    ``inlier_share``: share of points with relative residual below 10 %; ``flags``: problems found
    (``"few_points"``, ``"bad_fit"``, ``"non_positive_depth"``); an empty list is a good fit.
    """

    A: float
    B: float
    model: str
    loss: str
    points: int
    median_rel_residual: float
    rms_rel_residual: float
    inlier_share: float
    flags: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.flags

    def to_dict(self) -> dict:
        return {
            "A": self.A,
            "B": self.B,
            "model": self.model,
            "loss": self.loss,
            "points": self.points,
            "median_rel_residual": self.median_rel_residual,
            "rms_rel_residual": self.rms_rel_residual,
            "inlier_share": self.inlier_share,
            "flags": list(self.flags),
        }


def normalise_disparity(disparity: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Min–max normalise a disparity map to 0..1 over ``valid`` pixels (the paper's step).

    ``disparity [H, W]`` float; ``valid [H, W]`` bool (None = all). Returns float32 ``[H, W]``.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    values = disparity[valid] if valid is not None else disparity.ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        return np.zeros_like(disparity, dtype=np.float32)
    low, high = float(values.min()), float(values.max())
    return ((disparity - low) / max(high - low, 1e-12)).astype(np.float32)


def apply_scale(disparity: np.ndarray, A: float, B: float, model: str = "reciprocal") -> np.ndarray:
    """Depth from disparity under ``model``; non-positive or non-finite results become 0 (invalid).

    ``disparity``: any shape, float. Returns float32 depth of the same shape, SLAM units.
    """
    d = np.asarray(disparity, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        if model == "reciprocal":
            depth = A / d + B
        elif model == "affine-disparity":
            depth = 1.0 / (A * d + B)
        else:
            raise ValueError(f"unknown scale model {model!r}; choose one of {MODELS}")
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return depth.astype(np.float32)


def _closed_form(d: np.ndarray, z: np.ndarray, model: str) -> tuple[float, float]:
    """Linear least squares of the model (reciprocal: z ~ A/d + B; affine: 1/z ~ A d + B)."""
    if model == "reciprocal":
        design, target = np.stack([1.0 / d, np.ones_like(d)], axis=1), z
    else:
        design, target = np.stack([d, np.ones_like(d)], axis=1), 1.0 / z
    solution, *_ = np.linalg.lstsq(design, target, rcond=None)
    return float(solution[0]), float(solution[1])


def fit_scale(
    disparity_at_points: np.ndarray,
    depth_at_points: np.ndarray,
    *,
    model: str = "reciprocal",
    loss: str = "huber",
    huber_delta: float = 0.05,
    trim: float = 0.2,
    min_points: int = 20,
    max_median_residual: float = 0.1,
    xatol: float = 1e-5,
    fatol: float = 1e-10,
) -> ScaleFit:
    """Fit one keyframe's ``A, B`` by Nelder–Mead.

    Args:
        disparity_at_points: ``[N]`` estimator disparity sampled at the SLAM points' pixels.
        depth_at_points: ``[N]`` those points' z-depth in the keyframe camera (SLAM units).
        model: ``"reciprocal"`` (paper, ``D = A/d + B``) or ``"affine-disparity"`` (``1/D = A d + B``).
        loss: ``"l2"`` (paper), ``"huber"`` (relative residuals, ``huber_delta``) or ``"trimmed"``.
        min_points: fewer valid points than this flag ``"few_points"`` (and the fit is not attempted
            below 3 points: ``A, B`` are NaN).
        max_median_residual: a larger median relative residual flags ``"bad_fit"``.
        xatol, fatol: Nelder–Mead tolerances on the normalised parameters and on the objective. The
            paper's ``xatol = 1e-5`` is kept; its ``fatol = 1e-4`` was on an objective in its own
            units and would stop this unit-free (relative-residual) objective at its first step.

    Returns:
        A :class:`ScaleFit`.
    """
    if model not in MODELS:
        raise ValueError(f"unknown scale model {model!r}; choose one of {MODELS}")
    if loss not in LOSSES:
        raise ValueError(f"unknown scale loss {loss!r}; choose one of {LOSSES}")
    d = np.asarray(disparity_at_points, dtype=np.float64).ravel()
    z = np.asarray(depth_at_points, dtype=np.float64).ravel()
    keep = np.isfinite(d) & np.isfinite(z) & (z > 0) & (d > 0)
    d, z = d[keep], z[keep]
    flags: list[str] = []
    if d.size < min_points:
        flags.append("few_points")
    if d.size < 3:
        return ScaleFit(float("nan"), float("nan"), model, loss, int(d.size), float("nan"), float("nan"), 0.0, flags)

    A0, B0 = _closed_form(d, z, model)
    # Optimise in units where both parameters are O(1), so that the tolerances mean the same in any
    # SLAM unit: A = A0 * (1 + p0) (A0 is never 0 for a depth-bearing signal), B = B0 + p1 * b_scale.
    b_scale = float(np.median(z)) if model == "reciprocal" else float(np.median(1.0 / z))
    a_scale = abs(A0) if abs(A0) > 1e-12 else 1.0

    def params(p: np.ndarray) -> tuple[float, float]:
        return A0 + p[0] * a_scale, B0 + p[1] * b_scale

    def predict(p: np.ndarray) -> np.ndarray:
        A, B = params(p)
        if model == "reciprocal":
            return A / d + B
        with np.errstate(divide="ignore"):
            return 1.0 / (A * d + B)

    def objective(p: np.ndarray) -> float:
        pred = predict(p)
        if loss == "l2":
            # the paper's objective, divided by the scale so that fatol is unit-free
            return float(np.mean(((pred - z) / b_scale) ** 2))
        rel = (pred - z) / z
        if not np.all(np.isfinite(rel)):
            return 1e12
        if loss == "huber":
            a = np.abs(rel)
            return float(np.mean(np.where(a <= huber_delta, 0.5 * a**2, huber_delta * (a - 0.5 * huber_delta))))
        sq = np.sort(rel**2)
        return float(np.mean(sq[: max(3, int(round(len(sq) * (1.0 - trim))))]))

    result = minimize(
        objective, np.zeros(2), method="Nelder-Mead", options={"xatol": xatol, "fatol": fatol, "maxiter": 2000}
    )
    A, B = params(result.x)
    pred = predict(result.x)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(pred - z) / z
    rel = np.where(np.isfinite(rel), rel, np.inf)
    if np.any(~np.isfinite(pred) | (pred <= 0)):
        flags.append("non_positive_depth")
    median_rel = float(np.median(rel))
    if median_rel > max_median_residual:
        flags.append("bad_fit")
    finite = rel[np.isfinite(rel)]
    return ScaleFit(
        A=float(A),
        B=float(B),
        model=model,
        loss=loss,
        points=int(d.size),
        median_rel_residual=median_rel,
        rms_rel_residual=float(np.sqrt(np.mean(finite**2))) if finite.size else float("inf"),
        inlier_share=float(np.mean(rel < 0.1)),
        flags=flags,
    )
