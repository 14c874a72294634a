"""Bundle adjustment that refines the camera too: the focal length (and the radial ``k1``) shared
by all keyframes as free parameters beside their poses and the points, and their 1σ
(self-calibration of ``--camera auto``, ``slam/autocalib.py``; COLMAP's ``refine_focal_length`` and
``refine_extra_params``).

:func:`bundle_adjust_intrinsics` extends :class:`~arthrosplat.slam.bundle.BundleProblem`'s
Levenberg–Marquardt with a small intrinsics block appended to the keyframe system; the points are
eliminated by the same Schur complement. :func:`project_radial` is its camera model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from arthrosplat.slam.bundle import BundleProblem, BundleResult, compose_poses, huber_cost, rms_px, skew


@dataclass
class IntrinsicsResult:
    """:func:`bundle_adjust_intrinsics`'s refined map and intrinsics, with their 1σ.

    Attributes:
        bundle: the refined poses, points and per-observation errors (px, through the new intrinsics).
        fx, fy: refined focal lengths (px); their ratio is the starting ``K``'s (square pixels stay square).
        k1: radial distortion on normalised coordinates (``u = fx·(1 + k1·r²)·x/z + cx``); the
            starting value when it was held fixed.
        sigma_fx: 1σ of ``fx`` (px): the intrinsics block of ``(JᵀWJ)⁻¹`` after the points are
            eliminated (their marginal covariance), times the residual variance.
        sigma_k1: 1σ of ``k1`` (``None`` when it was held fixed).
        residual_sigma_px: the residual standard deviation behind those σ, px per coordinate.
    """

    bundle: BundleResult
    fx: float
    fy: float
    k1: float
    sigma_fx: float
    sigma_k1: float | None
    residual_sigma_px: float


def project_radial(
    K: np.ndarray, k1: float, T_cam_world: np.ndarray, points: np.ndarray, obs_kf: np.ndarray, obs_pt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[O, 2]`` and depths ``[O]`` of each observation's point through ``K [3, 3]`` and a
    one-coefficient radial lens ``k1`` (OpenCV's model truncated after ``k1``)."""
    X = np.einsum("oij,oj->oi", T_cam_world[obs_kf, :3, :3], points[obs_pt]) + T_cam_world[obs_kf, :3, 3]
    z = X[:, 2]
    zs = np.where(z > 1e-9, z, 1.0)
    xn, yn = X[:, 0] / zs, X[:, 1] / zs
    d = 1.0 + k1 * (xn * xn + yn * yn)
    return np.stack([K[0, 0] * d * xn + K[0, 2], K[1, 1] * d * yn + K[1, 2]], axis=1), z


class IntrinsicsProblem:
    """A :class:`BundleProblem` with a shared intrinsics block: the focal length (``fx``, with ``fy``
    tied by the starting aspect ratio) and optionally ``k1``, appended to the keyframe system
    (COLMAP's ``refine_focal_length`` and ``refine_extra_params``). The principal point stays fixed."""

    def __init__(self, base: BundleProblem, K: np.ndarray, refine_k1: bool) -> None:
        self.base = base
        self.aspect = float(K[1, 1] / K[0, 0])
        self.cx, self.cy = float(K[0, 2]), float(K[1, 2])
        self.n_i = 2 if refine_k1 else 1

    def K_of(self, theta: np.ndarray) -> np.ndarray:
        """``K [3, 3]`` of intrinsics ``theta = (fx, k1)``."""
        return np.array([[theta[0], 0.0, self.cx], [0.0, theta[0] * self.aspect, self.cy], [0.0, 0.0, 1.0]])

    def errors(self, R: np.ndarray, t: np.ndarray, P: np.ndarray, theta: np.ndarray) -> np.ndarray:
        b = self.base
        uv, z = project_radial(self.K_of(theta), float(theta[1]), compose_poses(R, t), P, b.obs_kf, b.obs_pt)
        err = np.linalg.norm(uv - b.obs_uv, axis=1)
        return np.where((z > 0) & np.isfinite(err), err, np.inf)

    def cost(self, R: np.ndarray, t: np.ndarray, P: np.ndarray, theta: np.ndarray) -> float:
        b = self.base
        c = huber_cost(self.errors(R, t, P, theta), b.huber_px)
        return c + (b.prior_residual(R, t) ** 2 if b.prior else 0.0)

    def linearise(self, R: np.ndarray, t: np.ndarray, P: np.ndarray, theta: np.ndarray) -> dict[str, Any]:
        """Huber-weighted normal equations as :meth:`BundleProblem.linearise`, with the keyframe system
        ``U [6F + I, 6F + I]``, ``g [6F + I]`` extended by the ``I`` intrinsics and their point
        coupling ``Wi [M, I, 3]``; also the weighted squared residual ``wsq`` and the count ``n_res``."""
        b = self.base
        fx, k1 = float(theta[0]), float(theta[1])
        fy = fx * self.aspect
        a = np.einsum("oij,oj->oi", R[b.obs_kf], P[b.obs_pt])
        X = a + t[b.obs_kf]
        valid = X[:, 2] > 1e-9
        zs = np.where(valid, X[:, 2], 1.0)
        xn, yn = X[:, 0] / zs, X[:, 1] / zs
        r2 = xn * xn + yn * yn
        d = 1.0 + k1 * r2
        e = np.stack([fx * d * xn + self.cx, fy * d * yn + self.cy], axis=1) - b.obs_uv
        en = np.linalg.norm(e, axis=1)
        w = np.where(en <= b.huber_px, 1.0, b.huber_px / np.maximum(en, 1e-12)) * valid
        e = e * valid[:, None]
        # d(pixel)/d(normalised coordinates), then d(normalised)/d(camera point).
        Jd = np.empty((len(xn), 2, 2))
        Jd[:, 0, 0] = fx * (d + 2 * k1 * xn * xn)
        Jd[:, 0, 1] = Jd[:, 1, 0] = 2 * k1 * xn * yn
        Jd[:, 0, 1] *= fx
        Jd[:, 1, 0] *= fy
        Jd[:, 1, 1] = fy * (d + 2 * k1 * yn * yn)
        Jn = np.zeros((len(xn), 2, 3))
        Jn[:, 0, 0] = Jn[:, 1, 1] = 1.0 / zs
        Jn[:, 0, 2] = -xn / zs
        Jn[:, 1, 2] = -yn / zs
        Jproj = Jd @ Jn
        Jp = Jproj @ R[b.obs_kf]
        Ji = np.stack(
            [np.stack([d * xn, self.aspect * d * yn], axis=1), np.stack([fx * r2 * xn, fy * r2 * yn], axis=1)], axis=2
        )[:, :, : self.n_i]  # [O, 2, I]
        wJp, wJi = w[:, None, None] * Jp, w[:, None, None] * Ji
        on_free = b.on_free
        Jc = np.concatenate([-(Jproj[on_free] @ skew(a[on_free])), Jproj[on_free]], axis=2)
        wJc = w[on_free, None, None] * Jc
        n_c = 6 * b.n_free
        U = np.zeros((n_c + self.n_i, n_c + self.n_i))
        U_blocks = b.sum_by_slot(np.einsum("oki,okj->oij", wJc, Jc))
        for s_ in range(b.n_free):
            U[6 * s_ : 6 * s_ + 6, 6 * s_ : 6 * s_ + 6] = U_blocks[s_]
        U_ci = b.sum_by_slot(np.einsum("oki,okj->oij", wJc, Ji[on_free])).reshape(n_c, self.n_i)
        U[:n_c, n_c:] = U_ci
        U[n_c:, :n_c] = U_ci.T
        U[n_c:, n_c:] = np.einsum("oki,okj->ij", wJi, Ji)
        g = np.concatenate(
            [b.sum_by_slot(np.einsum("oki,ok->oi", wJc, e[on_free])).reshape(-1), np.einsum("oki,ok->i", wJi, e)]
        )
        if b.prior:
            Js, r_s = b.prior_jacobian(R, t)
            U[:n_c, :n_c] += np.outer(Js, Js)
            g[:n_c] += Js * r_s
        Wb = np.einsum("oki,okj->oij", wJc, Jp[on_free])
        return {
            "V": b.sum_by_point(np.einsum("oki,okj->oij", wJp, Jp)),
            "gp": b.sum_by_point(np.einsum("oki,ok->oi", wJp, e)),
            "U": U,
            "g": g,
            "Wb": Wb,
            "W": b.coupling(Wb),
            "Wi": b.sum_by_point(np.einsum("oki,okj->oij", wJi, Jp)),
            "wsq": float(np.sum(w * np.sum(e * e, axis=1))),
            "n_res": 2 * int(valid.sum()),
        }

    def reduced(self, lin: dict[str, Any], lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The damped reduced system ``S [6F + I, 6F + I]``, its right side, and ``V⁻¹ [M, 3, 3]``,
        ``V⁻¹ gp [M, 3]`` for the point back-substitution (points eliminated by the Schur complement)."""
        b = self.base
        V, gp, Wb, Wi = lin["V"], lin["gp"], lin["Wb"], lin["Wi"]
        Vinv = np.linalg.inv(V + (lam * np.einsum("pii->pi", V) + 1e-9)[:, :, None] * np.eye(3)[None])
        Vinv_gp = np.einsum("pij,pj->pi", Vinv, gp)
        n_c = 6 * b.n_free
        Y = b.coupling(np.einsum("oij,ojk->oik", Wb, Vinv[b.free_pt]))  # W_c V⁻¹, [6F, 3M]
        WiT = Wi.transpose(0, 2, 1).reshape(3 * b.n_pt, self.n_i)
        S = lin["U"].copy()
        S[:n_c, :n_c] -= (Y @ lin["W"].T).toarray()
        S_ci = np.asarray(Y @ WiT)
        S[:n_c, n_c:] -= S_ci
        S[n_c:, :n_c] -= S_ci.T
        S[n_c:, n_c:] -= np.einsum("pij,pjk,plk->il", Wi, Vinv, Wi)
        S += np.diag(lam * np.diag(lin["U"]) + 1e-9)
        rhs = -lin["g"]
        rhs[:n_c] += b.sum_by_slot(np.einsum("oij,oj->oi", Wb, Vinv_gp[b.free_pt])).reshape(-1)
        rhs[n_c:] += np.einsum("pij,pj->i", Wi, Vinv_gp)
        return S, rhs, Vinv, Vinv_gp

    def solve(self, lin: dict[str, Any], lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Damped step ``(keyframes [6F], intrinsics [I], points [M, 3])``; ``LinAlgError`` when singular."""
        b = self.base
        S, rhs, Vinv, Vinv_gp = self.reduced(lin, lam)
        step = np.linalg.solve(S, rhs)
        dc, di = step[: 6 * b.n_free], step[6 * b.n_free :]
        Wt_d = b.sum_free_by_point(np.einsum("oij,oi->oj", lin["Wb"], dc.reshape(b.n_free, 6)[b.free_slot]))
        Wt_d += np.einsum("pij,i->pj", lin["Wi"], di)
        return dc, di, -Vinv_gp - np.einsum("pij,pj->pi", Vinv, Wt_d)

    def covariance(self, lin: dict[str, Any]) -> np.ndarray:
        """Covariance ``[I, I]`` of the intrinsics at the linearisation point: the intrinsics block of
        the undamped reduced system's inverse (the points' and poses' uncertainty marginalised),
        scaled by the residual variance (weighted squared residual over the degrees of freedom)."""
        S, _, _, _ = self.reduced(lin, 0.0)
        dof = max(lin["n_res"] - len(S) - 3 * self.base.n_pt, 1)
        return np.linalg.inv(S)[-self.n_i :, -self.n_i :] * (lin["wsq"] / dof)


def bundle_adjust_intrinsics(
    K: np.ndarray,
    T_cam_world: np.ndarray,
    points: np.ndarray,
    obs_kf: np.ndarray,
    obs_pt: np.ndarray,
    obs_uv: np.ndarray,
    fixed: np.ndarray,
    *,
    k1: float = 0.0,
    refine_k1: bool = False,
    huber_px: float = 2.0,
    max_iterations: int = 50,
    tolerance: float = 1e-9,
) -> IntrinsicsResult:
    """:func:`bundle_adjust` with the focal length (and ``k1`` when ``refine_k1``) shared by all
    keyframes as free parameters: self-calibration of ``--camera auto`` (docs/slam.md).

    Arguments as :func:`bundle_adjust`; ``K`` is the starting camera (its principal point and
    ``fy / fx`` are kept), ``k1`` the starting radial coefficient. Needs at least one free keyframe.
    The focal length is only determined when the keyframes' baselines give parallax: from a
    pure rotation the points' depths are free and ``sigma_fx`` (or the solve) says so.
    """
    fixed = np.asarray(fixed, dtype=bool)
    if not fixed.any() or fixed.all():
        raise ValueError("bundle_adjust_intrinsics needs at least one fixed and one free keyframe")
    base = BundleProblem(K, T_cam_world, len(points), obs_kf, obs_pt, obs_uv, fixed, huber_px)
    problem = IntrinsicsProblem(base, K, refine_k1)
    R = T_cam_world[:, :3, :3].copy()
    t = T_cam_world[:, :3, 3].copy()
    P = np.asarray(points, dtype=np.float64).copy()
    theta = np.array([float(K[0, 0]), float(k1)])
    initial_errors = problem.errors(R, t, P, theta)
    cost = problem.cost(R, t, P, theta)
    lam = 1e-4
    iterations = 0
    for _ in range(max_iterations):
        iterations += 1
        lin = problem.linearise(R, t, P, theta)
        improved, rel = False, 0.0
        while lam < 1e8:
            try:
                dc, di, dp = problem.solve(lin, lam)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            R_new, t_new, P_new = base.apply(R, t, P, dc, dp)
            theta_new = theta.copy()
            theta_new[: problem.n_i] += di
            new_cost = problem.cost(R_new, t_new, P_new, theta_new) if theta_new[0] > 0 else np.inf
            if new_cost < cost:
                improved = True
                rel = (cost - new_cost) / max(cost, 1e-12)
                R, t, P, theta, cost = R_new, t_new, P_new, theta_new, new_cost
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < tolerance:
            break
    lin = problem.linearise(R, t, P, theta)
    try:
        cov = problem.covariance(lin)
        sigma = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sigma = np.full(problem.n_i, np.inf)  # a singular system: the intrinsics are not determined
    errors = problem.errors(R, t, P, theta)
    dof = max(lin["n_res"] - 6 * base.n_free - problem.n_i - 3 * base.n_pt, 1)
    return IntrinsicsResult(
        bundle=BundleResult(compose_poses(R, t), P, errors, rms_px(initial_errors), rms_px(errors), iterations),
        fx=float(theta[0]),
        fy=float(theta[0] * problem.aspect),
        k1=float(theta[1]),
        sigma_fx=float(sigma[0]),
        sigma_k1=float(sigma[1]) if refine_k1 else None,
        residual_sigma_px=float(np.sqrt(lin["wsq"] / dof)),
    )
