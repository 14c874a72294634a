"""Issue 17 case 8 (strict camera and flag validation) and issue 13's camera formats.

Every format is written by its own tool (``json``, ``cv2.FileStorage``, ``pycolmap``), read back
through the one entry point ``Camera.load`` (what ``--camera`` uses) and compared with the
intrinsics it was written with. The fisheye model is checked on a synthetic fisheye picture of a
dot grid: after ingest's undistortion the dots lie where an ideal pinhole puts them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.cli import main
from arthrosplat.errors import ArthrosplatError
from arthrosplat.ingest.rectify import Rectifier

GOOD = {"width": 192, "height": 160, "fx": 110.0, "fy": 111.0, "cx": 96.5, "cy": 80.25}


def _write(tmp_path: Path, data, name: str = "camera.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


# --- issue 17 case 8: nonsense is refused, naming the file, the key and the fix --------------------

@pytest.mark.parametrize("change, key, words", [
    ({"fx": True}, "fx", "is not a number; write a plain number"),
    ({"fy": None}, "fy", "is not a number"),
    ({"width": 192.5}, "width", "must be a whole, positive number of pixels"),
    ({"height": "160.5"}, "height", "must be a whole, positive number of pixels"),
    ({"cx": -5000}, "cx", "far outside the 192x160 image"),
    ({"cy": 900}, "cy", "far outside the 192x160 image"),
    ({"fx": "nan"}, "fx", "is not finite"),
    ({"distortion": [1e6, 1e6, 0, 0]}, "distortion", "maps the image to nothing"),
    ({"distortion": [-0.9, 0, 0, 0]}, "distortion", "folds the image"),
    ({"distortion": [0.1, True, 0, 0]}, "distortion[1]", "is not a number"),
    ({"distortion": {"model": "opencv", "k1": 0.1}}, "distortion", "unknown coefficient(s) model"),
    ({"distortion": [0.1, 0.2, 0.3]}, "distortion", "must have 4 or 5 or 8 coefficients"),
    ({"distortion_model": "kannala-brandt-8"}, "distortion_model", "use one of pinhole, opencv, fisheye"),
    ({"distortion_model": "pinhole", "distortion": [0.1, 0, 0, 0]}, "distortion_model", "drop one of them"),
    ({"distortion_model": "fisheye", "distortion": [0.1, 0, 0, 0, 0]}, "distortion", "must have 4 coefficients"),
])
def test_nonsense_camera_json_is_refused_naming_file_key_and_fix(tmp_path, change, key, words):
    path = _write(tmp_path, {**GOOD, **change})
    with pytest.raises(ArthrosplatError) as caught:
        Camera.load(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: key {key}") and words in message


def test_whole_numbers_written_as_floats_and_numeric_strings_are_accepted(tmp_path):
    camera = Camera.load(_write(tmp_path, {**GOOD, "width": 192.0, "height": "160", "fx": "110"}))
    assert (camera.width, camera.height, camera.fx) == (192, 160, 110.0) and isinstance(camera.width, int)


def test_ingest_refuses_a_boolean_focal_length_in_one_line(tmp_path, capsys):
    from helpers.scope_frames import scope_frames, write_folder

    folder = write_folder(tmp_path / "input", scope_frames(2))
    camera = _write(tmp_path, {**GOOD, "width": 160, "height": 120, "cx": 80, "cy": 60, "fx": True})
    assert main(["-q", "ingest", str(folder), "--camera", str(camera), "--out", str(tmp_path / "R")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{camera}: key fx = true is not a number" in err
    assert not (tmp_path / "R" / "frames.json").exists()


@pytest.mark.parametrize("fps", ["inf", "-inf", "nan", "0", "-25", "fast"])
def test_fps_must_be_finite_and_positive(tmp_path, capsys, fps):
    from helpers.scope_frames import scope_frames, write_folder

    folder = write_folder(tmp_path / "input", scope_frames(2))
    camera = _write(tmp_path, {**GOOD, "width": 160, "height": 120, "cx": 80, "cy": 60})
    with pytest.raises(SystemExit) as stopped:      # a usage error, before anything runs
        main(["-q", "ingest", str(folder), "--camera", str(camera), "--out", str(tmp_path / "R"), f"--fps={fps}"])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and err.count("\n") == 1 and f"argument --fps: value '{fps}'" in err
    assert ("finite, positive frame rate" if fps != "fast" else "is not a number") in err
    assert not (tmp_path / "R").exists()


def test_a_valid_fps_gives_finite_timestamps(tmp_path):
    from helpers.scope_frames import scope_frames, write_folder

    folder = write_folder(tmp_path / "input", scope_frames(3))
    camera = _write(tmp_path, {**GOOD, "width": 160, "height": 120, "cx": 80, "cy": 60})
    assert main(["-q", "ingest", str(folder), "--camera", str(camera), "--out", str(tmp_path / "R"),
                 "--fps", "29.97"]) == 0
    text = (tmp_path / "R" / "frames.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text)["timestamps"] == pytest.approx([0.0, 1 / 29.97, 2 / 29.97])


# --- issue 13: the formats users have ------------------------------------------------------------------

def test_named_coefficients_equal_the_list(tmp_path):
    listed = Camera.load(_write(tmp_path, {**GOOD, "distortion": [-0.2, 0.05, 0.001, -0.002, 0.01]}, "a.json"))
    named = Camera.load(_write(tmp_path, {**GOOD, "distortion": {"k1": -0.2, "k2": 0.05, "p1": 0.001, "p2": -0.002,
                                                                   "k3": 0.01}}, "b.json"))
    assert named == listed and named.distortion_model == "opencv"
    short = Camera.load(_write(tmp_path, {**GOOD, "distortion": {"k1": -0.2}}, "c.json"))
    assert short.distortion == (-0.2, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("model, coefficients", [
    ("opencv", (-0.2, 0.05, 0.001, -0.002, 0.01)),
    ("fisheye", (-0.03, 0.004, -0.001, 0.0002)),
    ("pinhole", ()),
])
def test_camera_json_round_trips_with_its_model(tmp_path, model, coefficients):
    camera = Camera(192, 160, 110.0, 111.0, 96.5, 80.25, coefficients, model if model != "pinhole" else "opencv")
    camera.save(tmp_path / "camera.json")
    assert Camera.load(tmp_path / "camera.json") == camera
    data = {**GOOD, "distortion_model": model, **({"distortion": list(coefficients)} if coefficients else {})}
    assert Camera.load(_write(tmp_path, data)) == camera


def test_a_fisheye_without_coefficients_is_still_a_fisheye(tmp_path):
    camera = Camera.load(_write(tmp_path, {**GOOD, "distortion_model": "fisheye"}))
    assert camera.is_fisheye and camera.has_distortion and camera.distortion == (0.0, 0.0, 0.0, 0.0)


def _write_opencv(path: Path, K: np.ndarray, D: np.ndarray | None, size: tuple[int, int], **extra) -> Path:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", size[0])
    storage.write("image_height", size[1])
    storage.write("camera_matrix", K)
    if D is not None:
        storage.write("distortion_coefficients", D)
    for key, value in extra.items():
        storage.write(key, value)
    storage.release()
    return path


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".xml"])
def test_opencv_filestorage_calibrations(tmp_path, suffix):
    """``cv2.calibrateCamera``'s K has pixel centres at integers: ``cx, cy`` come back +0.5."""
    K = np.array([[110.0, 0.0, 96.0], [0.0, 111.0, 79.75], [0.0, 0.0, 1.0]])
    D = np.array([[-0.2, 0.05, 0.001, -0.002, 0.01]])
    camera = Camera.load(_write_opencv(tmp_path / f"calib{suffix}", K, D, (192, 160)))
    assert camera == Camera(192, 160, 110.0, 111.0, 96.5, 80.25, tuple(D.ravel()), "opencv")
    np.testing.assert_allclose(camera.K_opencv, K)
    fisheye = Camera.load(_write_opencv(tmp_path / f"fish{suffix}", K, D[:, :4] / 10, (192, 160), fisheye_model=1))
    assert fisheye.is_fisheye and fisheye.distortion == pytest.approx(tuple(D.ravel()[:4] / 10))
    named = Camera.load(_write_opencv(tmp_path / f"named{suffix}", K, D[:, :4] / 10, (192, 160),
                                      distortion_model="equidistant"))
    assert named == fisheye
    pinhole = Camera.load(_write_opencv(tmp_path / f"pin{suffix}", K, None, (192, 160)))
    assert not pinhole.has_distortion and pinhole.cx == 96.5


def test_opencv_calibration_problems_name_the_key(tmp_path):
    K = np.array([[110.0, 0.0, 96.0], [0.0, 111.0, 79.75], [0.0, 0.0, 1.0]])
    path = _write_opencv(tmp_path / "no_size.yaml", K, None, (192, 160))
    text = path.read_text().replace("image_width", "width_of_image")
    path.write_text(text)
    with pytest.raises(ArthrosplatError, match=f"{path}: missing key\\(s\\) image_width"):
        Camera.load(path)
    skewed = K.copy()
    skewed[0, 1] = 3.0
    with pytest.raises(ArthrosplatError, match=r"key camera_matrix must be .* \(no skew\)"):
        Camera.load(_write_opencv(tmp_path / "skew.xml", skewed, None, (192, 160)))
    (tmp_path / "broken.yaml").write_text("%YAML:1.0\ncamera_matrix: [1, 2\n")
    with pytest.raises(ArthrosplatError, match="broken.yaml"):
        Camera.load(tmp_path / "broken.yaml")
    with pytest.raises(ArthrosplatError, match="key camera_matrix\\[0\\]\\[2\\] = .* far outside"):
        Camera.load(_write_opencv(tmp_path / "far.yaml", np.array([[110.0, 0, -5000], [0, 111, 80], [0, 0, 1]]),
                                  None, (192, 160)))


COLMAP_CASES = [
    ("SIMPLE_PINHOLE", [110.0, 96.5, 80.25], Camera(192, 160, 110.0, 110.0, 96.5, 80.25)),
    ("PINHOLE", [110.0, 111.0, 96.5, 80.25], Camera(192, 160, 110.0, 111.0, 96.5, 80.25)),
    ("SIMPLE_RADIAL", [110.0, 96.5, 80.25, -0.1], Camera(192, 160, 110.0, 110.0, 96.5, 80.25, (-0.1, 0, 0, 0))),
    ("RADIAL", [110.0, 96.5, 80.25, -0.1, 0.02], Camera(192, 160, 110.0, 110.0, 96.5, 80.25, (-0.1, 0.02, 0, 0))),
    ("OPENCV", [110.0, 111.0, 96.5, 80.25, -0.1, 0.02, 0.001, -0.002],
     Camera(192, 160, 110.0, 111.0, 96.5, 80.25, (-0.1, 0.02, 0.001, -0.002))),
    ("OPENCV_FISHEYE", [110.0, 111.0, 96.5, 80.25, -0.03, 0.004, -0.001, 0.0002],
     Camera(192, 160, 110.0, 111.0, 96.5, 80.25, (-0.03, 0.004, -0.001, 0.0002), "fisheye")),
]


@pytest.mark.parametrize("model, params, expected", COLMAP_CASES, ids=[c[0] for c in COLMAP_CASES])
def test_colmap_cameras_txt_and_bin(tmp_path, model, params, expected):
    """COLMAP's pixel centres are at +0.5 like ours: the parameters come through unchanged."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(
        pycolmap.Camera(model=model, width=192, height=160, params=params, camera_id=1))
    (tmp_path / "text").mkdir()
    (tmp_path / "binary").mkdir()
    reconstruction.write_text(str(tmp_path / "text"))
    reconstruction.write_binary(str(tmp_path / "binary"))
    for path in (tmp_path / "text" / "cameras.txt", tmp_path / "binary" / "cameras.bin", tmp_path / "binary"):
        camera = Camera.load(path)
        assert camera == expected, path


def test_colmap_models_we_do_not_read_and_several_cameras_are_refused(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text("# one camera\n1 FOV 192 160 110 111 96 80 0.9\n")
    with pytest.raises(ArthrosplatError, match="line 2 uses the COLMAP model FOV.*calibrate with one of"):
        Camera.load(path)
    path.write_text("1 PINHOLE 192 160 110 111 96 80\n2 PINHOLE 192 160 120 121 96 80\n")
    with pytest.raises(ArthrosplatError, match="holds 2 different cameras"):
        Camera.load(path)
    path.write_text("1 PINHOLE 192 160 110 111 96\n")
    with pytest.raises(ArthrosplatError, match="PINHOLE has 4 parameters \\(fx fy cx cy\\), got 3"):
        Camera.load(path)
    (tmp_path / "cameras.bin").write_bytes(b"\x01\x00\x00\x00\x00\x00\x00\x00\x01\x00")
    with pytest.raises(ArthrosplatError, match="truncated or not a COLMAP cameras.bin"):
        Camera.load(tmp_path / "cameras.bin")
    with pytest.raises(ArthrosplatError, match="unknown format .ini"):
        Camera.load(_write(tmp_path, GOOD, "camera.ini"))


# --- the fisheye model through ingest's undistortion ------------------------------------------------

FISHEYE = Camera(320, 256, 130.0, 131.0, 160.5, 128.25, (-0.04, 0.006, -0.002, 0.0003), "fisheye")


def _fisheye_pixel(camera: Camera, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised pinhole coordinates → fisheye pixels, by the equidistant formula itself (not OpenCV)."""
    k1, k2, k3, k4 = camera.distortion
    r = np.hypot(x, y)
    theta = np.arctan(r)
    theta_d = theta * (1 + k1 * theta ** 2 + k2 * theta ** 4 + k3 * theta ** 6 + k4 * theta ** 8)
    factor = np.where(r > 0, theta_d / np.maximum(r, 1e-12), 1.0)
    return camera.fx * factor * x + camera.cx, camera.fy * factor * y + camera.cy


def test_fisheye_grid_undistorts_to_a_pinhole_grid():
    """Dots on a regular pinhole grid, rendered through the fisheye lens, come back to the grid."""
    pinhole = FISHEYE.without_distortion()
    u0, v0 = np.meshgrid(np.arange(40.0, 290.0, 30.0), np.arange(36.0, 230.0, 30.0))
    u0, v0 = u0.ravel() + 0.5, v0.ravel() + 0.5
    ud, vd = _fisheye_pixel(FISHEYE, (u0 - pinhole.cx) / pinhole.fx, (v0 - pinhole.cy) / pinhole.fy)
    cols, rows = np.meshgrid(np.arange(FISHEYE.width) + 0.5, np.arange(FISHEYE.height) + 0.5)
    image = np.zeros((FISHEYE.height, FISHEYE.width), np.float32)
    for u, v in zip(ud, vd):
        image += np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * 1.6 ** 2))
    rectifier = Rectifier.build(FISHEYE, long_side=0, undistort=True)
    assert rectifier.working == pinhole
    out = rectifier.apply(image)
    errors = []
    for u, v in zip(u0, v0):
        c0, r0 = int(u), int(v)
        patch = out[r0 - 6:r0 + 7, c0 - 6:c0 + 7].astype(np.float64)
        pc, pr = np.meshgrid(np.arange(c0 - 6, c0 + 7) + 0.5, np.arange(r0 - 6, r0 + 7) + 0.5)
        errors.append(math.hypot((patch * pc).sum() / patch.sum() - u, (patch * pr).sum() / patch.sum() - v))
    errors = np.array(errors)
    assert np.median(errors) < 0.1 and errors.max() < 0.3, errors.max()
    # the lens is strong enough to matter: the same dots without undistortion are pixels away
    assert np.median(np.hypot(ud - u0, vd - v0)) > 5.0
    # and the OpenCV (Brown) model with the same numbers would not undistort it
    brown = Rectifier.build(Camera(**{**FISHEYE.__dict__, "distortion_model": "opencv"}), 0, True)
    assert not np.allclose(brown.map_x, rectifier.map_x, atol=1.0)


def test_fisheye_project_rays_follows_the_formula():
    rays = np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [-0.8, 0.6, 1.0], [1.1, 0.9, 1.0]])
    u, v = _fisheye_pixel(FISHEYE, rays[:, 0], rays[:, 1])
    np.testing.assert_allclose(FISHEYE.project_rays(rays), np.stack([u, v], axis=1), atol=1e-9)


def test_ingest_takes_any_format_with_camera(tmp_path):
    """``--camera`` with a COLMAP fisheye camera: ingest undistorts with it and records the native model."""
    import pycolmap

    from helpers.scope_frames import scope_frames, write_folder

    folder = write_folder(tmp_path / "input", scope_frames(3, width=160, height=120))
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(pycolmap.Camera(
        model="OPENCV_FISHEYE", width=160, height=120, params=[70.0, 70.0, 80.0, 60.0, -0.02, 0.003, 0, 0],
        camera_id=1))
    reconstruction.write_text(str(tmp_path))
    assert main(["-q", "ingest", str(folder), "--camera", str(tmp_path / "cameras.txt"), "--out",
                 str(tmp_path / "R"), "--long-side", "0"]) == 0
    index = json.loads((tmp_path / "R" / "frames.json").read_text())
    assert index["native_camera"]["distortion_model"] == "fisheye" and index["working"]["undistorted"]
    working = Camera.load(tmp_path / "R" / "camera.json")
    assert not working.has_distortion and (working.fx, working.cx) == (70.0, 80.0)


def test_ar_pixel_mapping_follows_the_fisheye_lens():
    """The AR tools map input pixels of a fisheye run through the same lens as ingest's undistortion."""
    from arthrosplat.ar.pixels import InputMapping

    pinhole = FISHEYE.without_distortion()
    mapping = InputMapping(FISHEYE, pinhole, True)
    u0, v0 = np.meshgrid(np.arange(40.0, 290.0, 50.0), np.arange(36.0, 230.0, 50.0))
    grid = np.stack([u0.ravel(), v0.ravel()], axis=1)
    ud, vd = _fisheye_pixel(FISHEYE, (grid[:, 0] - pinhole.cx) / pinhole.fx, (grid[:, 1] - pinhole.cy) / pinhole.fy)
    np.testing.assert_allclose(mapping.to_input(grid), np.stack([ud, vd], axis=1), atol=1e-6)
    np.testing.assert_allclose(mapping.to_working(np.stack([ud, vd], axis=1)), grid, atol=1e-6)


SURGT_CALIBRATION = Path(__file__).parents[1] / "benchmarks" / "data" / "real" / "surgt-left" / "calibration.yaml"


def test_stereo_calibration_without_image_size_says_what_to_add():
    """SurgT's shipped stereo calibration (M1/D1, M2/D2, no size): named as such, not "camera_matrix is missing"."""
    with pytest.raises(
        ArthrosplatError,
        match=r"stereo calibration \(left camera M1, D1; right M2, D2\) without the "
        r"image size; add image_width and image_height of one view",
    ):
        Camera.load(SURGT_CALIBRATION)


def test_stereo_calibration_gives_its_left_camera(tmp_path, caplog):
    path = tmp_path / "calibration.yaml"
    path.write_text(SURGT_CALIBRATION.read_text() + "image_width: 1280\nimage_height: 1024\n")
    with caplog.at_level("WARNING", logger="arthrosplat.camera"):
        camera = Camera.load(path)
    assert "using its left camera (M1, D1)" in caplog.text
    assert (camera.width, camera.height) == (1280, 1024)
    np.testing.assert_allclose([camera.fx, camera.fy], [1035.30811, 1035.08765], rtol=1e-7)
    np.testing.assert_allclose([camera.cx, camera.cy], [596.955017 + 0.5, 520.410034 + 0.5], rtol=1e-7)
    np.testing.assert_allclose(camera.distortion, [-5.95157442e-04, -5.46629308e-04, 0.0, 0.0, 1.82959007e-03])
