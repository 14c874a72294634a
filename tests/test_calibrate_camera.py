"""``arthrosplat calibrate-camera``: synthetic board videos rendered exactly through known lenses.

The views are traced per pixel through the true lens (``arthrosplat.intrinsics.synthetic``), inside
a circular field stop, with blur and sensor noise; the goals of issue 29 are asserted: focal error
≤ 0.3 %, principal point within 1 px, RMS ≤ 0.3 px, for the pinhole (OpenCV distortion) and the
fisheye model.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.errors import ArthrosplatError
from arthrosplat.intrinsics.board import Board, parse_squares
from arthrosplat.intrinsics.core import (
    MAX_RMS_PX,
    MIN_FRAMES,
    View,
    _refuse_poor,
    calibrate_camera,
    intrinsic_sigma,
    rim_margin_px,
    select_views,
    usable_views,
)
from arthrosplat.intrinsics.synthetic import BoardRenderer, spread_poses
from arthrosplat.io import write_image

FOV_RADIUS = 230.0
PINHOLE = Camera(640, 480, 420.0, 421.0, 322.3, 238.9, (-0.28, 0.09, 0.001, -0.0005, -0.01), "opencv")
FISHEYE = Camera(640, 480, 260.0, 260.5, 322.3, 238.9, (0.05, -0.02, 0.004, -0.001), "fisheye")
CHARUCO = Board("charuco", 9, 7, 3.0, 2.2)


def render_folder(folder: Path, camera: Camera, board: Board, count: int, distance_mm: float, **pose_args) -> Path:
    """``count`` views of ``board`` through ``camera`` as PNGs in ``folder``."""
    renderer = BoardRenderer(camera, board, fov_radius=FOV_RADIUS)
    poses = spread_poses(camera, board, count, fov_radius=FOV_RADIUS, distance_mm=distance_mm, **pose_args)
    rng = np.random.default_rng(1)
    folder.mkdir(parents=True)
    for i, pose in enumerate(poses):
        write_image(folder / f"{i:04d}.png", renderer.render(pose, rng=rng))
    return folder


@pytest.fixture(scope="module")
def pinhole_views(tmp_path_factory) -> Path:
    return render_folder(tmp_path_factory.mktemp("calib") / "pinhole", PINHOLE, CHARUCO, 25, 30.0, spread=0.6)


@pytest.fixture(scope="module")
def fisheye_views(tmp_path_factory) -> Path:
    return render_folder(tmp_path_factory.mktemp("calib") / "fisheye", FISHEYE, CHARUCO, 25, 22.0, spread=0.6)


def assert_goals(found: Camera, truth: Camera, rms_px: float) -> None:
    assert found.distortion_model == truth.distortion_model
    assert abs(found.fx / truth.fx - 1) <= 0.003 and abs(found.fy / truth.fy - 1) <= 0.003
    assert abs(found.cx - truth.cx) <= 1.0 and abs(found.cy - truth.cy) <= 1.0
    assert rms_px <= 0.3


def test_pinhole_board_video_recovers_the_camera(pinhole_views):
    calibration = calibrate_camera(pinhole_views, CHARUCO, "pinhole")
    assert_goals(calibration.camera, PINHOLE, calibration.fit.rms_px)
    stop = calibration.field_of_view.circle  # the picture's disc, found on the board video itself
    assert calibration.field_of_view.kind == "circle" and abs(stop.radius - FOV_RADIUS) < 3
    # The lens as a whole (principal point included): rays land within 0.5 px of the truth in the field stop.
    rays = PINHOLE.without_distortion().pixel_rays()[::20, ::20].reshape(-1, 3)
    inside = np.hypot(*(PINHOLE.project_rays(rays) - [PINHOLE.cx, PINHOLE.cy]).T) < FOV_RADIUS - 20
    error = calibration.camera.project_rays(rays[inside]) - PINHOLE.project_rays(rays[inside])
    assert np.hypot(*error.T).max() < 0.5


def test_fisheye_board_video_recovers_the_camera(fisheye_views):
    calibration = calibrate_camera(fisheye_views, CHARUCO, "fisheye")
    assert_goals(calibration.camera, FISHEYE, calibration.fit.rms_px)


def test_fisheye_sigma_agrees_with_opencv_on_the_pinhole_model(pinhole_views):
    """The σ computed for the fisheye (numerical Jacobian, Schur complement) is OpenCV's on a pinhole fit."""
    calibration = calibrate_camera(pinhole_views, CHARUCO, "pinhole")
    objects = [CHARUCO.corner_points()[v.ids] for v in calibration.views]
    ours = intrinsic_sigma(calibration.fit, objects)
    np.testing.assert_allclose(ours, calibration.fit.sigma, rtol=0.05)


def test_chessboard_video_recovers_the_camera(tmp_path):
    board = Board("chessboard", 8, 6, 2.5)
    folder = render_folder(tmp_path / "chess", PINHOLE, board, 14, 38.0, spread=0.45)
    calibration = calibrate_camera(folder, board, "pinhole")
    assert abs(calibration.camera.fx / PINHOLE.fx - 1) <= 0.003
    assert abs(calibration.camera.cx - PINHOLE.cx) <= 1.0 and abs(calibration.camera.cy - PINHOLE.cy) <= 1.0
    assert calibration.fit.rms_px <= 0.3


def test_board_only_in_the_centre_is_refused(tmp_path):
    folder = render_folder(tmp_path / "centre", PINHOLE, CHARUCO, 12, 55.0, spread=0.0)
    refusal = r"poor coverage: .* only \d+% of the field of view.*not only in the centre"
    with pytest.raises(ArthrosplatError, match=refusal):
        calibrate_camera(folder, CHARUCO, "pinhole")


def test_untilted_boards_are_refused(tmp_path):
    folder = render_folder(tmp_path / "flat", PINHOLE, CHARUCO, 12, 30.0, spread=0.6, max_tilt_deg=0.0)
    with pytest.raises(ArthrosplatError, match=r"tilt varies by only .*focal length is not determined"):
        calibrate_camera(folder, CHARUCO, "pinhole")


def test_too_few_detections_are_refused(tmp_path):
    folder = render_folder(tmp_path / "few", PINHOLE, CHARUCO, MIN_FRAMES - 3, 30.0, spread=0.6)
    with pytest.raises(ArthrosplatError, match=rf"too few board views: {MIN_FRAMES - 3} usable .*need {MIN_FRAMES}"):
        calibrate_camera(folder, CHARUCO, "pinhole")


def test_video_without_a_board_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "tissue"
    folder.mkdir()
    disc = np.hypot(np.arange(640) - 320, np.arange(480)[:, None] - 240) < FOV_RADIUS
    for i in range(6):
        image = (rng.uniform(60, 200, (480, 640, 1)) * disc[..., None]).repeat(3, axis=2).astype(np.uint8)
        write_image(folder / f"{i}.png", image)
    with pytest.raises(ArthrosplatError, match=r"no ChArUco board 9x7 found in any of the 6 frames .*--dictionary"):
        calibrate_camera(folder, CHARUCO, "pinhole")


def test_large_residual_and_uncertain_focal_length_are_refused(pinhole_views):
    calibration = calibrate_camera(pinhole_views, CHARUCO, "pinhole")
    fit, coverage = calibration.fit, calibration.coverage
    _refuse_poor(fit, coverage, len(calibration.views))  # the good calibration passes
    good_residuals, good_sigma = fit.residuals, fit.sigma.copy()
    fit.residuals = [r * (1.5 * MAX_RMS_PX / fit.rms_px) for r in good_residuals]
    with pytest.raises(ArthrosplatError, match=r"reprojection error 1.50 px RMS \(limit 1 px\).*--model fisheye"):
        _refuse_poor(fit, coverage, len(calibration.views))
    fit.residuals, fit.sigma = good_residuals, good_sigma
    fit.sigma[1] = 0.01 * fit.K[1, 1]
    with pytest.raises(ArthrosplatError, match=r"focal length is not determined: fy = 42\d\.\d ± 4\.2 px \(1\.00%"):
        _refuse_poor(fit, coverage, len(calibration.views))


def test_selection_prefers_new_cells_then_new_tilts():
    views = [
        View(0, np.arange(12), np.zeros((12, 2)), cells=frozenset({1, 2, 3}), tilt_bin=(2, 0)),
        View(1, np.arange(12), np.zeros((12, 2)), cells=frozenset({1, 2, 3}), tilt_bin=(2, 0)),
        View(2, np.arange(12), np.zeros((12, 2)), cells=frozenset({1, 2, 3}), tilt_bin=(3, 1)),
        View(3, np.arange(12), np.zeros((12, 2)), cells=frozenset({7, 8}), tilt_bin=(2, 0)),
    ]
    assert [v.index for v in select_views(views, 2, use_tilt=False)] == [0, 3]
    assert [v.index for v in select_views(views, 3, use_tilt=True)] == [0, 2, 3]


def test_views_off_the_field_stop_blurred_or_repeated_are_skipped():
    """Corners outside the disc or on its rim are dropped; a blurred view and a near-repeat are skipped."""
    i, j = np.meshgrid(np.arange(8), np.arange(6))
    grid = np.stack([200 + 25.0 * i.ravel(), 150 + 25.0 * j.ravel()], axis=1)  # 48 corners, x 200..375
    ids = np.arange(48)
    views = [
        View(0, ids, grid, sharpness=100.0),
        View(1, ids, grid + 0.5, sharpness=100.0),  # the same view, 0.7 px on: a near-repeat
        View(2, ids, grid + [30.0, 0.0], sharpness=100.0),
        View(3, ids, grid + [60.0, 0.0], sharpness=10.0),  # blurred
        View(4, ids, grid + [250.0, 0.0], sharpness=100.0),  # x 450..625: mostly outside the disc
        View(5, ids, grid + [290.0, 0.0], sharpness=100.0),  # x 490..665: under 12 corners inside
    ]
    disc = np.hypot(np.arange(640) + 0.5 - 320, np.arange(480)[:, None] + 0.5 - 240) < 200
    kept = usable_views(views, CHARUCO, disc)
    assert [v.index for v in kept] == [0, 2, 4]
    assert len(kept[0].ids) == len(kept[1].ids) == 48 and kept[0].cells
    off_centre = np.hypot(kept[2].pixels[:, 0] + 0.5 - 320, kept[2].pixels[:, 1] + 0.5 - 240)
    assert 12 <= len(kept[2].ids) < 48 and off_centre.max() < 200 - rim_margin_px(640, 480) + 1


def test_fit_of_the_wrong_board_geometry_is_not_silently_accepted(pinhole_views):
    """A board declared with the wrong square size scales only the poses, never the intrinsics."""
    wrong = Board("charuco", 9, 7, 6.0, 4.4)
    calibration = calibrate_camera(pinhole_views, wrong, "pinhole")
    assert abs(calibration.camera.fx / PINHOLE.fx - 1) <= 0.003
    assert np.linalg.norm(calibration.fit.tvecs[0]) > 40.0  # twice the true ~30 mm


@pytest.mark.parametrize(
    ("text", "message"),
    [("9", "must be COLSxROWS"), ("2x7", "at least 3 squares"), ("9 x 7x", "must be COLSxROWS")],
)
def test_squares_flag_is_checked(text, message):
    with pytest.raises(ArthrosplatError, match=message):
        parse_squares(text)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("charuco", 9, 7, 3.0, None), "needs --marker-mm"),
        (("charuco", 9, 7, 3.0, 3.5), "smaller than --square-mm"),
        (("chessboard", 9, 7, 3.0, 2.0), "charuco only"),
        (("charuco", 9, 7, 3.0, 2.0, "DICT_9X9_1"), "not an OpenCV ArUco dictionary"),
        (("charuco", 15, 9, 3.0, 2.0, "DICT_4X4_50"), "holds 67 markers but DICT_4X4_50 has only 50"),
        (("charuco", 9, 7, 0.0, 2.0), "--square-mm 0 must be"),
    ],
)
def test_board_flags_are_checked(args, message):
    from arthrosplat.options import ConfigError

    with pytest.raises(ConfigError, match=message):
        Board(*args)


def test_misuse_from_code_is_a_value_error_not_a_user_error(tmp_path):
    """A lens model the command's choices rule out, or the markers of a chessboard, are the caller's bug."""
    with pytest.raises(ValueError, match="--model 'kannala'") as info:
        calibrate_camera(tmp_path, CHARUCO, "kannala")
    assert not isinstance(info.value, ArthrosplatError)
    with pytest.raises(ValueError, match="no ArUco markers"):
        _ = Board("chessboard", 8, 6, 2.5).charuco


@pytest.mark.slow
def test_calibrate_camera_command_end_to_end(tmp_path, capsys):
    """A board video (mp4) → CAMERA.json that every command reads, the residual plot and the JSON figures."""
    from arthrosplat.cli import main
    from arthrosplat.video import write_video

    renderer = BoardRenderer(PINHOLE, CHARUCO, fov_radius=FOV_RADIUS)
    poses = spread_poses(PINHOLE, CHARUCO, 20, fov_radius=FOV_RADIUS, distance_mm=30.0, spread=0.6)
    rng = np.random.default_rng(2)
    video = tmp_path / "board.mp4"
    write_video(video, (renderer.render(p, rng=rng) for p in poses), fps=10.0, crf=8)
    out = tmp_path / "scope" / "camera.json"
    args = ["-q", "calibrate-camera", str(video), "--board", "charuco", "--squares", "9x7", "--square-mm", "3",
            "--marker-mm", "2.2", "--out", str(out)]
    assert main(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {"rms_px", "frames_used", "sigma", "coverage"} <= set(printed)
    assert set(printed["sigma"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert {"fraction", "tilt_spread_deg"} <= set(printed["coverage"])
    assert printed["frames_used"] == 20 and printed["rms_px"] <= 0.3
    camera = Camera.load(out)
    assert camera == Camera.from_dict(printed["camera"])
    assert abs(camera.fx / PINHOLE.fx - 1) <= 0.003
    document = json.loads(out.read_text())
    assert document["distortion_model"] == "opencv" and document["calibration"]["rms_px"] == printed["rms_px"]
    assert (tmp_path / "scope" / "camera.residuals.png").stat().st_size > 10_000

    # A refusal is one line and exit 2; the earlier camera file stays as it was.
    before = out.read_bytes()
    assert main([*args, "--dictionary", "DICT_5X5_50"]) == 2
    error = capsys.readouterr().err.splitlines()[-1]  # after the progress bar (tqdm imported before -q)
    assert error.startswith("arthrosplat calibrate-camera: error: no ChArUco board 9x7 found")
    assert out.read_bytes() == before
