"""The training losses of the paper (Sec. 3.2.2) and their default weights and schedules.

Every image loss takes a per-pixel weight map ``[H, W]`` (≥ 0): the FOV mask, times the depth
confidence for the losses that compare with pseudo depth or its normals, times validity. Each
returns the weight-normalised mean, so a weight means the same at every resolution.

Total loss (paper eq. 5, weights of the authors' code unless noted, ``p = step / iterations``):

=====================================  ==========================  =====================
term                                   formula                      default weight
=====================================  ==========================  =====================
photometric                            (1−λ)·L1 + λ·(1 − SSIM)      λ = 0.2
depth                                  |D̂ − D| / median(D)          0.2 − 0.1·p
depth–normal consistency               1 − N̂·N(D̂)                   0.01 + 0.1·min(2p, 1)
normal prior                           1 − N̂·N_pseudo               0.04 − 0.03·p
normal smoothness ("curvature")        |∇N̂|₁                        0.005
opacity                                exp(−(o − 0.5)² / 0.05)      0 (paper: 0.01)
=====================================  ==========================  =====================

The depth term is divided by the frame's median pseudo depth because SLAM units are arbitrary:
a plain L1 (the paper) would change its strength with the scene's scale.

Pixels the static model cannot explain (instruments, debris, bubbles: transient content) are
down-weighted by :class:`RobustMask` (RobustNeRF / SpotLessSplats' percentile mask without
semantic features) in the photometric and the geometric terms; specular highlights and the user's
ignored pixels have photometric weight 0 from the start (``View.keep`` in ``scene.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from arthrosplat.splat.ssim import ssim


def _weighted_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ w·v / Σ w over pixels; ``values [H, W]`` or ``[H, W, C]`` (channels averaged)."""
    if values.dim() == 3:
        values = values.mean(dim=-1)
    return (values * weight).sum() / weight.sum().clamp_min(1e-12)


def photometric_loss(
    render: torch.Tensor, target: torch.Tensor, weight: torch.Tensor, ssim_lambda: float = 0.2
) -> torch.Tensor:
    """(1 − λ)·L1 + λ·(1 − SSIM) of ``render`` against ``target`` (``[H, W, 3]`` in 0..1).

    ``weight [H, W]``: pixels outside it (the FOV mask) neither count in L1 nor in the SSIM mean;
    both images are set to 0 there first so that the SSIM windows near the mask edge compare
    the same black border.
    """
    l1 = _weighted_mean((render - target).abs(), weight)
    if ssim_lambda == 0.0:
        return l1
    inside = (weight > 0).to(render.dtype)[..., None]
    a = (render * inside).permute(2, 0, 1)[None]
    b = (target * inside).permute(2, 0, 1)[None]
    d_ssim = 1.0 - ssim(a, b, weight[None, None])
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * d_ssim


def depth_l1(render_depth: torch.Tensor, target_depth: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted L1 between rendered and pseudo z-depth ``[H, W]``, relative to the median pseudo depth.

    Pixels with ``target_depth <= 0`` (invalid) are left out whatever ``weight`` says.
    """
    valid = target_depth > 0
    w = weight * valid.to(weight.dtype)
    if not bool(valid.any()):
        return render_depth.sum() * 0.0
    scale = target_depth[valid].median().clamp_min(1e-12)
    return _weighted_mean((render_depth - target_depth).abs() / scale, w)


def depth_to_normals(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame unit normals ``[H, W, 3]`` of a z-depth map ``[H, W]``, facing the camera.

    Back-projects every pixel centre with ``K [3, 3]`` (pixel centres at +0.5) and crosses the
    central differences along rows and columns (one-sided at the border). Normals point towards
    the camera (negative z for a surface seen head-on), as the depth stage's normals do.
    """
    H, W = depth.shape
    u = torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5
    v = torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5
    x = ((u[None, :] - K[0, 2]) / K[0, 0]) * depth
    y = ((v[:, None] - K[1, 2]) / K[1, 1]) * depth
    points = torch.stack([x, y, depth], dim=-1)
    padded = torch.cat([2 * points[:, :1] - points[:, 1:2], points, 2 * points[:, -1:] - points[:, -2:-1]], dim=1)
    d_u = padded[:, 2:] - padded[:, :-2]
    padded = torch.cat([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]], dim=0)
    d_v = padded[2:] - padded[:-2]
    # x right, y down, z forward: d_v × d_u points towards the camera.
    normals = torch.cross(d_v, d_u, dim=-1)
    return normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def normalize_normals(normals: torch.Tensor) -> torch.Tensor:
    """Unit-length ``[H, W, 3]`` (zero vectors stay zero)."""
    return normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def normal_cosine_loss(normals: torch.Tensor, reference: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean of ``1 − n·n_ref`` over pixels; both ``[H, W, 3]`` unit (or zero) vectors."""
    return _weighted_mean(1.0 - (normals * reference).sum(dim=-1), weight)


def normal_smoothness(normals: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``|∇N̂|₁``: weighted mean of the absolute forward differences of ``normals [H, W, 3]``.

    A difference counts where both of its pixels have weight (the smaller weight is used).
    """
    d_u = (normals[:, 1:] - normals[:, :-1]).abs().sum(dim=-1)
    d_v = (normals[1:] - normals[:-1]).abs().sum(dim=-1)
    w_u = torch.minimum(weight[:, 1:], weight[:, :-1])
    w_v = torch.minimum(weight[1:], weight[:-1])
    return 0.5 * ((d_u * w_u).sum() / w_u.sum().clamp_min(1e-12) + (d_v * w_v).sum() / w_v.sum().clamp_min(1e-12))


def opacity_regulariser(opacities: torch.Tensor) -> torch.Tensor:
    """Mean of ``exp(−(o − 0.5)² / 0.05)`` over ``opacities [N]`` (after the sigmoid): pushes them to 0 or 1."""
    if opacities.numel() == 0:
        return opacities.sum()
    return torch.exp(-((opacities - 0.5) ** 2) / 0.05).mean()


class RobustMask:
    """Per-pixel weights that drop what the static model cannot explain (RobustNeRF, SpotLessSplats).

    Without semantic features: the per-pixel photometric residual ``[H, W]``, divided by the
    image's median residual, is compared with a *running* percentile of these relative residuals
    (an exponential moving average, rate ``rate``, of each step's ``percentile``-th inside the
    weight), so that a frame where an instrument fills a third of the view has most of it above the
    threshold that frames without it set. The division by the median makes the mask blind to a
    frame-wide error (an exposure the model has not matched yet would otherwise drop a frame as a
    whole); on the phantom with instruments it rendered the static scene 0.3 dB better than raw
    residuals (``docs/training.md``). Outliers get weight 0 once training progress reaches
    ``warmup``. Spatial regularisation: a pixel is an inlier
    when at least half of its 3×3 neighbourhood is (thin structures, edges and noise with large
    residuals come back, as in RobustNeRF; blobs stay out), then the outliers grow by ``grow`` pixels
    (an object's soft rim, whose residual is lower, goes with it). RobustNeRF's second rule (a
    16×16 patch with ≥ 60 % inliers counts whole) is left out: it gave back an instrument's rim
    rows wherever a patch straddled it.

    ``threshold`` is checkpointed with the training state (``splat/checkpoints.py``).
    """

    def __init__(self, percentile: float, warmup: float, rate: float = 0.1, grow: int = 1) -> None:
        self.percentile = float(percentile)
        self.warmup = float(warmup)
        self.rate = float(rate)
        self.grow = int(grow)
        self.threshold: float | None = None
        self.outlier_share: list[float] = []

    def __call__(self, residual: torch.Tensor, weight: torch.Tensor, progress: float) -> torch.Tensor:
        """Weights ``[H, W]`` (0 or 1, no gradient) for ``residual [H, W]`` (≥ 0, per pixel) where
        ``weight [H, W]`` > 0; ``progress`` ∈ [0, 1] is the share of training done."""
        residual = residual.detach()
        inside = weight > 0
        if not bool(inside.any()):
            return torch.ones_like(residual)
        residual = residual / residual[inside].median().clamp_min(1e-6)
        values = residual[inside]
        if values.numel() > 1_000_000:  # torch.quantile's input limit; a sample is as good
            values = values[torch.randperm(values.numel(), device=values.device)[:1_000_000]]
        level = float(torch.quantile(values.float(), self.percentile))
        self.threshold = level if self.threshold is None else (1.0 - self.rate) * self.threshold + self.rate * level
        if progress < self.warmup:
            return torch.ones_like(residual)
        inlier = (residual <= self.threshold).to(residual.dtype)[None, None]
        near = F.avg_pool2d(F.pad(inlier, (1, 1, 1, 1), mode="replicate"), 3, stride=1) >= 0.5
        outlier = (~near).to(residual.dtype)
        if self.grow > 0:
            g = self.grow
            outlier = F.max_pool2d(F.pad(outlier, (g, g, g, g), mode="replicate"), 2 * g + 1, stride=1)
        out = (1.0 - outlier)[0, 0]
        self.outlier_share.append(float(1.0 - out[inside].mean()))
        return out
