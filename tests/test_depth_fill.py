"""Hole filling: exact on a slanted plane, stays on its own side of a colour/depth edge."""

import numpy as np

from arthrosplat.depth.fill import fill_depth

H, W = 80, 96
FX = FY = 80.0
CX, CY = 48.0, 40.0


def _slanted_plane() -> np.ndarray:
    """z-depth of the plane n·X = d seen by a pinhole camera (analytic)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1)
    n = np.array([0.4, -0.3, 1.0])
    return (30.0 / (rays @ n)).astype(np.float32)


def test_fill_is_exact_on_a_slanted_plane_where_a_mean_is_biased():
    truth = _slanted_plane()
    measured = np.ones((H, W), bool)
    measured[34:46, 0:6] = False  # a hole reaching the border: extrapolation, not interpolation
    measured[20:30, 50:62] = False
    region = np.ones((H, W), bool)
    image = np.full((H, W, 3), 128, np.uint8)
    confidence = np.ones((H, W), np.float32)
    filled, support = fill_depth(np.where(measured, truth, 0), confidence, measured, region, image, radius=8)
    hole = ~measured
    assert (support[hole] > 0).all() and (support[measured] == 0).all()
    rel = np.abs(filled[hole] / truth[hole] - 1.0)
    assert rel.max() < 1e-3
    # an independent check of what a plain weighted mean would give at the border hole: biased
    inverse = np.where(measured, 1.0 / truth, 0.0)
    r, c = 40, 0
    rr, cc = np.mgrid[r - 8 : r + 9, c : c + 9]
    ok = (rr >= 0) & (cc >= 0) & measured[rr.clip(0, H - 1), cc.clip(0, W - 1)] & ((rr - r) ** 2 + (cc - c) ** 2 <= 64)
    w = np.exp(-((rr - r) ** 2 + (cc - c) ** 2) / (2 * 4.0**2)) * ok
    mean_depth = 1.0 / (np.sum(w * inverse[rr.clip(0, H - 1), cc.clip(0, W - 1)]) / w.sum())
    assert abs(mean_depth / truth[r, c] - 1.0) > 0.01
    assert abs(filled[r, c] / truth[r, c] - 1.0) < 1e-3


def test_fill_follows_the_image_across_a_step_edge():
    truth = np.where(np.arange(W)[None, :] < W // 2, 20.0, 45.0) * np.ones((H, 1))
    image = np.where(truth[..., None] < 30, 200, 60).astype(np.uint8) * np.ones((1, 1, 3), np.uint8)
    measured = np.ones((H, W), bool)
    measured[:, W // 2 - 5 : W // 2 + 5] = False  # the occlusion hole straddles the step
    region = np.ones((H, W), bool)
    region[:3] = False  # outside the field of view: never filled
    filled, support = fill_depth(np.where(measured, truth, 0).astype(np.float32), np.ones((H, W), np.float32),
                                 measured, region, image, radius=8)
    hole = ~measured & region
    assert (filled[hole] > 0).all()
    np.testing.assert_allclose(filled[hole], truth[hole], rtol=1e-3)
    assert (filled[~region & ~measured] == 0).all()


def test_fill_leaves_holes_without_support():
    depth = np.zeros((H, W), np.float32)
    depth[:5, :5] = 30.0
    measured = depth > 0
    filled, support = fill_depth(depth, np.ones((H, W), np.float32), measured, np.ones((H, W), bool),
                                 np.zeros((H, W), np.uint8), radius=6)
    assert (filled[40:, 40:] == 0).all() and (support[40:, 40:] == 0).all()
    assert (filled[measured] == 30.0).all()


def test_fill_refuses_a_hole_whose_support_straddles_a_step_it_cannot_see():
    # the same grey on both sides: the guide cannot separate them, and one plane fits neither side
    truth = np.where(np.arange(W)[None, :] < W // 2, 20.0, 45.0) * np.ones((H, 1))
    measured = np.ones((H, W), bool)
    measured[:, W // 2 - 3 : W // 2 + 3] = False
    filled, support = fill_depth(truth.astype(np.float32), np.ones((H, W), np.float32), measured,
                                 np.ones((H, W), bool), np.full((H, W, 3), 100, np.uint8), radius=8)
    hole = ~measured
    assert (filled[hole] == 0).all() and (support[hole] == 0).all()
    # with a spread tolerance wide enough the same hole is filled, between the two surfaces
    loose, _ = fill_depth(truth.astype(np.float32), np.ones((H, W), np.float32), measured,
                          np.ones((H, W), bool), np.full((H, W, 3), 100, np.uint8), radius=8, max_spread=10.0)
    assert (loose[hole] > 20.5).any() and (loose[hole] < 44.5).any()
