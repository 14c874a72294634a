"""Numba kernels of the CPU rasterizer: tile binning, forward compositing, backward.

Layout: C cameras × N Gaussians are flattened to ``M = C·N`` entries (index ``c·N + n``);
tiles of all cameras are flattened to ``C·tiles_y·tiles_x`` (index ``c·T + ty·tiles_x + tx``).
Each tile holds a depth-sorted list of the entries whose screen box touches it.

Per tile, the Gaussians are walked front to back and each one visits only the pixels of its
own box inside the tile (not every pixel of the tile against every Gaussian, the CUDA
structure, which measured ~3× slower on CPU, see ``docs/rasterizer.md``). The forward pass
keeps, per pixel, the final transmittance and the number of list entries it walked; the
backward pass walks each tile's list back to front and rebuilds the transmittance by division,
as 3DGS does, so nothing per fragment is stored. Gradients go to one row per list entry (no two
tiles write the same row, so no atomics) and are summed per Gaussian at the end.

All arrays are float32 / int32; kernels are compiled once and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

ALPHA_THRESHOLD = np.float32(1.0 / 255.0)
ALPHA_MAX = np.float32(0.999)
T_MIN = np.float32(1e-4)


@njit(inline="always", cache=True)
def _row_span(mx, dy, ca, cb, cc, max_power, x0, x1):
    """Inclusive pixel-column range of one row where the Gaussian's power can be ≤ max_power
    (its α ≥ 1/255), clipped to [x0, x1]; empty when the first value exceeds the second.
    Rounded outwards: the per-pixel tests still decide, this only skips pixels that must fail.
    """
    disc = np.float32(2.0) * ca * max_power - dy * dy * (ca * cc - cb * cb)
    if disc < 0:
        return 1, 0
    root = np.sqrt(disc)
    lo = mx - (-cb * dy + root) / ca - np.float32(0.5)
    hi = mx - (-cb * dy - root) / ca - np.float32(0.5)
    return max(x0, int(np.ceil(lo - np.float32(0.01)))), min(x1, int(np.floor(hi + np.float32(0.01))))


@njit(cache=True)
def bin_gaussians(means2d, radii, order, n_visible, width, height, tile_size, tiles_x, tiles_y):
    """Screen boxes and per-tile depth-sorted lists.

    means2d ``[M, 2]`` f32, radii ``[M, 2]`` i32, order ``[C, N]`` i32 (per camera, entry ids
    sorted by depth; the first ``n_visible[c]`` are the visible ones).
    Returns boxes ``[M, 4]`` i32 (x0, x1, y0, y1 inclusive pixel range, empty if x0 > x1),
    tile_offsets ``[n_tiles + 1]`` i64 and tile_entries ``[n_isect]`` i32 (flat entry ids).
    A pixel belongs to a Gaussian's box when its centre lies within ±radius of the 2D mean.
    """
    n_cams = order.shape[0]
    n_tiles_cam = tiles_x * tiles_y
    n_tiles = n_cams * n_tiles_cam
    n_entries = means2d.shape[0]
    boxes = np.empty((n_entries, 4), dtype=np.int32)
    counts = np.zeros(n_tiles + 1, dtype=np.int64)
    for c in range(n_cams):
        for k in range(n_visible[c]):
            e = order[c, k]
            rx = radii[e, 0]
            ry = radii[e, 1]
            mx = means2d[e, 0]
            my = means2d[e, 1]
            x0 = max(int(np.ceil(mx - rx - 0.5)), 0)
            x1 = min(int(np.floor(mx + rx - 0.5)), width - 1)
            y0 = max(int(np.ceil(my - ry - 0.5)), 0)
            y1 = min(int(np.floor(my + ry - 0.5)), height - 1)
            boxes[e, 0] = x0
            boxes[e, 1] = x1
            boxes[e, 2] = y0
            boxes[e, 3] = y1
            if x0 > x1 or y0 > y1:
                continue
            base = c * n_tiles_cam
            for ty in range(y0 // tile_size, y1 // tile_size + 1):
                for tx in range(x0 // tile_size, x1 // tile_size + 1):
                    counts[base + ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    tile_entries = np.empty(counts[n_tiles], dtype=np.int32)
    fill = counts[:n_tiles].copy()
    for c in range(n_cams):
        base = c * n_tiles_cam
        for k in range(n_visible[c]):
            e = order[c, k]
            x0 = boxes[e, 0]
            x1 = boxes[e, 1]
            y0 = boxes[e, 2]
            y1 = boxes[e, 3]
            if x0 > x1 or y0 > y1:
                continue
            for ty in range(y0 // tile_size, y1 // tile_size + 1):
                for tx in range(x0 // tile_size, x1 // tile_size + 1):
                    t = base + ty * tiles_x + tx
                    tile_entries[fill[t]] = e
                    fill[t] += 1
    return boxes, counts, tile_entries


@njit(parallel=True, cache=True)
def rasterize_forward(
    tile_offsets,
    tile_entries,
    boxes,
    means2d,
    conics,
    opacities,
    max_powers,
    features,
    backgrounds,
    width,
    height,
    tile_size,
    tiles_x,
    tiles_y,
    out_features,
    out_transmittance,
    out_n_walked,
):
    """Front-to-back compositing of every tile.

    max_powers ``[M]``: log(255·opacity) plus a hair, the power beyond which α < 1/255 (it
    lets a pixel skip exp). features ``[M, D]``, backgrounds ``[C, D]``. Writes out_features ``[C, H, W, D]``
    (Σ wᵢ fᵢ + T·background), out_transmittance ``[C, H, W]`` (final T) and out_n_walked
    ``[C, H, W]`` i32 (entries of the tile list up to and including the last one that
    contributed to the pixel).
    """
    n_tiles_cam = tiles_x * tiles_y
    n_tiles = tile_offsets.shape[0] - 1
    n_feat = features.shape[1]
    n_pix_tile = tile_size * tile_size
    for t in prange(n_tiles):
        c = t // n_tiles_cam
        tile_in_cam = t - c * n_tiles_cam
        tile_y0 = (tile_in_cam // tiles_x) * tile_size
        tile_x0 = (tile_in_cam % tiles_x) * tile_size
        tile_x1 = min(tile_x0 + tile_size, width) - 1
        tile_y1 = min(tile_y0 + tile_size, height) - 1
        n_pixels = (tile_x1 - tile_x0 + 1) * (tile_y1 - tile_y0 + 1)
        trans = np.ones(n_pix_tile, dtype=np.float32)
        accum = np.zeros((n_pix_tile, n_feat), dtype=np.float32)
        n_walked = np.zeros(n_pix_tile, dtype=np.int32)
        done = np.zeros(n_pix_tile, dtype=np.bool_)
        n_done = 0
        start = tile_offsets[t]
        end = tile_offsets[t + 1]
        for k in range(start, end):
            e = tile_entries[k]
            x0 = max(boxes[e, 0], tile_x0)
            x1 = min(boxes[e, 1], tile_x1)
            y0 = max(boxes[e, 2], tile_y0)
            y1 = min(boxes[e, 3], tile_y1)
            mx = means2d[e, 0]
            my = means2d[e, 1]
            ca = conics[e, 0]
            cb = conics[e, 1]
            cc = conics[e, 2]
            opac = opacities[e]
            max_power = max_powers[e]
            rank = np.int32(k - start + 1)
            for py in range(y0, y1 + 1):
                dy = my - (np.float32(py) + np.float32(0.5))
                row = (py - tile_y0) * tile_size - tile_x0
                sx0, sx1 = _row_span(mx, dy, ca, cb, cc, max_power, x0, x1)
                for px in range(sx0, sx1 + 1):
                    p = row + px
                    if done[p]:
                        continue
                    dx = mx - (np.float32(px) + np.float32(0.5))
                    power = np.float32(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if power < 0 or power > max_power:
                        continue
                    alpha = min(ALPHA_MAX, opac * np.exp(-power))
                    if alpha < ALPHA_THRESHOLD:
                        continue
                    t_now = trans[p]
                    t_next = t_now * (np.float32(1.0) - alpha)
                    if t_next <= T_MIN:
                        done[p] = True
                        n_done += 1
                        continue
                    weight = alpha * t_now
                    for d in range(n_feat):
                        accum[p, d] += weight * features[e, d]
                    trans[p] = t_next
                    n_walked[p] = rank
            if n_done == n_pixels:
                break
        for py in range(tile_y0, tile_y1 + 1):
            for px in range(tile_x0, tile_x1 + 1):
                p = (py - tile_y0) * tile_size + px - tile_x0
                t_final = trans[p]
                for d in range(n_feat):
                    out_features[c, py, px, d] = accum[p, d] + t_final * backgrounds[c, d]
                out_transmittance[c, py, px] = t_final
                out_n_walked[c, py, px] = n_walked[p]


# Laid out by hand: ruff format's one item per line would spread the kernel's 19 arrays
# past the 120-line cap on a function.
# fmt: off
@njit(parallel=True, cache=True)
def rasterize_backward(tile_offsets, tile_entries, boxes, means2d, conics, opacities, max_powers,  # noqa: PLR0915 - one fused numba loop: per-pixel state stays in locals, no per-call overhead
                       features, backgrounds, width, height, tile_size, tiles_x, tiles_y,
                       transmittance, n_walked, grad_features, grad_alphas, entry_grads):
    """Back-to-front pass of every tile; gradient rows per tile-list entry.

    grad_features ``[C, H, W, D]`` and grad_alphas ``[C, H, W]`` are dL/d(output). Writes
    entry_grads ``[n_isect, 6 + D]``: dL/d(mean x, mean y, conic a, b, c, opacity, features).
    """
    n_tiles_cam = tiles_x * tiles_y
    n_tiles = tile_offsets.shape[0] - 1
    n_feat = features.shape[1]
    n_pix_tile = tile_size * tile_size
    for t in prange(n_tiles):
        start = tile_offsets[t]
        if tile_offsets[t + 1] == start:
            continue
        c = t // n_tiles_cam
        tile_in_cam = t - c * n_tiles_cam
        tile_y0 = (tile_in_cam // tiles_x) * tile_size
        tile_x0 = (tile_in_cam % tiles_x) * tile_size
        tile_x1 = min(tile_x0 + tile_size, width) - 1
        tile_y1 = min(tile_y0 + tile_size, height) - 1
        trans = np.ones(n_pix_tile, dtype=np.float32)
        behind = np.zeros(n_pix_tile, dtype=np.float32)
        walked = np.zeros(n_pix_tile, dtype=np.int32)
        grad_pix = np.zeros((n_pix_tile, n_feat), dtype=np.float32)
        max_walked = 0
        for py in range(tile_y0, tile_y1 + 1):
            for px in range(tile_x0, tile_x1 + 1):
                p = (py - tile_y0) * tile_size + px - tile_x0
                t_final = transmittance[c, py, px]
                trans[p] = t_final
                walked[p] = n_walked[c, py, px]
                max_walked = max(max_walked, walked[p])
                bg_dot = np.float32(0.0)
                for d in range(n_feat):
                    g = grad_features[c, py, px, d]
                    grad_pix[p, d] = g
                    bg_dot += g * backgrounds[c, d]
                # dL/dαᵢ gets −(colour behind i + T·bg)·g/(1−αᵢ) and, through alpha = 1 − T,
                # +dL/dalpha·T/(1−αᵢ); both are carried in one scalar per pixel.
                behind[p] = t_final * (bg_dot - grad_alphas[c, py, px])
        grad_feat = np.zeros(n_feat, dtype=np.float32)
        for k in range(start + max_walked - 1, start - 1, -1):
            e = tile_entries[k]
            rank = np.int32(k - start)
            x0 = max(boxes[e, 0], tile_x0)
            x1 = min(boxes[e, 1], tile_x1)
            y0 = max(boxes[e, 2], tile_y0)
            y1 = min(boxes[e, 3], tile_y1)
            mx = means2d[e, 0]
            my = means2d[e, 1]
            ca = conics[e, 0]
            cb = conics[e, 1]
            cc = conics[e, 2]
            opac = opacities[e]
            max_power = max_powers[e]
            g_mx = np.float32(0.0)
            g_my = np.float32(0.0)
            g_ca = np.float32(0.0)
            g_cb = np.float32(0.0)
            g_cc = np.float32(0.0)
            g_op = np.float32(0.0)
            for d in range(n_feat):
                grad_feat[d] = 0.0
            for py in range(y0, y1 + 1):
                dy = my - (np.float32(py) + np.float32(0.5))
                row = (py - tile_y0) * tile_size - tile_x0
                sx0, sx1 = _row_span(mx, dy, ca, cb, cc, max_power, x0, x1)
                for px in range(sx0, sx1 + 1):
                    p = row + px
                    if rank >= walked[p]:
                        continue
                    dx = mx - (np.float32(px) + np.float32(0.5))
                    power = np.float32(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if power < 0 or power > max_power:
                        continue
                    vis = np.exp(-power)
                    alpha_raw = opac * vis
                    alpha = min(ALPHA_MAX, alpha_raw)
                    if alpha < ALPHA_THRESHOLD:
                        continue
                    inv_one_minus = np.float32(1.0) / (np.float32(1.0) - alpha)
                    t_before = trans[p] * inv_one_minus
                    weight = alpha * t_before
                    feat_dot = np.float32(0.0)
                    for d in range(n_feat):
                        g = grad_pix[p, d]
                        grad_feat[d] += weight * g
                        feat_dot += features[e, d] * g
                    grad_alpha = t_before * feat_dot - behind[p] * inv_one_minus
                    behind[p] += weight * feat_dot
                    trans[p] = t_before
                    if alpha_raw <= ALPHA_MAX:
                        g_op += vis * grad_alpha
                        grad_power = -alpha * grad_alpha
                        g_mx += grad_power * (ca * dx + cb * dy)
                        g_my += grad_power * (cb * dx + cc * dy)
                        g_ca += grad_power * np.float32(0.5) * dx * dx
                        g_cb += grad_power * dx * dy
                        g_cc += grad_power * np.float32(0.5) * dy * dy
            entry_grads[k, 0] = g_mx
            entry_grads[k, 1] = g_my
            entry_grads[k, 2] = g_ca
            entry_grads[k, 3] = g_cb
            entry_grads[k, 4] = g_cc
            entry_grads[k, 5] = g_op
            for d in range(n_feat):
                entry_grads[k, 6 + d] = grad_feat[d]
# fmt: on


@njit(cache=True)
def sum_entry_grads(tile_entries, entry_grads, n_entries):
    """Per-Gaussian gradients ``[M, 6 + D]``: the sum of each entry's tile rows."""
    out = np.zeros((n_entries, entry_grads.shape[1]), dtype=np.float32)
    for k in range(tile_entries.shape[0]):
        e = tile_entries[k]
        for j in range(entry_grads.shape[1]):
            out[e, j] += entry_grads[k, j]
    return out
