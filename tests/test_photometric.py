"""The scope's photometric model: formula, gradients, recovery of a known light and exposure,
persistence, and the trainer without it unchanged."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from arthrosplat.errors import ArthrosplatError
from arthrosplat.geometry import invert_pose
from arthrosplat.splat.config import PhotometricConfig
from arthrosplat.splat.photometric import PhotometricModel, field_stop_from_mask

from helpers.photometric_scenes import (
    FOCAL,
    HEIGHT,
    WIDTH,
    cameras,
    intrinsics,
    look_at,
    model_with,
    plane_scene,
    synthetic_observations,
)


def independent_colour(albedo, mean, normal, eye, axis, u, v, gain, profile, vignetting, ambient, d_ref, gamma,
                       stop):
    """The module docstring's formula, written out for one Gaussian in NumPy."""
    to_light = eye - mean
    d = np.linalg.norm(to_light)
    to_light /= d
    cos_in = abs(normal @ to_light)
    cos_axis = -(to_light @ axis)
    rho2 = min(((u - stop[0]) ** 2 + (v - stop[1]) ** 2) / stop[2] ** 2, 4.0)   # clamped off-image
    P = math.exp(sum(a * (1 - cos_axis) ** (j + 1) for j, a in enumerate(profile)))
    V = math.exp(sum(c * rho2 ** (j + 1) for j, c in enumerate(vignetting)))
    s = gain * V * P * (ambient + (1 - ambient) * cos_in) * (d_ref / d) ** 2
    return albedo * s ** (1 / gamma)


def test_colours_match_an_independent_computation():
    means, quats, scales = plane_scene(6)
    rng = np.random.default_rng(0)
    quats = quats + rng.normal(0, 0.3, quats.shape)          # tilted normals
    viewmats = cameras((9.0, 14.0))
    K = intrinsics()
    albedo = rng.uniform(0.2, 0.9, (len(means), 3))
    model = model_with([4, 10], [-0.8, -0.3], [-0.2, -0.1, 0.02], 0.07, [0.3, -0.2])
    colours = model(torch.tensor(means), torch.tensor(quats), torch.tensor(scales), torch.tensor(albedo),
                    torch.tensor(viewmats), torch.tensor(K)[None].repeat(2, 1, 1), WIDTH, HEIGHT, [4, 10])
    from scipy.spatial.transform import Rotation

    normals = Rotation.from_quat(quats[:, [1, 2, 3, 0]]).as_matrix()[:, :, 2]   # smallest scale: z
    for c, (T, frame_gain) in enumerate(zip(viewmats, [1.0, math.exp(-0.5)])):   # gauge: first frame 1
        eye = -T[:3, :3].T @ T[:3, 3]
        for i in range(len(means)):
            cam = T[:3, :3] @ means[i] + T[:3, 3]
            u = FOCAL * cam[0] / cam[2] + WIDTH / 2
            v = FOCAL * cam[1] / cam[2] + HEIGHT / 2
            expected = independent_colour(albedo[i], means[i], normals[i], eye, T[2, :3], u, v, frame_gain,
                                          [-0.8, -0.3], [-0.2, -0.1, 0.02], 0.07, 12.0, 2.2,
                                          (WIDTH / 2, HEIGHT / 2, 0.5 * HEIGHT))
            np.testing.assert_allclose(colours[c, i].detach().numpy(), expected, rtol=1e-9)


def test_gradients_match_finite_differences():
    means, quats, scales = plane_scene(3)
    rng = np.random.default_rng(1)
    quats = quats + rng.normal(0, 0.3, quats.shape)
    scales = scales * rng.uniform(0.5, 1.5, scales.shape)
    viewmats = torch.tensor(cameras((9.0, 13.0)))
    Ks = torch.tensor(intrinsics())[None].repeat(2, 1, 1)
    model = model_with([0, 5], [-0.6, -0.2], [-0.3, 0.1, -0.05], 0.1, [[0.1, 0.0, -0.1], [0.2, 0.3, -0.4]],
                       per_channel_gain=True)
    names = ["log_gain", "profile", "vignetting", "ambient_logit"]

    def colours(m, q, s, a, log_gain, profile, vignetting, ambient_logit):
        params = dict(zip(names, (log_gain, profile, vignetting, ambient_logit)))
        return torch.func.functional_call(model, params, (m, q, s, a, viewmats, Ks, WIDTH, HEIGHT, [0, 5]))

    colors = rng.uniform(0.2, 0.9, (len(means), 3))
    inputs = [torch.tensor(x, requires_grad=True) for x in (means, quats, scales, colors)]
    inputs += [getattr(model, name).detach().clone().requires_grad_(True) for name in names]
    assert torch.autograd.gradcheck(colours, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_smoothness_regulariser_value():
    model = model_with([0, 2, 3], [0, 0], [0, 0, 0], 0.05, [0.0, 0.4, 0.1])
    expected = ((0.4 - 0.0) ** 2 / 2 + (0.1 - 0.4) ** 2 / 1) / 2
    assert float(model.smoothness_loss().detach()) == pytest.approx(expected, rel=1e-12)
    assert float(model.regulariser().detach()) == pytest.approx(model.config.smoothness * expected, rel=1e-12)


@torch.no_grad()
def test_gain_gauge_and_interpolation():
    model = model_with([10, 20, 40], [0, 0], [0, 0, 0], 0.05, [0.5, 1.5, -0.5])
    assert float(model.log_gain_of(10)) == 0.0                       # first learned frame: gain 1
    assert float(model.log_gain_of(20)) == pytest.approx(1.0)
    assert float(model.log_gain_of(30)) == pytest.approx(0.0)        # halfway between 1.0 and −1.0
    assert float(model.log_gain_of(25)) == pytest.approx(0.5)
    assert float(model.log_gain_of(0)) == 0.0 and float(model.log_gain_of(99)) == pytest.approx(-1.0)


@pytest.fixture
def one_thread():
    """One PyTorch thread: these small tensors only lose time to thread hand-offs on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_fit_recovers_known_light_and_exposure(one_thread):
    args, albedo, viewmats, Ks, frames, truth, observed, visible = synthetic_observations()
    assert visible.float().mean() > 0.3
    model = PhotometricModel(frames, 12.0, (WIDTH / 2, HEIGHT / 2, 0.5 * HEIGHT), (WIDTH, HEIGHT),
                             PhotometricConfig(smoothness=0.0))
    # The albedo starts as the mean observed colour: what the plain trainer would learn. In log
    # space the fit is linear in everything but the ambient floor, so L-BFGS converges quickly.
    seen = visible[..., None].double()
    start = (observed * seen).sum(0) / seen.sum(0).clamp_min(1)
    log_albedo = torch.nn.Parameter(torch.log(start.clamp_min(1e-3)))
    optimizer = torch.optim.LBFGS([log_albedo, *model.parameters()], max_iter=300, history_size=50,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-15)
    viewmats_t = torch.tensor(viewmats)

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        colours = model(*args, torch.exp(log_albedo), viewmats_t, Ks, WIDTH, HEIGHT, frames)
        loss = (((torch.log(colours) - torch.log(observed)) ** 2) * seen).sum() / seen.sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    loss = closure().detach()
    assert float(loss) < 1e-6
    gains = np.exp(model.gains().detach().numpy()[:, 0])
    np.testing.assert_allclose(gains, np.exp(truth.gains().detach().numpy()[:, 0]), rtol=0.01)
    assert float(model.ambient().detach()) == pytest.approx(0.06, abs=0.01)
    # With the light at the lens, the angular profile and the vignetting are both functions of the
    # angle off the axis: only their product is identifiable (docs/photometric.md).
    cos_axis = torch.linspace(math.cos(math.atan(0.5 * HEIGHT / FOCAL)), 1.0, 20, dtype=torch.float64)
    rho2 = (FOCAL * torch.tan(torch.acos(cos_axis)) / (0.5 * HEIGHT)) ** 2
    product = lambda m: (m.light_profile_log(cos_axis) + m.vignetting_log(rho2)).detach().numpy()
    np.testing.assert_allclose(product(model), product(truth), atol=0.02)
    seen_any = visible.any(0).numpy()
    np.testing.assert_allclose(torch.exp(log_albedo).detach().numpy()[seen_any], albedo[seen_any], rtol=0.02)


def test_json_round_trip_reproduces_colours(tmp_path):
    args, albedo, viewmats, Ks, frames, truth, observed, visible = synthetic_observations()
    path = tmp_path / "photometric.json"
    truth.save(path)
    again = PhotometricModel.load(path)
    with torch.no_grad():
        colours = again(*args, torch.tensor(albedo), torch.tensor(viewmats), Ks, WIDTH, HEIGHT, frames)
    np.testing.assert_allclose(colours.numpy(), observed.numpy(), rtol=1e-12)
    first, second = truth.to_json(), again.to_json()
    assert second["frames"][3]["gain"] == pytest.approx(first["frames"][3]["gain"], rel=1e-12)
    assert second["ambient"] == pytest.approx(first["ambient"], rel=1e-12)
    assert second["config"] == first["config"] and second["field_stop"] == first["field_stop"]
    broken = truth.to_json()
    broken["frames"][0]["gain"] = [-1.0]
    with pytest.raises(ArthrosplatError, match="gains"):
        PhotometricModel.from_json(broken)
    with pytest.raises(ArthrosplatError, match="format"):
        PhotometricModel.from_json({"format": "other"})


def test_field_stop_from_mask():
    v, u = np.mgrid[0:80, 0:100] + 0.5
    mask = (u - 47.0) ** 2 + (v - 41.0) ** 2 < 30.0**2
    cx, cy, radius = field_stop_from_mask(mask)
    assert cx == pytest.approx(47.0, abs=0.05) and cy == pytest.approx(41.0, abs=0.05)
    assert radius == pytest.approx(30.0, abs=0.2)
    assert field_stop_from_mask(np.ones((10, 20))) == (10.0, 5.0, pytest.approx(0.5 * math.hypot(20, 10)))


def gaussian_model(means, quats, scales, rgb):
    from arthrosplat.ar.model import GaussianModel

    return GaussianModel.from_arrays(means, quats, scales, np.full(len(means), 1 / (1 + math.exp(-5.0))), rgb)


def test_render_as_seen_applies_fall_off_and_gain():
    """Ambient ≈ 1 and a flat profile and vignetting leave the fall-off and the gain: the scope's
    render equals the evenly lit render of colours albedo · (d_ref / d)^(2/γ) · gain^(1/γ),
    computed here by hand."""
    from arthrosplat.ar.model import render_as_seen

    means, quats, scales = plane_scene(40, half=30.0)
    rng = np.random.default_rng(2)
    colors = rng.uniform(0.2, 0.6, (len(means), 3))
    eye = np.array([1.0, -2.0, 12.0])
    T_world_cam = invert_pose(look_at(eye, np.zeros(3)))
    photometric = model_with([0, 8], [0, 0], [0, 0, 0], 1 - 1e-12, [0.0, math.log(2.0)], gamma=2.0)
    lit = colors * (12.0 / np.linalg.norm(means - eye, axis=1))[:, None]          # ((d_ref/d)²)^(1/2)
    albedo = gaussian_model(means, quats, scales, colors)
    expected = render_as_seen(gaussian_model(means, quats, scales, lit), None, T_world_cam, intrinsics(), WIDTH, HEIGHT)
    first = render_as_seen(albedo, photometric, T_world_cam, intrinsics(), WIDTH, HEIGHT, 0)
    default = render_as_seen(albedo, photometric, T_world_cam, intrinsics(), WIDTH, HEIGHT)
    second = render_as_seen(albedo, photometric, T_world_cam, intrinsics(), WIDTH, HEIGHT, 8)
    halfway = render_as_seen(albedo, photometric, T_world_cam, intrinsics(), WIDTH, HEIGHT, 4)
    even = render_as_seen(albedo, None, T_world_cam, intrinsics(), WIDTH, HEIGHT)
    assert expected.mean() > 0.2 and expected.dtype == np.float32 and expected.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_allclose(first, expected, atol=1e-5)
    np.testing.assert_allclose(default, first)                 # no frame: the first learned frame's exposure
    np.testing.assert_allclose(second, np.clip(expected * math.sqrt(2.0), 0, 1), atol=1e-5)
    # Frame 4 is not learned: its log gain is interpolated halfway, gain √2, shown as 2^(1/4).
    np.testing.assert_allclose(halfway, np.clip(expected * 2.0 ** 0.25, 0, 1), atol=1e-5)
    assert np.abs(even - expected).max() > 0.01       # the light is visible in the render


def test_ar_run_renders_a_photometric_run_as_seen_or_evenly_lit(tmp_path):
    """``ArRun.render_frame`` (evaluation, viewer) reads RUN/photometric.json: "as seen by the scope"
    is the scope's look of that frame, "evenly lit" the albedo; a run without the model gives
    the same image for both."""
    from arthrosplat.ar.model import render_as_seen
    from arthrosplat.ar.session import ArRun
    from arthrosplat.errors import ArthrosplatError

    from helpers.ar_runs import AR_CAMERA as CAMERA
    from helpers.ar_runs import ligament_scene, make_run, scene_poses

    model, _ = ligament_scene()
    paths = make_run(tmp_path, model, scene_poses())
    run = ArRun(paths)
    frame = int(run.trajectory[0][1])
    plain_seen, plain_even = run.render_frame(frame), run.render_frame(frame, "evenly lit")
    np.testing.assert_array_equal(plain_seen, plain_even)
    scope = PhotometricModel([frame], 20.0, (CAMERA.width / 2, CAMERA.height / 2, 0.5 * CAMERA.height),
                             (CAMERA.width, CAMERA.height), PhotometricConfig())
    with torch.no_grad():
        scope.vignetting.copy_(torch.tensor([-0.8, 0.0, 0.0], dtype=torch.float64))
    scope.save(paths.photometric)
    run = ArRun(paths)
    seen, even = run.render_frame(frame), run.render_frame(frame, "evenly lit")
    np.testing.assert_array_equal(even, plain_even)
    expected = render_as_seen(run.model, scope, run.pose(frame), CAMERA.K, CAMERA.width, CAMERA.height, frame)
    np.testing.assert_array_equal(seen, np.round(expected * 255).astype(np.uint8))
    assert np.abs(seen.astype(int) - even.astype(int)).max() > 10
    with pytest.raises(ArthrosplatError, match="lighting"):
        run.render_frame(frame, "daylight")


# --- the trainer's hook ----------------------------------------------------------------------------
def trainer_scene():
    """A textured plane of surfels lit by the scope's light, seen from four distances with known gains
    (three training views, frame 4 held out)."""
    from arthrosplat.camera import Camera
    from arthrosplat.splat.gaussians import quats_from_normals
    from arthrosplat.splat.rasterizer import rasterization
    from arthrosplat.splat.scene import Scene, View

    # A wavy sheet seen obliquely: a flat sheet seen head-on cannot tell the exposure from the
    # fall-off (1/d² = cos²θ / h², so gains ∝ h^x and a profile ∝ cos^−x fit it equally well).
    means, _, scales = plane_scene(30, half=14.0)
    means[:, 2] = 1.5 * np.sin(means[:, 0] / 3.0)
    normals = np.stack([-0.5 * np.cos(means[:, 0] / 3.0), np.zeros(len(means)), np.ones(len(means))], axis=1)
    quats = quats_from_normals(normals)
    rng = np.random.default_rng(5)
    albedo = np.clip(0.5 + 0.3 * np.sin(means[:, :1] * [0.9, 1.3, 0.7]) * np.cos(means[:, 1:2] * 0.8), 0, 1)
    frames = [0, 4, 8, 12]
    # Frame 4 is held out; its gain is the log-linear interpolation of frames 0 and 8's.
    truth = model_with(frames, [-1.0, -0.3], [-0.2, -0.1, 0.0], 0.05, np.log([1.0, 1.2, 1.44, 0.8]))
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)
    K = t(intrinsics())
    mask = torch.ones(HEIGHT, WIDTH)
    views = []
    for frame, height in zip(frames, (9.0, 12.0, 15.0, 18.0)):
        side = rng.choice([-1.0, 1.0], 2) * rng.uniform(3.0, 5.0, 2)
        viewmat = t(look_at(np.array([side[0], side[1], height]), np.zeros(3)))
        with torch.no_grad():
            colours = truth(t(means), t(quats), t(scales), t(albedo), viewmat[None], K[None], WIDTH, HEIGHT,
                            [frame]).float()
            out, alpha, _ = rasterization(t(means), t(quats), t(scales), torch.full((len(means),), 0.95), colours,
                                          viewmat[None], K[None], WIDTH, HEIGHT, render_mode="RGB+ED+N",
                                          backgrounds=torch.zeros(1, 3), backend="cpu")
        normals = out[0, ..., 4:7] / out[0, ..., 4:7].norm(dim=-1, keepdim=True).clamp_min(1e-8)
        views.append(View(frame, out[0, ..., :3].clamp(0, 1), mask, viewmat, K, out[0, ..., 3],
                          (alpha[0, ..., 0] > 0.5).float(), normals))
    camera = Camera(WIDTH, HEIGHT, FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2)
    heldout = [replace(views[1], depth=None, confidence=None, normals=None)]
    return Scene(camera, [views[0], views[2], views[3]], heldout, [],
                 means[::10].copy(), np.round(albedo[::10] * 255).astype(np.uint8), 12.0, 4, 4)


def trainer_config(**changes):
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.strategy import DensifyStrategy

    base = TrainConfig(iterations=60, init_points=600, checkpoint_every=0, eval_frames=0, sh_degree=0,
                       device="cpu", backend="cpu",
                       densify=DensifyStrategy(refine_start_iter=10, refine_every=10, reset_every=1000,
                                               max_gaussians=1500))
    return replace(base, **changes)


@pytest.fixture(scope="module")
def lit_scene():
    return trainer_scene()


def test_trainer_without_the_model_is_the_plain_trainer(lit_scene, one_thread):
    """Model off: ``render_view`` renders the SH colours exactly as the rasterizer does, and the
    new configuration fields change nothing — same parameters and losses, bit for bit."""
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.gaussians import activated
    from arthrosplat.splat.initialisation import flat_log_scale, initial_parameters
    from arthrosplat.splat.rasterizer import rasterization
    from arthrosplat.splat.render import render_view
    from arthrosplat.splat.train import train

    conf = trainer_config()
    params = initial_parameters(lit_scene, conf)
    flat = flat_log_scale(lit_scene, conf)
    view = lit_scene.train[0]
    hooked, _, _ = render_view(params, view, sh_degree=0, flat_log=flat, render_mode="RGB", backend="cpu")
    means, quats, scales, opacities, sh = activated(params, flat)
    plain, _, _ = rasterization(means, quats, scales, opacities, sh, view.viewmat[None], view.K[None], WIDTH, HEIGHT,
                                sh_degree=0, backend="cpu", backgrounds=torch.zeros(1, 3))
    assert torch.equal(hooked, plain[0])
    first, history_a = train(lit_scene, conf, torch.device("cpu"))
    from_dict = TrainConfig.from_dict({k: v for k, v in conf.to_dict().items() if k != "photometric_config"})
    second, history_b = train(lit_scene, from_dict, torch.device("cpu"), photometric=None)
    assert all(torch.equal(first[name], second[name]) for name in first.keys())
    assert history_a["steps"] == history_b["steps"]


def test_trainer_with_the_model_beats_plain_on_a_held_out_exposure(lit_scene, one_thread, tmp_path):
    """The held-out frame's exposure differs from the training frames'; the model interpolates it.
    (The gains themselves are not checked here: on a nearly planar sheet the exposure trades
    against the fall-off, see docs/photometric.md; the model-level fit above checks recovery.)"""
    from arthrosplat.splat.checkpoints import load_checkpoint
    from arthrosplat.splat.initialisation import flat_log_scale
    from arthrosplat.splat.photometric import model_for_scene
    from arthrosplat.splat.results import evaluate_views
    from arthrosplat.splat.train import train

    conf = trainer_config(photometric=True, iterations=150)
    model = model_for_scene(lit_scene, conf.photometric_config)
    params, _ = train(lit_scene, conf, torch.device("cpu"), photometric=model, checkpoints=tmp_path)
    saved = model_for_scene(lit_scene, conf.photometric_config)
    load_checkpoint(next(tmp_path.glob("step_*.pt")), conf, torch.device("cpu"), photometric=saved)
    torch.testing.assert_close(saved.gains(), model.gains().detach(), rtol=0, atol=0)
    flat = flat_log_scale(lit_scene, conf)
    held = evaluate_views(params, lit_scene.held_keyframes, conf, flat, photometric=model)
    plain_params, _ = train(lit_scene, replace(conf, photometric=False), torch.device("cpu"))
    plain = evaluate_views(plain_params, lit_scene.held_keyframes, conf, flat)
    assert held["psnr"] > plain["psnr"] + 2.0


def test_photometric_model_is_on_by_default_and_the_cli_switches_it():
    import argparse

    from arthrosplat.splat.cli import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    assert train_config_from_args(parser.parse_args(["--photometric"])).photometric is True
    assert train_config_from_args(parser.parse_args([])).photometric is True
    assert train_config_from_args(parser.parse_args(["--no-photometric"])).photometric is False


def test_loss_options_of_the_cli():
    """``--losses`` switches terms off, ``--opacity-weight`` sets the regulariser (off by default)."""
    import argparse

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.splat.cli import add_train_arguments, train_config_from_args

    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    default = train_config_from_args(parser.parse_args([])).losses
    assert default.opacity == 0.0 and default.depth_start == 0.2
    assert train_config_from_args(parser.parse_args(["--opacity-weight", "0.01"])).losses.opacity == 0.01
    only_depth = train_config_from_args(parser.parse_args(["--losses", "depth", "--opacity-weight", "0.02"])).losses
    assert only_depth.depth_start == 0.2 and only_depth.normal_start == 0.0 and only_depth.opacity == 0.02
    with pytest.raises(ArthrosplatError, match="opacity-weight"):
        train_config_from_args(parser.parse_args(["--opacity-weight", "-1"]))
