"""The benchmarks' training curve (``benchmarks/_common.py``) and ``train``'s ``on_step`` hook."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from _common import TrainingCurve, heldout_scores, score_saved_renders  # noqa: E402
from arthrosplat.splat.initialisation import flat_log_scale
from arthrosplat.splat.results import evaluate_views
from arthrosplat.splat.train import train  # noqa: E402

from helpers.train_scenes import small_config, synthetic_scene  # noqa: E402


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_curve_samples_evenly_and_leaves_its_own_evaluation_out_of_the_cpu_seconds():
    clock = FakeClock()
    calls = []

    def evaluate(params, scene, photometric):
        calls.append(len(params["means"]))
        clock.now += 5.0  # each evaluation costs 5 CPU seconds, which must not count as training
        return 20.0 + len(calls), 0.5

    curve = TrainingCurve(100, evaluate, points=4, clock=clock)
    params = {"means": torch.zeros(7, 3)}
    for done in range(0, 101):
        curve(done, params, None, None)
        clock.now += 0.5  # one training step: 0.5 CPU seconds
    assert [e["step"] for e in curve.entries] == [0, 25, 50, 75, 100]
    assert [e["cpu_s"] for e in curve.entries] == pytest.approx([0.0, 12.5, 25.0, 37.5, 50.0])
    assert [e["heldout_psnr"] for e in curve.entries] == [21.0, 22.0, 23.0, 24.0, 25.0]
    assert all(e["gaussians"] == 7 and e["heldout_ssim"] == 0.5 for e in curve.entries)
    assert curve.evaluating_cpu_s == pytest.approx(25.0)


@pytest.mark.slow  # four short trainings: ~1 min on a loaded 2-core machine
@pytest.mark.parametrize("photometric", [False, True])
def test_training_with_the_curve_is_bit_identical_to_training_without(photometric):
    from arthrosplat.splat.photometric import model_for_scene

    scene = synthetic_scene()
    conf = replace(small_config(iterations=40, densify_until=1.0), photometric=photometric)

    def light():
        return model_for_scene(scene, conf.photometric_config) if photometric else None

    plain, plain_history = train(scene, conf, torch.device("cpu"), photometric=light())
    curve = TrainingCurve(conf.iterations, heldout_scores(conf), points=4)
    model = light()
    hooked, hooked_history = train(scene, conf, torch.device("cpu"), photometric=model, on_step=curve)
    assert {d["step"] for d in plain_history["densify"]}, "densification must run inside the sampled steps"
    for name in plain.keys():
        assert torch.equal(plain[name], hooked[name]), name
    assert plain_history["steps"] == hooked_history["steps"]
    assert [e["step"] for e in curve.entries] == [0, 10, 20, 30, 40]
    # the last point is the trained model's held-out score, as the stage's summary computes it
    final = evaluate_views(hooked, scene.held_keyframes + scene.held_frames, conf, flat_log_scale(scene, conf),
                           photometric=model)
    assert curve.entries[-1]["heldout_psnr"] == pytest.approx(np.mean([f["psnr"] for f in final["frames"]]))
    assert curve.entries[-1]["gaussians"] == len(hooked["means"])
    assert curve.entries[-1]["heldout_psnr"] > curve.entries[0]["heldout_psnr"]
    assert all(b["cpu_s"] >= a["cpu_s"] for a, b in zip(curve.entries, curve.entries[1:]))


def test_saved_renders_are_scored_inside_the_run_mask_with_and_without_highlights(tmp_path):
    from arthrosplat.evaluate.images import fov_scores
    from arthrosplat.io import write_image

    rng = np.random.default_rng(0)
    H, W = 48, 64
    yy, xx = np.mgrid[:H, :W] + 0.5
    fov = (xx - W / 2) ** 2 + (yy - H / 2) ** 2 < 22**2
    write_image(tmp_path / "mask.png", fov.astype(np.uint8) * 255)
    expected = []
    for i in range(2):
        target = np.clip(np.array([160, 80, 70]) * (0.8 + 0.2 * rng.random((H, W, 1))), 0, 255).astype(np.uint8)
        render = np.clip(target + rng.normal(0, 4, target.shape), 0, 255).astype(np.uint8)
        target[(xx - 30) ** 2 + (yy - 20) ** 2 < 9] = 250  # a highlight the render does not have
        render[~fov] = 0
        write_image(tmp_path / "splat" / "renders" / f"{i:06d}.png", np.concatenate([target, render], axis=1))
        expected.append(fov_scores(render, target, fov))
    out = score_saved_renders(tmp_path)
    assert out["renders"] == 2
    for key in ("psnr", "ssim", "psnr_no_specular", "ssim_no_specular", "specular_share"):
        assert out[key] == pytest.approx(np.mean([e[key] for e in expected]), abs=1e-4), key
    assert out["psnr_no_specular"] > out["psnr"] and out["specular_share"] > 0
    # a hand-made mask that leaves out the left half scores only the right half
    reference = np.ones((2 * H, 2 * W), np.uint8) * 255
    reference[:, :W] = 0
    write_image(tmp_path / "reference.png", reference)
    half = score_saved_renders(tmp_path, tmp_path / "reference.png")
    assert half["psnr"] != out["psnr"]


def test_the_plot_skips_points_without_a_held_out_score(tmp_path):
    from _common import plot_curves

    curves = {"a": [{"step": 0, "cpu_s": 0.0, "heldout_psnr": 20.0, "heldout_ssim": 0.7, "gaussians": 5},
                    {"step": 10, "cpu_s": 1.0, "heldout_psnr": 22.0, "heldout_ssim": 0.8, "gaussians": 5}],
              "no held-out views": [{"step": 0, "cpu_s": 0.0, "heldout_psnr": None, "heldout_ssim": None,
                                     "gaussians": 5}]}
    plot_curves(tmp_path / "curve.png", curves)
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
