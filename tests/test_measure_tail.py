"""The evaluation's tail statistics of the random-pairs protocol, against numpy on fixed arrays."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.evaluate.align import Similarity
from arthrosplat.evaluate.measurement import MeasurementResult, compare_pairs


def test_tail_statistics_against_numpy():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2.0, 20.0, 300)
    error = np.concatenate([rng.normal(0.0, 0.5, 270), rng.normal(-6.0, 2.0, 30)])
    depth = rng.uniform(10.0, 55.0, 300)
    result = MeasurementResult(gt, gt + error, np.zeros(600), requested=320, refused=12, far_depth=depth)
    s = result.summary()
    e = np.abs(error)
    assert s["measure_err_mm_p95"] == pytest.approx(np.percentile(e, 95))
    assert s["measure_share_over_2mm"] == pytest.approx(np.count_nonzero(e > 2) / 300)
    assert s["measure_share_over_3mm"] == pytest.approx(np.count_nonzero(e > 3) / 300)
    assert s["measure_refused_share"] == pytest.approx(12 / 312)
    assert s["measure_pairs"] == 300 and s["measure_pairs_refused"] == 12
    band = (depth >= 30) & (depth < 40)
    assert s["measure_pairs_depth_30_40"] == np.count_nonzero(band)
    assert s["measure_err_mm_mean_depth_30_40"] == pytest.approx(np.mean(e[band]))
    assert s["measure_err_mm_median_depth_30_40"] == pytest.approx(np.median(e[band]))
    assert s["measure_signed_err_mm_mean_depth_30_40"] == pytest.approx(np.mean(error[band]))
    assert s["measure_share_over_3mm_depth_30_40"] == pytest.approx(np.mean(e[band] > 3))
    far = depth >= 40
    assert s["measure_pairs_depth_40_60"] == np.count_nonzero(far)
    assert "measure_pairs_depth_0_15" in s and "measure_pairs_depth_60_up" not in s  # empty band left out


def test_refusals_are_counted_only_where_the_gt_has_a_surface():
    g1 = np.array([[0.0, 0, 10], [0, 0, 10], [np.nan] * 3, [0, 0, 10]])
    g2 = g1 + [3.0, 0, 0]
    p1, p2 = g1.copy(), g2.copy()
    p1[1] = np.nan       # refused by our side
    p1[2] = [0, 0, 10]   # GT missed: not a refusal
    p2[2] = [3, 0, 10]
    result = compare_pairs(g1, g2, p1, p2, Similarity(1.0, np.eye(3), np.zeros(3)), np.array([10.0, 10, 10, 10]))
    assert result.refused == 1 and len(result.gt) == 2 and result.requested == 4
    assert len(result.far_depth) == 2
