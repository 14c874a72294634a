"""What downstream stages need from the phantom's images: texture that Lucas–Kanade tracks and NCC
matches, exposure that varies smoothly, vignetting, noise and motion blur that act as documented.
Checked against the ground truth (depth + poses give the true image motion)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.geometry import invert_pose, read_tum, transform_points
from arthrosplat.io import read_image
from arthrosplat.phantom import PhantomConfig, generate

# Full working resolution; three frames 0.08 s apart (two frames at 25 fps).
PAIR = PhantomConfig(frames=3, width=384, height=320, fps=12.5, motion="common", seed=1)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("realism") / "knee"
    generate(out, PAIR)
    return out


def _gray(out: Path, index: int) -> np.ndarray:
    return cv2.cvtColor(read_image(out / "frames" / f"{index:06d}.png"), cv2.COLOR_RGB2GRAY)


def _true_motion(out: Path, i: int, j: int, points: np.ndarray) -> np.ndarray:
    """Where OpenCV pixel positions ``points [N, 2]`` of frame i land in frame j, by the GT."""
    K = Camera.load(out / "camera.json").K
    _, T = read_tum(out / "gt" / "trajectory.tum")
    depth = np.load(out / "gt" / "depth" / f"{i:06d}.npy")
    z = depth[np.round(points[:, 1]).astype(int), np.round(points[:, 0]).astype(int)].astype(np.float64)
    uv = points + 0.5
    X = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    Xj = transform_points(invert_pose(T[j]) @ T[i], X)
    return np.stack([K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2], K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]], 1) - 0.5


def _mask(out: Path, erode: int) -> np.ndarray:
    mask = read_image(out / "gt" / "fov_mask.png", unchanged=True)
    return cv2.erode(mask, np.ones((erode, erode), np.uint8))


def test_lucas_kanade_tracks_the_texture(sequence):
    first, second = _gray(sequence, 0), _gray(sequence, 1)
    corners = cv2.goodFeaturesToTrack(first, 800, 0.01, 5, mask=_mask(sequence, 15))
    assert corners is not None and len(corners) >= 500, "too little trackable texture"
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(first, second, corners, None, winSize=(21, 21), maxLevel=3)
    points = corners.reshape(-1, 2)
    truth = _true_motion(sequence, 0, 1, points)
    assert np.median(np.linalg.norm(truth - points, axis=1)) > 1.0, "frames barely move"
    error = np.linalg.norm(tracked.reshape(-1, 2) - truth, axis=1)[status.ravel() == 1]
    assert status.mean() > 0.9
    assert np.median(error) < 0.5 and (error < 1.0).mean() > 0.7, (np.median(error), (error < 1.0).mean())


def test_ncc_matching_along_the_epipolar_line_finds_the_true_match(sequence):
    """11×11 NCC over candidate depths 0.6–1.6× the truth: the best score lies at the true match."""
    K = Camera.load(sequence / "camera.json").K
    _, T = read_tum(sequence / "gt" / "trajectory.tum")
    i, j = 0, 2
    left, right = _gray(sequence, i).astype(np.float32), _gray(sequence, j).astype(np.float32)
    depth = np.load(sequence / "gt" / "depth" / f"{i:06d}.npy")
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(_mask(sequence, 41) > 0)
    pick = rng.choice(len(rows), 150, replace=False)
    T_j_i = invert_pose(T[j]) @ T[i]
    hits = 0
    for r, c in zip(rows[pick], cols[pick]):
        ref = cv2.getRectSubPix(left, (11, 11), (float(c), float(r)))
        ref = (ref - ref.mean()) / (ref.std() + 1e-6)
        z_true = float(depth[r, c])
        ray = np.array([(c + 0.5 - K[0, 2]) / K[0, 0], (r + 0.5 - K[1, 2]) / K[1, 1], 1.0])
        scores, positions = [], []
        for scale in np.geomspace(0.6, 1.6, 121):
            X = transform_points(T_j_i, (ray * z_true * scale)[None])[0]
            u, v = K[0, 0] * X[0] / X[2] + K[0, 2] - 0.5, K[1, 1] * X[1] / X[2] + K[1, 2] - 0.5
            patch = cv2.getRectSubPix(right, (11, 11), (float(u), float(v)))
            patch = (patch - patch.mean()) / (patch.std() + 1e-6)
            scores.append(float((ref * patch).mean()))
            positions.append((u, v))
        X = transform_points(T_j_i, (ray * z_true)[None])[0]
        truth = np.array([K[0, 0] * X[0] / X[2] + K[0, 2] - 0.5, K[1, 1] * X[1] / X[2] + K[1, 2] - 0.5])
        hits += np.linalg.norm(np.array(positions[int(np.argmax(scores))]) - truth) < 1.5
    assert hits / len(pick) > 0.75, hits / len(pick)


def _renderer():
    from arthrosplat.phantom.anatomy import build_knee_mesh
    from arthrosplat.phantom.config import Optics
    from arthrosplat.phantom.render import Renderer, scope_camera

    optics = Optics()
    return Renderer(build_knee_mesh(PAIR.voxel_mm), scope_camera(PAIR.width, PAIR.height, optics), optics)


def test_image_formation_follows_the_documented_model(sequence):
    """Re-render frame 0's radiance at its GT pose: exposure.json's brightness and gain belong to
    it, and pixel^gamma / (gain · radiance) is the documented vignetting V(ρ)."""
    renderer = _renderer()
    exposure = json.loads((sequence / "gt" / "exposure.json").read_text())
    optics, row = exposure["optics"], exposure["frames"][0]
    _, T = read_tum(sequence / "gt" / "trajectory.tum")
    radiance = renderer.radiance(renderer.trace(T[0]), T[0])
    assert abs(renderer.brightness(radiance) - row["brightness"]) < 1e-3 * row["brightness"]
    assert abs(row["gain"] - optics["exposure_target"] / row["brightness"]) < 1e-9
    frame = read_image(sequence / "frames" / "000000.png").astype(np.float64)
    linear = (frame / 255.0) ** optics["gamma"]
    expected = row["gain"] * radiance
    H, W = frame.shape[:2]
    v, u = np.mgrid[0:H, 0:W] + 0.5
    stop = exposure["field_stop"]
    rho = np.hypot(u - stop["cx"], v - stop["cy"]) / stop["radius"]
    usable = (expected > 0.08) & (expected < 0.6) & (rho < 1.0)[:, :, None]
    rho3 = np.broadcast_to(rho[:, :, None], expected.shape)
    for lo in (0.0, 0.3, 0.6, 0.8):
        ring = usable & (rho3 >= lo) & (rho3 < lo + 0.15)
        measured = linear[ring].sum() / expected[ring].sum()
        centre = lo + 0.075
        model = 1 - optics["vignetting_r2"] * centre**2 - optics["vignetting_r4"] * centre**4
        assert abs(measured - model) < 0.04, (lo, measured, model)


def test_exposure_gain_follows_brightness_changes_smoothly(tmp_path):
    longer = tmp_path / "longer"
    generate(longer, PhantomConfig(frames=8, width=64, height=48, fps=2.0, motion="inout", seed=0))
    rows = json.loads((longer / "gt" / "exposure.json").read_text())["frames"]
    gains = np.array([row["gain"] for row in rows])
    brightness = np.array([row["brightness"] for row in rows])
    assert brightness.max() / brightness.min() > 1.1
    assert gains.max() / gains.min() > 1.05
    assert np.abs(np.diff(np.log(gains))).max() < 0.5


def test_sensor_noise_is_seeded_and_of_the_documented_size(sequence):
    """The same radiance exposed with two noise seeds: identical per seed, and the spread of the
    difference is what σ² = shot·x + read² predicts through the gamma curve."""
    from arthrosplat.phantom.render import vignetting

    renderer = _renderer()
    optics = renderer.optics
    _, T = read_tum(sequence / "gt" / "trajectory.tum")
    radiance = renderer.radiance(renderer.trace(T[0]), T[0])
    gain = 1.0 / renderer.brightness(radiance) * optics.exposure_target
    a = renderer.expose(radiance, gain, np.random.default_rng(1)).astype(np.float64)
    b = renderer.expose(radiance, gain, np.random.default_rng(2)).astype(np.float64)
    c = renderer.expose(radiance, gain, np.random.default_rng(1)).astype(np.float64)
    assert (a == c).all() and (a != b).any()
    x = gain * radiance * vignetting(PAIR.width, PAIR.height, optics)[:, :, None]
    usable = (x > 0.05) & (x < 0.7) & renderer.mask[:, :, None]
    sigma = np.sqrt(optics.shot_noise * x + optics.read_noise**2)
    slope = 255.0 / optics.gamma * np.maximum(x, 1e-3) ** (1.0 / optics.gamma - 1.0)
    predicted = np.sqrt(np.mean((slope * sigma)[usable] ** 2))
    measured = np.std((a - b)[usable]) / np.sqrt(2.0)
    assert 1.0 < predicted < 6.0                      # a few grey levels, as a real sensor
    assert abs(measured / predicted - 1.0) < 0.15, (measured, predicted)


def test_motion_blur_smears_the_image_but_keeps_the_ground_truth(tmp_path):
    conf = PhantomConfig(frames=2, width=192, height=160, fps=4.0, motion="pivot", seed=2)
    generate(tmp_path / "sharp", conf)
    generate(tmp_path / "blur", dataclasses.replace(conf, motion_blur=True, shutter=1.0))
    for rel in ("gt/depth/000001.npy", "gt/trajectory.tum", "gt/labels/000001.png"):
        assert (tmp_path / "sharp" / rel).read_bytes() == (tmp_path / "blur" / rel).read_bytes()

    def sharpness(path: Path) -> float:
        gray = cv2.cvtColor(read_image(path), cv2.COLOR_RGB2GRAY)
        inner = cv2.erode(read_image(tmp_path / "sharp" / "gt" / "fov_mask.png", unchanged=True),
                          np.ones((9, 9), np.uint8)) > 0
        return float(cv2.Laplacian(cv2.GaussianBlur(gray, (3, 3), 0), cv2.CV_64F)[inner].var())

    assert sharpness(tmp_path / "blur/frames/000001.png") < 0.8 * sharpness(tmp_path / "sharp/frames/000001.png")
