"""Bundle adjustment with a Huber loss: our Levenberg–Marquardt with a Schur complement, and
SciPy's sparse ``least_squares`` as the reference it was measured against.

Parameters are, per free keyframe, a rotation increment (axis-angle, applied on the left of its
current rotation, so it stays small and far from the 180° singularity) and its translation,
and per point its three coordinates. Each observation's 2-pixel residual depends on one keyframe
and one point.

:func:`bundle_adjust` (the one the SLAM uses) builds the analytic Jacobian, weights each
observation by the Huber function of its pixel error (iteratively reweighted least squares),
eliminates the points from the normal equations (their 3×3 blocks invert in closed batches) and
solves the small dense keyframe system: a few milliseconds per iteration and convergence in
5–15 iterations. :func:`bundle_adjust_scipy` hands the same residuals and their sparsity to
``scipy.optimize.least_squares`` (finite-difference Jacobian in ~10 evaluations, LSMR steps);
on the test problem of ``tests/test_slam_geometry.py`` it needs ~100 iterations where ours
needs ~10 (measured in ``benchmarks/slam.py --ba``; see ``docs/slam.md``). The same solver with
the focal length and ``k1`` free (self-calibration) is ``slam/bundle_intrinsics.py``.

Monocular BA has a seven-dimensional gauge (pose and scale of the world). When fewer than two
keyframes are held fixed, the first free keyframe's distance to the first fixed one is held by
a stiff prior residual, so the scale cannot drift.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix

_SCALE_PRIOR_WEIGHT = 1000.0


def rodrigues(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle ``[N, 3]`` → rotation matrices ``[N, 3, 3]`` (vectorised Rodrigues formula)."""
    theta = np.linalg.norm(rotvec, axis=1)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    k = rotvec / safe[:, None]
    Kx = np.zeros((len(rotvec), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2] = -k[:, 2], k[:, 1]
    Kx[:, 1, 0], Kx[:, 1, 2] = k[:, 2], -k[:, 0]
    Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(theta))[:, None, None]
    c = np.where(small, 0.0, 1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * Kx + c * (Kx @ Kx)


@dataclass
class BundleResult:
    """Refined ``T_cam_world [K, 4, 4]``, ``points [M, 3]``, per-observation error ``[O]`` (px)."""

    T_cam_world: np.ndarray
    points: np.ndarray
    errors_px: np.ndarray
    initial_rms_px: float
    final_rms_px: float
    iterations: int


def reprojection_errors(
    K: np.ndarray,
    T_cam_world: np.ndarray,
    points: np.ndarray,
    obs_kf: np.ndarray,
    obs_pt: np.ndarray,
    obs_uv: np.ndarray,
) -> np.ndarray:
    """Pixel distance ``[O]`` of each observation from its point's projection (inf behind the camera)."""
    X = np.einsum("oij,oj->oi", T_cam_world[obs_kf, :3, :3], points[obs_pt]) + T_cam_world[obs_kf, :3, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]], axis=1)
        err = np.linalg.norm(uv - obs_uv, axis=1)
    return np.where((z > 0) & np.isfinite(err), err, np.inf)


def bundle_adjust_scipy(
    K: np.ndarray,
    T_cam_world: np.ndarray,
    points: np.ndarray,
    obs_kf: np.ndarray,
    obs_pt: np.ndarray,
    obs_uv: np.ndarray,
    fixed: np.ndarray,
    *,
    huber_px: float = 2.0,
    max_iterations: int = 20,
) -> BundleResult:
    """Jointly refine free keyframe poses and all given points with SciPy (the reference solver).

    Same arguments (shapes, frames) and result as :func:`bundle_adjust`, except that the Huber
    threshold ``huber_px`` applies to each pixel coordinate's residual and ``max_iterations``
    caps SciPy's function evaluations.
    """
    n_kf = len(T_cam_world)
    n_pt = len(points)
    fixed = np.asarray(fixed, dtype=bool)
    if not fixed.any():
        raise ValueError("bundle_adjust needs at least one fixed keyframe (the gauge)")
    free = np.flatnonzero(~fixed)
    slot = np.full(n_kf, -1, dtype=np.int64)
    slot[free] = np.arange(len(free))
    n_free = len(free)
    R0 = T_cam_world[:, :3, :3].copy()
    t0 = T_cam_world[:, :3, 3].copy()

    # Scale gauge: with a single fixed keyframe, pin the first free keyframe's distance to it.
    prior = _scale_prior(T_cam_world, fixed)

    n_obs = len(obs_kf)
    obs_slot = slot[obs_kf]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R = R0.copy()
        t = t0.copy()
        if n_free:
            cam = x[: 6 * n_free].reshape(n_free, 6)
            R[free] = rodrigues(cam[:, :3]) @ R0[free]
            t[free] = cam[:, 3:]
        return R, t, x[6 * n_free :].reshape(n_pt, 3)

    def residuals(x: np.ndarray) -> np.ndarray:
        R, t, P = unpack(x)
        X = np.einsum("oij,oj->oi", R[obs_kf], P[obs_pt]) + t[obs_kf]
        z = np.where(X[:, 2] > 1e-9, X[:, 2], 1e-9)
        r = np.empty(2 * n_obs + (1 if prior else 0))
        r[0 : 2 * n_obs : 2] = fx * X[:, 0] / z + cx - obs_uv[:, 0]
        r[1 : 2 * n_obs : 2] = fy * X[:, 1] / z + cy - obs_uv[:, 1]
        if prior:
            a, b, d0 = prior
            ca = -R[a].T @ t[a]
            cb = -R[b].T @ t[b]
            r[-1] = _SCALE_PRIOR_WEIGHT * (np.linalg.norm(cb - ca) / d0 - 1.0)
        return r

    # Jacobian sparsity: residual rows 2o, 2o+1 touch their keyframe's 6 and their point's 3 columns.
    rows, cols = [], []
    has_cam = obs_slot >= 0
    obs_idx = np.arange(n_obs)
    for axis in range(2):
        r = 2 * obs_idx + axis
        for j in range(6):
            rows.append(r[has_cam])
            cols.append(6 * obs_slot[has_cam] + j)
        for j in range(3):
            rows.append(r)
            cols.append(6 * n_free + 3 * obs_pt + j)
    if prior:
        a, b, _ = prior
        for k in (a, b):
            if slot[k] >= 0:
                rows.append(np.full(6, 2 * n_obs))
                cols.append(6 * slot[k] + np.arange(6))
    rows_a = np.concatenate(rows)
    cols_a = np.concatenate(cols)
    n_res = 2 * n_obs + (1 if prior else 0)
    n_par = 6 * n_free + 3 * n_pt
    sparsity = coo_matrix((np.ones(len(rows_a), dtype=np.int8), (rows_a, cols_a)), shape=(n_res, n_par)).tocsr()
    sparsity.data[:] = 1

    x0 = np.concatenate([np.concatenate([np.zeros((n_free, 3)), t0[free]], axis=1).ravel(), points.ravel()])
    r0 = residuals(x0)
    initial_rms = float(np.sqrt(np.mean(r0[: 2 * n_obs] ** 2) * 2)) if n_obs else 0.0
    result = least_squares(
        residuals,
        x0,
        jac_sparsity=sparsity,
        method="trf",
        loss="huber",
        f_scale=huber_px,
        x_scale="jac",
        tr_solver="lsmr",
        max_nfev=max_iterations,
        xtol=1e-10,
        ftol=1e-8,
        gtol=1e-10,
    )
    R, t, P = unpack(result.x)
    T = compose_poses(R, t)
    errors = reprojection_errors(K, T, P, obs_kf, obs_pt, obs_uv)
    return BundleResult(T, P, errors, initial_rms, rms_px(errors), int(result.nfev))


def _scale_prior(T_cam_world: np.ndarray, fixed: np.ndarray) -> tuple[int, int, float] | None:
    """``(anchor, other, distance)`` of the scale prior when fewer than two keyframes are fixed."""
    free = np.flatnonzero(~fixed)
    if fixed.sum() >= 2 or len(free) == 0:
        return None
    anchor, other = int(np.flatnonzero(fixed)[0]), int(free[0])
    centres = -np.einsum("kji,kj->ki", T_cam_world[:, :3, :3], T_cam_world[:, :3, 3])
    d0 = float(np.linalg.norm(centres[other] - centres[anchor]))
    return (anchor, other, d0) if d0 > 1e-12 else None


def skew(v: np.ndarray) -> np.ndarray:
    """``[N, 3]`` → cross-product matrices ``[N, 3, 3]``."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def huber_cost(err: np.ndarray, huber: float) -> float:
    """Huber cost of pixel errors ``[O]`` (quadratic up to ``huber`` px, linear beyond)."""
    e = np.where(np.isfinite(err), err, 1e6)
    return float(np.sum(np.where(e <= huber, e * e, 2 * huber * e - huber * huber)))


class _GroupSum:
    """Sums rows of arrays by an integer key; the grouping is computed once (BA structure is fixed)."""

    def __init__(self, keys: np.ndarray, n_groups: int) -> None:
        self.order = np.argsort(keys, kind="stable")
        ordered = keys[self.order]
        self.starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]]) if len(keys) else np.zeros(0, int)
        self.ids = ordered[self.starts] if len(keys) else np.zeros(0, int)
        self.n = n_groups

    def __call__(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((self.n,) + values.shape[1:])
        if len(self.ids):
            out[self.ids] = np.add.reduceat(values[self.order], self.starts, axis=0)
        return out


def _block_csr_layout(obs_slot: np.ndarray, obs_pt: np.ndarray, n_free: int, n_pt: int):
    """CSR structure of the ``[6F, 3M]`` keyframe–point coupling, one ``6×3`` block per observation.

    Returns ``(indices, indptr, perm)``: ``blocks.reshape(-1)[perm]`` is the CSR data array of
    blocks ``[O, 6, 3]`` given in observation order.
    """
    by_slot = _GroupSum(obs_slot, n_free)
    counts = np.bincount(obs_slot, minlength=n_free)
    block_index = np.arange(len(obs_slot) * 18).reshape(-1, 6, 3)
    perm_parts, index_parts = [], []
    bounds = np.r_[0, np.cumsum(counts)]
    for s in range(n_free):
        obs = by_slot.order[bounds[s] : bounds[s + 1]]
        perm_parts.append(block_index[obs].transpose(1, 0, 2).reshape(-1))
        cols = (3 * obs_pt[obs])[:, None] + np.arange(3)[None]
        index_parts.append(np.tile(cols.reshape(-1), 6))
    perm = np.concatenate(perm_parts) if perm_parts else np.zeros(0, int)
    indices = np.concatenate(index_parts) if index_parts else np.zeros(0, int)
    row_lengths = np.repeat(3 * counts, 6)
    indptr = np.r_[0, np.cumsum(row_lengths)]
    return indices, indptr, perm


class BundleProblem:
    """The fixed structure of one bundle adjustment: observations, free keyframes, group sums,
    the sparse layout of the keyframe–point coupling and the scale prior."""

    def __init__(
        self,
        K: np.ndarray,
        T_cam_world: np.ndarray,
        n_pt: int,
        obs_kf: np.ndarray,
        obs_pt: np.ndarray,
        obs_uv: np.ndarray,
        fixed: np.ndarray,
        huber_px: float,
    ) -> None:
        self.K, self.obs_kf, self.obs_pt, self.obs_uv, self.huber_px = K, obs_kf, obs_pt, obs_uv, huber_px
        self.n_pt = n_pt
        self.free = np.flatnonzero(~fixed)
        self.n_free = len(self.free)
        self.slot = np.full(len(T_cam_world), -1, dtype=np.int64)
        self.slot[self.free] = np.arange(self.n_free)
        obs_slot = self.slot[obs_kf]
        self.on_free = obs_slot >= 0
        self.free_slot = obs_slot[self.on_free]
        self.free_pt = obs_pt[self.on_free]
        self.prior = _scale_prior(T_cam_world, fixed)
        self.sum_by_point = _GroupSum(obs_pt, n_pt)
        self.sum_free_by_point = _GroupSum(self.free_pt, n_pt)
        self.sum_by_slot = _GroupSum(self.free_slot, self.n_free)
        if self.n_free:
            self.layout = _block_csr_layout(self.free_slot, self.free_pt, self.n_free, n_pt)

    def coupling(self, blocks: np.ndarray) -> csr_matrix:
        """``[6F, 3M]`` sparse matrix of per-observation ``[Of, 6, 3]`` blocks."""
        indices, indptr, perm = self.layout
        return csr_matrix((blocks.reshape(-1)[perm], indices, indptr), shape=(6 * self.n_free, 3 * self.n_pt))

    def prior_residual(self, R: np.ndarray, t: np.ndarray) -> float:
        assert self.prior is not None
        a, b, d0 = self.prior
        ca, cb = -R[a].T @ t[a], -R[b].T @ t[b]
        return float(_SCALE_PRIOR_WEIGHT * (np.linalg.norm(cb - ca) / d0 - 1.0))

    def errors(self, R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
        return reprojection_errors(self.K, compose_poses(R, t), P, self.obs_kf, self.obs_pt, self.obs_uv)

    def cost(self, R: np.ndarray, t: np.ndarray, P: np.ndarray) -> float:
        c = huber_cost(self.errors(R, t, P), self.huber_px)
        return c + (self.prior_residual(R, t) ** 2 if self.prior else 0.0)

    def linearise(self, R: np.ndarray, t: np.ndarray, P: np.ndarray) -> dict[str, Any]:
        """Huber-weighted normal equations at ``(R, t, P)``: point blocks ``V [M, 3, 3]``, point
        gradient ``gp [M, 3]`` and, with free keyframes, ``U [6F, 6F]``, ``g [6F]``, the coupling
        blocks ``Wb [Of, 6, 3]`` and their sparse matrix ``W``."""
        K, obs_kf, obs_pt, on_free = self.K, self.obs_kf, self.obs_pt, self.on_free
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        a = np.einsum("oij,oj->oi", R[obs_kf], P[obs_pt])
        X = a + t[obs_kf]
        z = X[:, 2]
        valid = z > 1e-9
        zs = np.where(valid, z, 1.0)
        e = np.stack([fx * X[:, 0] / zs + cx, fy * X[:, 1] / zs + cy], axis=1) - self.obs_uv
        en = np.linalg.norm(e, axis=1)
        w = np.where(en <= self.huber_px, 1.0, self.huber_px / np.maximum(en, 1e-12)) * valid
        e = e * valid[:, None]
        Jproj = np.zeros((len(obs_kf), 2, 3))
        Jproj[:, 0, 0] = fx / zs
        Jproj[:, 0, 2] = -fx * X[:, 0] / zs**2
        Jproj[:, 1, 1] = fy / zs
        Jproj[:, 1, 2] = -fy * X[:, 1] / zs**2
        Jp = Jproj @ R[obs_kf]  # [O, 2, 3]
        wJp = w[:, None, None] * Jp
        lin: dict[str, Any] = {
            "V": self.sum_by_point(np.einsum("oki,okj->oij", wJp, Jp)),
            "gp": self.sum_by_point(np.einsum("oki,ok->oi", wJp, e)),
        }
        if not self.n_free:
            return lin
        n_free = self.n_free
        Jc = np.concatenate([-(Jproj[on_free] @ skew(a[on_free])), Jproj[on_free]], axis=2)  # [Of, 2, 6]
        wJc = w[on_free, None, None] * Jc
        U = self.sum_by_slot(np.einsum("oki,okj->oij", wJc, Jc))
        gc = self.sum_by_slot(np.einsum("oki,ok->oi", wJc, e[on_free]))
        Wb = np.einsum("oki,okj->oij", wJc, Jp[on_free])  # [Of, 6, 3]
        U_full = np.zeros((6 * n_free, 6 * n_free))
        for s_ in range(n_free):
            U_full[6 * s_ : 6 * s_ + 6, 6 * s_ : 6 * s_ + 6] = U[s_]
        g_full = gc.reshape(-1)
        if self.prior:
            Js, r_s = self.prior_jacobian(R, t)
            U_full += np.outer(Js, Js)
            g_full = g_full + Js * r_s
        lin.update(U=U_full, g=g_full, Wb=Wb, W=self.coupling(Wb))
        return lin

    def prior_jacobian(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, float]:
        """Row ``[6F]`` of the scale prior's Jacobian over the free keyframes, and its residual."""
        assert self.prior is not None
        pa, pb, d0 = self.prior
        ca, cb = -R[pa].T @ t[pa], -R[pb].T @ t[pb]
        diff = cb - ca
        dist = max(float(np.linalg.norm(diff)), 1e-12)
        r_s = _SCALE_PRIOR_WEIGHT * (dist / d0 - 1.0)
        dr_dc = _SCALE_PRIOR_WEIGHT * diff / (dist * d0)
        Js = np.zeros(6 * self.n_free)
        for k, sign in ((pa, -1.0), (pb, 1.0)):
            s = self.slot[k]
            if s >= 0:
                # c = -R^T t with R ← exp(ω) R: dc/dω = -R^T [t]×, dc/dt = -R^T.
                dc_dw = -R[k].T @ skew(t[k][None])[0]
                dc_dt = -R[k].T
                Js[6 * s : 6 * s + 3] = sign * dr_dc @ dc_dw
                Js[6 * s + 3 : 6 * s + 6] = sign * dr_dc @ dc_dt
        return Js, r_s

    def solve(self, lin: dict[str, Any], lam: float) -> tuple[np.ndarray, np.ndarray]:
        """Damped step ``(keyframes [6F], points [M, 3])``; raises ``LinAlgError`` when singular."""
        V, gp = lin["V"], lin["gp"]
        Vd = V + (lam * np.einsum("pii->pi", V) + 1e-9)[:, :, None] * np.eye(3)[None]
        Vinv = np.linalg.inv(Vd)
        Vinv_gp = np.einsum("pij,pj->pi", Vinv, gp)
        if not self.n_free:
            return np.zeros(0), -Vinv_gp
        U_full, Wb, free_pt, free_slot = lin["U"], lin["Wb"], self.free_pt, self.free_slot
        # Schur complement on the keyframes: S = U - W V^-1 W^T, block by block.
        Y = np.einsum("oij,ojk->oik", Wb, Vinv[free_pt])  # W V^-1 per observation
        S = U_full + np.diag(lam * np.diag(U_full) + 1e-9) - (self.coupling(Y) @ lin["W"].T).toarray()
        rhs = -lin["g"] + self.sum_by_slot(np.einsum("oij,oj->oi", Wb, Vinv_gp[free_pt])).reshape(-1)
        dc = np.linalg.solve(S, rhs)
        Wt_dc = self.sum_free_by_point(np.einsum("oij,oi->oj", Wb, dc.reshape(self.n_free, 6)[free_slot]))
        return dc, -Vinv_gp - np.einsum("pij,pj->pi", Vinv, Wt_dc)

    def apply(
        self, R: np.ndarray, t: np.ndarray, P: np.ndarray, dc: np.ndarray, dp: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        R_new, t_new = R.copy(), t.copy()
        if self.n_free:
            free = self.free
            step = dc.reshape(self.n_free, 6)
            R_new[free] = rodrigues(step[:, :3]) @ R[free]
            t_new[free] = t[free] + step[:, 3:]
        return R_new, t_new, P + dp


def bundle_adjust(
    K: np.ndarray,
    T_cam_world: np.ndarray,
    points: np.ndarray,
    obs_kf: np.ndarray,
    obs_pt: np.ndarray,
    obs_uv: np.ndarray,
    fixed: np.ndarray,
    *,
    huber_px: float = 2.0,
    max_iterations: int = 20,
    tolerance: float = 1e-7,
) -> BundleResult:
    """Jointly refine free keyframe poses and all given points (Levenberg–Marquardt, Schur complement).

    Args:
        K: ``[3, 3]`` intrinsics.
        T_cam_world: ``[K, 4, 4]`` world→camera of the keyframes taking part.
        points: ``[M, 3]`` world points taking part (every one observed at least once).
        obs_kf, obs_pt: ``[O]`` int64 keyframe and point row of each observation.
        obs_uv: ``[O, 2]`` observed pixels.
        fixed: ``[K]`` bool, keyframes held constant (at least one).
        huber_px: Huber threshold in pixels on each observation's 2D error.
        max_iterations: cap on Levenberg–Marquardt iterations (each one linearisation).
        tolerance: stop when an accepted step lowers the robust cost by less than this share.
    """
    fixed = np.asarray(fixed, dtype=bool)
    if not fixed.any():
        raise ValueError("bundle_adjust needs at least one fixed keyframe (the gauge)")
    problem = BundleProblem(K, T_cam_world, len(points), obs_kf, obs_pt, obs_uv, fixed, huber_px)
    R = T_cam_world[:, :3, :3].copy()
    t = T_cam_world[:, :3, 3].copy()
    P = np.asarray(points, dtype=np.float64).copy()

    cost = problem.cost(R, t, P)
    initial_errors = problem.errors(R, t, P)
    lam = 1e-4
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        lin = problem.linearise(R, t, P)
        improved = False
        rel = 0.0
        while lam < 1e8:
            try:
                dc, dp = problem.solve(lin, lam)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            R_new, t_new, P_new = problem.apply(R, t, P, dc, dp)
            new_cost = problem.cost(R_new, t_new, P_new)
            if new_cost < cost:
                improved = True
                rel = (cost - new_cost) / max(cost, 1e-12)
                R, t, P, cost = R_new, t_new, P_new, new_cost
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < tolerance:
            break

    T_out = compose_poses(R, t)
    errors = reprojection_errors(K, T_out, P, obs_kf, obs_pt, obs_uv)
    return BundleResult(T_out, P, errors, rms_px(initial_errors), rms_px(errors), iterations)


def compose_poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotations ``[K, 3, 3]`` and translations ``[K, 3]`` → poses ``[K, 4, 4]``."""
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def rms_px(errors: np.ndarray) -> float:
    """Root mean square of the finite pixel errors ``[O]`` (0 when there are none)."""
    finite = errors[np.isfinite(errors)]
    return float(np.sqrt(np.mean(finite**2))) if len(finite) else 0.0
