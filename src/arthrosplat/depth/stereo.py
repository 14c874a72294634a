"""Weight-free multi-view plane-sweep stereo between neighbouring keyframes (SLAM poses).

For a reference keyframe, fronto-parallel planes are swept uniformly in inverse depth over the range
of its SLAM points. Each source keyframe is warped onto every plane by the plane homography
(``cv2.warpPerspective``) and compared with the reference by zero-mean normalised cross-correlation
over a box window — invariant to the local gain and offset that the scope's moving light causes. The
per-source scores are aggregated by the mean of the best ``best_k`` sources (occlusion robust), the
cost slice of each plane is aggregated further by a guided filter on the reference image (edge
aware: a small NCC window plus guided aggregation keeps a bright foreground's texture from pulling
the background next to it onto its depth), the winning plane is refined to sub-plane precision by
a parabola on the cost, and confidence combines the matching score and a multi-view consistency
check (after a median clean-up) against the source keyframes' own depth maps. Depth comes out in SLAM units.

OpenCV does the warps and box filters (vectorised, multi-threaded C++); a hand-written loop would
only be slower.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numba import njit

from arthrosplat.camera import Camera
from arthrosplat.depth.config import StereoConfig
from arthrosplat.depth.estimator import DepthPrediction, KeyframeViews, Output
from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.ingest.specular import unreliable_pixels

log = logging.getLogger(__name__)


@dataclass
class SweepResult:
    """One reference keyframe's sweep: ``depth [H, W]`` float32 (0 = none), ``ncc [H, W]`` best score,
    ``coverage [H, W]`` bool (a source saw the pixel and the winner is not a range-end plane)."""

    depth: np.ndarray
    ncc: np.ndarray
    coverage: np.ndarray


def to_gray(image: np.ndarray) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]`` → float32 ``[H, W]`` luminance 0..1."""
    import cv2

    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def plane_homographies(camera: Camera, T_src_ref: np.ndarray, depths: np.ndarray) -> np.ndarray:
    """Homographies ``[P, 3, 3]`` mapping reference pixels to source pixels for planes ``z = depth``.

    ``T_src_ref [4, 4]`` maps reference-camera to source-camera coordinates; ``depths [P]`` in the
    same unit. Pixels in OpenCV's integer-centre frame (``Camera.K_opencv``), ready for
    ``cv2.warpPerspective(..., flags=WARP_INVERSE_MAP)``.
    """
    K = camera.K_opencv
    K_inv = np.linalg.inv(K)
    R, t = T_src_ref[:3, :3], T_src_ref[:3, 3]
    n = np.array([0.0, 0.0, 1.0])
    H = K[None] @ (R[None] + t[None, :, None] * n[None, None, :] / np.asarray(depths)[:, None, None]) @ K_inv[None]
    return H


def _box(image: np.ndarray, window: int) -> np.ndarray:
    import cv2

    return cv2.boxFilter(image, -1, (window, window), normalize=True, borderType=cv2.BORDER_REFLECT)


@njit(cache=True)
def _insert_ncc(
    top: np.ndarray,
    mu: np.ndarray,
    mu2: np.ndarray,
    mu_rw: np.ndarray,
    mu_ref: np.ndarray,
    inv_std_ref: np.ndarray,
    inside: np.ndarray,
) -> None:
    """Zero-mean NCC of one warped source from its box moments, inserted into the running top-k.

    Fused in numba (serial: under the shared machine's load, numba's parallel threads cost more CPU
    than they saved): one pass instead of a dozen NumPy temporaries for NCC, top-k and plane cost.
    ``top [k, H, W]`` holds the best scores so far in decreasing order (``-inf`` = none); pixels whose
    window leaves the source's view (``inside == 0``) are not evidence either way.
    """
    k, H, W = top.shape
    for r in range(H):
        for c in range(W):
            if inside[r, c] == 0:
                continue
            var = mu2[r, c] - mu[r, c] * mu[r, c]
            if var < 1e-6:
                var = 1e-6
            value = (mu_rw[r, c] - mu_ref[r, c] * mu[r, c]) * inv_std_ref[r, c] / np.sqrt(var)
            for level in range(k):
                current = top[level, r, c]
                if value > current:
                    top[level, r, c] = value
                    value = current


@njit(cache=True)
def _plane_cost(top: np.ndarray, cost: np.ndarray, coverage: np.ndarray) -> None:
    """``cost [H, W] = 1 − mean of the finite top-k scores`` (3 where none); marks ``coverage``."""
    k, H, W = top.shape
    for r in range(H):
        for c in range(W):
            total = 0.0
            count = 0
            for level in range(k):
                value = top[level, r, c]
                if value > -np.inf:
                    total += value
                    count += 1
            if count:
                cost[r, c] = 1.0 - total / count
                coverage[r, c] = True
            else:
                cost[r, c] = 3.0


def plane_sweep(
    ref_gray: np.ndarray,
    src_grays: list[np.ndarray],
    T_src_ref: list[np.ndarray],
    camera: Camera,
    depth_range: tuple[float, float],
    *,
    ref_mask: np.ndarray | None = None,
    src_masks: list[np.ndarray] | None = None,
    planes: int = 64,
    window: int = 9,
    best_k: int = 2,
    guide_radius: int = 0,
    guide_eps: float = 1e-3,
) -> SweepResult:
    """Plane-sweep one reference image against source images.

    Args:
        ref_gray: ``[H, W]`` float32 reference luminance.
        src_grays: ``S`` source images ``[H, W]`` float32.
        T_src_ref: ``S`` transforms ``[4, 4]`` reference camera → source camera.
        camera: intrinsics shared by all views (working resolution).
        depth_range: ``(near, far)`` z-depth bounds of the sweep (SLAM units), near < far.
        ref_mask, src_masks: ``[H, W]`` bool fields of view (None = whole image).
        planes: number of fronto-parallel planes, uniform in inverse depth.
        window: NCC box size in pixels (odd).
        best_k: per pixel, the mean NCC of the best ``best_k`` covering sources is the score.
        guide_radius: radius (pixels) of the guided filter applied to each plane's cost, with the
            reference image as guide; 0 = none.
        guide_eps: the guided filter's regularisation (intensities 0..1).

    Returns:
        :class:`SweepResult` (depth refined to sub-plane precision, 0 where no source covers).
    """
    import cv2

    H, W = ref_gray.shape
    near, far = depth_range
    inv_depths = np.linspace(1.0 / near, 1.0 / far, planes)
    ref = ref_gray.astype(np.float32)
    mu_ref = _box(ref, window)
    var_ref = np.maximum(_box(ref * ref, window) - mu_ref * mu_ref, 1e-6)
    n_src = len(src_grays)
    k = max(1, min(best_k, n_src))
    # Source validity eroded by half a window (image border included), so that testing only the
    # window's centre after the warp stands for the whole window: a nearest-neighbour uint8 warp of
    # it costs half a float warp and saves a box filter.
    erode = cv2.getStructuringElement(cv2.MORPH_RECT, (window + 2, window + 2))
    src_valid = []
    for s in range(n_src):
        valid = np.ones((H, W), np.uint8) if src_masks is None else src_masks[s].astype(np.uint8)
        valid = np.pad(valid[1:-1, 1:-1], 1)
        src_valid.append(cv2.erode(valid, erode))
    # the reference window must lie inside the image and the field of view too
    ref_inside = np.ones((H, W), np.uint8) if ref_mask is None else ref_mask.astype(np.uint8)
    ref_valid = (
        cv2.erode(np.pad(ref_inside[1:-1, 1:-1], 1), cv2.getStructuringElement(cv2.MORPH_RECT, (window, window))) > 0
    )
    homographies = [plane_homographies(camera, T, 1.0 / inv_depths) for T in T_src_ref]
    cost = np.empty((planes, H, W), np.float32)
    coverage = np.zeros((H, W), bool)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    inv_std_ref = (1.0 / np.sqrt(var_ref)).astype(np.float32)
    top = np.empty((k, H, W), np.float32)
    guide = _GuidedFilter(ref, guide_radius, guide_eps) if guide_radius else None
    for p in range(planes):
        top.fill(-np.inf)
        for s in range(n_src):
            Hm = homographies[s][p]
            warped = cv2.warpPerspective(src_grays[s], Hm, (W, H), flags=flags, borderMode=cv2.BORDER_CONSTANT)
            inside = cv2.warpPerspective(
                src_valid[s], Hm, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT
            )
            _insert_ncc(
                top,
                _box(warped, window),
                _box(warped * warped, window),
                _box(ref * warped, window),
                mu_ref,
                inv_std_ref,
                inside,
            )
        _plane_cost(top, cost[p], coverage)
        if guide is not None:
            cost[p] = guide.filter(cost[p])

    winner = np.argmin(cost, axis=0)
    rows, cols = np.indices((H, W))
    c0 = cost[winner, rows, cols]
    cm = cost[np.maximum(winner - 1, 0), rows, cols]
    cp = cost[np.minimum(winner + 1, planes - 1), rows, cols]
    # the extreme planes are range clamps, not measurements
    interior = (winner > 0) & (winner < planes - 1)
    step = inv_depths[1] - inv_depths[0] if planes > 1 else 0.0
    inv = inv_depths[winner] + _parabola_offset(cm, c0, cp, 0.5) * step
    valid = coverage & ref_valid & interior & (inv > 0)
    depth = np.where(valid, 1.0 / np.where(inv > 0, inv, 1.0), 0.0).astype(np.float32)
    ncc_best = np.where(coverage, 1.0 - c0, -1.0).astype(np.float32)
    # (A per-pixel re-evaluation around each pixel's own depth was tried against the plane grid's
    # terraces: with neighbours at their own noisy depths the warped window jitters, and it measured
    # worse on the phantom — 2 % inliers 0.48 → 0.41.)
    return SweepResult(depth=depth, ncc=ncc_best, coverage=valid)


class _GuidedFilter:
    """He et al.'s guided filter with a grey guide ``[H, W]``: edge-preserving smoothing of cost slices."""

    def __init__(self, guide: np.ndarray, radius: int, eps: float) -> None:
        self.size = 2 * radius + 1
        self.guide = guide
        self.mean_I = _box(guide, self.size)
        self.var_I = _box(guide * guide, self.size) - self.mean_I * self.mean_I
        self.inv = 1.0 / (self.var_I + eps)

    def filter(self, p: np.ndarray) -> np.ndarray:
        mean_p = _box(p, self.size)
        a = (_box(self.guide * p, self.size) - self.mean_I * mean_p) * self.inv
        b = mean_p - a * self.mean_I
        return _box(a, self.size) * self.guide + _box(b, self.size)


def _parabola_offset(cm: np.ndarray, c0: np.ndarray, cp: np.ndarray, limit: float) -> np.ndarray:
    """Minimum of the parabola through costs at −1, 0, +1 (in sample steps), clipped to ±``limit``;
    where the centre is not a minimum, a full ``limit`` step towards the lower side."""
    curvature = cm + cp - 2.0 * c0
    convex = curvature > 1e-6
    offset = np.where(convex, 0.5 * (cm - cp) / np.where(convex, curvature, 1.0), np.sign(cm - cp) * limit)
    return np.clip(offset, -limit, limit)


def select_sources(
    index: int,
    T_world_cam: np.ndarray,
    median_depths: np.ndarray,
    *,
    count: int = 4,
    min_baseline_ratio: float = 0.02,
) -> list[int]:
    """Pick source keyframes for keyframe ``index``: the nearest in sequence with enough baseline.

    ``T_world_cam [K, 4, 4]``; ``median_depths [K]`` scene depth per keyframe (SLAM units). A
    candidate needs baseline ≥ ``min_baseline_ratio`` × the reference's median depth and a viewing
    direction within 45° of the reference's. When fewer qualify, the widest-baseline ones among the
    nearest candidates fill up. Returns up to ``count`` row indices.
    """
    K = len(T_world_cam)
    centres = T_world_cam[:, :3, 3]
    axes = T_world_cam[:, :3, 2]
    order = sorted((j for j in range(K) if j != index), key=lambda j: (abs(j - index), j))
    baseline = np.linalg.norm(centres - centres[index], axis=1)
    cos_angle = axes @ axes[index]
    scale = median_depths[index] if np.isfinite(median_depths[index]) and median_depths[index] > 0 else 1.0
    chosen = [j for j in order if baseline[j] >= min_baseline_ratio * scale and cos_angle[j] > np.cos(np.radians(45))]
    chosen = chosen[:count]
    if len(chosen) < count:
        rest = [j for j in order[: 4 * count] if j not in chosen and cos_angle[j] > np.cos(np.radians(45))]
        rest.sort(key=lambda j: -baseline[j])
        chosen += rest[: count - len(chosen)]
    return chosen


def consistency_share(
    depths: list[np.ndarray],
    T_world_cam: np.ndarray,
    camera: Camera,
    sources: list[list[int]],
    tolerance: float = 0.03,
) -> list[np.ndarray]:
    """Multi-view check: per keyframe, the share of its sources whose own depth agrees.

    Each valid pixel of keyframe ``i`` is back-projected, moved into source ``j`` and compared with
    ``depths[j]`` at the (nearest) pixel it lands on; agreement is a relative difference below
    ``tolerance``. Returns per keyframe ``[H, W]`` float32 in 0..1 (0 where the depth is invalid or
    no source covers the pixel).
    """
    from arthrosplat.geometry import unproject_depth

    K_mat = camera.K
    H, W = depths[0].shape
    T_cam_world = invert_pose(T_world_cam)
    result = []
    for i, depth in enumerate(depths):
        valid = depth > 0
        points = unproject_depth(K_mat, depth.astype(np.float64))[valid]
        agree = np.zeros(points.shape[0], np.float32)
        seen = np.zeros(points.shape[0], np.float32)
        for j in sources[i]:
            T = T_cam_world[j] @ T_world_cam[i]
            X = points @ T[:3, :3].T + T[:3, 3]
            z = X[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K_mat[0, 0] * X[:, 0] / z + K_mat[0, 2]
                v = K_mat[1, 1] * X[:, 1] / z + K_mat[1, 2]
            col = np.floor(np.nan_to_num(u, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
            row = np.floor(np.nan_to_num(v, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
            inside = (z > 0) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
            other = np.zeros_like(z)
            other[inside] = depths[j][row[inside], col[inside]]
            has = inside & (other > 0)
            seen += has
            agree += has & (np.abs(z - other) <= tolerance * other)
        share = np.zeros((H, W), np.float32)
        share[valid] = np.where(seen > 0, agree / np.maximum(seen, 1), 0.0)
        result.append(share)
    return result


def stereo_confidence(sweep: SweepResult, consistency: np.ndarray, config: StereoConfig) -> np.ndarray:
    """Combine matching score and multi-view agreement into ``[H, W]`` float32 0..1.

    Agreement of half the sources already counts fully (the others may not see the point). A
    peak-distinctness term was measured and left out: on the phantom's smooth cartilage the cost
    curve is broad but right, and the term rejected correct depth that the multi-view check keeps.
    """
    matching = np.clip((sweep.ncc - config.min_ncc) / (config.good_ncc - config.min_ncc), 0.0, 1.0)
    confidence = matching * np.clip(2.0 * consistency, 0.0, 1.0)
    confidence[~sweep.coverage] = 0.0
    return confidence.astype(np.float32)


def sweep_range(
    sparse_depth: np.ndarray, margin: float, fallback: tuple[float, float] | None
) -> tuple[float, float] | None:
    """``(near, far)`` from the 2nd–98th percentile of a keyframe's SLAM depths ``[n]``, widened in
    inverse depth by ``margin`` of its span at each end; ``fallback`` when fewer than 8 points."""
    z = np.asarray(sparse_depth, dtype=np.float64)
    z = z[np.isfinite(z) & (z > 0)]
    if z.size < 8:
        return fallback
    inv_near, inv_far = 1.0 / np.percentile(z, 2), 1.0 / np.percentile(z, 98)
    span = max(inv_near - inv_far, 0.05 * inv_near)
    inv_near += margin * span
    inv_far = max(inv_far - margin * span, 0.2 * inv_far)
    return 1.0 / inv_near, 1.0 / inv_far


class StereoEstimator:
    """Plane-sweep stereo between each keyframe and its neighbouring keyframes (weight-free).

    Its depth is in SLAM units already (the poses fix the scale); ``output = "depth"``.
    """

    name = "stereo"
    output: Output = "depth"

    def __init__(self, config: StereoConfig | None = None) -> None:
        self.config = config or StereoConfig()

    def estimate(self, views: KeyframeViews) -> list[DepthPrediction]:
        """Depth and confidence for every keyframe of ``views`` (needs ≥ 2 keyframes)."""
        from arthrosplat.progress import progress_bar

        cfg = self.config
        count = len(views)
        if count < 2:
            raise ArthrosplatError(
                "stereo depth needs at least 2 keyframes; the SLAM map has "
                f"{count}; use --estimator depth-anything or a longer clip"
            )
        all_depths = np.concatenate([z for z in views.sparse_depth if len(z)] or [np.zeros(0)])
        global_range = sweep_range(all_depths, cfg.range_margin, None)
        if global_range is None:
            raise ArthrosplatError(
                f"stereo depth needs SLAM points to bound its depth range; the map has {all_depths.size} observations"
            )
        medians = np.array([np.median(z) if len(z) else np.nan for z in views.sparse_depth])
        grays = [to_gray(image) for image in views.images]
        # Specular highlights move with the light and the user's ignored pixels (instruments) with
        # themselves: neither is evidence for a depth plane, in the reference or in a source.
        usable = [
            views.mask & ~unreliable_pixels(image, views.mask, None if views.ignore is None else views.ignore[i])
            for i, image in enumerate(views.images)
        ]
        T_cam_world = invert_pose(views.T_world_cam)
        sources = [
            select_sources(i, views.T_world_cam, medians, count=cfg.sources, min_baseline_ratio=cfg.min_baseline_ratio)
            for i in range(count)
        ]
        sweeps = []
        for i in progress_bar(range(count), desc="plane sweep", unit="keyframe"):
            depth_range = sweep_range(views.sparse_depth[i], cfg.range_margin, None) or global_range
            log.debug(
                "keyframe %d: sources %s, depth range %.4g..%.4g",
                int(views.frame_indices[i]),
                [int(views.frame_indices[j]) for j in sources[i]],
                *depth_range,
            )
            sweeps.append(
                plane_sweep(
                    grays[i],
                    [grays[j] for j in sources[i]],
                    [T_cam_world[j] @ views.T_world_cam[i] for j in sources[i]],
                    views.camera,
                    depth_range,
                    ref_mask=usable[i],
                    src_masks=[usable[j] for j in sources[i]],
                    planes=cfg.planes,
                    window=cfg.window,
                    best_k=cfg.best_k,
                    guide_radius=cfg.guide_radius,
                    guide_eps=cfg.guide_eps,
                )
            )
        if cfg.median:
            import cv2

            # an edge-preserving clean-up of isolated wrong planes; it also thins occlusion fattening
            for s in sweeps:
                s.depth = cv2.medianBlur(s.depth, cfg.median)
        consistency = consistency_share(
            [s.depth for s in sweeps], views.T_world_cam, views.camera, sources, cfg.consistency_tolerance
        )
        return [
            DepthPrediction(values=s.depth, confidence=stereo_confidence(s, c, cfg))
            for s, c in zip(sweeps, consistency)
        ]
