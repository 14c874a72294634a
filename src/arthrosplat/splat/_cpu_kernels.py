"""Numba kernels of the CPU rasterizer: tile binning, forward compositing, backward.

Layout: C cameras × N Gaussians are flattened to ``M = C·N`` entries (index ``c·N + n``);
tiles of all cameras are flattened to ``C·tiles_y·tiles_x`` (index ``c·T + ty·tiles_x + tx``).
Each tile holds a depth-sorted list of the entries whose screen box touches it.

Per tile, the Gaussians are walked front to back and each one visits only the pixels of its
own box inside the tile (not every pixel of the tile against every Gaussian, the CUDA
structure, which measured ~3× slower on CPU, see ``docs/rasterizer.md``). The forward pass
keeps, per pixel, the final transmittance, and records every contributing visit (pixel, α) in
walking order; the backward pass replays each tile's records back to front and rebuilds the
transmittance by division, as 3DGS does, with no exp, no ellipse test and no walk over pixels
that did not contribute. Gradients go to one row per list entry (no two tiles write the same
row, so no atomics) and are summed per Gaussian at the end.

All arrays are float32 / int32 (visit pixels uint16, so tiles are at most 256 px wide);
kernels are compiled once and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

ALPHA_THRESHOLD = np.float32(1.0 / 255.0)
ALPHA_MAX = np.float32(0.999)
T_MIN = np.float32(1e-4)


@njit(inline="always", cache=True)
def _row_span(mx, dy, cb, inv_ca, span_k, span_det, x0, x1):
    """Inclusive pixel-column range of one row where the Gaussian's power can be ≤ max_power
    (its α ≥ 1/255), clipped to [x0, x1]; empty when the first value exceeds the second.
    Per-Gaussian constants: inv_ca = 1/a, span_k = 2·a·max_power, span_det = a·c − b².
    Rounded outwards: the per-pixel tests still decide, this only skips pixels that must fail.
    """
    disc = span_k - dy * dy * span_det
    if disc < 0:
        return 1, 0
    root = np.sqrt(disc)
    lo = mx + (cb * dy - root) * inv_ca - np.float32(0.5)
    hi = mx + (cb * dy + root) * inv_ca - np.float32(0.5)
    return max(x0, int(np.ceil(lo - np.float32(0.01)))), min(x1, int(np.floor(hi + np.float32(0.01))))


@njit(cache=True)
def _radix_argsort(keys):
    """Stable argsort ``[n]`` int64 of uint32 keys ``[n]`` (LSD radix, three 11-bit digits)."""
    n = keys.shape[0]
    idx = np.arange(n)
    cur = keys.copy()
    idx_tmp = np.empty(n, dtype=np.int64)
    key_tmp = np.empty(n, dtype=np.uint32)
    for shift in (0, 11, 22):
        hist = np.zeros(2049, dtype=np.int64)
        for i in range(n):
            hist[((cur[i] >> shift) & 2047) + 1] += 1
        for b in range(2048):
            hist[b + 1] += hist[b]
        for i in range(n):
            b = (cur[i] >> shift) & 2047
            j = hist[b]
            hist[b] = j + 1
            idx_tmp[j] = idx[i]
            key_tmp[j] = cur[i]
        idx, idx_tmp = idx_tmp, idx
        cur, key_tmp = key_tmp, cur
    return idx


@njit(cache=True)
def _depth_keys(depths):
    """uint32 keys ``[n]`` whose unsigned order is the float32 order of depths ``[n]`` (finite)."""
    bits = (depths + np.float32(0.0)).view(np.uint32)  # + 0 turns −0 into +0, as a comparison sort sees them
    keys = np.empty(bits.shape[0], dtype=np.uint32)
    for i in range(bits.shape[0]):
        b = bits[i]
        keys[i] = ~b if b & np.uint32(0x80000000) else b | np.uint32(0x80000000)
    return keys


@njit(parallel=True, cache=True)
def bin_gaussians(means2d, radii, depths, n_cams, width, height, tile_size, tiles_x, tiles_y):
    """Screen boxes, per-tile depth-sorted lists and per-tile bounds on pixel visits.

    means2d ``[M, 2]`` f32 (px), radii ``[M, 2]`` i32 (0 = culled), depths ``[M]`` f32 camera
    z, M = C·N (entry ``c·N + n``). A pixel belongs to a Gaussian's box when its centre lies
    within ±radius of the 2D mean. Returns boxes ``[M, 4]`` i32 (x0, x1, y0, y1 inclusive
    pixel range, empty if x0 > x1), tile_offsets ``[n_tiles + 1]`` i64, tile_entries
    ``[n_isect]`` i32 (flat entry ids; each tile's run in stable depth order, as a stable
    argsort of depth would give) and visit_offsets ``[n_tiles + 1]`` i64 (prefix sums of the
    box areas clipped to each tile: room for the forward pass's visit records).

    Boxes, tile counts and the (tile, entry) pairs are computed in parallel over entries; the
    depth sort is a radix sort per camera and the grouping by tile a counting sort, both
    stable and linear, so no global comparison sort.
    """
    n_entries = means2d.shape[0]
    n_per_cam = n_entries // n_cams
    n_tiles_cam = tiles_x * tiles_y
    n_tiles = n_cams * n_tiles_cam
    boxes = np.empty((n_entries, 4), dtype=np.int32)
    n_touched = np.zeros(n_entries, dtype=np.int64)
    for e in prange(n_entries):
        rx = radii[e, 0]
        ry = radii[e, 1]
        x0, x1, y0, y1 = 1, 0, 1, 0
        if rx > 0 and ry > 0:
            mx = means2d[e, 0]
            my = means2d[e, 1]
            x0 = max(int(np.ceil(mx - rx - 0.5)), 0)
            x1 = min(int(np.floor(mx + rx - 0.5)), width - 1)
            y0 = max(int(np.ceil(my - ry - 0.5)), 0)
            y1 = min(int(np.floor(my + ry - 0.5)), height - 1)
            if x0 <= x1 and y0 <= y1:
                n_touched[e] = (x1 // tile_size - x0 // tile_size + 1) * (y1 // tile_size - y0 // tile_size + 1)
        boxes[e, 0] = x0
        boxes[e, 1] = x1
        boxes[e, 2] = y0
        boxes[e, 3] = y1
    # Depth order of the entries that touch a tile, camera after camera.
    sorted_entries = np.empty(n_entries, dtype=np.int64)
    n_sorted = 0
    for c in range(n_cams):
        base = c * n_per_cam
        ids = np.nonzero(n_touched[base : base + n_per_cam])[0]
        perm = _radix_argsort(_depth_keys(depths[base + ids]))
        for i in range(ids.shape[0]):
            sorted_entries[n_sorted + i] = base + ids[perm[i]]
        n_sorted += ids.shape[0]
    pair_start = np.empty(n_sorted + 1, dtype=np.int64)
    pair_start[0] = 0
    for k in range(n_sorted):
        pair_start[k + 1] = pair_start[k] + n_touched[sorted_entries[k]]
    n_pairs = pair_start[n_sorted]
    pair_tile = np.empty(n_pairs, dtype=np.int64)
    pair_area = np.empty(n_pairs, dtype=np.int64)
    for k in prange(n_sorted):
        e = sorted_entries[k]
        base = (e // n_per_cam) * n_tiles_cam
        x0 = boxes[e, 0]
        x1 = boxes[e, 1]
        y0 = boxes[e, 2]
        y1 = boxes[e, 3]
        j = pair_start[k]
        for ty in range(y0 // tile_size, y1 // tile_size + 1):
            h = min(y1, ty * tile_size + tile_size - 1) - max(y0, ty * tile_size) + 1
            for tx in range(x0 // tile_size, x1 // tile_size + 1):
                w = min(x1, tx * tile_size + tile_size - 1) - max(x0, tx * tile_size) + 1
                pair_tile[j] = base + ty * tiles_x + tx
                pair_area[j] = w * h
                j += 1
    # Stable counting sort of the pairs by tile: each tile's run keeps the depth order.
    tile_offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    visit_offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    for j in range(n_pairs):
        tile_offsets[pair_tile[j] + 1] += 1
        visit_offsets[pair_tile[j] + 1] += pair_area[j]
    for t in range(n_tiles):
        tile_offsets[t + 1] += tile_offsets[t]
        visit_offsets[t + 1] += visit_offsets[t]
    fill = tile_offsets[:n_tiles].copy()
    tile_entries = np.empty(n_pairs, dtype=np.int32)
    for k in range(n_sorted):
        e = sorted_entries[k]
        for j in range(pair_start[k], pair_start[k + 1]):
            t = pair_tile[j]
            tile_entries[fill[t]] = e
            fill[t] += 1
    return boxes, tile_offsets, tile_entries, visit_offsets


@njit(parallel=True, cache=True)
def rasterize_forward(
    tile_order,
    tile_offsets,
    tile_entries,
    visit_offsets,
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
    record,
    visit_pixels,
    visit_alphas,
    entry_visit_end,
):
    """Front-to-back compositing of every tile, recording each contributing pixel visit.

    tile_order ``[n_tiles]`` i64: the order tiles are handed to the threads (heaviest first).
    max_powers ``[M]``: log(255·opacity) plus a hair, the power beyond which α < 1/255 (it
    lets a pixel skip exp). features ``[M, D]``, backgrounds ``[C, D]``. Writes out_features
    ``[C, H, W, D]`` (Σ wᵢ fᵢ + T·background), out_transmittance ``[C, H, W]`` (final T), and
    the visit records the backward pass replays: for tile t, from ``visit_offsets[t]`` on,
    visit_pixels ``[n_visit_bound]`` u16 (``local_y << 8 | local_x``) and visit_alphas f32
    (αᵢ of that pixel, negated where the 0.999 cap clipped it), in walking order; entry_visit_end
    ``[n_isect]`` i64 the end of each tile-list entry's records; nothing is recorded
    without ``record`` (no backward pass to come; the visit arrays may then be empty).
    """
    n_tiles_cam = tiles_x * tiles_y
    n_feat = features.shape[1]
    n_pix_tile = tile_size * tile_size
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        c = t // n_tiles_cam
        tile_in_cam = t - c * n_tiles_cam
        tile_y0 = (tile_in_cam // tiles_x) * tile_size
        tile_x0 = (tile_in_cam % tiles_x) * tile_size
        tile_x1 = min(tile_x0 + tile_size, width) - 1
        tile_y1 = min(tile_y0 + tile_size, height) - 1
        n_pixels = (tile_x1 - tile_x0 + 1) * (tile_y1 - tile_y0 + 1)
        trans = np.ones(n_pix_tile, dtype=np.float32)
        accum = np.zeros((n_pix_tile, n_feat), dtype=np.float32)
        done = np.zeros(n_pix_tile, dtype=np.bool_)
        n_done = 0
        start = tile_offsets[t]
        end = tile_offsets[t + 1]
        w = visit_offsets[t]
        for k in range(start, end):
            if n_done == n_pixels:
                if record:
                    entry_visit_end[k] = w
                continue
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
            half_ca = np.float32(0.5) * ca
            inv_ca = np.float32(1.0) / ca
            span_k = np.float32(2.0) * ca * max_power
            span_det = ca * cc - cb * cb
            for py in range(y0, y1 + 1):
                dy = my - (np.float32(py) + np.float32(0.5))
                row = (py - tile_y0) * tile_size - tile_x0
                code_row = (py - tile_y0) << 8
                sx0, sx1 = _row_span(mx, dy, cb, inv_ca, span_k, span_det, x0, x1)
                # power = ½a·dx² + b·dy·dx + ½c·dy²: the terms without dx are the row's.
                row_b = cb * dy
                row_c = np.float32(0.5) * cc * dy * dy
                for px in range(sx0, sx1 + 1):
                    p = row + px
                    if done[p]:
                        continue
                    dx = mx - (np.float32(px) + np.float32(0.5))
                    power = (half_ca * dx + row_b) * dx + row_c
                    if power < 0 or power > max_power:
                        continue
                    alpha_raw = opac * np.exp(-power)
                    alpha = min(ALPHA_MAX, alpha_raw)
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
                    if record:
                        visit_pixels[w] = code_row | (px - tile_x0)
                        visit_alphas[w] = -alpha if alpha_raw > ALPHA_MAX else alpha
                        w += 1
            if record:
                entry_visit_end[k] = w
        for py in range(tile_y0, tile_y1 + 1):
            for px in range(tile_x0, tile_x1 + 1):
                p = (py - tile_y0) * tile_size + px - tile_x0
                t_final = trans[p]
                for d in range(n_feat):
                    out_features[c, py, px, d] = accum[p, d] + t_final * backgrounds[c, d]
                out_transmittance[c, py, px] = t_final


# Laid out by hand: ruff format's one item per line would spread the kernel's arrays
# past the 120-line cap on a function.
# fmt: off
@njit(parallel=True, cache=True)
def rasterize_backward(tile_order, tile_offsets, tile_entries, visit_offsets, means2d, conics, opacities,  # noqa: PLR0915 - one fused numba loop: per-pixel state stays in locals, no per-call overhead
                       features, backgrounds, width, height, tile_size, tiles_x, tiles_y,
                       transmittance, visit_pixels, visit_alphas, entry_visit_end,
                       grad_features, grad_alphas, entry_grads):
    """Back-to-front replay of every tile's visit records; gradient rows per tile-list entry.

    grad_features ``[C, H, W, D]`` and grad_alphas ``[C, H, W]`` are dL/d(output). Writes
    entry_grads ``[n_isect, 6 + D]``: dL/d(mean x, mean y, conic a, b, c, opacity, features)
    (rows of entries without visits are left as they are: zero).
    """
    n_tiles_cam = tiles_x * tiles_y
    n_feat = features.shape[1]
    n_pix_tile = tile_size * tile_size
    for i in prange(tile_order.shape[0]):
        t = tile_order[i]
        start = tile_offsets[t]
        end = tile_offsets[t + 1]
        if end == start:
            continue
        c = t // n_tiles_cam
        tile_in_cam = t - c * n_tiles_cam
        tile_y0 = (tile_in_cam // tiles_x) * tile_size
        tile_x0 = (tile_in_cam % tiles_x) * tile_size
        tile_x1 = min(tile_x0 + tile_size, width) - 1
        tile_y1 = min(tile_y0 + tile_size, height) - 1
        trans = np.ones(n_pix_tile, dtype=np.float32)
        behind = np.zeros(n_pix_tile, dtype=np.float32)
        grad_pix = np.zeros((n_pix_tile, n_feat), dtype=np.float32)
        for py in range(tile_y0, tile_y1 + 1):
            for px in range(tile_x0, tile_x1 + 1):
                p = (py - tile_y0) * tile_size + px - tile_x0
                t_final = transmittance[c, py, px]
                trans[p] = t_final
                bg_dot = np.float32(0.0)
                for d in range(n_feat):
                    g = grad_features[c, py, px, d]
                    grad_pix[p, d] = g
                    bg_dot += g * backgrounds[c, d]
                # dL/dαᵢ gets −(colour behind i + T·bg)·g/(1−αᵢ) and, through alpha = 1 − T,
                # +dL/dalpha·T/(1−αᵢ); both are carried in one scalar per pixel.
                behind[p] = t_final * (bg_dot - grad_alphas[c, py, px])
        grad_feat = np.zeros(n_feat, dtype=np.float32)
        fx0 = np.float32(tile_x0) + np.float32(0.5)
        fy0 = np.float32(tile_y0) + np.float32(0.5)
        for k in range(end - 1, start - 1, -1):
            first = visit_offsets[t] if k == start else entry_visit_end[k - 1]
            last = entry_visit_end[k]
            if first == last:
                continue
            e = tile_entries[k]
            mx = means2d[e, 0] - fx0
            my = means2d[e, 1] - fy0
            # Moments of dL/dpower over the entry's pixels; the chain rule to the mean and the
            # conic is applied once per entry instead of per pixel.
            s_1 = np.float32(0.0)
            s_x = np.float32(0.0)
            s_y = np.float32(0.0)
            s_xx = np.float32(0.0)
            s_xy = np.float32(0.0)
            s_yy = np.float32(0.0)
            for d in range(n_feat):
                grad_feat[d] = 0.0
            # One entry's visits are distinct pixels: their order within the entry is free.
            for j in range(first, last):
                code = np.int32(visit_pixels[j])
                lx = code & 255
                ly = code >> 8
                p = ly * tile_size + lx
                recorded = visit_alphas[j]
                alpha = abs(recorded)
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
                if recorded > 0:  # a capped α has no gradient
                    dx = mx - np.float32(lx)
                    dy = my - np.float32(ly)
                    grad_power = -alpha * grad_alpha
                    s_1 += grad_power
                    g_x = grad_power * dx
                    g_y = grad_power * dy
                    s_x += g_x
                    s_y += g_y
                    s_xx += g_x * dx
                    s_xy += g_x * dy
                    s_yy += g_y * dy
            ca = conics[e, 0]
            cb = conics[e, 1]
            cc = conics[e, 2]
            entry_grads[k, 0] = ca * s_x + cb * s_y
            entry_grads[k, 1] = cb * s_x + cc * s_y
            entry_grads[k, 2] = np.float32(0.5) * s_xx
            entry_grads[k, 3] = s_xy
            entry_grads[k, 4] = np.float32(0.5) * s_yy
            # α = o·exp(−power), so dα/do = α/o and dα/dpower = −α.
            entry_grads[k, 5] = -s_1 / opacities[e]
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
