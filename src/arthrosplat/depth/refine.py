"""Pose-and-depth refinement of the keyframes (issue 26): a final dense alignment.

One responsibility: given the SLAM keyframes (poses, sparse map) and a dense depth map per
keyframe, jointly refine

- every keyframe's pose (but the first, which holds the world's pose),
- every map point, and
- every keyframe's depth correction ``1 / D' = a · (1 / D) + b`` (an affine map of inverse depth,
  the family in which a compressed relief lives: a constant offset of ``1 / Z`` is the
  bas-relief ambiguity of a short, narrow-baseline clip),

so that

1. each keyframe's corrected depth, back-projected and moved into its neighbouring keyframes,
   agrees with their corrected depth there (dense multi-view geometric consistency, relative
   inverse-depth residuals, Huber);
2. the map points reproject onto their observations (the sparse map's reprojection, Huber in
   pixels) — the anchor that keeps the poses on the images;
3. the map points' depth in each keyframe that sees them agrees with that keyframe's corrected
   dense depth (the depth prior of a depth-aware bundle adjustment);
4. the distance from the first keyframe to the one farthest from it stays (the world's scale, the
   seventh gauge freedom, is held in the SLAM unit), and every ``a, b`` is weakly held at the start.

Solved by Gauss–Newton / Levenberg–Marquardt with iteratively reweighted Huber weights, an
analytic sparse Jacobian and a sparse direct solve (``scipy.sparse.linalg.spsolve``); a step
is kept only when it lowers the robust cost. All arrays are float64 numpy; frames are OpenCV
camera axes (x right, y down, z forward), pixel centres at +0.5 (``docs/conventions.md``);
poses are ``T_world_cam`` (camera → world) like :class:`arthrosplat.slam.SparseMap`.

What it can and cannot do: the dense terms carry information the sparse map lacks only when
the depth maps are independent of the SLAM poses (a monocular network); stereo depth swept
with the SLAM poses already agrees with them, so on it the refinement stays near the start
(``docs/depth.md``, *Pose-and-depth refinement*).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix, diags
from scipy.sparse.linalg import spsolve

#: Parameters per keyframe: rotation increment (3), translation increment (3), log a, b / median(1 / D).
_PER_KEYFRAME = 8
#: Weight of the scale gauge (log of one keyframe baseline).
_GAUGE_WEIGHT = 1e4


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine_keyframes`.

    Attributes:
        neighbours: each keyframe is compared with up to this many keyframes before and after it
            in sequence (those whose view overlaps: ≥ ``min_overlap`` of its samples land on their
            valid depth).
        min_overlap: least share of a keyframe's samples that must land on a neighbour's valid depth.
        samples: dense samples per keyframe (a regular grid over its valid, smooth depth).
        max_step: a pixel whose inverse depth differs by more than this share from a 4-neighbour is
            at a depth step: neither sampled nor used as a bilinear target.
        depth_sigma: relative inverse-depth error of one dense sample (weights the dense residuals).
        pixel_sigma: reprojection error of one map observation, pixels.
        huber: Huber threshold in units of each residual's sigma.
        prior_depth_sigma: map points' depth against the corrected dense depth (relative).
        scale_prior_sigma: weak prior of every keyframe's ``a`` and ``b`` towards the start (keeps
            directions the data leave free from wandering); relative.
        outlier: a dense or depth-prior residual beyond this relative disagreement is another
            surface (occlusion, a depth step) and is left out of the iteration.
        dense_weight: the dense samples together weigh at most this many times the map's
            observations (their errors are correlated within a depth map; without it the tens of
            thousands of samples outvote the reprojection and flatten the relief, where a relative
            residual is smallest).
        iterations: most Gauss–Newton / Levenberg–Marquardt iterations.
        tolerance: stop when the robust cost falls by less than this share in an iteration.
        refine_depth: fit each keyframe's ``a, b`` (False: poses and points only).
        min_confidence: dense samples need at least this confidence.
    """

    neighbours: int = 3
    min_overlap: float = 0.2
    samples: int = 1200
    max_step: float = 0.05
    depth_sigma: float = 0.02
    pixel_sigma: float = 0.5
    huber: float = 2.0
    prior_depth_sigma: float = 0.05
    scale_prior_sigma: float = 0.2
    dense_weight: float = 1.0
    outlier: float = 0.1
    iterations: int = 20
    tolerance: float = 1e-4
    refine_depth: bool = True
    min_confidence: float = 0.5

    def __post_init__(self) -> None:
        if self.neighbours < 1 or self.samples < 10 or self.iterations < 0:
            raise ValueError("neighbours ≥ 1, samples ≥ 10 and iterations ≥ 0 are required")
        for name in ("depth_sigma", "pixel_sigma", "huber", "prior_depth_sigma", "scale_prior_sigma", "max_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass
class RefineResult:
    """What :func:`refine_keyframes` returns.

    Attributes:
        T_world_cam: ``[K, 4, 4]`` refined camera → world poses (the first keyframe's unchanged).
        points: ``[M, 3]`` refined map points, world frame.
        a, b: ``[K]`` depth correction per keyframe: corrected inverse depth ``a / D + b``
            (``b`` in inverse SLAM units); :meth:`apply` maps a depth map through it.
        pairs: ``[P, 2]`` keyframe rows compared densely (source, target).
        cost: robust cost after each iteration (over that iteration's inliers), the start first.
        dense_rms: RMS relative inverse-depth disagreement of the dense samples (inliers: within
            ``outlier``), before / after.
        reprojection_rms_px: RMS reprojection error of the map, before / after.
        iterations: iterations run.
    """

    T_world_cam: np.ndarray
    points: np.ndarray
    a: np.ndarray
    b: np.ndarray
    pairs: np.ndarray
    cost: list[float] = field(default_factory=list)
    dense_rms: tuple[float, float] = (float("nan"), float("nan"))
    reprojection_rms_px: tuple[float, float] = (float("nan"), float("nan"))
    iterations: int = 0

    def apply(self, depth: np.ndarray) -> np.ndarray:
        """Corrected depth maps: ``depth [K, H, W]`` (0 = invalid) → float32 ``[K, H, W]``, 0 stays 0."""
        depth = np.asarray(depth, dtype=np.float64)
        if depth.ndim != 3 or len(depth) != len(self.a):
            raise ValueError(f"depth must be [K={len(self.a)}, H, W], got {depth.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = self.a[:, None, None] / depth + self.b[:, None, None]
            out = np.where((depth > 0) & (inv > 0), 1.0 / inv, 0.0)
        return out.astype(np.float32)

    def to_dict(self) -> dict:
        """JSON-ready summary (no arrays but ``a``, ``b`` and the pairs)."""
        return {
            "a": [float(x) for x in self.a],
            "b": [float(x) for x in self.b],
            "pairs": int(len(self.pairs)),
            "iterations": self.iterations,
            "cost": [float(c) for c in self.cost],
            "dense_rms": [float(x) for x in self.dense_rms],
            "reprojection_rms_px": [float(x) for x in self.reprojection_rms_px],
        }


# --------------------------------------------------------------------------- small geometry


def _skew(v: np.ndarray) -> np.ndarray:
    """``[N, 3]`` → ``[N, 3, 3]`` cross-product matrices."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Axis-angle ``[N, 3]`` → rotations ``[N, 3, 3]``."""
    theta = np.linalg.norm(w, axis=1)
    safe = np.where(theta < 1e-12, 1.0, theta)
    k = _skew(w / safe[:, None])
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3)[None] + s * k + c * (k @ k)


# --------------------------------------------------------------------------- dense maps


@dataclass
class _InverseDepthMaps:
    """Per keyframe inverse depth ``w [K, H, W]`` (0 = invalid) and ``usable [K, H, W]``: valid
    and no depth step to a 4-neighbour (a bilinear sample there is trusted)."""

    w: np.ndarray
    usable: np.ndarray
    median: np.ndarray

    @classmethod
    def build(cls, depth: np.ndarray, confidence: np.ndarray | None, conf: RefineConfig) -> _InverseDepthMaps:
        depth = np.asarray(depth, dtype=np.float64)
        valid = np.isfinite(depth) & (depth > 0)
        if confidence is not None:
            valid &= np.asarray(confidence) >= conf.min_confidence
        w = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0)
        usable = valid.copy()
        rows = np.abs(np.diff(w, axis=1)) > conf.max_step * np.maximum(w[:, 1:], w[:, :-1])  # a step between rows
        cols = np.abs(np.diff(w, axis=2)) > conf.max_step * np.maximum(w[:, :, 1:], w[:, :, :-1])
        usable[:, 1:] &= ~rows
        usable[:, :-1] &= ~rows
        usable[:, :, 1:] &= ~cols
        usable[:, :, :-1] &= ~cols
        median = np.array([np.median(x[m]) if m.any() else 1.0 for x, m in zip(w, valid)])
        return cls(w, usable, median)

    def sample(self, k: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear inverse depth of keyframes ``k [N]`` at ``uv [N, 2]``: values ``[N]``, gradient
        ``[N, 2]`` (per pixel, d/du, d/dv) and ``ok [N]`` (all four corners usable)."""
        _, H, W = self.w.shape
        x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
        inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1)
        x0 = np.where(inside, np.floor(np.where(inside, x, 0)), 0).astype(np.int64)
        y0 = np.where(inside, np.floor(np.where(inside, y, 0)), 0).astype(np.int64)
        fx, fy = np.where(inside, x - x0, 0.0), np.where(inside, y - y0, 0.0)
        k = np.where(inside, k, 0)
        c00, c10 = self.w[k, y0, x0], self.w[k, y0, x0 + 1]
        c01, c11 = self.w[k, y0 + 1, x0], self.w[k, y0 + 1, x0 + 1]
        ok = inside & self.usable[k, y0, x0] & self.usable[k, y0, x0 + 1]
        ok &= self.usable[k, y0 + 1, x0] & self.usable[k, y0 + 1, x0 + 1]
        top, bottom = c00 + fx * (c10 - c00), c01 + fx * (c11 - c01)
        value = top + fy * (bottom - top)
        du = (1 - fy) * (c10 - c00) + fy * (c11 - c01)
        dv = bottom - top
        return value, np.stack([du, dv], axis=1), ok


def _grid_samples(maps: _InverseDepthMaps, n: int) -> list[np.ndarray]:
    """Per keyframe ``[S, 2]`` pixel rows/cols on a regular grid over its usable pixels (≈ ``n``)."""
    out = []
    for usable in maps.usable:
        rows, cols = np.nonzero(usable)
        if rows.size == 0:
            out.append(np.zeros((0, 2), np.int64))
            continue
        stride = max(1, int(np.floor(rows.size / n)))
        out.append(np.stack([rows[::stride], cols[::stride]], axis=1)[:n])
    return out


# --------------------------------------------------------------------------- the problem


@dataclass
class _State:
    R: np.ndarray  # [K, 3, 3] camera → world rotations
    t: np.ndarray  # [K, 3] camera centres, world
    X: np.ndarray  # [M, 3] points
    alpha: np.ndarray  # [K] log a
    beta: np.ndarray  # [K] b / median inverse depth

    def copy(self) -> _State:
        return _State(self.R.copy(), self.t.copy(), self.X.copy(), self.alpha.copy(), self.beta.copy())


@dataclass
class _Residuals:
    """Stacked weighted residuals ``r [N]`` with their Jacobian as COO triplets (rows, cols, vals)
    and each residual's Huber threshold in the same (weighted) units."""

    r: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    dense: slice
    reproj: slice
    prior: slice

    @property
    def cauchy(self) -> np.ndarray:
        """``[N]`` bool: the residuals under the redescending (Cauchy) loss: dense and depth prior."""
        out = np.zeros(len(self.r), bool)
        out[self.dense] = True
        out[self.prior] = True
        return out


def _weights(r: np.ndarray, threshold: float, cauchy: np.ndarray) -> np.ndarray:
    """IRLS weights: Huber, or Cauchy where ``cauchy`` (redescending: an occluded sample, whose
    target is another surface, pulls with a force that vanishes as it grows)."""
    a = np.abs(r)
    huber = np.where(a <= threshold, 1.0, threshold / np.maximum(a, 1e-300))
    return np.where(cauchy, 1.0 / (1.0 + (a / threshold) ** 2), huber)


def _robust_cost(r: np.ndarray, threshold: float, cauchy: np.ndarray) -> float:
    a = np.abs(r)
    huber = np.where(a <= threshold, 0.5 * a**2, threshold * (a - 0.5 * threshold))
    return float(np.sum(np.where(cauchy, 0.5 * threshold**2 * np.log1p((a / threshold) ** 2), huber)))


class _Collector:
    """Gathers residual blocks and their Jacobian triplets in order."""

    def __init__(self, jacobian: bool) -> None:
        self.jacobian = jacobian
        self.rows = 0
        self.r: list[np.ndarray] = []
        self.ij: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, r: np.ndarray, cols: np.ndarray | None, vals: np.ndarray | None) -> None:
        """A block of residuals ``r [n]``; ``cols, vals [n, c]``: each residual's nonzero Jacobian entries."""
        self.r.append(r)
        if self.jacobian and cols is not None and vals is not None:
            self.ij.append(np.repeat(np.arange(self.rows, self.rows + len(r)), cols.shape[1]))
            self.cols.append(cols.ravel())
            self.vals.append(vals.ravel())
        self.rows += len(r)

    def result(self, dense: slice, reproj: slice, prior: slice) -> _Residuals:
        r = np.concatenate(self.r)
        if not self.jacobian:
            none = np.zeros(0, np.int64)
            return _Residuals(r, none, none, np.zeros(0), dense, reproj, prior)
        return _Residuals(
            r, np.concatenate(self.ij), np.concatenate(self.cols), np.concatenate(self.vals), dense, reproj, prior
        )


class _Problem:
    """The residuals of :func:`refine_keyframes` and their analytic Jacobian.

    Parameter layout: keyframe ``k`` owns columns ``8k .. 8k+7`` (rotation 3, translation 3,
    ``log a``, ``b / median``); point ``m`` owns ``8K + 3m .. 8K + 3m + 2``. The first keyframe's
    pose columns are dropped by the solver (gauge).
    """

    def __init__(self, K_cam, maps, samples, pairs, obs_kf, obs_pt, obs_uv, n_points, conf):
        self.Kc = K_cam
        self.maps = maps
        self.conf = conf
        self.pairs = pairs
        self.n_kf = len(maps.w)
        self.n_params = _PER_KEYFRAME * self.n_kf + 3 * n_points
        src, tgt, pix = [], [], []
        for i, j in pairs:
            s = samples[i]
            src.append(np.full(len(s), i))
            tgt.append(np.full(len(s), j))
            pix.append(s)
        self.src = np.concatenate(src) if src else np.zeros(0, np.int64)
        self.tgt = np.concatenate(tgt) if tgt else np.zeros(0, np.int64)
        pix_all = np.concatenate(pix) if pix else np.zeros((0, 2), np.int64)
        self.w_src = maps.w[self.src, pix_all[:, 0], pix_all[:, 1]] if len(pix_all) else np.zeros(0)
        # normalised rays of the source pixels (z = 1)
        u, v = pix_all[:, 1] + 0.5, pix_all[:, 0] + 0.5
        self.ray = np.stack([(u - K_cam[0, 2]) / K_cam[0, 0], (v - K_cam[1, 2]) / K_cam[1, 1], np.ones(len(u))], axis=1)
        self.obs_kf, self.obs_pt, self.obs_uv = obs_kf, obs_pt, obs_uv
        self.scale_keyframe, self.log_baseline0 = 0, 0.0
        # The dense samples are many and their errors correlated (one depth map's bias is shared by
        # all its samples): together they weigh ``dense_weight`` times the map's observations.
        n_dense = max(len(self.src), 1)
        self.dense_sigma = conf.depth_sigma / np.sqrt(min(1.0, conf.dense_weight * max(len(obs_kf), 1) / n_dense))

    def hold_scale(self, s: _State) -> None:
        """Hold the world's scale at ``s``: the distance from the first keyframe to the farthest."""
        distance = np.linalg.norm(s.t - s.t[0], axis=1)
        self.scale_keyframe = int(np.argmax(distance)) if len(distance) > 1 and distance.max() > 0 else 0
        self.log_baseline0 = float(np.log(max(distance[self.scale_keyframe], 1e-12)))

    # ---- projection helpers
    def _project(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels ``[N, 2]`` of camera points ``Y [N, 3]`` and d(uv)/dY ``[N, 2, 3]``."""
        fx, fy = self.Kc[0, 0], self.Kc[1, 1]
        z = np.where(np.abs(Y[:, 2]) > 1e-12, Y[:, 2], 1e-12)
        uv = np.stack([fx * Y[:, 0] / z + self.Kc[0, 2], fy * Y[:, 1] / z + self.Kc[1, 2]], axis=1)
        J = np.zeros((len(Y), 2, 3))
        J[:, 0, 0], J[:, 0, 2] = fx / z, -fx * Y[:, 0] / z**2
        J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * Y[:, 1] / z**2
        return uv, J

    def evaluate(self, s: _State, jacobian: bool = True) -> _Residuals:
        """All residuals at ``s`` (weighted by their sigmas) and, when ``jacobian``, their Jacobian."""
        a, b = np.exp(s.alpha), s.beta * self.maps.median
        out = _Collector(jacobian)
        start = out.rows
        self._dense(s, a, b, out)
        dense = slice(start, out.rows)
        reproj, prior = self._sparse(s, a, b, out)
        self._priors(s, out)
        return out.result(dense, reproj, prior)

    def _dense(self, s: _State, a: np.ndarray, b: np.ndarray, out: _Collector) -> None:
        """Dense consistency: each source sample, moved into its target keyframe, against the
        target's corrected inverse depth there, ``(a_j w_j(π(Y)) + b_j − 1 / Y_z) / (a_i w_i)``:
        relative to the sample's inverse depth under its correction's scale alone. Dividing by the
        fully corrected ``a_i w_i + b_i`` would let an offset ``b`` shrink every residual, not
        dividing by ``a`` would let ``a < 1`` shrink them: both reward flattening the relief."""
        conf, med, jacobian = self.conf, self.maps.median, out.jacobian
        i, j = self.src, self.tgt
        rho_i = a[i] * self.w_src + b[i]
        rho_i = np.where(rho_i > 1e-12, rho_i, 1e-12)
        P = self.ray / rho_i[:, None]
        RP = np.einsum("nab,nb->na", s.R[i], P)
        Xw = RP + s.t[i]
        d = Xw - s.t[j]
        Y = np.einsum("nba,nb->na", s.R[j], d)  # R_j^T d
        uv, Jp = self._project(Y)
        wt, grad, ok = self.maps.sample(j, uv)
        ok &= Y[:, 2] > 0
        rho_t = a[j] * wt + b[j]
        z = np.where(ok, Y[:, 2], 1.0)
        scale = 1.0 / (a[i] * self.w_src * self.dense_sigma)
        r_dense = np.where(ok, rho_t - 1.0 / z, 0.0) * scale
        if jacobian:
            g = a[j][:, None] * np.einsum("na,nab->nb", grad, Jp)
            g[:, 2] += 1.0 / z**2
            g = np.where(ok[:, None], g, 0.0) * scale[:, None]
            gR = np.einsum("na,nba->nb", g, s.R[j])  # g R_j^T, as a row
            dX_drho = -np.einsum("nab,nb->na", s.R[i], self.ray) / rho_i[:, None] ** 2
            d_rho = np.einsum("na,na->n", gR, dX_drho)
            cols = np.concatenate(
                [
                    _PER_KEYFRAME * i[:, None] + np.arange(8)[None],
                    _PER_KEYFRAME * j[:, None] + np.arange(8)[None],
                ],
                axis=1,
            )
            vals = np.concatenate(
                [
                    -np.einsum("na,nab->nb", gR, _skew(RP)),
                    gR,
                    (d_rho * a[i] * self.w_src - r_dense)[:, None],
                    (d_rho * med[i])[:, None],
                    np.einsum("na,nab->nb", gR, _skew(d)),
                    -gR,
                    np.where(ok, a[j] * wt * scale, 0.0)[:, None],
                    np.where(ok, med[j] * scale, 0.0)[:, None],
                ],
                axis=1,
            )
            if not conf.refine_depth:
                vals[:, [6, 7, 14, 15]] = 0.0
            out.add(r_dense, cols, vals)
        else:
            out.add(r_dense, None, None)

    def _sparse(self, s: _State, a: np.ndarray, b: np.ndarray, out: _Collector) -> tuple[slice, slice]:
        """The map's reprojection (pixels) and its points' depth against the corrected dense
        depth at their observations (relative); returns the two residuals' row slices."""
        conf, med, jacobian = self.conf, self.maps.median, out.jacobian
        k, m = self.obs_kf, self.obs_pt
        d = s.X[m] - s.t[k]
        Y = np.einsum("nba,nb->na", s.R[k], d)
        uv, Jp = self._project(Y)
        front = Y[:, 2] > 0
        r_rep = np.where(front[:, None], uv - self.obs_uv, 0.0) / conf.pixel_sigma
        reproj = slice(out.rows, out.rows + 2 * len(k))
        base_pt = _PER_KEYFRAME * self.n_kf + 3 * m
        kf_cols = _PER_KEYFRAME * k[:, None] + np.arange(6)[None]
        pt_cols = base_pt[:, None] + np.arange(3)[None]
        if jacobian:
            JR = np.einsum("nab,ncb->nac", Jp, s.R[k])  # Jp R_k^T : [N, 2, 3]
            JR = np.where(front[:, None, None], JR, 0.0) / conf.pixel_sigma
            d_w = np.einsum("nab,nbc->nac", JR, _skew(d))
            for c in range(2):
                out.add(
                    r_rep[:, c],
                    np.concatenate([kf_cols, pt_cols], axis=1),
                    np.concatenate([d_w[:, c], -JR[:, c], JR[:, c]], axis=1),
                )
        else:
            out.add(r_rep[:, 0], None, None)
            out.add(r_rep[:, 1], None, None)
        wt, grad, ok = self.maps.sample(k, self.obs_uv)
        ok &= front
        rho = a[k] * wt + b[k]
        z = np.where(ok, Y[:, 2], 1.0)
        scale = np.where(ok, 1.0 / (a[k] * np.where(ok, wt, 1.0) * conf.prior_depth_sigma), 0.0)
        r_prior = np.where(ok, rho - 1.0 / z, 0.0) * scale
        prior = slice(out.rows, out.rows + len(r_prior))
        if jacobian:
            # the observation's pixel is fixed: the prior moves depth along the observed ray
            g = np.zeros((len(k), 3))
            g[:, 2] = scale / z**2
            gR = np.einsum("na,nba->nb", g, s.R[k])
            cols = np.concatenate([kf_cols, _PER_KEYFRAME * k[:, None] + np.array([6, 7])[None], pt_cols], axis=1)
            vals = np.concatenate(
                [
                    np.einsum("na,nab->nb", gR, _skew(d)),
                    -gR,
                    (a[k] * wt * scale - r_prior)[:, None],
                    (med[k] * scale)[:, None],
                    gR,
                ],
                axis=1,
            )
            if not conf.refine_depth:
                vals[:, 6:8] = 0.0
            out.add(r_prior, cols, vals)
        else:
            out.add(r_prior, None, None)

        return reproj, prior

    def _priors(self, s: _State, out: _Collector) -> None:
        """Weak priors of every ``a, b`` towards the start, and the scale gauge: the distance from
        the first keyframe to the one farthest from it at the start stays (the SLAM unit)."""
        conf, jacobian = self.conf, out.jacobian
        kf = np.arange(self.n_kf)
        r_ab = np.concatenate([s.alpha, s.beta]) / conf.scale_prior_sigma
        j = self.scale_keyframe
        baseline = s.t[j] - s.t[0]
        length = max(float(np.linalg.norm(baseline)), 1e-12)
        r_scale = np.array([(np.log(length) - self.log_baseline0) * _GAUGE_WEIGHT]) if j else np.zeros(0)
        if not jacobian:
            out.add(r_ab, None, None)
            out.add(r_scale, None, None)
            return
        cols = np.concatenate([_PER_KEYFRAME * kf + 6, _PER_KEYFRAME * kf + 7])[:, None]
        out.add(r_ab, cols, np.full((2 * self.n_kf, 1), 1.0 / conf.scale_prior_sigma))
        if j:
            grad = _GAUGE_WEIGHT * baseline / length**2
            out.add(r_scale, (_PER_KEYFRAME * j + 3 + np.arange(3))[None], grad[None])

    def step(self, s: _State, delta: np.ndarray) -> _State:
        """Apply an increment (full parameter vector) to a copy of ``s``."""
        out = s.copy()
        kf = delta[: _PER_KEYFRAME * self.n_kf].reshape(self.n_kf, _PER_KEYFRAME)
        dR = _exp_so3(kf[:, :3])
        out.R = dR @ s.R
        out.t = s.t + kf[:, 3:6]
        if self.conf.refine_depth:
            out.alpha = s.alpha + kf[:, 6]
            out.beta = s.beta + kf[:, 7]
        out.X = s.X + delta[_PER_KEYFRAME * self.n_kf :].reshape(-1, 3)
        return out


def _select_pairs(problem_maps: _InverseDepthMaps, samples, R, t, K_cam, conf: RefineConfig) -> np.ndarray:
    """Keyframe pairs (source, target) within ``neighbours`` in sequence whose views overlap."""
    n = len(R)
    pairs = []
    for i in range(n):
        s = samples[i]
        if len(s) == 0:
            continue
        w = problem_maps.w[i, s[:, 0], s[:, 1]]
        u, v = s[:, 1] + 0.5, s[:, 0] + 0.5
        P = (
            np.stack([(u - K_cam[0, 2]) / K_cam[0, 0], (v - K_cam[1, 2]) / K_cam[1, 1], np.ones(len(u))], 1)
            / w[:, None]
        )
        Xw = P @ R[i].T + t[i]
        for j in range(max(0, i - conf.neighbours), min(n, i + conf.neighbours + 1)):
            if j == i:
                continue
            Y = (Xw - t[j]) @ R[j]
            z = np.where(Y[:, 2] > 1e-12, Y[:, 2], 1e-12)
            uv = np.stack([K_cam[0, 0] * Y[:, 0] / z + K_cam[0, 2], K_cam[1, 1] * Y[:, 1] / z + K_cam[1, 2]], 1)
            _, _, ok = problem_maps.sample(np.full(len(uv), j), uv)
            if np.mean(ok & (Y[:, 2] > 0)) >= conf.min_overlap:
                pairs.append((i, j))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def _rms_px(r: np.ndarray, conf: RefineConfig) -> float:
    return float(np.sqrt(np.mean((r * conf.pixel_sigma) ** 2))) if r.size else float("nan")


def _masked(res: _Residuals, inliers: np.ndarray) -> np.ndarray:
    return np.where(inliers, res.r, 0.0)


def _inliers(res: _Residuals, conf: RefineConfig, dense_sigma: float) -> np.ndarray:
    """``[N]`` bool: residuals kept in this iteration. A dense or depth-prior residual beyond
    ``conf.outlier`` (relative) is another surface (occlusion, a depth step) and is dropped."""
    keep = np.ones(len(res.r), bool)
    keep[res.dense] = np.abs(res.r[res.dense]) * dense_sigma < conf.outlier
    keep[res.prior] = np.abs(res.r[res.prior]) * conf.prior_depth_sigma < conf.outlier
    return keep


def _solve(
    problem: _Problem, state: _State, columns: np.ndarray, conf: RefineConfig
) -> tuple[_State, _Residuals, list[float], int]:
    """Levenberg–Marquardt with IRLS weights over the free ``columns``; the inlier set is fixed
    while one iteration's steps are tried (so that a step cannot win by pushing samples out)."""
    remap = -np.ones(problem.n_params, np.int64)
    remap[columns] = np.arange(len(columns))
    res = problem.evaluate(state)
    history = [_robust_cost(_masked(res, _inliers(res, conf, problem.dense_sigma)), conf.huber, res.cauchy)]
    lam, it = 1e-4, 0
    for it in range(1, conf.iterations + 1):  # noqa: B007 - the count is returned
        inliers = _inliers(res, conf, problem.dense_sigma)
        r = _masked(res, inliers)
        cost = _robust_cost(r, conf.huber, res.cauchy)
        weights = _weights(r, conf.huber, res.cauchy) * inliers
        keep = remap[res.cols] >= 0
        J = coo_matrix(
            (res.vals[keep], (res.rows[keep], remap[res.cols[keep]])), shape=(len(res.r), len(columns))
        ).tocsr()
        JW = J.T.multiply(weights[None]).tocsr()
        H = (JW @ J).tocsc()
        g = JW @ r
        trial_cost = np.inf
        for _ in range(6):
            delta = np.zeros(problem.n_params)
            delta[columns] = spsolve(H + diags(lam * (H.diagonal() + 1e-9)), -g)
            trial = problem.step(state, delta)
            trial_res = problem.evaluate(trial)
            trial_cost = _robust_cost(_masked(trial_res, inliers), conf.huber, trial_res.cauchy)
            if np.isfinite(trial_cost) and trial_cost < cost:
                break
            lam *= 10.0
        if not trial_cost < cost:
            break
        lam = max(lam / 10.0, 1e-7)
        state, res = trial, trial_res
        history.append(float(trial_cost))
        if (cost - trial_cost) < conf.tolerance * cost:
            break
    return state, res, history, it


def refine_keyframes(
    K: np.ndarray,
    T_world_cam: np.ndarray,
    depth: np.ndarray,
    points: np.ndarray,
    obs_keyframe: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    *,
    confidence: np.ndarray | None = None,
    conf: RefineConfig | None = None,
) -> RefineResult:
    """Jointly refine keyframe poses, map points and per-keyframe depth corrections.

    Args:
        K: ``[3, 3]`` pinhole intrinsics of the working resolution (pixels).
        T_world_cam: ``[K, 4, 4]`` camera → world keyframe poses (SLAM units); the first holds
            the world's pose and is not moved.
        depth: ``[K, H, W]`` z-depth per keyframe, SLAM units, 0 (or non-finite) = invalid.
        points: ``[M, 3]`` map points, world frame.
        obs_keyframe, obs_point: ``[O]`` int, the keyframe row and the point row of each observation.
        obs_uv: ``[O, 2]`` observed pixel (centres at +0.5).
        confidence: ``[K, H, W]`` 0..1 or None; samples below ``conf.min_confidence`` are not used.
        conf: :class:`RefineConfig` (defaults when None).

    Returns:
        A :class:`RefineResult`; ``result.apply(depth)`` gives the corrected depth maps.
    """
    conf = conf or RefineConfig()
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    depth = np.asarray(depth)
    n_kf = len(T)
    if K.shape != (3, 3) or T.shape != (n_kf, 4, 4) or depth.ndim != 3 or len(depth) != n_kf:
        raise ValueError(
            f"K [3, 3], T_world_cam [K, 4, 4] and depth [K, H, W] expected, got {K.shape}, {T.shape}, {depth.shape}"
        )
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    obs_keyframe = np.asarray(obs_keyframe, dtype=np.int64).ravel()
    obs_point = np.asarray(obs_point, dtype=np.int64).ravel()
    obs_uv = np.asarray(obs_uv, dtype=np.float64).reshape(-1, 2)
    if not len(obs_keyframe) == len(obs_point) == len(obs_uv):
        raise ValueError("obs_keyframe, obs_point and obs_uv must have the same length")
    if len(obs_point) and (obs_point.max() >= len(points) or obs_keyframe.max() >= n_kf or obs_keyframe.min() < 0):
        raise ValueError("an observation refers to a point or keyframe that does not exist")
    maps = _InverseDepthMaps.build(depth, confidence, conf)
    samples = _grid_samples(maps, conf.samples)
    state = _State(T[:, :3, :3].copy(), T[:, :3, 3].copy(), points.copy(), np.zeros(n_kf), np.zeros(n_kf))
    pairs = _select_pairs(maps, samples, state.R, state.t, K, conf)
    problem = _Problem(K, maps, samples, pairs, obs_keyframe, obs_point, obs_uv, len(points), conf)
    problem.hold_scale(state)

    free = np.ones(problem.n_params, bool)
    free[:6] = False  # the first keyframe's pose: the world's gauge
    if not conf.refine_depth:
        free[6 : _PER_KEYFRAME * n_kf : _PER_KEYFRAME] = False
        free[7 : _PER_KEYFRAME * n_kf : _PER_KEYFRAME] = False
    observed = np.zeros(len(points), bool)
    observed[obs_point] = True
    pt_cols = _PER_KEYFRAME * n_kf + 3 * np.nonzero(~observed)[0][:, None] + np.arange(3)[None]
    free[pt_cols.ravel()] = False
    columns = np.nonzero(free)[0]

    start = problem.evaluate(state)
    state, res, history, iterations = _solve(problem, state, columns, conf)

    def rms(r: np.ndarray, sigma: float) -> float:
        inlier = (r != 0) & (np.abs(r) * sigma < conf.outlier)
        return float(np.sqrt(np.mean((r[inlier] * sigma) ** 2))) if inlier.any() else float("nan")

    out_T = T.copy()
    out_T[:, :3, :3], out_T[:, :3, 3] = state.R, state.t
    return RefineResult(
        T_world_cam=out_T,
        points=state.X,
        a=np.exp(state.alpha),
        b=state.beta * maps.median,
        pairs=pairs,
        cost=history,
        dense_rms=(rms(start.r[start.dense], problem.dense_sigma), rms(res.r[res.dense], problem.dense_sigma)),
        reprojection_rms_px=(_rms_px(start.r[start.reproj], conf), _rms_px(res.r[res.reproj], conf)),
        iterations=iterations,
    )
