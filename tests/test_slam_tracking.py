"""Point tracking: shifts are recovered, illumination changes are normalised away, bad tracks end."""

from __future__ import annotations

import cv2
import numpy as np

from arthrosplat.slam.tracking import LKTracker, inside_mask, normalise_illumination, sample_points

H, W = 160, 192


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, size=(H, W)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 2.0)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return (40 + 170 * smooth).astype(np.float32)


def _shift(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(image, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def _interior_points(image: np.ndarray, margin: int = 25) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[margin:-margin, margin:-margin] = True
    return sample_points(image, mask, np.zeros((0, 2)), 200, 6.0)


def test_tracker_recovers_a_subpixel_shift():
    base = _texture()
    shift = np.array([3.3, -2.6])
    moved = _shift(base, *shift)
    a, b = base.astype(np.uint8), moved.astype(np.uint8)
    uv = _interior_points(a)
    assert len(uv) > 50
    out, ok = LKTracker().track(a, b, uv)
    assert ok.mean() > 0.95
    err = np.linalg.norm(out[ok] - uv[ok] - shift, axis=1)
    assert np.median(err) < 0.05
    assert np.percentile(err, 95) < 0.2


def test_tracker_uses_the_motion_guess_for_large_shifts():
    base = _texture(1)
    shift = np.array([45.0, 0.0])
    moved = _shift(base, *shift)
    a, b = base.astype(np.uint8), moved.astype(np.uint8)
    uv = _interior_points(a, margin=50)
    tracker = LKTracker(levels=1)
    _, ok_blind = tracker.track(a, b, uv)
    out, ok = tracker.track(a, b, uv, guess=uv + shift + 1.0)
    assert ok.mean() > 0.9 and ok_blind.mean() < 0.5
    assert np.median(np.linalg.norm(out[ok] - uv[ok] - shift, axis=1)) < 0.1


def test_forward_backward_check_ends_occluded_tracks():
    base = _texture(2)
    moved = _shift(base, 1.0, 1.0)
    moved[60:110, 70:130] = _texture(3)[60:110, 70:130]  # something else covers this region
    a, b = base.astype(np.uint8), moved.astype(np.uint8)
    uv = _interior_points(a)
    _, ok = LKTracker().track(a, b, uv)
    inside = (uv[:, 0] > 80) & (uv[:, 0] < 120) & (uv[:, 1] > 70) & (uv[:, 1] < 100)
    outside = (uv[:, 0] < 60) | (uv[:, 0] > 140) | (uv[:, 1] < 50) | (uv[:, 1] > 120)
    assert inside.sum() > 5
    assert ok[inside].mean() < 0.3
    assert ok[outside].mean() > 0.9


def test_local_normalisation_removes_a_light_falloff():
    base = _texture(4)
    yy, xx = np.mgrid[0:H, 0:W]
    falloff = 0.35 + 0.65 * np.exp(-((xx - 40) ** 2 + (yy - 40) ** 2) / (2 * 80.0 ** 2))
    lit = np.clip(base * falloff, 0, 255).astype(np.uint8)
    mask = np.ones((H, W), dtype=bool)
    plain = normalise_illumination(base.astype(np.uint8), mask, "local")
    relit = normalise_illumination(lit, mask, "local")
    core = (slice(20, -20), slice(20, -20))
    # Without normalisation the images differ by tens of grey levels; after it, by a few.
    raw_diff = np.abs(base.astype(np.float32) - lit.astype(np.float32))[core].mean()
    norm_diff = np.abs(plain.astype(np.float32) - relit.astype(np.float32))[core].mean()
    assert raw_diff > 30
    assert norm_diff < 0.25 * raw_diff


def test_scope_normalisation_removes_exposure_and_radial_fall_off():
    """A frame under gain g and vignetting exp(b ρ² + c ρ⁴) inside a circular stop normalises to
    the same image as the evenly lit frame; the fit recovers the radial model itself."""
    from arthrosplat.slam.tracking import scope_brightness

    base = 60.0 + 0.5 * _texture(7)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    cx, cy, radius = W / 2, H / 2, 0.45 * min(H, W)
    mask = (xx - cx) ** 2 + (yy - cy) ** 2 < radius**2
    radius = np.sqrt(mask.sum() / np.pi)   # the stop the fit infers from the mask's area
    rho2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / radius**2
    look = 0.8 * np.exp(-0.9 * rho2 + 0.2 * rho2**2)
    lit = np.clip(base * look, 0, 255)
    fitted = scope_brightness(lit.astype(np.uint8), mask) / scope_brightness(base.astype(np.uint8), mask)
    assert np.abs(fitted / look - 1)[mask].max() < 0.05
    plain = normalise_illumination(base.astype(np.uint8), mask, "scope").astype(np.float32)
    relit = normalise_illumination(lit.astype(np.uint8), mask, "scope").astype(np.float32)
    raw_diff = np.abs(base - lit)[mask].mean()
    assert raw_diff > 30
    assert np.abs(plain - relit)[mask].mean() < 0.1 * raw_diff


def test_normalisation_greys_out_the_border():
    gray = _texture(5).astype(np.uint8)
    mask = np.zeros((H, W), dtype=bool)
    mask[20:-20, 20:-20] = True
    for method in ("local", "scope", "clahe", "none"):
        out = normalise_illumination(gray, mask, method)
        assert out.dtype == np.uint8 and out.shape == gray.shape
        assert np.all(out[~mask] == 128)


def test_sampling_respects_mask_and_existing_tracks():
    gray = _texture(6).astype(np.uint8)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    mask = (xx - W / 2) ** 2 + (yy - H / 2) ** 2 < 60 ** 2
    existing = np.array([[96.0, 80.0], [70.0, 70.0]])
    uv = sample_points(gray, mask, existing, 300, 8.0)
    assert len(uv) > 50
    assert inside_mask(mask, uv).all()
    d = np.linalg.norm(uv[:, None, :] - existing[None], axis=2)
    assert d.min() >= 7.0
    pair = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9
    assert pair.min() >= 7.9
