"""Per-frame affine colour in the photometric model (``PhotometricConfig(colour_bias=True)``):
colours, interpolation, regulariser, fit, JSON and checkpoint state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arthrosplat.splat.config import PhotometricConfig
from arthrosplat.splat.photometric import PhotometricModel

from helpers.photometric_scenes import HEIGHT, WIDTH, synthetic_observations


def _with_bias(truth: PhotometricModel, bias: np.ndarray, **config) -> PhotometricModel:
    """``truth``'s light and gains with ``colour_bias`` on and the biases set to ``bias [F, 3]``."""
    data = truth.to_json()
    data["config"] = {**data["config"], "colour_bias": True, **config}
    for row, b in zip(sorted(data["frames"], key=lambda r: r["index"]), bias):
        row["bias"] = [float(x) for x in b]
    return PhotometricModel.from_json(data)


def test_colours_are_the_gain_model_plus_the_frame_bias_interpolated_between_frames():
    args, albedo, viewmats, Ks, frames, truth, observed, _ = synthetic_observations()
    bias = np.random.default_rng(1).normal(0, 0.05, (len(frames), 3))
    model = _with_bias(truth, bias)
    with torch.no_grad():
        colours = model(*args, torch.tensor(albedo), torch.tensor(viewmats), Ks, WIDTH, HEIGHT, frames)
    np.testing.assert_allclose(colours.numpy(), observed.numpy() + bias[:, None, :], rtol=0, atol=1e-12)
    # Frame 4 lies a third of the way from learned frame 3 to 6; beyond the ends the bias is held.
    np.testing.assert_allclose(model.bias_of(4).detach().numpy(), bias[1] + (bias[2] - bias[1]) / 3, atol=1e-12)
    np.testing.assert_allclose(model.bias_of(40).detach().numpy(), bias[-1], atol=1e-12)
    expected = float((bias**2).mean())
    assert float((model.regulariser() - truth.regulariser()).detach()) == pytest.approx(expected, rel=1e-12)
    assert np.array_equal(truth.bias_of(4).numpy(), np.zeros(3))


def test_fit_recovers_a_known_per_frame_bias():
    args, albedo, viewmats, Ks, frames, truth, observed, visible = synthetic_observations()
    bias = np.random.default_rng(2).normal(0, 0.04, (len(frames), 3))
    target = observed + torch.tensor(bias)[:, None, :]
    model = _with_bias(truth, np.zeros_like(bias), bias_weight=0.0)
    optimizer = torch.optim.LBFGS([model.bias], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-14,
                                  tolerance_change=1e-16)
    seen = visible[..., None].double()

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        colours = model(*args, torch.tensor(albedo), torch.tensor(viewmats), Ks, WIDTH, HEIGHT, frames)
        loss = (((colours - target) ** 2) * seen).sum() / seen.sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    np.testing.assert_allclose(model.bias.detach().numpy(), bias, atol=1e-6)


def test_bias_survives_json_and_state_dict_and_gain_only_models_keep_their_keys(tmp_path):
    *_, truth, _, _ = synthetic_observations()
    bias = np.random.default_rng(3).normal(0, 0.05, (len(truth.frames), 3))
    model = _with_bias(truth, bias)
    model.save(tmp_path / "photometric.json")
    again = PhotometricModel.load(tmp_path / "photometric.json")
    np.testing.assert_allclose(again.bias.detach().numpy(), bias, atol=1e-15)
    state = model.state_dict()
    assert "bias" in state and "bias" not in truth.state_dict()
    fresh = PhotometricModel(truth.frames, truth.reference_distance, truth.field_stop, truth.image_size,
                             PhotometricConfig(colour_bias=True))
    fresh.load_state_dict(state)
    assert torch.equal(fresh.bias, model.bias)
    assert any(p is model.bias for group in model.optimizer().param_groups for p in group["params"])


def test_training_with_affine_colour_resumes_to_the_identical_model(tmp_path):
    from dataclasses import replace

    from arthrosplat.splat.photometric import model_for_scene
    from arthrosplat.splat.train import train

    from helpers.train_scenes import small_config, synthetic_scene

    scene = synthetic_scene()
    conf = replace(small_config(iterations=20, checkpoint_every=5, densify_until=1.0), photometric=True,
                   photometric_config=PhotometricConfig(colour_bias=True, per_channel_gain=True))
    full_model = model_for_scene(scene, conf.photometric_config)
    uninterrupted, _ = train(scene, conf, torch.device("cpu"), photometric=full_model)
    assert float(full_model.bias.detach().abs().max()) > 0        # it was trained
    folder = tmp_path / "checkpoints"
    train(scene, conf, torch.device("cpu"), checkpoints=folder, stop_after=10,
          photometric=model_for_scene(scene, conf.photometric_config))
    resumed_model = model_for_scene(scene, conf.photometric_config)
    resumed, history = train(scene, conf, torch.device("cpu"), checkpoints=folder, photometric=resumed_model)
    assert history["resumed_from"] == 10
    for name in uninterrupted:
        assert torch.equal(uninterrupted[name], resumed[name]), name
    assert torch.equal(full_model.bias, resumed_model.bias)
