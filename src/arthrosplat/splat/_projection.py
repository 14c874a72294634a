"""Differentiable projection of 3D Gaussians to 2D (EWA splatting), SH colours and normals.

Everything here is plain PyTorch so autograd carries the gradient from the 2D quantities the
rasterizer differentiates (means2d, conics, opacities, per-Gaussian features) back to the 3D
parameters. The per-pixel work, where the time goes, is the hand-written kernel in
``_cpu_kernels``. Semantics follow gsplat's "classic" mode (see ``docs/rasterizer.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

# An alpha below this is not composited; it also tightens a Gaussian's screen extent (gsplat).
ALPHA_THRESHOLD = 1.0 / 255.0
# Screen extent of a Gaussian in standard deviations before the opacity tightening (gsplat).
MAX_EXTENT_SIGMA = 3.33
# Radii are int32 in meta; a Gaussian that covers the whole screen keeps a finite radius.
_MAX_RADIUS = 1 << 24
# Scales beyond this would overflow float32 covariances; far beyond any real scene.
_MAX_SCALE = 1e12

_SH_C0 = 0.28209479177387814
_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


@dataclass
class Projected:
    """The 2D Gaussians of C cameras (non-packed: every camera has all N Gaussians).

    means_cam: ``[C, N, 3]`` camera-frame centres (OpenCV axes).
    means2d: ``[C, N, 2]`` pixel coordinates of the centres (pixel centres at +0.5).
    conics: ``[C, N, 3]`` upper triangle ``(a, b, c)`` of the inverse 2D covariance (px⁻²).
    depths: ``[C, N]`` camera-frame z.
    radii: ``[C, N, 2]`` int32 half-extent of the screen box in x and y (px); 0 = culled.
    rotmats: ``[N, 3, 3]`` world-frame rotation of each Gaussian (columns = its axes).
    """

    means_cam: torch.Tensor
    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    rotmats: torch.Tensor


def quats_to_rotmats(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[N, 3, 3]`` of quaternions ``[N, 4]`` wxyz (normalised here; a zero
    quaternion gives the identity without NaN)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    eps2d: float,
) -> Projected:
    """Project N Gaussians into C pinhole cameras as gsplat's classic mode does.

    means ``[N, 3]`` world; quats ``[N, 4]`` wxyz; scales ``[N, 3]`` (after exp); opacities
    ``[N]`` (after sigmoid); viewmats ``[C, 4, 4]`` world→camera; Ks ``[C, 3, 3]``.
    A Gaussian is culled (radius 0) when its centre is outside ``[near_plane, far_plane]`` in z,
    its 2D covariance is not positive definite or not finite, its opacity is below 1/255, or its
    screen box misses the image. Culled entries carry finite placeholder values so that no NaN
    reaches the gradient.
    """
    rot_w2c = viewmats[:, :3, :3]
    t_w2c = viewmats[:, :3, 3]
    # (einsum is avoided throughout: in torch 2.13 on CPU it costs milliseconds per call.)
    means_cam = torch.matmul(means[None], rot_w2c.transpose(1, 2)) + t_w2c[:, None, :]
    x, y, z = means_cam.unbind(-1)
    in_depth = (z >= near_plane) & (z <= far_plane)
    z_safe = torch.where(in_depth, z, torch.ones_like(z))

    rotmats = quats_to_rotmats(quats)
    # World-frame axes scaled by the standard deviations: cov_world = A Aᵀ.
    axes_scaled = rotmats * scales.clamp(max=_MAX_SCALE)[:, None, :]

    fx = Ks[:, 0, 0][:, None]
    fy = Ks[:, 1, 1][:, None]
    cx = Ks[:, 0, 2][:, None]
    cy = Ks[:, 1, 2][:, None]
    u = x / z_safe
    v = y / z_safe
    # Off-screen centres use the Jacobian at the frustum edge (+30 % margin), as gsplat does.
    lim_x_pos = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_x_neg = cx / fx + 0.3 * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_y_neg = cy / fy + 0.3 * (0.5 * height / fy)
    u_clamped = torch.maximum(torch.minimum(u, lim_x_pos), -lim_x_neg)
    v_clamped = torch.maximum(torch.minimum(v, lim_y_pos), -lim_y_neg)
    # The rows of J·R_w2c (J = [[fx/z, 0, -fx·u/z], [0, fy/z, -fy·v/z]]) as world vectors,
    # then times A: the 2D covariance is (J R A)(J R A)ᵀ.
    r0 = rot_w2c[:, None, 0, :]
    r1 = rot_w2c[:, None, 1, :]
    r2 = rot_w2c[:, None, 2, :]
    inv_z = (1.0 / z_safe)[..., None]
    jr_x = (fx[..., None] * inv_z) * (r0 - u_clamped[..., None] * r2)
    jr_y = (fy[..., None] * inv_z) * (r1 - v_clamped[..., None] * r2)
    row_x = (jr_x[..., :, None] * axes_scaled[None]).sum(-2)
    row_y = (jr_y[..., :, None] * axes_scaled[None]).sum(-2)
    # float64 keeps det finite for huge Gaussians; the arrays are only [C, N].
    cov_xx = (row_x * row_x).sum(-1).double() + eps2d
    cov_xy = (row_x * row_y).sum(-1).double()
    cov_yy = (row_y * row_y).sum(-1).double() + eps2d
    det = cov_xx * cov_yy - cov_xy * cov_xy
    valid = in_depth & (det > 0) & torch.isfinite(det)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack((cov_yy / det_safe, -cov_xy / det_safe, cov_xx / det_safe), dim=-1).to(means.dtype)
    conics = torch.where(valid[..., None], conics, torch.zeros_like(conics))

    means2d = torch.stack((fx * u + cx, fy * v + cy), dim=-1)
    means2d = torch.where(valid[..., None], means2d, torch.zeros_like(means2d))

    with torch.no_grad():
        opac = opacities.detach().double()[None, :].expand_as(det)
        visible = valid & (opac >= ALPHA_THRESHOLD)
        extent = torch.sqrt(2.0 * torch.log(opac.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD))
        extent = extent.clamp(max=MAX_EXTENT_SIGMA)
        cov_xx_safe = torch.where(visible, cov_xx.detach(), torch.zeros_like(det))
        cov_yy_safe = torch.where(visible, cov_yy.detach(), torch.zeros_like(det))
        radius_x = torch.ceil(extent * cov_xx_safe.sqrt()).clamp(max=_MAX_RADIUS)
        radius_y = torch.ceil(extent * cov_yy_safe.sqrt()).clamp(max=_MAX_RADIUS)
        m2d = means2d.detach().double()
        on_screen = (
            (m2d[..., 0] + radius_x > 0)
            & (m2d[..., 0] - radius_x < width)
            & (m2d[..., 1] + radius_y > 0)
            & (m2d[..., 1] - radius_y < height)
        )
        visible &= on_screen & (radius_x > 0) & (radius_y > 0)
        radii = torch.stack((radius_x, radius_y), dim=-1)
        radii = torch.where(visible[..., None], radii, torch.zeros_like(radii)).to(torch.int32)

    return Projected(means_cam=means_cam, means2d=means2d, conics=conics, depths=z, radii=radii, rotmats=rotmats)


def camera_centres(viewmats: torch.Tensor) -> torch.Tensor:
    """World-frame camera centres ``[C, 3]`` of world→camera matrices ``[C, 4, 4]``."""
    rot = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    return -(rot.transpose(1, 2) @ t[:, :, None])[..., 0]


def sh_basis_count(degree: int) -> int:
    return (degree + 1) ** 2


def evaluate_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Real spherical harmonics of the 3DGS convention, plus 0.5 and clamped at 0 (as gsplat).

    coeffs ``[..., K, 3]`` with ``K ≥ (degree+1)²``; dirs ``[..., 3]`` (normalised here),
    broadcastable against ``coeffs[..., 0, :]``. Returns RGB ``[..., 3]``.
    """
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = (d[..., None] for d in dirs.unbind(-1))
    out = _SH_C0 * coeffs[..., 0, :]
    if degree >= 1:
        out = out + _SH_C1 * (-y * coeffs[..., 1, :] + z * coeffs[..., 2, :] - x * coeffs[..., 3, :])
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out = (
            out
            + _SH_C2[0] * xy * coeffs[..., 4, :]
            + _SH_C2[1] * yz * coeffs[..., 5, :]
            + _SH_C2[2] * (2 * zz - xx - yy) * coeffs[..., 6, :]
            + _SH_C2[3] * xz * coeffs[..., 7, :]
            + _SH_C2[4] * (xx - yy) * coeffs[..., 8, :]
        )
    if degree >= 3:
        out = (
            out
            + _SH_C3[0] * y * (3 * xx - yy) * coeffs[..., 9, :]
            + _SH_C3[1] * xy * z * coeffs[..., 10, :]
            + _SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[..., 11, :]
            + _SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[..., 12, :]
            + _SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[..., 13, :]
            + _SH_C3[5] * z * (xx - yy) * coeffs[..., 14, :]
            + _SH_C3[6] * x * (xx - 3 * yy) * coeffs[..., 15, :]
        )
    return torch.clamp_min(out + 0.5, 0.0)


def camera_normals(rotmats: torch.Tensor, viewmats: torch.Tensor, means_cam: torch.Tensor) -> torch.Tensor:
    """Camera-frame unit normals ``[C, N, 3]``: each Gaussian's z axis (its thin axis as a
    surfel) rotated into the camera and flipped to face it (n · centre ≤ 0)."""
    normals_cam = torch.matmul(rotmats[None, :, :, 2], viewmats[:, :3, :3].transpose(1, 2))
    facing = torch.where((normals_cam * means_cam.detach()).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    return normals_cam * facing.to(normals_cam.dtype)


def gaussian_colors(
    means: torch.Tensor, colors: torch.Tensor, viewmats: torch.Tensor, sh_degree: int | None
) -> torch.Tensor:
    """Per-camera colours ``[C, N, D]`` from plain colours or SH coefficients (see
    ``rasterizer.rasterization`` for the accepted shapes)."""
    n_cams = viewmats.shape[0]
    if sh_degree is None:
        if colors.dim() == 2:
            return colors[None].expand(n_cams, -1, -1)
        return colors
    n_basis = sh_basis_count(sh_degree)
    coeffs = colors[..., :n_basis, :]
    dirs = means[None, :, :] - camera_centres(viewmats)[:, None, :]
    rgb = evaluate_sh(sh_degree, coeffs if coeffs.dim() == 4 else coeffs[None], dirs)
    return rgb.expand(n_cams, -1, -1)
