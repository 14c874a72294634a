"""The robust mask against transient content (``splat/losses.py: RobustMask``) and its use in the loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arthrosplat.splat.losses import RobustMask, photometric_loss


def lower_median(values: np.ndarray) -> float:
    """The median as torch defines it (the lower of the two middle values)."""
    ordered = np.sort(np.ravel(values))
    return float(ordered[(len(ordered) - 1) // 2])


def residual_field(seed: int = 0) -> tuple[torch.Tensor, np.ndarray, list[tuple[int, int]]]:
    """``[64, 80]`` residuals: small noise, a 20×24 block of large ones (an instrument) and a few
    isolated large ones (edges, noise)."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.0, 0.05, size=(64, 80))
    blob = np.zeros((64, 80), bool)
    blob[10:30, 40:64] = True
    r[blob] = rng.uniform(0.3, 0.6, size=blob.sum())
    singles = [(50, 10), (45, 30), (5, 5), (60, 70)]
    for y, x in singles:
        r[y, x] = 0.8
    return torch.tensor(r, dtype=torch.float32), blob, singles


def test_threshold_is_a_running_percentile_of_relative_residuals() -> None:
    r, blob, _ = residual_field()
    robust = RobustMask(0.9, warmup=0.0, rate=0.1)
    first_mask = robust(r, torch.ones_like(r), 1.0)
    relative = r.numpy() / lower_median(r.numpy())
    first = np.quantile(relative, 0.9)
    assert robust.threshold == pytest.approx(first, rel=1e-5)
    # A frame the model renders twice as bad everywhere (an exposure not yet matched) is not an
    # outlier as a whole: the same pixels drop, the threshold stays.
    second_mask = robust(2.0 * r, torch.ones_like(r), 1.0)
    assert robust.threshold == pytest.approx(first, rel=1e-5)
    assert torch.equal(first_mask, second_mask)
    other = r.clone()
    other[~torch.tensor(blob)] *= 0.5
    robust(other, torch.ones_like(r), 1.0)
    relative = other.numpy() / lower_median(other.numpy())
    assert robust.threshold == pytest.approx(0.9 * first + 0.1 * np.quantile(relative, 0.9), rel=1e-5)


def test_warm_up_keeps_everything_then_blobs_drop_and_isolated_pixels_stay() -> None:
    r, blob, singles = residual_field()
    weight = torch.ones_like(r)
    robust = RobustMask(0.9, warmup=0.5)
    assert torch.all(robust(r, weight, 0.2) == 1)
    out = robust(r, weight, 0.6).numpy()
    inner = np.zeros_like(blob)
    inner[11:29, 41:63] = True
    assert np.all(out[inner] == 0)
    for y, x in singles:
        assert out[y, x] == 1
    ring = np.zeros_like(blob)
    ring[9:31, 39:65] = True
    assert np.all(out[blob] == 0)
    assert (out[ring & ~blob] == 0).mean() > 0.95   # the rim goes with the blob (corners are rounded)
    assert out[~ring].mean() > 0.98
    assert robust.outlier_share[-1] == pytest.approx(1.0 - out.mean(), abs=1e-6)


def test_pixels_outside_the_weight_do_not_set_the_threshold() -> None:
    r, blob, _ = residual_field()
    weight = torch.tensor(~blob, dtype=torch.float32)
    robust = RobustMask(0.9, warmup=0.0)
    robust(r, weight, 1.0)
    kept = r.numpy()[~blob]
    assert robust.threshold == pytest.approx(np.quantile(kept / lower_median(kept), 0.9), rel=1e-5)


def test_training_loss_leaves_the_outliers_and_the_kept_out_pixels_out() -> None:
    from arthrosplat.splat.config import TrainConfig
    from arthrosplat.splat.render import training_loss
    from arthrosplat.splat.scene import View

    rng = np.random.default_rng(3)
    H, W = 48, 64
    target = torch.tensor(rng.uniform(0.2, 0.8, size=(H, W, 3)), dtype=torch.float32)
    render = target + torch.tensor(rng.normal(0, 0.01, size=(H, W, 3)), dtype=torch.float32)
    render[5:25, 10:40] = 1.0                 # an instrument in the target that the model lacks
    keep = torch.ones(H, W)
    keep[40:44, 50:54] = 0.0                  # a specular highlight
    render[40:44, 50:54] = 0.0
    view = View(0, target, torch.ones(H, W), torch.eye(4), torch.eye(3), confidence=torch.ones(H, W), keep=keep)
    conf = TrainConfig()
    weights = {"depth": 0.0, "consistency": 0.0, "normal": 0.0, "smoothness": 0.0, "opacity": 0.0}
    robust = RobustMask(0.9, warmup=0.0)
    robust.threshold = 5.0                    # relative residual, as set by frames without the instrument
    loss, _ = training_loss(conf, weights, view, render, torch.ones(H, W), {}, robust, 1.0)
    clean = torch.ones(H, W)
    clean[4:26, 9:41] = 0.0                   # the instrument and its one-pixel rim
    clean[40:44, 50:54] = 0.0
    expected = photometric_loss(render, target, clean, conf.losses.ssim_lambda)
    assert float(loss) == pytest.approx(float(expected), rel=0.05)
    plain, _ = training_loss(conf, weights, view, render, torch.ones(H, W), {}, None)
    assert float(plain) > 3 * float(loss)


def test_swept_volume_share_counts_opaque_gaussians_inside_the_capsules() -> None:
    from arthrosplat.evaluate.transient import distance_to_segments, swept_volume_share

    rng = np.random.default_rng(7)
    tips = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    bases = np.array([[0.0, 0.0, 20.0], [10.0, 20.0, 0.0]])
    points = rng.uniform(-5, 25, size=(4000, 3))
    # Independent distance: dense samples along both segments.
    s = np.linspace(0, 1, 4001)[:, None]
    samples = np.concatenate([tips[0] + s * (bases[0] - tips[0]), tips[1] + s * (bases[1] - tips[1])])
    brute = np.sqrt(((points[:, None, :] - samples[None]) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(distance_to_segments(points, tips, bases), brute, atol=1e-2)
    opacities = rng.uniform(0, 1, size=len(points))
    result = swept_volume_share(points, opacities, tips, bases, 2.0)
    inside = brute <= 2.0
    assert result["inside"] == inside.sum() and result["opaque"] == (opacities > 0.5).sum()
    assert result["opaque_inside"] == (inside & (opacities > 0.5)).sum()
    assert result["share"] == pytest.approx(result["opaque_inside"] / result["opaque"])


def test_resume_with_the_robust_mask_gives_the_identical_model(tmp_path) -> None:
    from dataclasses import replace

    from arthrosplat.splat.checkpoints import load_checkpoint
    from arthrosplat.splat.train import train

    from helpers.train_scenes import small_config, synthetic_scene

    scene = synthetic_scene()
    base = small_config(iterations=40, checkpoint_every=5, densify_until=1.0)
    conf = replace(base, losses=replace(base.losses, robust_percentile=0.8, robust_warmup=0.2))
    uninterrupted, history = train(scene, conf, torch.device("cpu"))
    assert history["robust_outlier_share"] > 0
    folder = tmp_path / "checkpoints"
    train(scene, conf, torch.device("cpu"), checkpoints=folder, stop_after=25)
    _, _, _, state = load_checkpoint(folder / "step_000025.pt", conf, torch.device("cpu"))
    assert state["robust_threshold"] > 0
    resumed, _ = train(scene, conf, torch.device("cpu"), checkpoints=folder)
    for name in uninterrupted.keys():
        assert torch.equal(uninterrupted[name], resumed[name]), name
