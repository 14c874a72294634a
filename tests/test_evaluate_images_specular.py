"""Held-out scores without the specular highlights (issue 13): ``evaluate.images.fov_scores``."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.evaluate.images import fov_scores, masked_ssim
from arthrosplat.ingest.specular import margin_px, specular_mask

H, W = 96, 120


def tissue(seed: int = 0) -> np.ndarray:
    """Reddish textured tissue well below the highlight levels: ``[H, W, 3]`` uint8."""
    rng = np.random.default_rng(seed)
    base = np.array([170.0, 80.0, 70.0]) * (0.8 + 0.2 * rng.random((H, W, 1)))
    return np.clip(base, 0, 255).astype(np.uint8)


def disc(cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W] + 0.5
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


@pytest.fixture()
def scene():
    fov = disc(W / 2, H / 2, 45)
    gt = tissue()
    highlight = disc(50, 40, 4)
    gt[highlight] = 252  # the mirrored light: near-saturated and white
    rng = np.random.default_rng(1)
    # the render: the tissue a static model would give (no highlight) plus a small error everywhere
    pred = np.clip(tissue().astype(np.float64) + rng.normal(0, 3, (H, W, 3)), 0, 255).astype(np.uint8)
    return gt, pred, fov, highlight


def test_scores_without_the_highlight_match_a_direct_numpy_computation(scene):
    from skimage.metrics import structural_similarity

    gt, pred, fov, highlight = scene
    out = fov_scores(pred, gt, fov)
    # the detection covers the synthetic highlight, and not much more than it with its margin
    grown = disc(50, 40, 4 + margin_px(H, W) + 1.5)
    excluded_share = out["specular_share"] * fov.sum()
    assert highlight.sum() <= excluded_share <= grown.sum()
    diff = pred.astype(np.float64) - gt.astype(np.float64)
    psnr_all = 10 * np.log10(255.0**2 / np.mean(diff[fov] ** 2))
    assert out["psnr"] == pytest.approx(psnr_all, abs=1e-9)
    # PSNR without: over the FOV less the detected highlights (the detection training uses)
    detected = specular_mask(gt, fov)
    assert detected[highlight].all()
    keep = fov & ~detected
    assert out["psnr_no_specular"] == pytest.approx(10 * np.log10(255.0**2 / np.mean(diff[keep] ** 2)), abs=1e-9)
    assert out["psnr_no_specular"] > out["psnr"] + 3.0  # the highlight dominated the error
    # SSIM without: skimage's map of the FOV-blacked images, averaged off the highlight and the border
    black = np.where(fov[..., None], pred, 0), np.where(fov[..., None], gt, 0)
    _, full = structural_similarity(*black, data_range=255, channel_axis=-1, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, full=True)
    pad = 5  # (11 - 1) / 2 for the σ = 1.5 window
    inner = np.zeros_like(fov)
    inner[pad:-pad, pad:-pad] = True
    assert out["ssim_no_specular"] == pytest.approx(float(full[fov & ~detected & inner].mean()), abs=1e-9)
    assert out["ssim"] == pytest.approx(float(full[fov & inner].mean()), abs=1e-9)
    assert out["ssim_no_specular"] > out["ssim"]


def test_without_a_highlight_both_pairs_agree(scene):
    _, pred, fov, _ = scene
    gt = tissue()
    out = fov_scores(pred, gt, fov)
    assert out["specular_share"] == 0.0
    assert out["psnr_no_specular"] == out["psnr"] and out["ssim_no_specular"] == out["ssim"]


def test_exclude_leaves_the_windows_alone(scene):
    gt, pred, fov, highlight = scene
    # excluding nothing is the plain masked SSIM; excluding pixels changes only which are averaged
    assert masked_ssim(pred, gt, fov, exclude=np.zeros_like(fov)) == masked_ssim(pred, gt, fov)
    assert masked_ssim(pred, gt, fov, exclude=highlight) != masked_ssim(pred, gt, fov & ~highlight)
