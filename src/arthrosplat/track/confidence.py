"""How well a frame's pose is determined by its 2D–3D correspondences (``position_sigma``).

A pose from PnP is only as good as the geometry of its points: a map seen from far away (depth
many times the camera's motion), a narrow cone of points or a near-planar patch leave the
camera's position along some direction nearly free — a lateral shift and a rotation of
``shift / depth`` give almost the same image. RANSAC still returns a pose there, with many
inliers and a small reprojection error, and a tracker that trusts the inlier count reports it as
localised. :func:`position_sigma` measures that freedom: the 1-σ uncertainty of the camera centre
along its worst direction, from the Gauss–Newton covariance of the reprojection error.

With the pose perturbed on the left, ``X_c' = X_c + ω × X_c + v`` (camera axes), the pixel
Jacobian is ``∂u/∂X_c · [I | −[X_c]×]``; the covariance of ``(v, ω)`` is ``σ² (JᵀJ)⁻¹`` and, to
first order, the camera centre ``c = −Rᵀ t`` moves by ``−Rᵀ v``, so the centre's covariance has
the eigenvalues of the ``v`` block.
"""

from __future__ import annotations

import numpy as np

#: Measurement noise assumed at least (px): sub-pixel LK/PnP residuals on clean (synthetic)
#: correspondences would otherwise claim a precision no tracker has.
MIN_SIGMA_PX = 0.5


def position_sigma(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray, uv: np.ndarray) -> float:
    """1-σ uncertainty of the camera centre along its least determined direction (world units).

    Args:
        K: ``[3, 3]`` intrinsics (pixels of ``uv``).
        T_cam_world: ``[4, 4]`` the pose (camera←world).
        points: ``[N, 3]`` world points; ``uv``: ``[N, 2]`` their measured pixels (same convention
            as ``K``, e.g. centres at +0.5).

    Returns ``inf`` when fewer than 4 points lie in front of the camera or the normal matrix is
    singular (the position is not determined at all). The noise ``σ`` is the residuals' RMS
    (``2N − 6`` degrees of freedom), at least :data:`MIN_SIGMA_PX`.
    """
    X = np.asarray(points, dtype=np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    uv = np.asarray(uv, dtype=np.float64)
    front = X[:, 2] > 1e-9
    X, uv = X[front], uv[front]
    n = len(X)
    if n < 4:
        return float("inf")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    proj = np.column_stack([fx * x / z + cx, fy * y / z + cy])
    residual = proj - uv
    sigma2 = max(float((residual**2).sum()) / max(2 * n - 6, 1), MIN_SIGMA_PX**2)
    du = np.zeros((n, 2, 3))
    du[:, 0, 0] = fx / z
    du[:, 0, 2] = -fx * x / z**2
    du[:, 1, 1] = fy / z
    du[:, 1, 2] = -fy * y / z**2
    skew = np.zeros((n, 3, 3))  # −[X]× : ∂(ω × X)/∂ω
    skew[:, 0, 1], skew[:, 0, 2] = z, -y
    skew[:, 1, 0], skew[:, 1, 2] = -z, x
    skew[:, 2, 0], skew[:, 2, 1] = y, -x
    J = np.concatenate([du, du @ skew], axis=2).reshape(2 * n, 6)
    normal = J.T @ J
    try:
        cov = sigma2 * np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return float("inf")
    eig = np.linalg.eigvalsh(0.5 * (cov[:3, :3] + cov[:3, :3].T))
    if not np.all(np.isfinite(eig)) or np.linalg.cond(normal) > 1e14:
        return float("inf")
    return float(np.sqrt(max(eig[-1], 0.0)))
