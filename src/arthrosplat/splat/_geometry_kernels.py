"""Numba kernels of the fused geometric losses (``splat/geometry_loss.py``): one pass forward, one backward.

Inputs per training view, all ``[H, W]`` or ``[H, W, 3]`` C-contiguous arrays of the render's
dtype: the rendered depth ``d`` and raw (unnormalised) normal ``r``, the pseudo depth ``D`` and
normals ``N``, and the per-term weight maps. Per pixel the forward pass normalises ``r`` (as
``losses.normalize_normals``), back-projects the depth (as ``losses.depth_to_normals``: pixel
centres at +0.5, central differences, linear extrapolation at the border) and evaluates the four
terms' numerators and weight sums; per row partial sums (float64) are reduced in Python, so the
result does not depend on the thread count. The backward pass recomputes the same per-pixel
quantities (cheaper than storing them) and writes the gradient of ``Σ_t c_t · numerator_t`` to
``d`` and ``r`` (``c_t`` = upstream gradient / weight sum); the depth-normal term's gradient to
the depth is scattered through the central differences in a second, gather-only pass, so no two
threads write the same pixel.

Row sums ``sums [H, 10]``: depth (num, weight), consistency (num, weight), normal prior (num,
weight), smoothness along rows (num, weight), along columns (num, weight).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(inline="always", cache=True)
def _unit(r, i, j, eps):
    """``r[i, j] / max(|r[i, j]|, eps)`` and ``max(|r|, eps)``."""
    x = r[i, j, 0]
    y = r[i, j, 1]
    z = r[i, j, 2]
    length = max(math.sqrt(x * x + y * y + z * z), eps)
    return x / length, y / length, z / length, length


@njit(inline="always", cache=True)
def _point(d, xc, yc, i, j):
    """Back-projected pixel ``(i, j)`` at depth ``d[i, j]``."""
    z = d[i, j]
    return xc[j] * z, yc[i] * z, z


@njit(inline="always", cache=True)
def _diff(d, xc, yc, i, j, height, width, along_row):
    """Central difference of the back-projected points along a row (``du``) or column (``dv``)."""
    if along_row:
        n = width
        k = j
    else:
        n = height
        k = i
    if k == 0:
        lo, hi, f = 0, 1, 2.0
    elif k == n - 1:
        lo, hi, f = n - 2, n - 1, 2.0
    else:
        lo, hi, f = k - 1, k + 1, 1.0
    if along_row:
        ax, ay, az = _point(d, xc, yc, i, hi)
        bx, by, bz = _point(d, xc, yc, i, lo)
    else:
        ax, ay, az = _point(d, xc, yc, hi, j)
        bx, by, bz = _point(d, xc, yc, lo, j)
    return f * (ax - bx), f * (ay - by), f * (az - bz)


@njit(inline="always", cache=True)
def _depth_normal(d, xc, yc, i, j, height, width):
    """``dv``, ``du``, the unnormalised normal ``c = dv × du`` and ``max(|c|, 1e-12)``."""
    ux, uy, uz = _diff(d, xc, yc, i, j, height, width, True)
    vx, vy, vz = _diff(d, xc, yc, i, j, height, width, False)
    cx = vy * uz - vz * uy
    cy = vz * ux - vx * uz
    cz = vx * uy - vy * ux
    length = max(math.sqrt(cx * cx + cy * cy + cz * cz), 1e-12)
    return ux, uy, uz, vx, vy, vz, cx, cy, cz, length


@njit(inline="always", cache=True)
def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(parallel=True, cache=True)
def unit_normals(r, unit, length):
    """``unit [H, W, 3] = r / max(|r|, 1e-8)`` and ``length [H, W] = max(|r|, 1e-8)`` (as
    ``losses.normalize_normals``), shared by the forward and the backward pass."""
    height, width = length.shape
    for i in prange(height):
        for j in range(width):
            x, y, z, n = _unit(r, i, j, 1e-8)
            unit[i, j, 0] = x
            unit[i, j, 1] = y
            unit[i, j, 2] = z
            length[i, j] = n


@njit(parallel=True, cache=True)
def geometry_forward(d, unit, target, normals, w_depth, w_cons, w_normal, w_smooth, xc, yc, scale, flags, sums):  # noqa: PLR0913
    """Row partial sums ``sums [H, 10]`` (float64) of the four terms for the rendered depth
    ``d [H, W]`` and unit normals ``unit [H, W, 3]`` (``unit_normals``); ``flags [4]`` (depth,
    consistency, normal prior, smoothness) switch terms on; ``scale`` the median pseudo depth."""
    height, width = d.shape
    for i in prange(height):
        acc = np.zeros(10)
        for j in range(width):
            nx = unit[i, j, 0]
            ny = unit[i, j, 1]
            nz = unit[i, j, 2]
            if flags[0]:
                w = w_depth[i, j]
                if target[i, j] > 0.0 and w != 0.0:
                    acc[0] += w * abs(d[i, j] - target[i, j]) / scale
                    acc[1] += w
            if flags[1]:
                w = w_cons[i, j]
                _, _, _, _, _, _, cx, cy, cz, length = _depth_normal(d, xc, yc, i, j, height, width)
                acc[2] += w * (1.0 - (nx * cx + ny * cy + nz * cz) / length)
                acc[3] += w
            if flags[2]:
                w = w_normal[i, j]
                acc[4] += w * (1.0 - (nx * normals[i, j, 0] + ny * normals[i, j, 1] + nz * normals[i, j, 2]))
                acc[5] += w
            if flags[3]:
                if j + 1 < width:
                    w = min(w_smooth[i, j], w_smooth[i, j + 1])
                    acc[6] += w * (
                        abs(unit[i, j + 1, 0] - nx) + abs(unit[i, j + 1, 1] - ny) + abs(unit[i, j + 1, 2] - nz)
                    )
                    acc[7] += w
                if i + 1 < height:
                    w = min(w_smooth[i, j], w_smooth[i + 1, j])
                    acc[8] += w * (
                        abs(unit[i + 1, j, 0] - nx) + abs(unit[i + 1, j, 1] - ny) + abs(unit[i + 1, j, 2] - nz)
                    )
                    acc[9] += w
        for k in range(10):
            sums[i, k] = acc[k]


@njit(parallel=True, cache=True)
def geometry_backward(  # noqa: PLR0912, PLR0913, PLR0915
    d,
    unit,
    length_r,
    target,
    normals,
    w_depth,
    w_cons,
    w_normal,
    w_smooth,
    xc,
    yc,
    scale,
    coef,
    grad_d,
    grad_r,
    g_du,
    g_dv,
):
    """Gradients ``grad_d [H, W]``, ``grad_r [H, W, 3]`` (written, may be strided views) of
    ``Σ_t coef[t] · numerator_t`` with respect to the depth and the raw normals.

    ``unit``, ``length_r``: ``unit_normals`` of the raw normals. ``coef [5]``: depth,
    consistency, normal prior, smoothness along rows, along columns (0 = off: its maps are not
    read). ``g_du``, ``g_dv [H, W, 3]``: scratch, the gradient to each pixel's central differences.
    """
    height, width = d.shape
    for i in prange(height):
        for j in range(width):
            nx = unit[i, j, 0]
            ny = unit[i, j, 1]
            nz = unit[i, j, 2]
            gx = 0.0
            gy = 0.0
            gz = 0.0
            gd = 0.0
            if coef[0] != 0.0 and target[i, j] > 0.0:
                gd += coef[0] * w_depth[i, j] * _sign(d[i, j] - target[i, j]) / scale
            if coef[1] != 0.0:
                g_du[i, j, 0] = 0.0
                g_du[i, j, 1] = 0.0
                g_du[i, j, 2] = 0.0
                g_dv[i, j, 0] = 0.0
                g_dv[i, j, 1] = 0.0
                g_dv[i, j, 2] = 0.0
            if coef[1] != 0.0 and w_cons[i, j] != 0.0:
                c = coef[1] * w_cons[i, j]
                ux, uy, uz, vx, vy, vz, cx, cy, cz, length = _depth_normal(d, xc, yc, i, j, height, width)
                mx, my, mz = cx / length, cy / length, cz / length
                gx -= c * mx
                gy -= c * my
                gz -= c * mz
                # ∂/∂m of −c·n·m, through m = cross / max(|cross|, 1e-12).
                px, py, pz = -c * nx, -c * ny, -c * nz
                if length > 1e-12:
                    dot = mx * px + my * py + mz * pz
                    px, py, pz = (px - mx * dot) / length, (py - my * dot) / length, (pz - mz * dot) / length
                else:
                    px, py, pz = px / length, py / length, pz / length
                # cross = dv × du: ∂/∂dv = du × g, ∂/∂du = g × dv.
                g_dv[i, j, 0] = uy * pz - uz * py
                g_dv[i, j, 1] = uz * px - ux * pz
                g_dv[i, j, 2] = ux * py - uy * px
                g_du[i, j, 0] = py * vz - pz * vy
                g_du[i, j, 1] = pz * vx - px * vz
                g_du[i, j, 2] = px * vy - py * vx
            if coef[2] != 0.0:
                c = coef[2] * w_normal[i, j]
                gx -= c * normals[i, j, 0]
                gy -= c * normals[i, j, 1]
                gz -= c * normals[i, j, 2]
            if coef[3] != 0.0 or coef[4] != 0.0:
                sx, sy, sz = _smoothness_gradient(unit, w_smooth, i, j, coef[3], coef[4])
                gx += sx
                gy += sy
                gz += sz
            # Through n = r / max(|r|, 1e-8).
            inv = 1.0 / length_r[i, j]
            if length_r[i, j] > 1e-8:
                dot = nx * gx + ny * gy + nz * gz
                gx -= nx * dot
                gy -= ny * dot
                gz -= nz * dot
            grad_r[i, j, 0] = gx * inv
            grad_r[i, j, 1] = gy * inv
            grad_r[i, j, 2] = gz * inv
            grad_d[i, j] = gd
    if coef[1] == 0.0:
        return
    for i in prange(height):
        for j in range(width):
            # The differences that read point (i, j), with their coefficients (``_tap``).
            px = 0.0
            py = 0.0
            pz = 0.0
            for slot in range(4):
                k, f = _tap(j, width, slot)
                if f != 0.0:
                    px += f * g_du[i, k, 0]
                    py += f * g_du[i, k, 1]
                    pz += f * g_du[i, k, 2]
                k, f = _tap(i, height, slot)
                if f != 0.0:
                    px += f * g_dv[k, j, 0]
                    py += f * g_dv[k, j, 1]
                    pz += f * g_dv[k, j, 2]
            grad_d[i, j] += px * xc[j] + py * yc[i] + pz


@njit(inline="always", cache=True)
def _smoothness_gradient(unit, w_smooth, i, j, along_row, along_column):
    """Gradient to unit normal ``(i, j)`` of ``along_row · Σ w·|Δ_u n|₁ + along_column · Σ w·|Δ_v n|₁``."""
    height, width = w_smooth.shape
    nx = unit[i, j, 0]
    ny = unit[i, j, 1]
    nz = unit[i, j, 2]
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for di, dj, c in ((0, -1, along_row), (0, 1, along_row), (-1, 0, along_column), (1, 0, along_column)):
        k = i + di
        m = j + dj
        if c != 0.0 and 0 <= k < height and 0 <= m < width:
            w = c * min(w_smooth[i, j], w_smooth[k, m])
            gx += w * _sign(nx - unit[k, m, 0])
            gy += w * _sign(ny - unit[k, m, 1])
            gz += w * _sign(nz - unit[k, m, 2])
    return gx, gy, gz


@njit(inline="always", cache=True)
def _tap(k, n, slot):
    """Slot ``0..3`` of the central differences along an axis of ``n`` that read sample ``k``:
    ``(difference index, coefficient)``, coefficient 0 where the slot is unused."""
    if slot == 0:
        if 1 <= k - 1 <= n - 2:
            return k - 1, 1.0
    elif slot == 1:
        if 1 <= k + 1 <= n - 2:
            return k + 1, -1.0
    elif slot == 2:
        if k == 0:
            return 0, -2.0
        if k == 1:
            return 0, 2.0
    elif k == n - 1:
        return n - 1, 2.0
    elif k == n - 2:
        return n - 1, -2.0
    return 0, 0.0
