"""``--auto-k1``: the radial lens of the self-calibration (re-undistorted rounds, refusal, two passes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arthrosplat.camera import Camera

from helpers.calibration_problem import K_TRUE, calibration_problem, slam_result_of
from helpers.stereo_scenes import make_texture

CAMERA = Camera(384, 320, K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2])


def test_a_round_on_frames_undistorted_with_a_wrong_k1_refines_towards_the_true_one():
    """A round's SLAM sees the frames undistorted with its candidate ``k1`` (-0.04 here, the truth
    -0.12): its map's observations are the distorted tracks undistorted with that candidate. Mapped
    back into the distorted image (``distort_pixels``, exact) they are the tracks again, and the
    refinement with ``k1`` free from the candidate finds the true ``k1`` and focal length within 3σ;
    a refinement that held the candidate's lens would stay > 10σ off in focal length."""
    from arthrosplat.slam.autocalib import refine_lens
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.lens import distort_pixels, with_k1

    truth, candidate = -0.12, -0.04
    K0, T0, P0, obs_kf, obs_pt, tracks, fixed = calibration_problem(3, k1=truth, noise_px=0.2)
    start = Camera(384, 320, K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    seen = with_k1(start, candidate).undistort_pixels(tracks, start.K)  # what the round's SLAM tracked
    assert np.abs(seen - tracks).max() > 2.0  # the candidate's undistortion moves the rim by pixels
    back = distort_pixels(seen, start, candidate)
    np.testing.assert_allclose(back, tracks, atol=1e-6)
    conf = SlamConfig(huber_px=3.0)
    slam = slam_result_of(T0, P0, obs_kf, obs_pt, seen)
    fit = refine_lens(slam, start, conf, obs_uv=back, k1=candidate, refine_k1=True)
    assert fit.sigma_k1 is not None and 0 < fit.sigma_k1 < 0.01
    assert abs(fit.k1 - truth) < 3 * fit.sigma_k1
    assert abs(fit.fx - K_TRUE[0, 0]) < 3 * fit.sigma_fx
    held = refine_lens(slam, start, conf, obs_uv=back, k1=candidate)
    assert held.sigma_k1 is None and abs(held.fx - K_TRUE[0, 0]) > 10 * held.sigma_fx


def test_undistort_frames_is_ingests_undistortion_and_inverts_the_lens():
    """The rounds undistort the working frames with ingest's own rectifier: an image rendered
    through a lens with ``k1`` -0.15 comes back as the pinhole image (within the interpolation's
    error inside the field of view), the mask grows with the barrel lens, and no lens means no remap."""
    import cv2

    from arthrosplat.ingest.rectify import Rectifier
    from arthrosplat.slam.lens import undistort_frames, with_k1

    pinhole_image = (make_texture(5, 384)[:320] * 255).astype(np.uint8)
    pinhole_image = np.repeat(cv2.GaussianBlur(pinhole_image, (0, 0), 1.5)[..., None], 3, axis=2)
    lens = with_k1(CAMERA, -0.15)
    v, u = np.mgrid[0:320, 0:384] + 0.5
    where = lens.undistort_pixels(np.stack([u.ravel(), v.ravel()], axis=1), CAMERA.K) - 0.5
    map_x, map_y = (where[:, i].reshape(320, 384).astype(np.float32) for i in (0, 1))
    distorted = cv2.remap(pinhole_image, map_x, map_y, cv2.INTER_CUBIC)
    mask = np.hypot(u - 192, v - 160) < 130
    frames = undistort_frames(distorted[None], mask, None, lens)
    assert not frames.camera.has_distortion and frames.camera.fx == CAMERA.fx
    inner = np.hypot(u - 192, v - 160) < 110
    error = np.abs(frames.images[0].astype(float) - pinhole_image.astype(float))[inner]
    assert np.median(error) < 3.0
    assert frames.mask.sum() > mask.sum()  # barrel: the rim moves outwards
    ingest = Rectifier.build(lens, 0, True)
    np.testing.assert_array_equal(frames.images[0], ingest.apply(distorted))
    batch = distorted[None]
    assert undistort_frames(batch, mask, None, CAMERA).images is batch  # a pinhole: the frames as they are


def test_k1_whose_sigma_moves_the_rim_by_more_than_half_a_pixel_is_refused():
    """The threshold is a displacement at the field stop's rim: ``σ_k1 · R³ / f²`` above
    ``AUTO_MAX_SIGMA_K1_RIM_PX`` (0.5 px) is refused in one line that names k1 and that
    displacement, below it the estimate stands. Tracks only near the centre (within a third of
    the field stop) leave ``k1`` that free; the same tracks over the whole field determine it."""
    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.slam.autocalib import AUTO_MAX_SIGMA_K1_RIM_PX, LensFit, _refuse_undetermined, refine_lens
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.slam.lens import rim_displacement_px

    assert AUTO_MAX_SIGMA_K1_RIM_PX == 0.5
    radius = 150.0  # 0.01 in k1 moves this rim by 0.375 px through f = 300 px
    _refuse_undetermined(LensFit(300.0, 0.5, -0.1, 0.0133), radius)  # 0.499 px: kept
    with pytest.raises(ArthrosplatError, match=r"does not determine k1 .* moves the field stop's rim by ± 0.51 px"):
        _refuse_undetermined(LensFit(300.0, 0.5, -0.1, 0.0136), radius)
    K0, T0, P0, obs_kf, obs_pt, tracks, fixed = calibration_problem(5, k1=-0.1, noise_px=0.3)
    start = Camera(384, 320, K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    central = np.hypot(*(tracks - K_TRUE[:2, 2]).T) < radius / 3
    keep_pt = np.flatnonzero(np.bincount(obs_pt[central], minlength=len(P0)) == np.bincount(obs_pt))
    rows = np.isin(obs_pt, keep_pt)
    assert rows.sum() > 200
    conf = SlamConfig(huber_px=3.0)
    fit = refine_lens(slam_result_of(T0, P0, obs_kf[rows], obs_pt[rows], tracks[rows]), start, conf, refine_k1=True)
    assert abs(rim_displacement_px(fit.sigma_k1, fit.fx, radius)) > AUTO_MAX_SIGMA_K1_RIM_PX
    whole = refine_lens(slam_result_of(T0, P0, obs_kf, obs_pt, tracks), start, conf, refine_k1=True)
    _refuse_undetermined(whole, radius)  # determined: no refusal
    assert abs(whole.k1 + 0.1) < 3 * whole.sigma_k1


def test_auto_k1_without_camera_auto_is_refused_in_one_line(tmp_path, capsys):
    from arthrosplat.cli import main as cli_main

    camera = tmp_path / "camera.json"
    CAMERA.save(camera)
    (tmp_path / "frames").mkdir()
    for command in ("slam", "reconstruct"):
        code = cli_main(
            [command, str(tmp_path / "frames"), "--camera", str(camera), "--auto-k1", "--out", str(tmp_path / command)]
        )
        err = capsys.readouterr().err.strip()
        assert code == 2
        assert "--auto-k1 needs --camera auto" in err and len(err.splitlines()) == 1
        assert not (tmp_path / command).exists()


def test_a_manifest_auto_k1_key_adds_auto_k1_to_that_sequence_only(tmp_path):
    """A batch manifest mirrors ``camera: auto`` with ``auto_k1: true`` (CSV column or JSON key):
    that sequence's ``reconstruct`` gets ``--auto-k1``; ``auto_k1`` with another camera is refused."""
    from arthrosplat.batch.core import BatchOptions, reconstruct_argv
    from arthrosplat.batch.manifest import load_sequences
    from arthrosplat.errors import ArthrosplatError

    (tmp_path / "a.mp4").write_bytes(b"")
    (tmp_path / "b.mp4").write_bytes(b"")
    manifest = tmp_path / "m.csv"
    manifest.write_text("name,input,camera,auto_k1\na,a.mp4,auto,true\nb,b.mp4,auto,\n")
    first, second = load_sequences(manifest)
    assert (first.auto_k1, second.auto_k1) == (True, False)
    options = BatchOptions(reconstruct_options=("--iterations", "10"))
    assert reconstruct_argv(first, tmp_path / "root", options)[-4:] == ["auto", "--auto-k1", "--iterations", "10"]
    assert "--auto-k1" not in reconstruct_argv(second, tmp_path / "root", options)
    as_json = tmp_path / "m.json"
    as_json.write_text(json.dumps([{"name": "a", "input": "a.mp4", "camera": "auto", "auto_k1": True}]))
    assert load_sequences(as_json)[0].auto_k1 is True
    as_json.write_text(json.dumps([{"name": "a", "input": "a.mp4", "camera": "cam.json", "auto_k1": True}]))
    with pytest.raises(ArthrosplatError, match="auto_k1 needs camera auto"):
        load_sequences(as_json)


@pytest.fixture(scope="module")
def auto_k1_run(tmp_path_factory):
    """``reconstruct --camera auto --auto-k1`` on a 40-frame 288x240 phantom seen through a barrel
    lens (``k1`` -0.15: the field stop's rim moves ~13 px), with a short training."""
    from arthrosplat.depth.config import DepthConfig
    from arthrosplat.ingest.config import IngestConfig
    from arthrosplat.phantom import PhantomConfig, generate
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.run import RunPaths
    from arthrosplat.slam.config import SlamConfig
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.strategy import DensifyStrategy

    root = tmp_path_factory.mktemp("auto-k1")
    generate(root / "phantom", PhantomConfig(frames=40, width=288, height=240, distortion=(-0.15, 0.0, 0.0, 0.0)))
    confs = (
        IngestConfig(input=str(root / "phantom" / "frames"), camera="auto", long_side=0),
        SlamConfig(auto_k1=True),
        DepthConfig(estimator="stereo"),
        TrainConfig(iterations=10, init_points=500, eval_frames=2, densify=DensifyStrategy(max_gaussians=1000)),
    )
    paths = RunPaths(root / "run")
    summary = reconstruct(*confs, paths)
    return root, paths, confs, summary


@pytest.mark.slow
def test_reconstruct_auto_k1_recovers_the_lens_and_undistorts_the_frames_for_every_later_stage(auto_k1_run):
    from arthrosplat.pipeline import reconstruct
    from arthrosplat.run import STAGES, stage_problem

    root, paths, confs, summary = auto_k1_run
    truth = Camera.load(root / "phantom" / "camera.json")
    intrinsics = json.loads(paths.slam_summary.read_text())["intrinsics"]
    assert intrinsics["source"] == "auto" and intrinsics["held"] is True  # the second pass held the first's
    assert abs(intrinsics["k1"] - truth.distortion[0]) < 3 * intrinsics["sigma_k1_total"]
    assert intrinsics["sigma_k1_total_rim_px"] < 0.5
    assert abs(intrinsics["fx"] - truth.fx) < 3 * intrinsics["sigma_f_total"]
    native = Camera.load(paths.native_camera)  # the reusable calibration: the lens included
    assert native.distortion[0] == intrinsics["k1"] and native.fx == intrinsics["fx"]
    working = Camera.load(paths.camera)  # what frames/ are in: undistorted, the same K
    assert not working.has_distortion and working.fx == intrinsics["fx"]
    frames = json.loads(paths.frames_index.read_text())
    assert frames["working"]["undistorted"] and frames["intrinsics"]["estimate"]["k1"] == intrinsics["k1"]
    assert all(stage_problem(paths, stage) is None for stage in STAGES)
    assert summary["gaussians"] > 0
    assert summary["camera"] == {key: intrinsics[key] for key in summary["camera"] if key != "source"} | {
        "source": "auto"
    }
    assert set(summary["camera"]) >= {"fx", "sigma_f_total", "k1", "sigma_k1_total", "k1_rim_px"}
    again = reconstruct(*confs, paths)  # resumed: the second pass is kept, the first not redone
    assert again["seconds_this_call"]["total"] < 10
    assert json.loads(paths.slam_summary.read_text())["intrinsics"] == intrinsics
