"""Numba kernels of the CPU backend's per-Gaussian stage: EWA projection, SH colours, normals,
and their hand-written backward passes.

The same mathematics as ``_projection`` (PyTorch, used when a camera needs a gradient), fused
into one loop per Gaussian: in PyTorch this stage is some hundred small tensor ops whose
overhead (≈ 40 ms forward and 80 ms backward for 50k Gaussians on this machine) exceeded the
pixel work. Inputs and outputs are float32; the arithmetic is float64 (scalar code, it costs
nothing and keeps the 2D covariance determinant exact for thin or huge Gaussians).
Parallel over Gaussians; a Gaussian's gradients from all cameras are summed by its own thread.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

ALPHA_THRESHOLD = 1.0 / 255.0
MAX_EXTENT_SIGMA = 3.33
MAX_RADIUS = float(1 << 24)

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2_0, SH_C2_1, SH_C2_2, SH_C2_3, SH_C2_4 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3_0, SH_C3_1, SH_C3_2, SH_C3_3, SH_C3_4, SH_C3_5, SH_C3_6 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


@njit(inline="always", cache=True)
def _rotation(qw, qx, qy, qz, rot):
    """Fill rot [3, 3] from a wxyz quaternion (normalised here); returns its norm."""
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    inv = 1.0 / max(norm, 1e-12)
    w, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
    rot[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    rot[0, 1] = 2.0 * (x * y - w * z)
    rot[0, 2] = 2.0 * (x * z + w * y)
    rot[1, 0] = 2.0 * (x * y + w * z)
    rot[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    rot[1, 2] = 2.0 * (y * z - w * x)
    rot[2, 0] = 2.0 * (x * z - w * y)
    rot[2, 1] = 2.0 * (y * z + w * x)
    rot[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return norm


@njit(parallel=True, cache=True)
def project_forward(
    means,
    quats,
    scales,
    opacities,
    viewmats,
    Ks,
    width,
    height,
    near_plane,
    far_plane,
    eps2d,
    means2d,
    conics,
    depths,
    normals,
    radii,
):
    """means [N, 3], quats [N, 4], scales [N, 3], opacities [N], viewmats [C, 4, 4], Ks [C, 3, 3]
    → means2d [C, N, 2], conics [C, N, 3], depths [C, N], normals [C, N, 3] (camera frame,
    facing the camera), radii [C, N, 2] int32 (0 = culled; culled rows are zeros)."""
    n_cams = viewmats.shape[0]
    n = means.shape[0]
    for g in prange(n):
        rot = np.empty((3, 3))
        _rotation(
            np.float64(quats[g, 0]), np.float64(quats[g, 1]), np.float64(quats[g, 2]), np.float64(quats[g, 3]), rot
        )
        sx, sy, sz = np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])
        mwx, mwy, mwz = np.float64(means[g, 0]), np.float64(means[g, 1]), np.float64(means[g, 2])
        opac = np.float64(opacities[g])
        for c in range(n_cams):
            for k in range(2):
                means2d[c, g, k] = 0.0
                radii[c, g, k] = 0
            for k in range(3):
                conics[c, g, k] = 0.0
                normals[c, g, k] = 0.0
            w = viewmats[c]
            px = w[0, 0] * mwx + w[0, 1] * mwy + w[0, 2] * mwz + w[0, 3]
            py = w[1, 0] * mwx + w[1, 1] * mwy + w[1, 2] * mwz + w[1, 3]
            pz = w[2, 0] * mwx + w[2, 1] * mwy + w[2, 2] * mwz + w[2, 3]
            depths[c, g] = pz
            if not (pz >= near_plane and pz <= far_plane):
                continue
            fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
            u = px / pz
            v = py / pz
            uc = min(max(u, -(cx / fx + 0.15 * width / fx)), (width - cx) / fx + 0.15 * width / fx)
            vc = min(max(v, -(cy / fy + 0.15 * height / fy)), (height - cy) / fy + 0.15 * height / fy)
            # Rows of J·W as world vectors; the 2D covariance is (J W R S)(J W R S)ᵀ.
            jx0 = fx / pz * (w[0, 0] - uc * w[2, 0])
            jx1 = fx / pz * (w[0, 1] - uc * w[2, 1])
            jx2 = fx / pz * (w[0, 2] - uc * w[2, 2])
            jy0 = fy / pz * (w[1, 0] - vc * w[2, 0])
            jy1 = fy / pz * (w[1, 1] - vc * w[2, 1])
            jy2 = fy / pz * (w[1, 2] - vc * w[2, 2])
            rx0 = (jx0 * rot[0, 0] + jx1 * rot[1, 0] + jx2 * rot[2, 0]) * sx
            rx1 = (jx0 * rot[0, 1] + jx1 * rot[1, 1] + jx2 * rot[2, 1]) * sy
            rx2 = (jx0 * rot[0, 2] + jx1 * rot[1, 2] + jx2 * rot[2, 2]) * sz
            ry0 = (jy0 * rot[0, 0] + jy1 * rot[1, 0] + jy2 * rot[2, 0]) * sx
            ry1 = (jy0 * rot[0, 1] + jy1 * rot[1, 1] + jy2 * rot[2, 1]) * sy
            ry2 = (jy0 * rot[0, 2] + jy1 * rot[1, 2] + jy2 * rot[2, 2]) * sz
            c00 = rx0 * rx0 + rx1 * rx1 + rx2 * rx2 + eps2d
            c01 = rx0 * ry0 + rx1 * ry1 + rx2 * ry2
            c11 = ry0 * ry0 + ry1 * ry1 + ry2 * ry2 + eps2d
            det = c00 * c11 - c01 * c01
            if not (det > 0.0 and det < np.inf) or opac < ALPHA_THRESHOLD:
                continue
            extent = min(MAX_EXTENT_SIGMA, math.sqrt(2.0 * math.log(opac / ALPHA_THRESHOLD)))
            rad_x = min(math.ceil(extent * math.sqrt(c00)), MAX_RADIUS)
            rad_y = min(math.ceil(extent * math.sqrt(c11)), MAX_RADIUS)
            mx = fx * u + cx
            my = fy * v + cy
            if (
                rad_x <= 0.0
                or rad_y <= 0.0
                or mx + rad_x <= 0.0
                or mx - rad_x >= width
                or my + rad_y <= 0.0
                or my - rad_y >= height
            ):
                continue
            means2d[c, g, 0] = mx
            means2d[c, g, 1] = my
            conics[c, g, 0] = c11 / det
            conics[c, g, 1] = -c01 / det
            conics[c, g, 2] = c00 / det
            radii[c, g, 0] = np.int32(rad_x)
            radii[c, g, 1] = np.int32(rad_y)
            nx = w[0, 0] * rot[0, 2] + w[0, 1] * rot[1, 2] + w[0, 2] * rot[2, 2]
            ny = w[1, 0] * rot[0, 2] + w[1, 1] * rot[1, 2] + w[1, 2] * rot[2, 2]
            nz = w[2, 0] * rot[0, 2] + w[2, 1] * rot[1, 2] + w[2, 2] * rot[2, 2]
            flip = -1.0 if nx * px + ny * py + nz * pz > 0.0 else 1.0
            normals[c, g, 0] = flip * nx
            normals[c, g, 1] = flip * ny
            normals[c, g, 2] = flip * nz


# Laid out by hand: ruff format's one item per line would spread the hand-derived chain rule
# past the 120-line cap on a function.
# fmt: off
@njit(parallel=True, cache=True)
def project_backward(means, quats, scales, viewmats, Ks, width, height, eps2d, radii,  # noqa: PLR0915 - one fused numba loop over Gaussians: the chain rule step by step in locals
                     v_means2d, v_conics, v_depths, v_normals, v_means, v_quats, v_scales):
    """Gradients of project_forward's differentiable outputs (means2d, conics, depths,
    normals; each [C, N, ...]) → v_means [N, 3], v_quats [N, 4], v_scales [N, 3]. Culled
    (camera, Gaussian) pairs contribute nothing."""
    n_cams = viewmats.shape[0]
    n = means.shape[0]
    for g in prange(n):
        rot = np.empty((3, 3))
        qw, qx, qy, qz = (np.float64(quats[g, 0]), np.float64(quats[g, 1]),
                          np.float64(quats[g, 2]), np.float64(quats[g, 3]))
        qnorm = _rotation(qw, qx, qy, qz, rot)
        s = np.array([np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])])
        mwx, mwy, mwz = np.float64(means[g, 0]), np.float64(means[g, 1]), np.float64(means[g, 2])
        g_rot = np.zeros((3, 3))
        g_s = np.zeros(3)
        g_m = np.zeros(3)
        jx = np.empty(3)
        jy = np.empty(3)
        rx = np.empty(3)
        ry = np.empty(3)
        for c in range(n_cams):
            if radii[c, g, 0] == 0 or radii[c, g, 1] == 0:
                continue
            w = viewmats[c]
            px = w[0, 0] * mwx + w[0, 1] * mwy + w[0, 2] * mwz + w[0, 3]
            py = w[1, 0] * mwx + w[1, 1] * mwy + w[1, 2] * mwz + w[1, 3]
            pz = w[2, 0] * mwx + w[2, 1] * mwy + w[2, 2] * mwz + w[2, 3]
            fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
            u = px / pz
            v = py / pz
            u_lo, u_hi = -(cx / fx + 0.15 * width / fx), (width - cx) / fx + 0.15 * width / fx
            v_lo, v_hi = -(cy / fy + 0.15 * height / fy), (height - cy) / fy + 0.15 * height / fy
            uc = min(max(u, u_lo), u_hi)
            vc = min(max(v, v_lo), v_hi)
            for j in range(3):
                jx[j] = fx / pz * (w[0, j] - uc * w[2, j])
                jy[j] = fy / pz * (w[1, j] - vc * w[2, j])
            for k in range(3):
                rx[k] = (jx[0] * rot[0, k] + jx[1] * rot[1, k] + jx[2] * rot[2, k]) * s[k]
                ry[k] = (jy[0] * rot[0, k] + jy[1] * rot[1, k] + jy[2] * rot[2, k]) * s[k]
            c00 = rx[0] * rx[0] + rx[1] * rx[1] + rx[2] * rx[2] + eps2d
            c01 = rx[0] * ry[0] + rx[1] * ry[1] + rx[2] * ry[2]
            c11 = ry[0] * ry[0] + ry[1] * ry[1] + ry[2] * ry[2] + eps2d
            det = c00 * c11 - c01 * c01
            a00, a01, a11 = c11 / det, -c01 / det, c00 / det
            # dL/dΣ = −A G A with G the symmetric gradient of A = Σ⁻¹ (b is A01 = A10).
            g00 = np.float64(v_conics[c, g, 0])
            g01 = 0.5 * np.float64(v_conics[c, g, 1])
            g11 = np.float64(v_conics[c, g, 2])
            t00 = g00 * a00 + g01 * a01
            t01 = g00 * a01 + g01 * a11
            t10 = g01 * a00 + g11 * a01
            t11 = g01 * a01 + g11 * a11
            v_c00 = -(a00 * t00 + a01 * t10)
            v_c11 = -(a01 * t01 + a11 * t11)
            v_c01 = -2.0 * (a00 * t01 + a01 * t11)
            # Σ = [[rx·rx + ε, rx·ry], [rx·ry, ry·ry + ε]].
            v_jx = np.zeros(3)
            v_jy = np.zeros(3)
            for k in range(3):
                v_rx = 2.0 * v_c00 * rx[k] + v_c01 * ry[k]
                v_ry = 2.0 * v_c11 * ry[k] + v_c01 * rx[k]
                g_s[k] += (v_rx * (jx[0] * rot[0, k] + jx[1] * rot[1, k] + jx[2] * rot[2, k])
                           + v_ry * (jy[0] * rot[0, k] + jy[1] * rot[1, k] + jy[2] * rot[2, k]))
                for j in range(3):
                    g_rot[j, k] += (jx[j] * v_rx + jy[j] * v_ry) * s[k]
                    v_jx[j] += rot[j, k] * s[k] * v_rx
                    v_jy[j] += rot[j, k] * s[k] * v_ry
            # jx = fx/z (W0 − uc W2), jy = fy/z (W1 − vc W2).
            v_z = -(v_jx[0] * jx[0] + v_jx[1] * jx[1] + v_jx[2] * jx[2]
                    + v_jy[0] * jy[0] + v_jy[1] * jy[1] + v_jy[2] * jy[2]) / pz
            v_u = fx * np.float64(v_means2d[c, g, 0])
            v_v = fy * np.float64(v_means2d[c, g, 1])
            if u_lo < u < u_hi:
                v_u -= fx / pz * (v_jx[0] * w[2, 0] + v_jx[1] * w[2, 1] + v_jx[2] * w[2, 2])
            if v_lo < v < v_hi:
                v_v -= fy / pz * (v_jy[0] * w[2, 0] + v_jy[1] * w[2, 1] + v_jy[2] * w[2, 2])
            v_px = v_u / pz
            v_py = v_v / pz
            v_z += np.float64(v_depths[c, g]) - (v_u * u + v_v * v) / pz
            for j in range(3):
                g_m[j] += w[0, j] * v_px + w[1, j] * v_py + w[2, j] * v_z
            # normal = flip · W · R[:, 2]
            nx = w[0, 0] * rot[0, 2] + w[0, 1] * rot[1, 2] + w[0, 2] * rot[2, 2]
            ny = w[1, 0] * rot[0, 2] + w[1, 1] * rot[1, 2] + w[1, 2] * rot[2, 2]
            nz = w[2, 0] * rot[0, 2] + w[2, 1] * rot[1, 2] + w[2, 2] * rot[2, 2]
            flip = -1.0 if nx * px + ny * py + nz * pz > 0.0 else 1.0
            vn0 = flip * np.float64(v_normals[c, g, 0])
            vn1 = flip * np.float64(v_normals[c, g, 1])
            vn2 = flip * np.float64(v_normals[c, g, 2])
            for j in range(3):
                g_rot[j, 2] += w[0, j] * vn0 + w[1, j] * vn1 + w[2, j] * vn2
        for j in range(3):
            v_means[g, j] = g_m[j]
            v_scales[g, j] = g_s[j]
        # Rotation matrix → normalised quaternion → raw quaternion.
        inv = 1.0 / max(qnorm, 1e-12)
        w_, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
        G = g_rot
        gw = 2.0 * (-z * G[0, 1] + y * G[0, 2] + z * G[1, 0] - x * G[1, 2] - y * G[2, 0] + x * G[2, 1])
        gx = 2.0 * (y * G[0, 1] + z * G[0, 2] + y * G[1, 0] - 2.0 * x * G[1, 1] - w_ * G[1, 2]
                    + z * G[2, 0] + w_ * G[2, 1] - 2.0 * x * G[2, 2])
        gy = 2.0 * (-2.0 * y * G[0, 0] + x * G[0, 1] + w_ * G[0, 2] + x * G[1, 0] + z * G[1, 2]
                    - w_ * G[2, 0] + z * G[2, 1] - 2.0 * y * G[2, 2])
        gz = 2.0 * (-2.0 * z * G[0, 0] - w_ * G[0, 1] + x * G[0, 2] + w_ * G[1, 0]
                    - 2.0 * z * G[1, 1] + y * G[1, 2] + x * G[2, 0] + y * G[2, 1])
        dot = gw * w_ + gx * x + gy * y + gz * z
        v_quats[g, 0] = (gw - w_ * dot) * inv
        v_quats[g, 1] = (gx - x * dot) * inv
        v_quats[g, 2] = (gy - y * dot) * inv
        v_quats[g, 3] = (gz - z * dot) * inv
# fmt: on


@njit(inline="always", cache=True)
def _sh_basis(degree, x, y, z, basis, d_basis):
    """Real SH basis (3DGS convention) at the unit direction (x, y, z) into basis [16], and its
    partial derivatives into d_basis [16, 3] when d_basis has rows."""
    want_grad = d_basis.shape[0] > 0
    basis[0] = SH_C0
    if want_grad:
        for k in range(16):
            for j in range(3):
                d_basis[k, j] = 0.0
    if degree < 1:
        return
    basis[1] = -SH_C1 * y
    basis[2] = SH_C1 * z
    basis[3] = -SH_C1 * x
    if want_grad:
        d_basis[1, 1] = -SH_C1
        d_basis[2, 2] = SH_C1
        d_basis[3, 0] = -SH_C1
    if degree < 2:
        return
    xx, yy, zz = x * x, y * y, z * z
    basis[4] = SH_C2_0 * x * y
    basis[5] = SH_C2_1 * y * z
    basis[6] = SH_C2_2 * (2.0 * zz - xx - yy)
    basis[7] = SH_C2_3 * x * z
    basis[8] = SH_C2_4 * (xx - yy)
    if want_grad:
        d_basis[4, 0], d_basis[4, 1] = SH_C2_0 * y, SH_C2_0 * x
        d_basis[5, 1], d_basis[5, 2] = SH_C2_1 * z, SH_C2_1 * y
        d_basis[6, 0], d_basis[6, 1], d_basis[6, 2] = -2.0 * SH_C2_2 * x, -2.0 * SH_C2_2 * y, 4.0 * SH_C2_2 * z
        d_basis[7, 0], d_basis[7, 2] = SH_C2_3 * z, SH_C2_3 * x
        d_basis[8, 0], d_basis[8, 1] = 2.0 * SH_C2_4 * x, -2.0 * SH_C2_4 * y
    if degree < 3:
        return
    basis[9] = SH_C3_0 * y * (3.0 * xx - yy)
    basis[10] = SH_C3_1 * x * y * z
    basis[11] = SH_C3_2 * y * (4.0 * zz - xx - yy)
    basis[12] = SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
    basis[13] = SH_C3_4 * x * (4.0 * zz - xx - yy)
    basis[14] = SH_C3_5 * z * (xx - yy)
    basis[15] = SH_C3_6 * x * (xx - 3.0 * yy)
    if want_grad:
        d_basis[9, 0], d_basis[9, 1] = 6.0 * SH_C3_0 * x * y, SH_C3_0 * (3.0 * xx - 3.0 * yy)
        d_basis[10, 0], d_basis[10, 1], d_basis[10, 2] = SH_C3_1 * y * z, SH_C3_1 * x * z, SH_C3_1 * x * y
        d_basis[11, 0] = -2.0 * SH_C3_2 * x * y
        d_basis[11, 1] = SH_C3_2 * (4.0 * zz - xx - 3.0 * yy)
        d_basis[11, 2] = 8.0 * SH_C3_2 * y * z
        d_basis[12, 0] = -6.0 * SH_C3_3 * x * z
        d_basis[12, 1] = -6.0 * SH_C3_3 * y * z
        d_basis[12, 2] = SH_C3_3 * (6.0 * zz - 3.0 * xx - 3.0 * yy)
        d_basis[13, 0] = SH_C3_4 * (4.0 * zz - 3.0 * xx - yy)
        d_basis[13, 1] = -2.0 * SH_C3_4 * x * y
        d_basis[13, 2] = 8.0 * SH_C3_4 * x * z
        d_basis[14, 0], d_basis[14, 1], d_basis[14, 2] = (
            2.0 * SH_C3_5 * x * z,
            -2.0 * SH_C3_5 * y * z,
            SH_C3_5 * (xx - yy),
        )
        d_basis[15, 0], d_basis[15, 1] = SH_C3_6 * (3.0 * xx - 3.0 * yy), -6.0 * SH_C3_6 * x * y


@njit(parallel=True, cache=True)
def sh_forward(degree, means, coeffs, cam_centres, colors):
    """coeffs [C', N, K, 3] (C' = 1: shared by all cameras), cam_centres [C, 3] world →
    colors [C, N, 3] = max(Σ basis·coeffs + 0.5, 0) for the direction camera → mean."""
    n_cams = cam_centres.shape[0]
    n = means.shape[0]
    n_basis = (degree + 1) * (degree + 1)
    shared = coeffs.shape[0] == 1
    for g in prange(n):
        basis = np.empty(16)
        no_grad = np.empty((0, 3))
        for c in range(n_cams):
            dx = np.float64(means[g, 0]) - cam_centres[c, 0]
            dy = np.float64(means[g, 1]) - cam_centres[c, 1]
            dz = np.float64(means[g, 2]) - cam_centres[c, 2]
            inv = 1.0 / max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            _sh_basis(degree, dx * inv, dy * inv, dz * inv, basis, no_grad)
            cc = 0 if shared else c
            for ch in range(3):
                acc = 0.0
                for b in range(n_basis):
                    acc += basis[b] * coeffs[cc, g, b, ch]
                colors[c, g, ch] = max(acc + 0.5, 0.0)


@njit(parallel=True, cache=True)
def sh_backward(degree, means, coeffs, cam_centres, v_colors, v_coeffs, v_means):
    """Gradients of sh_forward: v_colors [C, N, 3] → v_coeffs (shape of coeffs; the first
    (degree+1)² rows of K filled) and v_means [N, 3] (through the view direction)."""
    n_cams = cam_centres.shape[0]
    n = means.shape[0]
    n_basis = (degree + 1) * (degree + 1)
    shared = coeffs.shape[0] == 1
    for g in prange(n):
        basis = np.empty(16)
        d_basis = np.empty((16, 3))
        gm0 = 0.0
        gm1 = 0.0
        gm2 = 0.0
        for c in range(n_cams):
            dx = np.float64(means[g, 0]) - cam_centres[c, 0]
            dy = np.float64(means[g, 1]) - cam_centres[c, 1]
            dz = np.float64(means[g, 2]) - cam_centres[c, 2]
            inv = 1.0 / max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            x, y, z = dx * inv, dy * inv, dz * inv
            _sh_basis(degree, x, y, z, basis, d_basis)
            cc = 0 if shared else c
            # dL/dcolour per channel, zero where the clamp at 0 was active.
            vc0 = 0.0
            vc1 = 0.0
            vc2 = 0.0
            acc0 = 0.5
            acc1 = 0.5
            acc2 = 0.5
            for b in range(n_basis):
                acc0 += basis[b] * coeffs[cc, g, b, 0]
                acc1 += basis[b] * coeffs[cc, g, b, 1]
                acc2 += basis[b] * coeffs[cc, g, b, 2]
            if acc0 >= 0.0:
                vc0 = np.float64(v_colors[c, g, 0])
            if acc1 >= 0.0:
                vc1 = np.float64(v_colors[c, g, 1])
            if acc2 >= 0.0:
                vc2 = np.float64(v_colors[c, g, 2])
            gx = 0.0
            gy = 0.0
            gz = 0.0
            for b in range(n_basis):
                v_coeffs[cc, g, b, 0] += basis[b] * vc0
                v_coeffs[cc, g, b, 1] += basis[b] * vc1
                v_coeffs[cc, g, b, 2] += basis[b] * vc2
                # dL/d(basis b), then through the basis to the direction.
                v_b = coeffs[cc, g, b, 0] * vc0 + coeffs[cc, g, b, 1] * vc1 + coeffs[cc, g, b, 2] * vc2
                gx += d_basis[b, 0] * v_b
                gy += d_basis[b, 1] * v_b
                gz += d_basis[b, 2] * v_b
            # Through the normalisation d / |d|.
            dot = gx * x + gy * y + gz * z
            gm0 += (gx - x * dot) * inv
            gm1 += (gy - y * dot) * inv
            gm2 += (gz - z * dot) * inv
        v_means[g, 0] = gm0
        v_means[g, 1] = gm1
        v_means[g, 2] = gm2
