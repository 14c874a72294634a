"""Dense float64 reference of ``arthrosplat.splat.rasterization`` (tests only).

Every Gaussian is evaluated at every pixel with plain PyTorch ops and autograd: no tiles, no
early exit, no hand-written gradient. It applies the same cut-offs as the fast backends
(culling, 3.33σ box tightened by opacity, α cap 0.999, α < 1/255 skipped, stop before T ≤ 1e-4)
written independently from them, as masks over a [pixels, Gaussians] matrix. Memory is
O(C·H·W·N): keep scenes small.
"""

from __future__ import annotations

import math

import torch

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396]
SH_C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435]


def rotation_matrices(quats: torch.Tensor) -> torch.Tensor:
    """[N, 3, 3] from wxyz quaternions [N, 4], via the Hamilton product q v q*."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, v = q[:, :1], q[:, 1:]
    eye = torch.eye(3, dtype=quats.dtype)
    cols = []
    for i in range(3):
        e = eye[i].expand_as(v)
        # Rotate basis vector e: e + 2w (v×e) + 2 v×(v×e).
        ve = torch.cross(v, e, dim=-1)
        cols.append(e + 2 * w * ve + 2 * torch.cross(v, ve, dim=-1))
    return torch.stack(cols, dim=-1)


def sh_rgb(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """coeffs [N, K, 3], dirs [N, 3] → rgb [N, 3] (3DGS real SH, +0.5, clamp ≥ 0)."""
    d = dirs / dirs.norm(dim=-1, keepdim=True)
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    basis = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        basis += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * z * z - x * x - y * y),
                  SH_C2[3] * x * z, SH_C2[4] * (x * x - y * y)]
    if degree >= 3:
        basis += [SH_C3[0] * y * (3 * x * x - y * y), SH_C3[1] * x * y * z,
                  SH_C3[2] * y * (4 * z * z - x * x - y * y),
                  SH_C3[3] * z * (2 * z * z - 3 * x * x - 3 * y * y),
                  SH_C3[4] * x * (4 * z * z - x * x - y * y), SH_C3[5] * z * (x * x - y * y),
                  SH_C3[6] * x * (x * x - 3 * y * y)]
    basis = torch.cat(basis, dim=-1)  # [N, (d+1)^2]
    rgb = torch.einsum("nk,nkc->nc", basis, coeffs[:, : basis.shape[1], :])
    return torch.clamp(rgb + 0.5, min=0.0)


def render_reference(  # noqa: PLR0915 - the dense reference reads top to bottom as the 3DGS maths
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, *,
    near_plane=0.01, far_plane=1e10, eps2d=0.3, sh_degree=None, backgrounds=None, render_mode="RGB",
):
    """Same signature and outputs (render [C,H,W,X], alphas [C,H,W,1]) as ``rasterization``;
    float64 throughout. Returns also per camera the radii [C, N, 2] and means2d [C, N, 2]."""
    f64 = torch.float64
    parts = render_mode.split("+")
    renders, alphas_all, radii_all, means2d_all = [], [], [], []
    for cam in range(viewmats.shape[0]):
        R = viewmats[cam, :3, :3].to(f64)
        t = viewmats[cam, :3, 3].to(f64)
        K = Ks[cam].to(f64)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        p_cam = means.to(f64) @ R.T + t
        z = p_cam[:, 2]
        rot = rotation_matrices(quats.to(f64))
        cov3 = rot @ torch.diag_embed(scales.to(f64) ** 2) @ rot.transpose(1, 2)
        cov_cam = R @ cov3 @ R.T
        in_z = (z >= near_plane) & (z <= far_plane)
        zs = torch.where(in_z, z, torch.ones_like(z))
        tx = p_cam[:, 0] / zs
        ty = p_cam[:, 1] / zs
        tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
        tx_c = torch.clamp(tx, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
        ty_c = torch.clamp(ty, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
        zero = torch.zeros_like(zs)
        J = torch.stack([
            torch.stack([fx / zs, zero, -fx * tx_c / zs], -1),
            torch.stack([zero, fy / zs, -fy * ty_c / zs], -1),
        ], dim=1)  # [N, 2, 3]
        cov2 = J @ cov_cam @ J.transpose(1, 2) + eps2d * torch.eye(2, dtype=f64)
        det = torch.linalg.det(cov2)
        ok = in_z & (det > 0)
        cov2_safe = torch.where(ok[:, None, None], cov2, torch.eye(2, dtype=f64).expand_as(cov2))
        conic = torch.linalg.inv(cov2_safe)
        mean2d = torch.stack([fx * tx + cx, fy * ty + cy], -1)
        opac = opacities.to(f64)
        with torch.no_grad():
            ok = ok & (opac >= 1 / 255)
            ext = torch.sqrt(2 * torch.log(torch.clamp(opac * 255, min=1.0))).clamp(max=3.33)
            rx = torch.ceil(ext * cov2_safe[:, 0, 0].sqrt())
            ry = torch.ceil(ext * cov2_safe[:, 1, 1].sqrt())
            ok &= (rx > 0) & (ry > 0)
            ok &= (mean2d[:, 0] + rx > 0) & (mean2d[:, 0] - rx < width)
            ok &= (mean2d[:, 1] + ry > 0) & (mean2d[:, 1] - ry < height)
            rx = torch.where(ok, rx, zero)
            ry = torch.where(ok, ry, zero)
        radii_all.append(torch.stack([rx, ry], -1).to(torch.int32))
        means2d_all.append(mean2d)

        feats = []
        n_color = 0
        if "RGB" in parts:
            if sh_degree is None:
                rgb = colors.to(f64) if colors.dim() == 2 else colors[cam].to(f64)
            else:
                coeffs = colors.to(f64) if colors.dim() == 3 else colors[cam].to(f64)
                cam_centre = -R.T @ t
                rgb = sh_rgb(sh_degree, coeffs, means.to(f64) - cam_centre)
            n_color = rgb.shape[1]
            feats.append(rgb)
        if "D" in parts or "ED" in parts:
            feats.append(z[:, None])
        if "N" in parts:
            n_cam = rot[:, :, 2] @ R.T
            flip = torch.where((n_cam * p_cam).sum(-1, keepdim=True).detach() > 0, -1.0, 1.0)
            feats.append(n_cam * flip)
        feats = torch.cat(feats, -1)

        idx = torch.nonzero(ok).squeeze(1)
        idx = idx[torch.argsort(z[idx].detach(), stable=True)]
        ys, xs = torch.meshgrid(torch.arange(height, dtype=f64) + 0.5,
                                torch.arange(width, dtype=f64) + 0.5, indexing="ij")
        pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # [P, 2]
        d = mean2d[idx][None, :, :] - pix[:, None, :]  # [P, M, 2]
        a, b, c = conic[idx, 0, 0], conic[idx, 0, 1], conic[idx, 1, 1]
        power = 0.5 * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
        raw = opac[idx] * torch.exp(-power)
        alpha = torch.clamp(raw, max=0.999)
        with torch.no_grad():
            inside = (d[..., 0].abs() <= rx[idx]) & (d[..., 1].abs() <= ry[idx])
            use = inside & (power >= 0) & (alpha >= 1 / 255)
            after = torch.cumprod(1 - torch.where(use, alpha, torch.zeros_like(alpha)), dim=1)
            use &= after > 1e-4
        alpha = torch.where(use, alpha, torch.zeros_like(alpha))
        one_minus = 1 - alpha
        trans = torch.cat([torch.ones_like(one_minus[:, :1]),
                           torch.cumprod(one_minus, dim=1)[:, :-1]], dim=1)
        weights = alpha * trans
        t_final = trans[:, -1] * one_minus[:, -1] if idx.numel() else torch.ones(pix.shape[0], dtype=f64)
        out = weights @ feats[idx]
        if backgrounds is not None:
            bg = torch.cat([backgrounds[cam].to(f64),
                            torch.zeros(out.shape[1] - n_color, dtype=f64)])
            out = out + t_final[:, None] * bg
        alpha_img = (1 - t_final)[:, None]
        if "ED" in parts:
            out = torch.cat([out[:, :n_color], out[:, n_color:n_color + 1] / alpha_img.clamp(min=1e-10),
                             out[:, n_color + 1:]], -1)
        renders.append(out.reshape(height, width, -1))
        alphas_all.append(alpha_img.reshape(height, width, 1))
    return (torch.stack(renders), torch.stack(alphas_all),
            {"radii": torch.stack(radii_all), "means2d": torch.stack(means2d_all)})


def box_margin(means2d: torch.Tensor, radii: torch.Tensor) -> float:
    """Smallest distance (px) from any visible Gaussian's box edge to a pixel centre; tests use
    it to reject scenes where float32 vs float64 could disagree about box membership."""
    vis = (radii > 0).all(-1)
    if not vis.any():
        return math.inf
    m = means2d[vis].detach().to(torch.float64)
    r = radii[vis].to(torch.float64)
    edges = torch.cat([m - r, m + r], -1) - 0.5
    return float((edges - edges.round()).abs().min())
