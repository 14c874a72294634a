"""Numba kernels of the photometric model's per-Gaussian shading (``splat/photometric.py``).

One pass per (camera, Gaussian) computes ``albedo · exp((log s + log g) / γ)`` with ``log s``
the model's light, vignetting and fall-off terms; the backward pass recomputes those terms and
applies the chain rule in locals, to the means, the (unnormalised) quaternions through the
normal axis, the albedo, the per-camera log gains, the light profile and vignetting
coefficients and the ambient floor. Gaussians are cut into a fixed number of chunks, so the
per-chunk partial sums of the shared parameters' gradients, and thus their totals, do not depend
on the thread count. Arithmetic in float64 whatever the inputs' dtype; fastmath off.

Scalars packed in ``consts`` (float64): ``[k, γ, falloff power, log d_ref, fx_scale... ]`` see
``pack_consts``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

CHUNKS = 64


def pack_consts(
    k: float, gamma: float, falloff: float, log_ref: float, stop: tuple[float, ...], scale: tuple[float, float]
) -> np.ndarray:
    """``[k, γ, falloff, log d_ref, cx·sx, cy·sy, radius·sx, radius·sy]`` as float64."""
    cx, cy, radius = stop
    sx, sy = scale
    return np.array([k, gamma, falloff, log_ref, cx * sx, cy * sy, radius * sx, radius * sy])


@njit(inline="always", cache=True)
def _normal(q, axis):
    """Unit quaternion ``q`` (wxyz) → column ``axis`` of its rotation matrix."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if axis == 0:
        return 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)
    if axis == 1:
        return 2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)
    return 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)


@njit(inline="always", cache=True)
def _normal_vjp(q, axis, g0, g1, g2):
    """``(∂normal/∂q)ᵀ g`` for the unit quaternion ``q``: ``[4]`` (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out = np.empty(4)
    if axis == 0:
        out[0] = 2.0 * (z * g1 - y * g2)
        out[1] = 2.0 * (y * g1 + z * g2)
        out[2] = 2.0 * (-2.0 * y * g0 + x * g1 - w * g2)
        out[3] = 2.0 * (-2.0 * z * g0 + w * g1 + x * g2)
    elif axis == 1:
        out[0] = 2.0 * (-z * g0 + x * g2)
        out[1] = 2.0 * (y * g0 - 2.0 * x * g1 + w * g2)
        out[2] = 2.0 * (x * g0 + z * g2)
        out[3] = 2.0 * (-w * g0 - 2.0 * z * g1 + y * g2)
    else:
        out[0] = 2.0 * (y * g0 - x * g1)
        out[1] = 2.0 * (z * g0 - w * g1 - 2.0 * x * g2)
        out[2] = 2.0 * (w * g0 + z * g1 - 2.0 * y * g2)
        out[3] = 2.0 * (x * g0 + y * g1)
    return out


@njit(inline="always", cache=True)
def _unit(quat):
    q = np.empty(4)
    norm = 0.0
    for i in range(4):
        q[i] = np.float64(quat[i])
        norm += q[i] * q[i]
    norm = max(np.sqrt(norm), 1e-12)
    for i in range(4):
        q[i] /= norm
    return q, norm


@njit(inline="always", cache=True)
def _polynomial(coef, u):
    """``Σ_j c_j u^j`` (j from 1) and its derivative in ``u``."""
    value = 0.0
    slope = 0.0
    power = 1.0
    for j in range(coef.shape[0]):
        slope += (j + 1) * coef[j] * power
        power *= u
        value += coef[j] * power
    return value, slope


@njit(parallel=True, cache=True)
def shade_forward(means, quats, axis, albedo, R, t, Ks, log_gain, profile, vignetting, consts, out):
    """``out [C, N, 3] = albedo [C, N, 3] · exp((log s + log_gain[c]) / γ)``.

    means ``[N, 3]``, quats ``[N, 4]`` wxyz, axis ``[N]`` i64 (the normal's column), R ``[C, 3, 3]``,
    t ``[C, 3]`` world→camera, Ks ``[C, 3, 3]``, log_gain ``[C, G]`` (G = 1 or 3), profile ``[P]``,
    vignetting ``[V]``, consts from ``pack_consts``.
    """
    n_cams = R.shape[0]
    n = means.shape[0]
    k, gamma, falloff, log_ref = consts[0], consts[1], consts[2], consts[3]
    per_channel = log_gain.shape[1] == 3
    for i in prange(n):
        q, _ = _unit(quats[i])
        n0, n1, n2 = _normal(q, axis[i])
        for c in range(n_cams):
            m = np.empty(3)
            nc = np.empty(3)
            for r in range(3):
                m[r] = R[c, r, 0] * means[i, 0] + R[c, r, 1] * means[i, 1] + R[c, r, 2] * means[i, 2] + t[c, r]
                nc[r] = R[c, r, 0] * n0 + R[c, r, 1] * n1 + R[c, r, 2] * n2
            d = max(np.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]), 1e-12)
            dot = -(nc[0] * m[0] + nc[1] * m[1] + nc[2] * m[2]) / d
            geo = np.log(k + (1.0 - k) * abs(dot))
            geo += _polynomial(profile, 1.0 - m[2] / d)[0]
            z = max(m[2], 1e-9)
            rx = (Ks[c, 0, 0] * m[0] / z + Ks[c, 0, 2] - consts[4]) / consts[6]
            ry = (Ks[c, 1, 1] * m[1] / z + Ks[c, 1, 2] - consts[5]) / consts[7]
            geo += _polynomial(vignetting, min(rx * rx + ry * ry, 4.0))[0]
            geo += falloff * (log_ref - np.log(d))
            for ch in range(3):
                gain = log_gain[c, ch] if per_channel else log_gain[c, 0]
                out[c, i, ch] = albedo[c, i, ch] * np.exp((geo + gain) / gamma)


@njit(parallel=True, cache=True)
def shade_backward(
    grad_out,
    means,
    quats,
    axis,
    albedo,
    R,
    t,
    Ks,
    log_gain,
    profile,
    vignetting,
    consts,  # noqa: PLR0915 - the chain rule step by step in locals
    grad_means,
    grad_quats,
    grad_albedo,
    partial,
):
    """Gradients of ``Σ grad_out · out`` (``shade_forward``): writes grad_means ``[N, 3]``,
    grad_quats ``[N, 4]``, grad_albedo ``[C, N, 3]`` and ``partial [CHUNKS, C·G + P + V + 1]``
    (per chunk: log gains, profile, vignetting, k)."""
    n_cams = R.shape[0]
    n = means.shape[0]
    k, gamma, falloff, log_ref = consts[0], consts[1], consts[2], consts[3]
    n_gain = log_gain.shape[1]
    per_channel = n_gain == 3
    n_prof = profile.shape[0]
    n_vig = vignetting.shape[0]
    chunks = partial.shape[0]
    step = (n + chunks - 1) // chunks
    for chunk in prange(chunks):
        acc = partial[chunk]
        for i in range(chunk * step, min(n, (chunk + 1) * step)):
            q, qnorm = _unit(quats[i])
            n0, n1, n2 = _normal(q, axis[i])
            gm = np.zeros(3)  # world-frame gradient of the mean
            gn = np.zeros(3)  # world-frame gradient of the normal
            for c in range(n_cams):
                m = np.empty(3)
                nc = np.empty(3)
                for r in range(3):
                    m[r] = R[c, r, 0] * means[i, 0] + R[c, r, 1] * means[i, 1] + R[c, r, 2] * means[i, 2] + t[c, r]
                    nc[r] = R[c, r, 0] * n0 + R[c, r, 1] * n1 + R[c, r, 2] * n2
                raw_d = np.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
                d = max(raw_d, 1e-12)
                dot = -(nc[0] * m[0] + nc[1] * m[1] + nc[2] * m[2]) / d
                light = k + (1.0 - k) * abs(dot)
                u_axis = 1.0 - m[2] / d
                log_prof, slope_prof = _polynomial(profile, u_axis)
                z_clamped = m[2] < 1e-9
                z = max(m[2], 1e-9)
                px = Ks[c, 0, 0] * m[0] / z
                py = Ks[c, 1, 1] * m[1] / z
                rx = (px + Ks[c, 0, 2] - consts[4]) / consts[6]
                ry = (py + Ks[c, 1, 2] - consts[5]) / consts[7]
                rho2 = rx * rx + ry * ry
                log_vig, slope_vig = _polynomial(vignetting, min(rho2, 4.0))
                geo = np.log(light) + log_prof + log_vig + falloff * (log_ref - np.log(d))
                g_geo = 0.0
                for ch in range(3):
                    g = 0 if not per_channel else ch
                    e = np.exp((geo + log_gain[c, g]) / gamma)
                    go = np.float64(grad_out[c, i, ch])
                    grad_albedo[c, i, ch] = go * e
                    ge = go * albedo[c, i, ch] * e / gamma
                    acc[c * n_gain + g] += ge
                    g_geo += ge
                # Shared parameters.
                power = 1.0
                for j in range(n_prof):
                    power *= u_axis
                    acc[n_cams * n_gain + j] += g_geo * power
                power = 1.0
                r2c = min(rho2, 4.0)
                for j in range(n_vig):
                    power *= r2c
                    acc[n_cams * n_gain + n_prof + j] += g_geo * power
                acc[n_cams * n_gain + n_prof + n_vig] += g_geo * (1.0 - abs(dot)) / light
                # Camera-frame gradients of the mean (gmc) and the normal (gnc).
                sign = 1.0 if dot > 0 else (-1.0 if dot < 0 else 0.0)
                g_dot = g_geo * (1.0 - k) / light * sign
                gmc = np.zeros(3)
                if raw_d >= 1e-12:
                    for r in range(3):
                        # ∂dot/∂m = (−nc + dot·l)/d with l = −m/d; ∂(−falloff·log d)/∂m = −falloff·m/d².
                        gmc[r] += g_dot * (-nc[r] - dot * m[r] / d) / d - g_geo * falloff * m[r] / (d * d)
                        # u_axis = 1 − m_z/d: ∂/∂m = −(e_z/d − m_z·m/d³).
                        gmc[r] += g_geo * slope_prof * (m[2] * m[r] / (d * d * d))
                    gmc[2] -= g_geo * slope_prof / d
                if rho2 <= 4.0:
                    g_r2 = g_geo * slope_vig
                    g_px = 2.0 * rx * g_r2 / consts[6]
                    g_py = 2.0 * ry * g_r2 / consts[7]
                    gmc[0] += g_px * Ks[c, 0, 0] / z
                    gmc[1] += g_py * Ks[c, 1, 1] / z
                    if not z_clamped:
                        gmc[2] -= (g_px * px + g_py * py) / z
                for r in range(3):
                    gnc_r = -g_dot * m[r] / d
                    for s in range(3):
                        gm[s] += R[c, r, s] * gmc[r]
                        gn[s] += R[c, r, s] * gnc_r
            for s in range(3):
                grad_means[i, s] = gm[s]
            gq = _normal_vjp(q, axis[i], gn[0], gn[1], gn[2])
            # Through the normalisation q = quat/|quat|.
            along = gq[0] * q[0] + gq[1] * q[1] + gq[2] * q[2] + gq[3] * q[3]
            for s in range(4):
                grad_quats[i, s] = (gq[s] - q[s] * along) / qnorm
