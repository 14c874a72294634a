"""``--camera auto``: focal self-calibration in bundle adjustment, and its refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthrosplat.camera import Camera
from arthrosplat.geometry import make_pose
from arthrosplat.slam.bundle_intrinsics import bundle_adjust_intrinsics

from helpers.calibration_problem import K_TRUE, calibration_problem, slam_result_of
from helpers.scope_frames import DISC, scope_frames, write_folder
from helpers.stereo_scenes import make_texture, render_plane


def test_focal_refinement_recovers_the_focal_from_20_percent_off_with_an_honest_sigma():
    errors, sigmas = [], []
    for seed in range(6):
        K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = calibration_problem(seed)
        result = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
        assert abs(result.fx / K_TRUE[0, 0] - 1) < 0.005
        assert result.fy == pytest.approx(result.fx)  # square pixels stay square
        assert result.bundle.final_rms_px < 0.3 * np.sqrt(2) * 1.05  # at the noise floor
        assert result.residual_sigma_px == pytest.approx(0.3, rel=0.1)
        errors.append(result.fx - K_TRUE[0, 0])
        sigmas.append(result.sigma_fx)
    # σ is what the estimates scatter by: their RMS error within a factor of two of the mean σ.
    spread = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.5 < spread / np.mean(sigmas) < 2.0


def test_focal_and_k1_refinement_recovers_both():
    K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = calibration_problem(11, k1=-0.1)
    held = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
    freed = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0, refine_k1=True)
    assert freed.sigma_k1 is not None and held.sigma_k1 is None
    assert abs(freed.k1 + 0.1) < 3 * freed.sigma_k1
    assert abs(freed.fx - K_TRUE[0, 0]) < 3 * freed.sigma_fx
    assert freed.bundle.final_rms_px < held.bundle.final_rms_px  # the lens model explains what a pinhole cannot


def test_a_pure_rotation_is_refused_not_guessed():
    """A scope turning about its own centre gives no parallax: the map a candidate initialises
    from tracking noise leaves the focal length uncertain by far more than the 2 % threshold, so
    ``--camera auto`` refuses with one line naming the motion instead of returning a guess."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.ingest.stage import provisional_camera
    from arthrosplat.slam.autocalib import self_calibrate
    from arthrosplat.slam.config import SlamConfig

    camera = Camera(192, 160, 150.0, 150.0, 96.0, 80.0)
    texture = make_texture()
    frames = []
    for i in range(24):  # 0.8° a frame about a tilted axis through the camera centre
        R = Rotation.from_rotvec(np.radians(0.8 * i) * np.array([0.6, 0.8, 0.0])).as_matrix()
        frames.append(
            render_plane(camera, make_pose(R, np.zeros(3)), np.array([0.0, 0.0, 30.0]), [0.2, 0.1, -1.0], texture)[0]
        )
    images = np.stack(frames)
    mask = np.ones((160, 192), dtype=bool)
    with pytest.raises(ArthrosplatError, match="does not determine the focal length .*pure rotation"):
        self_calibrate(np.arange(len(images)), images, mask, provisional_camera(192, 160), SlamConfig())


@pytest.fixture(scope="module")
def auto_run(tmp_path_factory):
    """``slam --camera auto`` on a 64-frame 384x320 phantom of the clinical motion mix (at 192x160
    the tracks' noise leaves the focal length 2 % uncertain, which is refused)."""
    from arthrosplat.cli import main as cli_main
    from arthrosplat.phantom import PhantomConfig, generate

    phantom = tmp_path_factory.mktemp("auto") / "common"
    generate(phantom, PhantomConfig(frames=64, width=384, height=320, motion="common", seed=0))
    run = phantom.parent / "run"
    code = cli_main(["-q", "slam", str(phantom / "frames"), "--camera", "auto", "--long-side", "0", "--out", str(run)])
    assert code == 0
    return phantom, run


@pytest.mark.slow
def test_slam_camera_auto_recovers_the_phantom_focal_and_every_artefact_agrees(auto_run):
    import pycolmap

    from arthrosplat.run import RunPaths, stage_problem

    phantom, run = auto_run
    paths = RunPaths(run)
    truth = Camera.load(phantom / "camera.json")
    camera = Camera.load(paths.camera)
    intrinsics = json.loads(paths.slam_summary.read_text())["intrinsics"]
    assert intrinsics["source"] == "auto"
    assert abs(camera.fx / truth.fx - 1) < 0.03
    assert (camera.fx, camera.fy) == (intrinsics["fx"], intrinsics["fy"])
    assert 0 < intrinsics["sigma_f"] < 0.02 * camera.fx
    assert abs(camera.cx - truth.cx) < 1.0 and abs(camera.cy - truth.cy) < 1.0  # the field-stop centre
    model = pycolmap.Reconstruction(str(paths.sparse_dir))
    assert list(model.cameras[1].params) == pytest.approx([camera.fx, camera.fy, camera.cx, camera.cy])
    # camera.json is the slam stage's output (ingest wrote none): both records verify.
    assert stage_problem(paths, "ingest") is None and stage_problem(paths, "slam") is None
    assert "intrinsics" in json.loads(paths.frames_index.read_text())


@pytest.mark.slow
def test_camera_auto_refuses_before_removing_the_finished_records(auto_run, monkeypatch):
    """A refusal of the self-calibration (here forced) comes from the stage's prepare step: the
    finished slam record, its camera.json and sparse map stay as they were."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.run import RunPaths, stage_problem
    from arthrosplat.slam import stage as slam_stage
    from arthrosplat.slam.config import SlamConfig

    paths = RunPaths(auto_run[1])
    before = {p: p.read_bytes() for p in (paths.camera, paths.stage_record("slam"), paths.trajectory)}

    def undetermined(*args, **kwargs):
        raise ArthrosplatError("--camera auto: the motion does not determine the focal length")

    monkeypatch.setattr(slam_stage, "self_calibrate", undetermined)
    with pytest.raises(ArthrosplatError, match="does not determine"):
        slam_stage.main(SlamConfig(), paths, force=True)
    assert {p: p.read_bytes() for p in before} == before
    assert stage_problem(paths, "slam") is None


def test_ingest_camera_auto_records_a_provisional_camera_at_the_field_stop(tmp_path):
    """``ingest --camera auto``: no calibration file is read or written; ``frames.json`` holds the
    provisional camera, principal point at the detected field stop's centre, 90° across it."""
    from arthrosplat.cli import main as cli_main
    from arthrosplat.run import RunPaths, stage_problem

    folder = write_folder(tmp_path / "images", scope_frames(8))
    run = tmp_path / "run"
    assert cli_main(["-q", "ingest", str(folder), "--camera", "auto", "--long-side", "0", "--out", str(run)]) == 0
    paths = RunPaths(run)
    assert not paths.camera.exists()  # the slam stage writes the self-calibrated one
    provisional = Camera.from_dict(json.loads(paths.frames_index.read_text())["intrinsics"]["provisional"])
    assert abs(provisional.cx - DISC.cx) < 0.5 and abs(provisional.cy - DISC.cy) < 0.5
    assert provisional.fx == pytest.approx(DISC.radius, rel=0.02)  # tan(45°) = 1
    assert stage_problem(paths, "ingest") is None


def test_a_manifest_camera_auto_is_kept_not_made_a_path(tmp_path):
    from arthrosplat.batch.manifest import load_sequences

    (tmp_path / "list.csv").write_text("name, input, camera\nknee1, one.mp4, auto\nknee2, two.mp4, cams/two.json\n")
    first, second = load_sequences(tmp_path / "list.csv")
    assert first.camera == "auto"
    assert second.camera == str(tmp_path.resolve() / "cams/two.json")


def test_the_total_sigma_covers_a_focal_error_that_the_keyframes_share():
    """Tracks whose error is coherent within each view (here each view's observations magnified
    about the principal point by its own 1 % draw, as a tracker's viewpoint-dependent error) bias
    the focal length far beyond the pixel-noise σ; the jackknife over keyframe blocks sees that
    spread and covers the error (within 2.5σ) where ``sigma_f`` does not; ``sigma_f_total`` adds
    the coherent part common to all views (``AUTO_TRACKING_BIAS_SHARE``) in quadrature."""

    from arthrosplat.slam.autocalib import AUTO_TRACKING_BIAS_SHARE, AutoIntrinsics, jackknife_focal_sigma
    from arthrosplat.slam.config import SlamConfig

    camera = Camera(384, 320, K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2])
    noise_z, blocks_z = [], []
    for seed in range(4):
        K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = calibration_problem(seed, noise_px=0.1, n_points=200)
        magnification = 1.0 + np.random.default_rng(100 + seed).normal(scale=0.01, size=len(T0))
        centre = K_TRUE[:2, 2]
        obs_uv = centre + (obs_uv - centre) * magnification[obs_kf, None]
        fit = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
        slam = slam_result_of(fit.bundle.T_cam_world, fit.bundle.points, obs_kf, obs_pt, obs_uv)
        start = Camera(384, 320, fit.fx, fit.fy, camera.cx, camera.cy)
        blocks = jackknife_focal_sigma(slam, start, SlamConfig(huber_px=3.0))
        auto = AutoIntrinsics(start, fit.sigma_fx, blocks, 200.0, None, [], [])  # type: ignore[arg-type]
        error = abs(fit.fx - K_TRUE[0, 0])
        noise_z.append(error / fit.sigma_fx)
        blocks_z.append(error / max(fit.sigma_fx, blocks))
        expected = np.hypot(max(fit.sigma_fx, blocks), AUTO_TRACKING_BIAS_SHARE * fit.fx)
        assert auto.sigma_f_total == pytest.approx(expected)
        assert auto.record()["sigma_f_total"] == pytest.approx(auto.sigma_f_total)
    assert max(noise_z) > 3.0  # the pixel-noise σ alone does not cover this error
    assert max(blocks_z) < 2.5


def _two_keyframe_map(uv_first: np.ndarray, uv_second: np.ndarray):
    """A map of two keyframes (frames 0 and 5) that both observe every point once."""
    from arthrosplat.slam.sparse_map import SparseMap

    n = len(uv_first)
    return SparseMap(
        keyframe_indices=np.array([0, 5]),
        T_world_cam=np.stack([np.eye(4)] * 2),
        points=np.zeros((n, 3)),
        colors=np.zeros((n, 3), np.uint8),
        obs_point=np.tile(np.arange(n), 2),
        obs_keyframe=np.repeat([0, 1], n),
        obs_uv=np.concatenate([uv_first, uv_second]),
    )


def test_affine_remeasurement_follows_a_window_that_the_viewpoint_scaled_and_sheared():
    """Between keyframes far apart a point's window is scaled and sheared, not only moved: the
    tracker's translation leaves a fraction of a pixel that biased the focal length by 1-2 % on the
    phantom. The affine re-measurement against the point's first keyframe recovers the true
    position (to 0.05 px here) from 0.6 px off, and keeps the first keyframe's observation."""
    import cv2

    from arthrosplat.slam.remeasure import affine_remeasure

    first = (make_texture(3, 256) * 255).astype(np.float32)
    A = np.array([[1.08, 0.05], [-0.03, 0.95]])
    shift = np.array([6.3, -4.1])
    # continuous pixel frame (centres at +0.5): x2 = A x1 + shift; OpenCV's integer centres need
    # the offset folded into its translation
    cv_shift = A @ np.full(2, 0.5) + shift - 0.5
    second = cv2.warpAffine(first, np.hstack([A, cv_shift[:, None]]), (256, 256), flags=cv2.INTER_CUBIC)
    rng = np.random.default_rng(0)
    uv_first = rng.uniform(60, 190, size=(40, 2))
    truth = uv_first @ A.T + shift
    start = truth + rng.normal(scale=0.6, size=truth.shape)
    smap = _two_keyframe_map(uv_first, start)
    out = affine_remeasure(smap, {0: first, 5: second}, window=21)
    np.testing.assert_array_equal(out[:40], uv_first)
    assert np.median(np.linalg.norm(start - truth, axis=1)) > 0.5
    assert np.median(np.linalg.norm(out[40:] - truth, axis=1)) < 0.05


def test_focal_refinement_leaves_out_tracks_that_are_no_fixed_point():
    """A few tracks that slide over the views (a texture along an occluding contour) pull the focal
    length by several σ although the Huber loss bounds each; ``refine_focal`` drops the tracks beyond
    3 robust σ and refines again, which returns the true focal length within 3σ."""

    from arthrosplat.slam.autocalib import refine_focal
    from arthrosplat.slam.config import SlamConfig

    K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed = calibration_problem(4, noise_px=0.1, n_points=300)
    sliding = np.isin(obs_pt, np.arange(0, 300, 6))  # one track in six
    obs_uv = obs_uv + sliding[:, None] * np.array([0.8, 0.0]) * obs_kf[:, None]  # 0.8 px to the right each view
    plain = bundle_adjust_intrinsics(K0, T0, P0, obs_kf, obs_pt, obs_uv, fixed, huber_px=3.0)
    assert abs(plain.fx - K_TRUE[0, 0]) > 4 * plain.sigma_fx
    start = Camera(384, 320, K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    fx, sigma = refine_focal(slam_result_of(T0, P0, obs_kf, obs_pt, obs_uv), start, SlamConfig(huber_px=3.0))
    assert abs(fx - K_TRUE[0, 0]) < 3 * sigma


def test_the_committed_auto_figures_lie_within_their_total_sigma():
    """``benchmarks/results/calibration.json`` (the figures docs/slam.md quotes): every motion that
    self-calibrated has its focal error within 2 ``sigma_f_total`` and within the 2 % goal."""
    from pathlib import Path

    figures = json.loads((Path(__file__).parents[1] / "benchmarks/results/calibration.json").read_text())["auto"]
    calibrated = {name: m for name, m in figures["motions"].items() if "fx" in m["auto"]}
    assert calibrated
    for name, motion in calibrated.items():
        error = abs(motion["auto"]["fx"] - motion["true_fx"])
        assert error <= 2 * motion["auto"]["sigma_f_total"], name
        assert abs(motion["auto"]["focal_error_percent"]) <= figures["goals"]["focal_error_percent"], name


def test_a_focal_length_the_keyframe_blocks_disagree_on_is_refused():
    """The pixel-noise σ alone passes (0.1 %), but the blocks' spread (5 %, as an unmodelled lens
    gave on the phantom) makes ``sigma_f_total`` exceed ``AUTO_MAX_RELATIVE_SIGMA``: refused, with
    ``--auto-k1`` suggested; the same estimate with a small spread is accepted."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.slam.autocalib import AUTO_MAX_RELATIVE_SIGMA, AutoIntrinsics, _consistent

    camera = Camera(384, 320, 300.0, 300.0, 192.0, 160.0)

    def estimate(blocks_px: float) -> AutoIntrinsics:
        return AutoIntrinsics(camera, 0.3, blocks_px, 150.0, None, [], [(300.0, 300.0)])  # type: ignore[arg-type]

    _consistent(estimate(0.5 * AUTO_MAX_RELATIVE_SIGMA * 300.0), refine_k1=False)
    with pytest.raises(ArthrosplatError, match="disagree on the focal length.*--auto-k1"):
        _consistent(estimate(15.0), refine_k1=False)
    with pytest.raises(ArthrosplatError, match="disagree") as refused:
        _consistent(estimate(15.0), refine_k1=True)
    assert "--auto-k1" not in str(refused.value)
