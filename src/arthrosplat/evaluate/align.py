"""Similarity alignment of a reconstruction onto the ground truth: Umeyama and ICP with scale.

A monocular reconstruction is known only up to a similarity transform, so every geometric metric
is taken after mapping it into the ground-truth frame (millimetres) with

    x_gt = s · R · x_run + t        (s > 0, R ∈ SO(3))

The authors' code aligned with three hand-picked points and the ICP refinement switched off; here
the alignment is automatic: a Sim(3) from the camera trajectories when a GT trajectory exists,
then ICP of the reconstructed cloud onto points sampled on the GT surface (rigid at the
trajectory's scale by default, or with scale; see ``icp_with_scale`` for why). Without a
trajectory a global initialisation (PCA axes, several rotations and scales) seeds an ICP with scale.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from arthrosplat.errors import ArthrosplatError


@dataclass(frozen=True)
class Similarity:
    """``x_gt = scale · rotation @ x + translation``; ``rotation [3, 3]``, ``translation [3]`` (GT units)."""

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def matrix(self) -> np.ndarray:
        """The ``[4, 4]`` homogeneous matrix ``[[sR, t], [0, 1]]``."""
        M = np.eye(4)
        M[:3, :3] = self.scale * np.asarray(self.rotation)
        M[:3, 3] = self.translation
        return M

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map ``points [N, 3]`` (run frame) → ``[N, 3]`` (GT frame)."""
        points = np.asarray(points, dtype=np.float64)
        return self.scale * points @ np.asarray(self.rotation).T + self.translation

    def apply_poses(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Map camera→world poses ``[N, 4, 4]`` of the run into rigid camera→GT-world poses."""
        T = np.array(T_world_cam, dtype=np.float64, copy=True)
        T[..., :3, :3] = np.asarray(self.rotation) @ T[..., :3, :3]
        T[..., :3, 3] = self.apply(T[..., :3, 3].reshape(-1, 3)).reshape(T[..., :3, 3].shape)
        return T

    def compose(self, first: Similarity) -> Similarity:
        """``self ∘ first``: apply ``first``, then ``self``."""
        R = np.asarray(self.rotation) @ np.asarray(first.rotation)
        return Similarity(
            self.scale * first.scale, R, self.scale * np.asarray(self.rotation) @ first.translation + self.translation
        )

    def inverse(self) -> Similarity:
        Rt = np.asarray(self.rotation).T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.translation) / self.scale)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scale": float(self.scale),
            "rotation": np.asarray(self.rotation).tolist(),
            "translation": np.asarray(self.translation).tolist(),
            "matrix": self.matrix.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Similarity:
        return cls(float(data["scale"]), np.asarray(data["rotation"], float), np.asarray(data["translation"], float))


def umeyama(
    source: np.ndarray, target: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None
) -> Similarity:
    """Least-squares similarity with ``target ≈ s R source + t`` (Umeyama 1991).

    Vectorised (evo's version sums outer products in a Python loop, too slow inside ICP).

    Args:
        source, target: corresponding points ``[N, 3]``, ``N ≥ 3`` not collinear.
        with_scale: estimate ``s``; otherwise ``s = 1`` (rigid).
        weights: optional ``[N]`` non-negative weights.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"umeyama: need two [N, 3] arrays of equal shape, got {source.shape} and {target.shape}")
    w = np.ones(len(source)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s = w @ source
    mu_t = w @ target
    xs = source - mu_s
    xt = target - mu_t
    var_s = float(w @ np.einsum("ij,ij->i", xs, xs))
    cov = (xt * w[:, None]).T @ xs
    U, D, Vt = np.linalg.svd(cov)
    if var_s <= 0 or np.count_nonzero(D > 1e-12 * max(D[0], 1e-300)) < 2:
        raise ArthrosplatError("alignment is degenerate: the corresponding points are (nearly) collinear")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    return Similarity(s, R, mu_t - s * R @ mu_s)


def sim3_from_trajectories(
    indices_run: np.ndarray, T_run: np.ndarray, indices_gt: np.ndarray, T_gt: np.ndarray, min_spread_ratio: float = 0.05
) -> tuple[Similarity, int]:
    """Sim(3) mapping the run's camera poses onto the GT ones, matched by frame index.

    Umeyama on the camera centres when they span a plane or a volume. When they lie (nearly) on a
    line — a scope moved only forward and back — the rotation about that line is not determined
    by the centres, so it is taken from the camera orientations instead (the chordal mean of
    ``R_gt · R_runᵀ``), and scale and translation then follow in closed form from the centres.

    Args:
        indices_run: ``[F]`` input frame indices of the run's poses; ``T_run [F, 4, 4]`` camera→world.
        indices_gt: ``[G]`` frame indices of the GT poses; ``T_gt [G, 4, 4]`` camera→world (mm).
        min_spread_ratio: centres count as collinear when the second singular value of their
            spread is below this share of the first.

    Returns:
        The similarity and the number of frames matched.
    """
    common, run_rows, gt_rows = np.intersect1d(np.asarray(indices_run), np.asarray(indices_gt), return_indices=True)
    if len(common) < 3:
        raise ArthrosplatError(f"only {len(common)} frames are both in the run's and the GT trajectory; need ≥ 3")
    source, target = T_run[run_rows, :3, 3], T_gt[gt_rows, :3, 3]
    spread = np.linalg.svd(source - source.mean(axis=0), compute_uv=False)
    if spread[0] > 0 and spread[1] >= min_spread_ratio * spread[0]:
        return umeyama(source, target), int(len(common))
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", T_gt[gt_rows, :3, :3], T_run[run_rows, :3, :3]))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    xs, xt = source - source.mean(axis=0), target - target.mean(axis=0)
    denominator = float(np.sum(xs * xs))
    if denominator <= 0:
        raise ArthrosplatError("the run's camera never moves: a trajectory gives no scale")
    s = float(np.sum((xs @ R.T) * xt) / denominator)
    if s <= 0:
        raise ArthrosplatError("the run's trajectory runs against the GT one (negative scale); cannot align")
    return Similarity(s, R, target.mean(axis=0) - s * R @ source.mean(axis=0)), int(len(common))


@dataclass(frozen=True)
class IcpResult:
    """Outcome of :func:`icp_with_scale`; distances in target units (mm)."""

    transform: Similarity
    iterations: int
    converged: bool
    inlier_rmse: float
    inlier_fraction: float


def icp_with_scale(
    source: np.ndarray,
    target: np.ndarray | cKDTree,
    init: Similarity | None = None,
    *,
    target_normals: np.ndarray | None = None,
    seen: np.ndarray | None = None,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    anchor_weight: float = 1.0,
    estimate_scale: bool = True,
    max_iterations: int = 60,
    trim_fraction: float = 0.9,
    tolerance: float = 1e-6,
) -> IcpResult:
    """Trimmed ICP of ``source`` onto ``target`` estimating a similarity (or, without scale, a rigid motion).

    Each iteration pairs every source point with its nearest target point and keeps the closest
    ``trim_fraction`` of the pairs (robust to floaters of the reconstruction, Chetverikov's trimmed
    ICP). With ``target_normals`` the step minimises point-to-plane distances (a damped
    Gauss–Newton step in rotation, translation and log-scale about the cloud's centroid); it
    converges in a few iterations where point-to-point ICP (Umeyama on the pairs, used without
    normals) needs hundreds, because point-to-point pairs on a smooth surface barely pull along it.

    **Scale needs the reverse direction.** With source → target pairs alone, shrinking a noisy
    reconstruction shrinks its residuals too, and a small copy of it still fits some patch of a
    smooth surface: ICP drifts to a too small scale (measured: a phantom run's scale fell from the
    trajectory's 0.89 to 0.26). ``seen`` — samples of the GT surface the cameras saw — adds the
    point-to-point pairs from each seen sample to its nearest source point (equally weighted with
    the first set, trimmed alike), which a shrunken cloud cannot satisfy. Without ``seen`` pass
    ``estimate_scale=False`` and take the scale from elsewhere (the trajectories).

    Args:
        source: ``[N, 3]`` reconstructed points (run units).
        target: ``[M, 3]`` points densely sampled on the GT surface (mm), or a ``cKDTree`` of them.
        init: starting similarity (identity if ``None``).
        target_normals: ``[M, 3]`` unit normals of the target points (same order as the tree's data).
        seen: ``[S, 3]`` GT-surface samples in view (mm).
        anchors: ``(source [F, 3], target [F, 3])`` known correspondences — the camera centres of
            the run and of the GT — kept as point-to-point pairs with total weight
            ``anchor_weight`` (the cloud's pairs weigh 1). They stop a partial or noisy cloud from
            sliding along the cavity wall away from where its own cameras put it.
        estimate_scale: update the scale; otherwise keep ``init``'s.
        trim_fraction: share of pairs kept each iteration in each direction, in ``(0, 1]``.
        tolerance: stop when an iteration moves the points by less than ``tolerance`` times the
            aligned cloud's RMS radius (RMS over the points).

    A run whose scale leaves ``(init/4, 4·init)`` stops there, unconverged.
    """
    if not 0 < trim_fraction <= 1:
        raise ValueError("trim_fraction must be in (0, 1]")
    tree = target if isinstance(target, cKDTree) else cKDTree(np.asarray(target, np.float64))
    source = np.asarray(source, dtype=np.float64)
    if len(source) < 3:
        raise ValueError(f"ICP needs at least 3 reconstructed points, got {len(source)}")
    current = init or Similarity()
    init_scale = current.scale
    keep = max(3, int(round(trim_fraction * len(source))))
    keep_seen = 0 if seen is None else max(3, int(round(trim_fraction * len(seen))))
    converged = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):  # noqa: B007 - the count after the loop is the result
        moved = current.apply(source)
        distances, nearest = tree.query(moved, workers=-1)
        rows = _closest(distances, keep)
        points, matches = moved[rows], tree.data[nearest[rows]]
        normals = None if target_normals is None else target_normals[nearest[rows]]
        weights = np.full(len(rows), 1.0 / len(rows))
        if seen is not None:
            back_distances, back_nearest = cKDTree(moved).query(seen, workers=-1)
            back = _closest(back_distances, keep_seen)
            if normals is None:
                points = np.concatenate([points, moved[back_nearest[back]]])
                matches = np.concatenate([matches, seen[back]])
                weights = np.concatenate([weights, np.full(len(back), 1.0 / len(back))])
            else:
                # point-to-point, as three point-to-plane rows along the axes: a shrunken cloud
                # leaves seen samples *beside* it, which point-to-plane rows would not see
                points = np.concatenate([points, np.repeat(moved[back_nearest[back]], 3, axis=0)])
                matches = np.concatenate([matches, np.repeat(seen[back], 3, axis=0)])
                normals = np.concatenate([normals, np.tile(np.eye(3), (len(back), 1))])
                weights = np.concatenate([weights, np.full(3 * len(back), 1.0 / len(back))])
        if anchors is not None:
            moved_anchors = current.apply(anchors[0])
            if normals is None:
                points = np.concatenate([points, moved_anchors])
                matches = np.concatenate([matches, anchors[1]])
                weights = np.concatenate([weights, np.full(len(moved_anchors), anchor_weight / len(moved_anchors))])
            else:
                points = np.concatenate([points, np.repeat(moved_anchors, 3, axis=0)])
                matches = np.concatenate([matches, np.repeat(anchors[1], 3, axis=0)])
                normals = np.concatenate([normals, np.tile(np.eye(3), (len(moved_anchors), 1))])
                weights = np.concatenate([weights, np.full(3 * len(moved_anchors), anchor_weight / len(moved_anchors))])
        if normals is None:
            step = umeyama(points, matches, with_scale=estimate_scale, weights=weights)
        else:
            step = _point_to_plane_step(points, matches, normals, weights, estimate_scale)
        updated = step.compose(current)
        if not 0.25 < updated.scale / init_scale < 4.0:
            # scale runs away (typically collapsing the cloud onto a patch of surface): a bad start
            break
        radius = float(np.sqrt(np.mean(np.sum((moved - moved.mean(0)) ** 2, axis=1))))
        change = float(np.sqrt(np.mean(np.sum((updated.apply(source) - moved) ** 2, axis=1))))
        current = updated
        if change <= tolerance * max(radius, 1e-12):
            converged = True
            break
    distances, _ = tree.query(current.apply(source), workers=-1)
    kept = np.sort(distances)[:keep]
    return IcpResult(current, iteration, converged, float(np.sqrt(np.mean(kept**2))), keep / len(source))


def _closest(distances: np.ndarray, keep: int) -> np.ndarray:
    """Indices of the ``keep`` smallest ``distances`` (all when ``keep`` covers them)."""
    return np.argpartition(distances, keep - 1)[:keep] if keep < len(distances) else np.arange(len(distances))


def _point_to_plane_step(
    points: np.ndarray,
    matches: np.ndarray,
    normals: np.ndarray,
    weights: np.ndarray,
    with_scale: bool = True,
    damping: float = 1e-6,
) -> Similarity:
    """One linearised similarity step minimising ``Σ w ((δ(p) − q) · n)²``.

    ``δ(p) = e^σ R(ω) (p − c) + c + τ`` about the weighted centroid ``c`` (so that scale and
    rotation do not trade against translation); unknowns ``(ω, τ[, σ])`` solved from the damped
    normal equations.
    """
    from scipy.spatial.transform import Rotation

    w = weights / weights.sum()
    centre = w @ points
    local = points - centre
    radius = float(np.sqrt(w @ np.sum(local**2, axis=1))) or 1.0
    local_unit = local / radius  # unit-free columns keep the system well scaled
    columns = [np.cross(local_unit, normals), normals]
    if with_scale:
        columns.append(np.einsum("ij,ij->i", local_unit, normals)[:, None])
    J = np.concatenate(columns, axis=1)
    residual = np.einsum("ij,ij->i", points - matches, normals) / radius
    H = J.T @ (J * w[:, None])
    H[np.diag_indices(len(H))] += damping * max(np.trace(H) / len(H), 1e-12)
    x = -np.linalg.solve(H, J.T @ (w * residual))
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    s = float(np.exp(x[6])) if with_scale else 1.0
    return Similarity(s, R, centre + radius * x[3:6] - s * R @ centre)


def _proper_rotations_between_axes() -> list[np.ndarray]:
    """The 24 rotations mapping one orthonormal frame's axes onto signed permutations of another."""
    rotations = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            P = np.zeros((3, 3))
            P[np.arange(3), perm] = signs
            if np.linalg.det(P) > 0:
                rotations.append(P)
    return rotations


def _principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    centre = points.mean(axis=0)
    centred = points - centre
    _, _, Vt = np.linalg.svd(centred, full_matrices=False)
    axes = Vt.T
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return centre, axes, float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))


def global_initialisation(
    source: np.ndarray,
    target: np.ndarray,
    *,
    target_normals: np.ndarray | None = None,
    scale_factors: tuple[float, ...] = (0.5, 1.0, 2.0),
    max_points: int = 1500,
    iterations: int = 20,
    trim_fraction: float = 0.8,
    seed: int = 0,
) -> tuple[Similarity, list[dict[str, float]]]:
    """A similarity from nothing but the two clouds: PCA frames × 24 axis rotations × scales, each ICP-refined.

    The starts put the source's centroid on the target's and map its principal axes onto the
    target's in every proper signed permutation, at the RMS-radius scale ratio times each of
    ``scale_factors``. Each is refined by a short trimmed ICP on subsamples of both clouds
    (``max_points`` of the source, five times as many of the target); the winner has the
    smallest *relative* residual (trimmed RMSE over the aligned cloud's RMS radius), which —
    unlike the plain RMSE — does not reward shrinking the cloud.

    Args:
        source: ``[N, 3]`` reconstructed points; ``target [M, 3]`` GT surface samples (and their
            ``target_normals`` for point-to-plane refinement).

    Returns:
        The best similarity and one ``{"start", "scale", "relative_residual"}`` record per start.
    """
    rng = np.random.default_rng(seed)
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    sub = source[rng.choice(len(source), min(max_points, len(source)), replace=False)]
    # A coarse target keeps nearest-neighbour queries of far-off points cheap (a k-d tree visits
    # every cell within the query's distance); the caller refines on the dense one.
    coarse = rng.choice(len(target), min(5 * max_points, len(target)), replace=False)
    target = target[coarse]
    if target_normals is not None:
        target_normals = np.asarray(target_normals)[coarse]
    tree = cKDTree(target)
    c_s, A_s, r_s = _principal_frame(sub)
    c_t, A_t, r_t = _principal_frame(target)
    best: tuple[float, Similarity] | None = None
    records = []
    for number, (P, factor) in enumerate(itertools.product(_proper_rotations_between_axes(), scale_factors)):
        R = A_t @ P @ A_s.T
        s = factor * r_t / max(r_s, 1e-12)
        start = Similarity(s, R, c_t - s * R @ c_s)
        result = icp_with_scale(
            sub, tree, start, target_normals=target_normals, max_iterations=iterations, trim_fraction=trim_fraction
        )
        radius = result.transform.scale * r_s
        relative = result.inlier_rmse / max(radius, 1e-12)
        records.append({"start": number, "scale": result.transform.scale, "relative_residual": relative})
        if best is None or relative < best[0]:
            best = (relative, result.transform)
    assert best is not None
    return best[1], records


# --- is the alignment believable? ----------------------------------------------------------------

#: The alignment's scale may differ from the scale the depths imply by this factor either way
#: before it is flagged degenerate (a wrong GT or a collapsed ICP gives 3x and more).
DEGENERATE_SCALE_FACTOR = 1.5
#: A residual (cameras after the alignment, or the ICP's inlier RMSE) above this share of the GT's
#: median viewing depth is flagged large. The phantom's SLAM leaves 0.02-0.15 mm at 26 mm (< 1 %).
LARGE_RESIDUAL_SHARE = 0.05


def depth_implied_scale(
    cloud: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], gt_median_depth: np.ndarray
) -> float | None:
    """The scale run → GT that the viewing depths alone imply, independent of any alignment.

    For each frame: the GT's median depth in view (mm) over the median z of the run's cloud in
    the camera's frustum (run units); the median of these ratios over the frames. Points hidden
    behind the visible surface are counted too, which biases the figure by a few per cent, far
    less than :data:`DEGENERATE_SCALE_FACTOR`.

    Args:
        cloud: ``[N, 3]`` reconstructed points, run world frame.
        T_world_cam: ``[F, 4, 4]`` the run's poses of the frames.
        K: ``[3, 3]`` the run's (working) intrinsics; ``size``: its ``(width, height)``.
        gt_median_depth: ``[F]`` the GT's median z-depth (mm) inside the field of view of each frame.

    Returns:
        The scale, or ``None`` when no frame sees enough of the cloud (50 points).
    """
    from arthrosplat.geometry import invert_pose, project_points

    ratios = []
    for T, gt_depth in zip(T_world_cam, gt_median_depth):
        uv, z = project_points(K, invert_pose(T), cloud)
        seen = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])
        if seen.sum() >= 50 and gt_depth > 0:
            ratios.append(float(gt_depth) / float(np.median(z[seen])))
    return float(np.median(ratios)) if ratios else None


def alignment_flags(
    scale: float,
    *,
    expected_scale: float | None = None,
    scale_trajectory: float | None = None,
    camera_residual_mm: float | None = None,
    icp_rmse_mm: float | None = None,
    gt_median_depth_mm: float | None = None,
) -> list[str]:
    """Warnings on an alignment that is degenerate or leaves a large residual; empty when it looks sound.

    Args:
        scale: the final alignment's scale.
        expected_scale: :func:`depth_implied_scale`.
        scale_trajectory: the trajectories' similarity's scale (before ICP).
        camera_residual_mm: RMS distance of the aligned run cameras to the GT's (mm).
        icp_rmse_mm: the ICP's inlier RMSE (mm).
        gt_median_depth_mm: the GT's median viewing depth, the yardstick of the residuals.
    """
    flags = []
    for name, reference in (("the viewing depths imply", expected_scale), ("the trajectories gave", scale_trajectory)):
        if (
            reference is not None
            and reference > 0
            and not (1 / DEGENERATE_SCALE_FACTOR <= scale / reference <= DEGENERATE_SCALE_FACTOR)
        ):
            flags.append(
                f"degenerate alignment: scale {scale:.4g} but {name} {reference:.4g} "
                f"({scale / reference:.2f}x); the GT may be another sequence's, or the alignment collapsed"
            )
    if gt_median_depth_mm:
        limit = LARGE_RESIDUAL_SHARE * gt_median_depth_mm
        for name, value in (
            ("camera residual", camera_residual_mm),
            ("surface residual (ICP inlier RMSE)", icp_rmse_mm),
        ):
            if value is not None and value > limit:
                flags.append(
                    f"large {name}: {value:.3g} mm, over {100 * LARGE_RESIDUAL_SHARE:g}% of the "
                    f"{gt_median_depth_mm:.3g} mm median viewing depth"
                )
    return flags
