"""The CPU rasterizer's binning (radix depth sort, parallel pairs, counting sort by tile) against
a plain argsort-and-append binning, and the compositing's independence of the tile schedule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from arthrosplat.splat import _cpu_kernels as kernels
from arthrosplat.splat import rasterization
from arthrosplat.splat import rasterizer as rmod

from helpers.raster_scenes import HEIGHT, WIDTH, make_scene


def reference_binning(means2d, radii, depths, n_cams, width, height, tile_size):
    """Stable argsort by depth per camera, then each Gaussian appended to every tile its box
    touches: the lists, offsets and clipped box areas the kernel must reproduce exactly."""
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    n = means2d.shape[0] // n_cams
    lists = [[] for _ in range(n_cams * tiles_x * tiles_y)]
    areas = np.zeros(len(lists), dtype=np.int64)
    for c in range(n_cams):
        ids = np.arange(c * n, (c + 1) * n)
        for e in ids[np.argsort(depths[ids], kind="stable")]:
            if radii[e, 0] <= 0 or radii[e, 1] <= 0:
                continue
            mx, my = float(means2d[e, 0]), float(means2d[e, 1])
            x0 = max(math.ceil(mx - radii[e, 0] - 0.5), 0)
            x1 = min(math.floor(mx + radii[e, 0] - 0.5), width - 1)
            y0 = max(math.ceil(my - radii[e, 1] - 0.5), 0)
            y1 = min(math.floor(my + radii[e, 1] - 0.5), height - 1)
            for py in range(y0, y1 + 1):
                for px in range(x0, x1 + 1):
                    t = c * tiles_x * tiles_y + (py // tile_size) * tiles_x + px // tile_size
                    if not lists[t] or lists[t][-1] != e:
                        lists[t].append(e)
                    areas[t] += 1
    offsets = np.concatenate([[0], np.cumsum([len(entries) for entries in lists])])
    entries = np.array([e for entries in lists for e in entries], dtype=np.int64)
    return offsets, entries, np.concatenate([[0], np.cumsum(areas)])


@pytest.mark.parametrize("tile_size", [16, 5])
def test_binning_equals_an_argsort_binning(tile_size):
    rng = np.random.default_rng(7)
    n_cams, n, width, height = 3, 700, 83, 61
    means2d = rng.uniform(-15, [width + 15, height + 15], (n_cams * n, 2)).astype(np.float32)
    radii = rng.integers(0, 12, (n_cams * n, 2)).astype(np.int32)
    # Few distinct depths (ties test the stability), negative ones and both signed zeros.
    depths = rng.choice(np.array([-2.5, -0.0, 0.0, 0.3, 1.0, 1.0 + 2**-20, 7.0], dtype=np.float32), n_cams * n)
    boxes, offsets, entries, visit_offsets = kernels.bin_gaussians(
        means2d,
        radii,
        depths,
        n_cams,
        width,
        height,
        tile_size,
        math.ceil(width / tile_size),
        math.ceil(height / tile_size),
    )
    ref_offsets, ref_entries, ref_areas = reference_binning(means2d, radii, depths, n_cams, width, height, tile_size)
    assert entries.shape[0] > 1000
    np.testing.assert_array_equal(offsets, ref_offsets)
    np.testing.assert_array_equal(entries, ref_entries)
    np.testing.assert_array_equal(visit_offsets, ref_areas)
    culled = (radii <= 0).any(axis=1)
    assert (boxes[culled, 0] > boxes[culled, 1]).all()


def test_radix_argsort_is_a_stable_argsort():
    rng = np.random.default_rng(3)
    values = np.concatenate(
        [
            rng.normal(0, 100, 5000),
            rng.choice([-1.0, 0.0, -0.0, 2.0], 5000),
            [np.float32(3.4e38), np.float32(-3.4e38), 1e-42, -1e-42],
        ]
    ).astype(np.float32)
    values = values[rng.permutation(values.shape[0])]
    perm = kernels._radix_argsort(kernels._depth_keys(values))
    np.testing.assert_array_equal(perm, np.argsort(values, kind="stable"))


def project(scene):
    """``(means2d, conics, depths, _, radii)`` of ``scene`` by the CPU projection (near 0.01, far 1e10, eps2d 0.3)."""
    return rmod._ProjectCPU.apply(
        scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["viewmats"], scene["Ks"],
        WIDTH, HEIGHT, 0.01, 1e10, 0.3,
    )


def test_tile_schedule_does_not_change_the_result():
    """Tiles are independent: any order of handing them to threads gives the same bits."""
    scene = make_scene(seed=5, n=200, n_cams=2, dtype=torch.float32)
    means2d, conics, depths, _, radii = project(scene)
    features = torch.rand(2, 200, 4, generator=torch.Generator().manual_seed(0))
    opacities = scene["opacities"][None].expand(2, -1)
    prepared = rmod.prepare_tiles(means2d, radii, depths, WIDTH, HEIGHT, 8)
    arrays = rmod.kernel_arrays(means2d, conics, opacities, features, None)
    shuffled = prepared[:4] + (prepared[4][::-1].copy(),) + prepared[5:]
    grad = torch.rand(2, HEIGHT, WIDTH, 4, generator=torch.Generator().manual_seed(1))
    grad_alpha = torch.rand(2, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(2))
    results = []
    for prep in (prepared, shuffled):
        forward = rmod.composite(prep, arrays, WIDTH, HEIGHT, 8)
        backward = rmod.composite_backward(prep, arrays, forward, grad, grad_alpha, WIDTH, HEIGHT, 8)
        results.append((forward[0], forward[1], *backward))
    assert float(results[0][1].min()) < 0.5  # something was composited
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)


def test_tile_size_is_limited_to_what_visit_records_hold():
    scene = make_scene(n=5, n_cams=1)
    with pytest.raises(ValueError, match="tile_size"):
        rasterization(**scene, width=WIDTH, height=HEIGHT, tile_size=257, backend="cpu")


def test_renders_without_gradient_skip_the_visit_records_and_match():
    scene = make_scene(seed=4, n=120, n_cams=2)
    inputs = {k: v.clone().requires_grad_(k == "means") for k, v in scene.items()}
    with_grad, alphas, _ = rasterization(**inputs, width=WIDTH, height=HEIGHT, backend="cpu")
    with torch.no_grad():
        without, alphas_ng, _ = rasterization(**inputs, width=WIDTH, height=HEIGHT, backend="cpu")
    assert torch.equal(with_grad.detach(), without) and torch.equal(alphas.detach(), alphas_ng)
    means2d, conics, depths, _, radii = project(scene)
    prepared = rmod.prepare_tiles(means2d, radii, depths, WIDTH, HEIGHT, 16)
    arrays = rmod.kernel_arrays(means2d, conics, scene["opacities"][None].expand(2, -1), torch.rand(2, 120, 3), None)
    _, _, visits = rmod.composite(prepared, arrays, WIDTH, HEIGHT, 16, record=False)
    assert all(v.shape[0] == 0 for v in visits)
    _, _, visits = rmod.composite(prepared, arrays, WIDTH, HEIGHT, 16)
    assert visits[2].shape[0] == prepared[2].shape[0] and int(visits[2].max()) > 0
