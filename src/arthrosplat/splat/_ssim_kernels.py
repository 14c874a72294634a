"""Numba kernels of the fused SSIM (``splat/ssim.py``): one pass forward, one pass backward.

Images are planes ``[P, H, W]`` (batch × channels flattened). The Gaussian window is separable;
each output row blurs its ``T`` input rows (reflected at the border for ``"same"``, or none for
``"valid"``) into a row buffer, reflect-pads it by ``pad`` columns and blurs along the row, for
the five statistics at once (μ_a, μ_b, E[a²], E[b²], E[ab]), then evaluates SSIM and its
derivatives with respect to the blurred statistics per pixel. The backward pass walks the input
rows: the upstream gradient times those derivatives is blurred back with the adjoint of the same
window (the transposed row table, then a full correlation along the row folded back over the
reflected border) and combined with the chain rule of E[a²] and E[ab].

Accumulation is float64 whatever the input dtype; fastmath is off (the inner loops run along a
row with no reduction, so they vectorise without reassociation). Compiled once, cached on disk.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit, prange


@functools.lru_cache(maxsize=64)
def row_tables(n_in: int, taps: tuple[float, ...], pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index tables of the 1D window along an axis of ``n_in`` samples reflected by ``pad``.

    Returns ``forward [n_out, T]`` int64 (input index of each tap of each output sample,
    ``n_out = n_in + 2·pad − T + 1``) and the transposed, duplicate-merged pair
    ``backward_index [n_in, R]`` int64, ``backward_weight [n_in, R]`` float64 (the outputs each
    input sample feeds and with which summed tap weight; unused slots have weight 0).
    """
    size = len(taps)
    n_out = n_in + 2 * pad - size + 1
    index = np.arange(n_out)[:, None] + np.arange(size)[None, :] - pad
    # numpy's "reflect" (edge not repeated), as torch's reflect padding.
    index = np.where(index < 0, -index, index)
    index = np.where(index >= n_in, 2 * (n_in - 1) - index, index)
    dense = np.zeros((n_in, n_out))
    np.add.at(dense, (index, np.broadcast_to(np.arange(n_out)[:, None], index.shape)), np.asarray(taps))
    width = int((dense != 0).sum(axis=1).max())
    backward_index = np.zeros((n_in, width), dtype=np.int64)
    backward_weight = np.zeros((n_in, width))
    for row in range(n_in):
        outputs = np.flatnonzero(dense[row])
        backward_index[row, : len(outputs)] = outputs
        backward_weight[row, : len(outputs)] = dense[row, outputs]
    return index.astype(np.int64), backward_index, backward_weight


@njit(parallel=True, cache=True)
def ssim_forward(a, b, taps, rows, pad, c1, c2, out, deriv):  # noqa: PLR0912 - one fused loop per output row
    """SSIM map and its derivatives for planes ``a, b [P, H, W]``.

    ``taps [T]`` f64, ``rows [H_out, T]`` i64 (``row_tables``), ``pad`` the column reflection.
    Writes ``out [P, H_out, W_out]`` (SSIM) and ``deriv [K, P, H_out, W_out]`` with
    ``deriv[0] = ∂S/∂μ_a``, ``deriv[1] = ∂S/∂E[a²] = ∂S/∂E[b²]``, ``deriv[2] = ∂S/∂E[ab]`` and,
    when ``K == 4``, ``deriv[3] = ∂S/∂μ_b`` (the blurred statistics taken as independent).
    """
    n_planes, height, width = a.shape
    size = taps.shape[0]
    h_out = rows.shape[0]
    w_out = out.shape[2]
    padded = width + 2 * pad
    with_b = deriv.shape[0] == 4
    for job in prange(n_planes * h_out):
        p = job // h_out
        y = job - p * h_out
        col = np.zeros((5, padded))
        for t in range(size):
            r = rows[y, t]
            w = taps[t]
            for x in range(width):
                va = np.float64(a[p, r, x])
                vb = np.float64(b[p, r, x])
                col[0, pad + x] += w * va
                col[1, pad + x] += w * vb
                col[2, pad + x] += w * va * va
                col[3, pad + x] += w * vb * vb
                col[4, pad + x] += w * va * vb
        for i in range(pad):
            for q in range(5):
                col[q, pad - 1 - i] = col[q, pad + 1 + i]
                col[q, pad + width + i] = col[q, pad + width - 2 - i]
        acc = np.zeros((5, w_out))
        for t in range(size):
            w = taps[t]
            for q in range(5):
                for x in range(w_out):
                    acc[q, x] += w * col[q, x + t]
        for x in range(w_out):
            mu_a = acc[0, x]
            mu_b = acc[1, x]
            a1 = 2.0 * mu_a * mu_b + c1
            a2 = 2.0 * (acc[4, x] - mu_a * mu_b) + c2
            b1 = mu_a * mu_a + mu_b * mu_b + c1
            b2 = (acc[2, x] - mu_a * mu_a) + (acc[3, x] - mu_b * mu_b) + c2
            inv = 1.0 / (b1 * b2)
            s = a1 * a2 * inv
            # Written without 1/A1 or 1/A2 (either may be 0); B1, B2 ≥ c1, c2 > 0.
            spread = s * (1.0 / b2 - 1.0 / b1)
            out[p, y, x] = s
            deriv[0, p, y, x] = 2.0 * (mu_b * (a2 - a1) * inv + mu_a * spread)
            deriv[1, p, y, x] = -s / b2
            deriv[2, p, y, x] = 2.0 * a1 * inv
            if with_b:
                deriv[3, p, y, x] = 2.0 * (mu_a * (a2 - a1) * inv + mu_b * spread)


@njit(parallel=True, cache=True)
def ssim_backward(x_img, y_img, g, g_div, scale, d_mu, d_sq, d_cross, taps, back_index, back_weight, pad, grad):
    """Gradient of ``Σ scale·g·S`` with respect to ``x_img [P, H, W]`` (the other image ``y_img``).

    ``g [P / g_div, H_out, W_out]`` the upstream weights (plane ``p`` uses ``g[p // g_div]``);
    ``d_mu, d_sq, d_cross [P, H_out, W_out]``: ∂S/∂μ_x, ∂S/∂E[x²], ∂S/∂E[xy] from
    ``ssim_forward``; ``back_index, back_weight [H, R]`` the transposed row table. Writes
    ``grad [P, H, W] = Bᵀ(g·∂S/∂μ_x) + 2x·Bᵀ(g·∂S/∂E[x²]) + y·Bᵀ(g·∂S/∂E[xy])``, Bᵀ the adjoint
    of the padded blur.
    """
    n_planes, height, width = x_img.shape
    size = taps.shape[0]
    w_out = d_mu.shape[2]
    padded = width + 2 * pad
    for job in prange(n_planes * height):
        p = job // height
        r = job - p * height
        gp = p // g_div
        v = np.zeros((3, w_out))
        for j in range(back_index.shape[1]):
            w = back_weight[r, j] * scale
            if w == 0.0:
                continue
            yo = back_index[r, j]
            for x in range(w_out):
                gw = w * np.float64(g[gp, yo, x])
                v[0, x] += gw * d_mu[p, yo, x]
                v[1, x] += gw * d_sq[p, yo, x]
                v[2, x] += gw * d_cross[p, yo, x]
        z = np.zeros((3, padded))
        for t in range(size):
            w = taps[t]
            for q in range(3):
                for x in range(w_out):
                    z[q, x + t] += w * v[q, x]
        # Fold the reflected columns back onto the samples they were copied from.
        for i in range(pad):
            for q in range(3):
                z[q, pad + 1 + i] += z[q, pad - 1 - i]
                z[q, pad + width - 2 - i] += z[q, pad + width + i]
        for x in range(width):
            xv = np.float64(x_img[p, r, x])
            yv = np.float64(y_img[p, r, x])
            grad[p, r, x] = z[0, pad + x] + 2.0 * xv * z[1, pad + x] + yv * z[2, pad + x]
