"""Reliability checks, snapping and the calibrated σ of picks (``arthrosplat.ar.uncertainty``), on
analytic arrays and on the synthetic ligament run (a patch at z = 4.5 in front of a floor at z = 6)."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.ar.uncertainty import (
    ReliabilitySettings,
    SigmaModel,
    alignment_scale_variance,
    coverage,
    fit_variance_coefficients,
    negative_log_likelihood,
    pair_design,
    pick_features,
    reliable_pixels,
    snap_offsets,
    view_disagreement,
    window_range,
)

from helpers.ar_runs import AR_CAMERA as CAMERA
from helpers.ar_runs import ligament_scene, make_run, scene_poses


def test_window_range_against_hand_computation():
    depth = np.full((1, 5, 5), 2.0)
    depth[0, :, 3:] = 3.0
    span = window_range(depth, 1)
    # Centre (2, 2): its 3×3 window holds 2s and 3s: (3 − 2) / median 2.
    assert span[0, 2, 2] == pytest.approx(0.5)
    assert span[0, 2, 1] == 0.0
    assert np.isinf(span[0, 0, 0])  # the window leaves the crop
    depth[0, 1, 1] = np.nan  # a hole in the window is left out
    depth[0, 1, 3] = 4.0
    assert window_range(depth, 1)[0, 2, 2] == pytest.approx((4.0 - 2.0) / np.nanmedian(depth[0, 1:4, 1:4]))
    depth[0] = np.nan
    assert np.isinf(window_range(depth, 1)[0, 2, 2])  # no surface at all


def test_snap_to_the_nearest_reliable_pixel():
    reliable = np.zeros((3, 7, 7), dtype=bool)
    reliable[0, 3, 5] = True           # 2 px right
    reliable[0, 0, 3] = True           # 3 px up: farther
    reliable[1, 3, 3] = True           # the centre itself
    offsets = snap_offsets(reliable, 3.0)
    assert offsets[0].tolist() == [2.0, 0.0]
    assert offsets[1].tolist() == [0.0, 0.0]
    assert np.isnan(offsets[2]).all()
    assert np.isnan(snap_offsets(reliable[:1] & False, 3.0)).all()


def test_view_disagreement_against_hand_computation():
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    pose = np.eye(4)
    depths = np.full((2, 80, 100), 10.0)
    depths[1] = 8.0
    point = np.array([[0.0, 0.0, 9.0]])
    disagreement, free_space = view_disagreement(point, np.stack([pose, pose]), K, depths)
    # View 0: (9 − 10) / 10 = −0.1 (in front: free-space violation 0.1); view 1: +0.125 (occluded).
    assert disagreement[0] == pytest.approx(np.median([0.1, 0.125]))
    assert free_space[0] == pytest.approx(np.median([0.1, 0.0]))
    far = view_disagreement(np.array([[100.0, 0.0, 1.0]]), pose[None], K, depths[:1])
    assert np.isnan(far[0][0]) and np.isnan(far[1][0])  # outside the image: no evidence


def test_sigma_fit_closed_form_with_one_column():
    rng = np.random.default_rng(1)
    a = rng.uniform(0.5, 2.0, 400)
    e = rng.normal(0.0, 1.0, 400) * np.sqrt(3.0 * a)
    c = fit_variance_coefficients(a[:, None], e)
    # One column: σ² = c·a, and the likelihood's maximum is c = mean(e² / a).
    assert c[0] == pytest.approx(np.mean(e**2 / a), rel=1e-4)


def test_sigma_fit_recovers_coefficients_and_calibrates():
    rng = np.random.default_rng(2)
    n = 20000
    design = np.stack([np.ones(n), rng.uniform(0, 4, n) ** 2, rng.uniform(0, 1, n)], axis=1)
    truth = np.array([0.04, 0.3, 0.5])
    sigma = np.sqrt(design @ truth)
    errors = rng.normal(size=n) * sigma
    fitted = fit_variance_coefficients(design, errors)
    assert np.allclose(fitted, truth, rtol=0.1)
    assert negative_log_likelihood(fitted, design, errors) <= negative_log_likelihood(truth, design, errors)
    cover = coverage(errors, np.sqrt(design @ fitted), np.array([1.0, 2.0]))
    assert cover[0] == pytest.approx(0.683, abs=0.01) and cover[1] == pytest.approx(0.954, abs=0.01)


def test_sigma_fit_with_a_known_variance_offset_recovers_the_rest():
    """A known part of each variance (the run's own scale variance times L²) is left out of the
    fitted coefficients: the fit returns the other part's, and without the offset it would not."""
    rng = np.random.default_rng(3)
    n = 20000
    design = np.stack([np.ones(n), rng.uniform(0, 1, n)], axis=1)
    truth = np.array([0.05, 0.2])
    offset = rng.uniform(0.0, 2.0, n)
    errors = rng.normal(size=n) * np.sqrt(design @ truth + offset)
    fitted = fit_variance_coefficients(design, errors, offset=offset)
    assert np.allclose(fitted, truth, rtol=0.15)
    assert not np.allclose(fit_variance_coefficients(design, errors), truth, rtol=0.5)


def test_coverage_against_numpy():
    e = np.array([0.1, -0.5, 1.0, 2.5, -3.0])
    s = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    assert coverage(e, s, np.array([0.5, 1.0, 3.0])).tolist() == [0.4, 0.6, 1.0]


def test_pair_design_matches_propagation():
    from arthrosplat.ar.measure import euclidean_with_sigma

    rng = np.random.default_rng(3)
    p1, p2 = rng.normal(size=(5, 3)) + [0, 0, 5], rng.normal(size=(5, 3)) + [0, 0, 7]
    r1, r2 = p1 / np.linalg.norm(p1, axis=1, keepdims=True), p2 / np.linalg.norm(p2, axis=1, keepdims=True)
    t1, t2 = np.linalg.norm(p1, axis=1), np.linalg.norm(p2, axis=1)
    f1, f2 = (pick_features(rng.uniform(0, 0.05, 5), rng.uniform(0, 0.1, 5), rng.uniform(0, 0.2, 5),
                            rng.uniform(0.3, 1, 5), np.full(5, 100.0), rng.uniform(0.5, 2, 5)) for _ in range(2))
    model = SigmaModel((1e-4, 0.5, 0.2, 0.3, 2.0, 1e-3), 2e-5, 1e-4)
    a1, l1 = model.relative_sigmas(f1)
    a2, l2 = model.relative_sigmas(f2)
    d, sigma = euclidean_with_sigma(p1, p2, r1, r2, a1 * t1, a2 * t2, l1 * t1, l2 * t2)
    u = (p2 - p1) / np.linalg.norm(p2 - p1, axis=1, keepdims=True)
    design = pair_design(u, u, r1, r2, t1, t2, f1, f2, d)
    assert np.allclose(np.sqrt(design @ model.coefficients), model.length_sigma(sigma, d), rtol=1e-12)
    # The scale term alone: σ = √c_scale · d.
    assert model.length_sigma(np.zeros(5), d) == pytest.approx(1e-2 * d)


def test_reliable_pixels_refuse_translucent_and_excluded():
    settings = ReliabilitySettings()
    depth = np.full((1, 11, 11), 5.0)
    alpha = np.ones((1, 11, 11))
    alpha[0, 5, 6] = 0.7
    exclude = np.zeros((1, 11, 11), dtype=bool)
    exclude[0, 5, 4] = True
    ok = reliable_pixels(depth, alpha, settings, exclude)
    assert ok[0, 5, 5] and not ok[0, 5, 6] and not ok[0, 5, 4] and not ok[0, 0, 0]


# ---------------------------------------------------------------------------------------------
# On the synthetic run


@pytest.fixture(scope="module")
def ligament(tmp_path_factory):
    from arthrosplat.ar.model import render_depth
    from arthrosplat.ar.session import ArRun

    model, _ = ligament_scene()
    poses = scene_poses()
    paths = make_run(tmp_path_factory.mktemp("unc") / "run", model, poses)
    depth, alpha = render_depth(model, poses[0], CAMERA.K, CAMERA.width, CAMERA.height)
    return ArRun(paths), depth, alpha


def _input(col: float, row: float) -> list[float]:
    """Working pixel (col, row) index → input pixel centre (the run's input is twice the working size)."""
    return [2.0 * (col + 0.5), 2.0 * (row + 0.5)]


def test_pick_on_a_flat_patch_is_answered_with_a_small_sigma(ligament):
    session, depth, _ = ligament
    picks = session.pick_checked(0, np.array([_input(48, 40)]))
    assert picks.code == [None] and np.isnan(picks.snapped).all()
    z_true = 4.5 if depth[40, 48] < 5 else 6.0
    assert picks.points[0, 2] == pytest.approx(z_true, rel=2e-3)
    f = picks.features[0]
    assert f[1] < 1e-2 and f[3] < 1e-2  # spread and edge
    # Small σ: within 10 % of what the model gives a perfect flat pick at that depth (the constant and
    # depth terms only; spread, views, edge and angle add nothing).
    c = session.reliability.sigma_model.along
    far = picks.features[0, 5]
    floor = np.sqrt(c[0] + c[5] * far**2) * picks.distance[0]
    # The point's depth over the frame's median rendered depth (camera 0 looks along ~+z from z = 0).
    z_cam = (np.linalg.inv(scene_poses()[0]) @ np.append(picks.points[0], 1.0))[2]
    assert far == pytest.approx(z_cam / np.nanmedian(depth), rel=1e-3)
    assert picks.sigma_along[0] <= 1.1 * floor + 1e-9


def test_pick_straddling_a_depth_edge_is_refused_or_snapped(ligament):
    session, depth, _ = ligament
    row = depth[40]
    col = int(np.nonzero(np.abs(np.diff(row)) > 0.5)[0][0]) + 1  # the first pixel past the jump
    picks = session.pick_checked(0, np.array([_input(col, 40)]))
    if picks.code[0] is None:
        assert np.isfinite(picks.snapped[0]).all() and np.hypot(*picks.snapped[0]) <= 3.0
        assert picks.snap_code[0] == "edge"
        # Snapped onto one surface, not between them.
        assert min(abs(picks.points[0, 2] - 4.5), abs(picks.points[0, 2] - 6.0)) < 0.02
    else:
        assert picks.code[0] == "edge"
    record = session.measure(0, np.array([_input(col, 40)]), np.array([_input(48, 40)]), geodesic=False)[0]
    assert ("snapped" in record) != ("error" in record)
    if "error" in record:
        assert record["euclidean"] is None and "depth discontinuity" in record["reason"]


def test_pick_on_a_hole_is_refused(ligament):
    session, _, alpha = ligament
    picks = session.pick_checked(0, np.array([_input(0, 0)]))
    assert alpha[:4, :4].max() < 0.5
    assert picks.code == ["hole"] and np.isnan(picks.points).all()
    record = session.measure(0, np.array([_input(0, 0)]), np.array([_input(48, 40)]), geodesic=False)[0]
    assert set(record) >= {"error", "reason"} and record["euclidean"] is None
    assert record["refusal"] == {"from": "hole"}


def test_a_floater_of_one_view_gives_way_to_the_surface_the_views_agree_on(tmp_path):
    """A translucent sheet (alpha ≈ 0.6) in front of the floor owns camera 0's pixel by the weighted
    median; the nearby view renders a blend of sheet and floor there (expected depth ≈ 4.7, the sheet
    at 4), so the pick is not answered on the sheet: moved to a layer the view agrees on, or refused."""
    from arthrosplat.ar.session import ArRun

    from helpers.ar_runs import combine, plane_gaussians

    poses = scene_poses()
    floor = plane_gaussians(6.0, 3.0, 0.1, (0.6, 0.6, 0.6))
    centre = poses[0][:3, 3] + (4.0 / poses[0][2, 2]) * poses[0][:3, 2]  # camera 0's axis at z = 4
    sheet = plane_gaussians(4.0, 0.5, 0.04, (0.9, 0.9, 0.2), opacity=0.15, centre=tuple(centre[:2]))
    paths = make_run(tmp_path / "run", combine(floor, sheet), poses)
    session = ArRun(paths)
    raw = session.pick(0, np.array([_input(48, 40)]))
    assert raw.points[0, 2] == pytest.approx(4.0, abs=0.05)  # without the check: on the sheet
    picks = session.pick_checked(0, np.array([_input(48, 40)]))
    if picks.code[0] is None:
        assert picks.relayered[0] and picks.points[0, 2] == pytest.approx(6.0, rel=0.01)
    else:
        assert picks.code[0] == "views"


def test_alignment_scale_variance_is_the_squared_log_ratio_of_the_two_scales():
    record = {"scale": 2.27, "checks": {"scale_expected_depth": 2.96}}
    assert alignment_scale_variance(record) == pytest.approx(np.log(2.27 / 2.96) ** 2, rel=1e-12)
    # Symmetric in the two estimates; zero when they agree; None without the depth-implied one.
    assert alignment_scale_variance({"scale": 2.96, "checks": {"scale_expected_depth": 2.27}}) == pytest.approx(
        alignment_scale_variance(record), rel=1e-12
    )
    assert alignment_scale_variance({"scale": 1.5, "checks": {"scale_expected_depth": 1.5}}) == 0.0
    assert alignment_scale_variance({"scale": 1.5, "checks": {}}) is None
    assert alignment_scale_variance({"scale": 1.5, "checks": {"scale_expected_depth": None}}) is None
    assert alignment_scale_variance({"scale": -1.0, "checks": {"scale_expected_depth": 1.0}}) is None


@pytest.mark.parametrize("where", ["alignment.json", "metrics.json"])
def test_an_evaluation_scale_puts_its_own_uncertainty_into_the_length_sigma(tmp_path, where):
    """A length measured at the evaluation's scale carries c_scale plus the alignment's own scale
    variance: two scale estimates 30 % apart widen its σ by exactly that term."""
    import json

    from arthrosplat.ar.session import ArRun

    model, _ = ligament_scene()
    paths = make_run(tmp_path / "run", model, scene_poses())
    a, b = (40.0, 60.0), (150.0, 100.0)
    before = ArRun(paths).measure(0, [a], [b])[0]
    paths.eval_dir.mkdir(parents=True, exist_ok=True)
    alignment = {"scale": 3.0, "rotation": np.eye(3).tolist(), "translation": [0, 0, 0]}
    if where == "alignment.json":
        record = {**alignment, "checks": {"scale_expected_depth": 3.9, "flags": []}}
        (paths.eval_dir / "alignment.json").write_text(json.dumps(record))
    else:
        record = {"alignment": alignment, "scale_expected_depth": 3.9}
        (paths.eval_dir / "metrics.json").write_text(json.dumps(record))
    session = ArRun(paths)
    after = session.measure(0, [a], [b])[0]
    assert after["scale_source"] == "evaluate" and after["unit"] == "mm"
    length = before["euclidean"]
    c_scale = session.reliability.sigma_model.scale
    points_part = before["euclidean_sigma"] ** 2 - c_scale * length**2
    own = np.log(3.0 / 3.9) ** 2
    expected = 3.0 * np.sqrt(points_part + (c_scale + own) * length**2)
    assert after["euclidean_sigma"] == pytest.approx(expected, rel=1e-9)
    assert after["euclidean_sigma"] > 3.0 * before["euclidean_sigma"] * 1.05
