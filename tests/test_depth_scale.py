"""Scale recovery D = A/d + B by Nelder–Mead: known parameters from noisy points with outliers."""

import numpy as np
import pytest

from arthrosplat.depth.scale import apply_scale, fit_scale, normalise_disparity


def _points(A: float, B: float, n: int = 300, noise: float = 0.01, outliers: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.15, 1.0, n)
    z = (A / d + B) * (1.0 + noise * rng.standard_normal(n))
    bad = rng.random(n) < outliers
    z[bad] *= rng.uniform(1.4, 3.0, bad.sum())  # wrong matches / dark-cavity failures: far too deep
    return d, z


@pytest.mark.parametrize("loss", ["huber", "trimmed"])
def test_robust_fit_recovers_known_parameters_despite_outliers(loss):
    A, B = 3.7, 0.8
    d, z = _points(A, B, outliers=0.2)
    fit = fit_scale(d, z, loss=loss)
    assert fit.A == pytest.approx(A, rel=0.02)
    assert fit.B == pytest.approx(B, abs=0.05 * A)
    assert fit.ok, fit.flags
    assert fit.points == len(d)


def test_plain_l2_is_exact_without_outliers_and_pulled_by_them():
    A, B = 3.7, 0.8
    d, z = _points(A, B, noise=0.0)
    fit = fit_scale(d, z, loss="l2")
    assert fit.A == pytest.approx(A, rel=1e-4)
    assert fit.B == pytest.approx(B, abs=1e-3)
    assert fit.median_rel_residual < 1e-4
    d, z = _points(A, B, outliers=0.2)
    l2 = fit_scale(d, z, loss="l2")
    huber = fit_scale(d, z, loss="huber")
    assert abs(huber.A - A) < abs(l2.A - A) or abs(huber.B - B) < abs(l2.B - B)


def test_affine_disparity_model_recovers_network_style_disparity():
    rng = np.random.default_rng(1)
    z = rng.uniform(10.0, 40.0, 200)
    scale, shift = 0.05, 0.3  # d = scale / z + shift (affine-invariant disparity)
    d = scale / z + shift
    fit = fit_scale(d, z * (1 + 0.005 * rng.standard_normal(200)), model="affine-disparity")
    depth = apply_scale(d, fit.A, fit.B, model="affine-disparity")
    assert np.median(np.abs(depth - z) / z) < 0.01


def test_flags_few_points_and_bad_fit():
    d, z = _points(1.0, 0.0, n=8)
    assert "few_points" in fit_scale(d, z, min_points=20).flags
    rng = np.random.default_rng(2)
    garbage = fit_scale(rng.uniform(0.1, 1, 200), rng.uniform(1, 100, 200))
    assert "bad_fit" in garbage.flags and not garbage.ok
    empty = fit_scale(np.zeros(0), np.zeros(0))
    assert np.isnan(empty.A) and "few_points" in empty.flags


def test_apply_scale_and_normalisation():
    d = np.array([[0.0, 0.5], [1.0, -1.0]])
    depth = apply_scale(d, 2.0, 1.0)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, [[0.0, 5.0], [3.0, 0.0]])  # d = 0 → inf → invalid; negative → invalid
    raw = np.array([[2.0, 4.0], [6.0, 100.0]])
    valid = np.array([[True, True], [True, False]])
    normalised = normalise_disparity(raw, valid)
    np.testing.assert_allclose(normalised[valid], [0.0, 0.5, 1.0])
