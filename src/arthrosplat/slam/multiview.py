"""Multi-view geometry of the SLAM stage: two-view initialisation, triangulation, PnP.

Pixel coordinates here are arthrosplat's (centres at +0.5) with the matching ``K``
(:attr:`Camera.K`). Projection is plain arithmetic, so OpenCV's geometric solvers take these
coordinates and ``K`` unchanged; only pixel-addressing calls (optical flow) need the −0.5 shift.
Poses are ``T_cam_world`` ``[4, 4]`` (world→camera) because that is what projection uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from arthrosplat.geometry import invert_pose, make_pose
from arthrosplat.slam.bundle import bundle_adjust


def to_normalised(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``[N, 2]`` → normalised image coordinates ``[N, 2]`` (``x = (u - cx) / fx``)."""
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)


def project(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ``points [N, 3]`` (world) → ``(uv [N, 2] pixels, z [N] camera depth)``; no nan masking."""
    X = points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = X[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    uv = np.stack([K[0, 0] * X[:, 0] / safe + K[0, 2], K[1, 1] * X[:, 1] / safe + K[1, 2]], axis=1)
    return uv, z


@dataclass
class Triangulation:
    """Result of :func:`triangulate_tracks` for ``P`` candidate points.

    Attributes:
        points: ``[P, 3]`` float64 world coordinates.
        parallax_deg: ``[P]`` largest angle between two viewing rays of the point, degrees.
        max_error_px: ``[P]`` largest reprojection error over its views, pixels.
        min_depth: ``[P]`` smallest camera-frame depth over its views (≤ 0: behind a camera).
    """

    points: np.ndarray
    parallax_deg: np.ndarray
    max_error_px: np.ndarray
    min_depth: np.ndarray

    def good(self, min_parallax_deg: float, max_error_px: float) -> np.ndarray:
        """``[P]`` bool: in front of every camera, enough parallax, small reprojection error."""
        return (
            (self.min_depth > 0)
            & (self.parallax_deg >= min_parallax_deg)
            & (self.max_error_px <= max_error_px)
            & np.all(np.isfinite(self.points), axis=1)
        )


def triangulate_tracks(
    K: np.ndarray,
    T_cam_world: np.ndarray,
    obs_point: np.ndarray,
    obs_view: np.ndarray,
    obs_uv: np.ndarray,
    n_points: int,
) -> Triangulation:
    """Triangulate ``n_points`` points from any number of views each (midpoint of the rays).

    The point minimises the summed squared distance to its viewing rays (a 3×3 solve per point,
    vectorised over all points); bundle adjustment refines it in image space afterwards.

    Args:
        K: ``[3, 3]`` intrinsics.
        T_cam_world: ``[V, 4, 4]`` world→camera of the views.
        obs_point: ``[O]`` int64 point (0..n_points-1) of each observation.
        obs_view: ``[O]`` int64 view of each observation.
        obs_uv: ``[O, 2]`` pixels.
        n_points: number of points; each needs ≥ 2 observations from different views.
    """
    T_world_cam = invert_pose(T_cam_world)
    xy = to_normalised(obs_uv, K)
    rays_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    rays = np.einsum("oij,oj->oi", T_world_cam[obs_view, :3, :3], rays_cam)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    centres = T_world_cam[obs_view, :3, 3]
    # Normal equations of the ray-distance least squares: sum (I - d d^T) X = sum (I - d d^T) c.
    projector = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
    A = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(A, obs_point, projector)
    np.add.at(b, obs_point, np.einsum("oij,oj->oi", projector, centres))
    det = np.linalg.det(A)
    ok = np.abs(det) > 1e-18
    points = np.full((n_points, 3), np.nan)
    if ok.any():
        points[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]

    # Parallax: the largest angle between any ray of a point and its first ray (cheap, close to
    # the true maximum for the short baselines of a sequence).
    first = np.full(n_points, -1, dtype=np.int64)
    order = np.argsort(obs_point, kind="stable")
    sorted_points = obs_point[order]
    starts = np.flatnonzero(np.r_[True, sorted_points[1:] != sorted_points[:-1]])
    first[sorted_points[starts]] = order[starts]
    cosines = np.clip(np.einsum("oi,oi->o", rays, rays[first[obs_point]]), -1.0, 1.0)
    min_cos = np.ones(n_points)
    np.minimum.at(min_cos, obs_point, cosines)
    parallax = np.degrees(np.arccos(min_cos))

    X = np.einsum("oij,oj->oi", T_cam_world[obs_view, :3, :3], points[obs_point]) + T_cam_world[obs_view, :3, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * X[:, 0] / z + K[0, 2], K[1, 1] * X[:, 1] / z + K[1, 2]], axis=1)
        err = np.linalg.norm(uv - obs_uv, axis=1)
    err = np.where(np.isfinite(err), err, np.inf)
    max_err = np.zeros(n_points)
    np.maximum.at(max_err, obs_point, err)
    min_depth = np.full(n_points, np.inf)
    np.minimum.at(min_depth, obs_point, np.where(np.isfinite(z), z, -np.inf))
    return Triangulation(points, parallax, max_err, min_depth)


@dataclass
class TwoViewInit:
    """A successful two-view initialisation.

    Attributes:
        T_cam1_cam0: ``[4, 4]`` pose of the second view relative to the first (unit baseline).
        points: ``[N, 3]`` points in the first camera's frame (nan where rejected).
        good: ``[N]`` bool, the points that passed cheirality, parallax and error checks.
        inliers: ``[N]`` bool, the essential-matrix inliers.
        median_parallax_deg: median parallax of the good points.
    """

    T_cam1_cam0: np.ndarray
    points: np.ndarray
    good: np.ndarray
    inliers: np.ndarray
    median_parallax_deg: float


def initialise_two_view(
    K: np.ndarray,
    uv0: np.ndarray,
    uv1: np.ndarray,
    *,
    threshold_px: float = 1.0,
    min_parallax_deg: float = 1.0,
    min_median_parallax_deg: float = 2.0,
    min_points: int = 50,
    seed: int = 0,
) -> TwoViewInit | None:
    """Relative pose and structure from two views of the same tracks, or ``None`` when too weak.

    Essential matrix by RANSAC (OpenCV's five-point solver), pose by the cheirality test of
    ``recoverPose``, triangulation, a two-view bundle adjustment of pose and points, and per-point
    checks. ``None`` when fewer than
    ``min_points`` points survive or the median parallax is below ``min_median_parallax_deg``
    (a near-pure rotation or too short a baseline: wait for more motion).

    Args:
        K: ``[3, 3]``; uv0, uv1: ``[N, 2]`` pixel positions of the same tracks in both views.
    """
    if len(uv0) < max(min_points, 8):
        return None
    cv2.setRNGSeed(seed)
    x0 = to_normalised(uv0, K)
    x1 = to_normalised(uv1, K)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    # RANSAC on a seeded subset (its cost grows with the point count), inliers over all points.
    rng = np.random.default_rng(seed)
    subset = rng.choice(len(x0), size=min(len(x0), 1000), replace=False)
    E, _ = cv2.findEssentialMat(
        x0[subset],
        x1[subset],
        np.eye(3),
        method=cv2.RANSAC,
        prob=0.999,
        threshold=threshold_px / focal,
        maxIters=2000,
    )
    if E is None or E.shape != (3, 3):
        return None
    inliers = _sampson_distance(E, x0, x1) * focal < threshold_px
    if inliers.sum() < min_points:
        return None
    inlier_mask = inliers.astype(np.uint8).reshape(-1, 1)
    _, R, t, _ = cv2.recoverPose(E, x0, x1, np.eye(3), mask=inlier_mask)
    T10 = make_pose(R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12))
    n = len(uv0)
    idx = np.flatnonzero(inliers)
    obs_point = np.concatenate([np.arange(len(idx)), np.arange(len(idx))])
    obs_view = np.concatenate([np.zeros(len(idx), dtype=np.int64), np.ones(len(idx), dtype=np.int64)])
    tri = triangulate_tracks(
        K,
        np.stack([np.eye(4), T10]),
        obs_point,
        obs_view,
        np.concatenate([uv0[idx], uv1[idx]]),
        len(idx),
    )
    good_sub = tri.good(min_parallax_deg, 4.0 * threshold_px)
    # Cheap rejections first: most calls come while the baseline is still too short.
    if good_sub.sum() < min_points or np.median(tri.parallax_deg[good_sub]) < 0.8 * min_median_parallax_deg:
        return None
    # The RANSAC model comes from a minimal sample: refine pose and points on all good points
    # (two-view bundle adjustment; the first camera and the unit baseline fix the gauge).
    sub = np.flatnonzero(good_sub)
    remap = np.full(len(idx), -1)
    remap[sub] = np.arange(len(sub))
    keep_obs = good_sub[obs_point]
    ba = bundle_adjust(
        K,
        np.stack([np.eye(4), T10]),
        tri.points[sub],
        obs_view[keep_obs],
        remap[obs_point[keep_obs]],
        np.concatenate([uv0[idx], uv1[idx]])[keep_obs],
        np.array([True, False]),
        huber_px=threshold_px,
    )
    T10 = ba.T_cam_world[1]
    T10[:3, 3] /= max(np.linalg.norm(T10[:3, 3]), 1e-12)
    tri = triangulate_tracks(
        K,
        np.stack([np.eye(4), T10]),
        obs_point,
        obs_view,
        np.concatenate([uv0[idx], uv1[idx]]),
        len(idx),
    )
    good_sub = tri.good(min_parallax_deg, 4.0 * threshold_px)
    good = np.zeros(n, dtype=bool)
    good[idx[good_sub]] = True
    if good.sum() < min_points:
        return None
    median_parallax = float(np.median(tri.parallax_deg[good_sub]))
    if median_parallax < min_median_parallax_deg:
        return None
    points = np.full((n, 3), np.nan)
    points[idx] = tri.points
    return TwoViewInit(T10, points, good, inliers, median_parallax)


def _sampson_distance(E: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """First-order geometric distance ``[N]`` of normalised correspondences to the epipolar geometry."""
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], axis=1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)
    Ex0 = h0 @ E.T
    Etx1 = h1 @ E
    num = np.einsum("ni,ni->n", h1, Ex0)
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-30))


@dataclass
class PoseEstimate:
    """PnP result: ``T_cam_world [4, 4]``, ``inliers [N]`` bool, RMS inlier error in pixels."""

    T_cam_world: np.ndarray
    inliers: np.ndarray
    rms_px: float


def estimate_pose(
    K: np.ndarray,
    points: np.ndarray,
    uv: np.ndarray,
    *,
    guess: np.ndarray | None = None,
    threshold_px: float = 2.0,
    min_inliers: int = 20,
    iterations: int = 100,
    seed: int = 0,
) -> PoseEstimate | None:
    """Camera pose from 2D–3D correspondences: PnP-RANSAC, then Levenberg–Marquardt on the inliers.

    Args:
        K: ``[3, 3]``; points: ``[N, 3]`` world; uv: ``[N, 2]`` pixels.
        guess: ``[4, 4]`` T_cam_world to start from (the motion prediction), or ``None``.
        threshold_px: RANSAC inlier threshold in pixels.

    Returns ``None`` when fewer than ``min_inliers`` correspondences agree.
    """
    n = len(points)
    if n < max(min_inliers, 6):
        return None
    cv2.setRNGSeed(seed)
    obj = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if guess is not None:
        rvec0, _ = cv2.Rodrigues(guess[:3, :3])
        tvec0 = guess[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            rvec0.copy(),
            tvec0,
            useExtrinsicGuess=True,
            iterationsCount=iterations,
            reprojectionError=threshold_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
    else:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj,
            img,
            K,
            None,
            iterationsCount=iterations,
            reprojectionError=threshold_px,
            confidence=0.999,
            flags=cv2.SOLVEPNP_SQPNP,
        )
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inliers = np.zeros(n, dtype=bool)
    inliers[inl.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, None, rvec, tvec)
    T = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    # Re-select inliers with the refined pose (RANSAC's set came from a minimal sample).
    proj, z = project(K, T, points)
    err = np.linalg.norm(proj - uv, axis=1)
    inliers = (err < threshold_px) & (z > 0)
    if inliers.sum() < min_inliers:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, None, rvec, tvec)
    T = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    proj, _ = project(K, T, points[inliers])
    rms = float(np.sqrt(np.mean(np.sum((proj - uv[inliers]) ** 2, axis=1))))
    return PoseEstimate(T, inliers, rms)
