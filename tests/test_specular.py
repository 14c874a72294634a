"""Specular-highlight detection (``ingest/specular.py``) against synthetic blobs of known extent."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.ingest.specular import (
    CORE_LEVEL,
    HALO_LEVEL,
    MAX_BLOB_FRACTION,
    MAX_CHROMA,
    margin_px,
    specular_mask,
)

H, W = 120, 160


def tissue(seed: int = 0) -> np.ndarray:
    """``[H, W, 3]`` uint8 red tissue, bright enough that its red channel clips in places."""
    rng = np.random.default_rng(seed)
    level = rng.uniform(0.55, 1.15, size=(H, W, 1))
    return np.clip(level * np.array([235.0, 120.0, 95.0]), 0, 255).astype(np.uint8)


def distance_to(cx: float, cy: float) -> np.ndarray:
    """``[H, W]`` distance (px) of every pixel centre to ``(cx, cy)``."""
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    return np.hypot(u[None, :] - cx, v[:, None] - cy)


def paint_disc(image: np.ndarray, cx: float, cy: float, radius: float, rgb: tuple[int, int, int]) -> np.ndarray:
    inside = distance_to(cx, cy) <= radius
    image[inside] = rgb
    return inside


def test_white_discs_are_found_with_their_margin() -> None:
    image = tissue()
    discs = [(30.0, 30.0, 3.0), (100.0, 40.0, 5.0), (60.0, 90.0, 2.0)]
    for cx, cy, r in discs:
        paint_disc(image, cx, cy, r, (254, 252, 249))
    mask = specular_mask(image)
    m = margin_px(H, W)
    for cx, cy, r in discs:
        d = distance_to(cx, cy)
        # Everything within the radius plus the margin (one pixel of slack for the digital disc).
        assert mask[d <= r + m - 1.0].all()
        local = d <= r + m + 8.0
        assert not mask[local & (d > r + m + 1.5)].any()
    expected = np.zeros((H, W), dtype=bool)
    for cx, cy, r in discs:
        expected |= distance_to(cx, cy) <= r + m
    iou = (mask & expected).sum() / (mask | expected).sum()
    assert iou > 0.85


def test_soft_highlight_grows_into_its_halo() -> None:
    image = tissue(1).astype(np.float64)
    d = distance_to(80.0, 60.0)
    # A Gaussian white spot on the tissue: white at the peak, fading into the red.
    weight = np.exp(-0.5 * (d / 3.0) ** 2)[..., None]
    image = np.clip((1.0 - weight) * image + weight * 255.0, 0, 255).astype(np.uint8)
    mask = specular_mask(image)
    rgb = image.astype(int)
    halo = ((rgb.max(axis=2) >= HALO_LEVEL) & ((rgb.max(axis=2) - rgb.min(axis=2)) <= MAX_CHROMA * rgb.max(axis=2))
            & (d < 15))
    core = (rgb.max(axis=2) >= CORE_LEVEL) & halo
    assert halo.sum() > core.sum() > 0
    assert mask[halo].all()
    assert not mask[d > 3.0 * 3.0 + margin_px(H, W) + 2].any()


def test_not_highlights() -> None:
    image = tissue(2)
    # Saturated red (clipped R, strong chroma): bright synovium, not a highlight.
    red = paint_disc(image, 40.0, 40.0, 6.0, (255, 90, 70))
    # White but not bright enough.
    dull = paint_disc(image, 120.0, 40.0, 5.0, (CORE_LEVEL - 6, CORE_LEVEL - 8, CORE_LEVEL - 9))
    # Bright white but larger than the blob limit: overexposed cartilage.
    side = int(np.ceil(np.sqrt(2.0 * MAX_BLOB_FRACTION * H * W)))
    image[70:70 + side, 20:20 + side] = (250, 250, 250)
    assert red.sum() > 0 and dull.sum() > 0
    assert not specular_mask(image).any()


def test_valid_region_limits_the_mask() -> None:
    image = tissue(3)
    paint_disc(image, 20.0, 20.0, 3.0, (255, 255, 255))
    paint_disc(image, 120.0, 80.0, 3.0, (255, 255, 255))
    valid = distance_to(W / 2, H / 2) < 50.0
    mask = specular_mask(image, valid)
    assert not mask[~valid].any()
    assert mask[distance_to(120.0, 80.0) <= 3.0].all()
    assert not mask[distance_to(20.0, 20.0) <= 3.0 + margin_px(H, W)].any()
    # The blob limit is relative to the field of view: this one is small for the image but not
    # for a field of view of only a hundred pixels.
    tiny_valid = distance_to(120.0, 80.0) < 6.0
    assert tiny_valid.sum() * MAX_BLOB_FRACTION < (distance_to(120.0, 80.0) <= 3.0).sum()
    assert not specular_mask(image, tiny_valid).any()


def test_bad_input_is_the_callers_mistake() -> None:
    with pytest.raises(ValueError, match="needs an"):
        specular_mask(np.zeros((H, W), dtype=np.uint8))
    with pytest.raises(TypeError, match="uint8"):
        specular_mask(np.zeros((H, W, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="valid mask"):
        specular_mask(np.zeros((H, W, 3), dtype=np.uint8), np.ones((H, W + 1), dtype=bool))


def test_unreliable_pixels_grow_highlights_and_add_ignored() -> None:
    from arthrosplat.ingest.specular import unreliable_pixels

    image = tissue(4)
    paint_disc(image, 50.0, 50.0, 3.0, (255, 255, 255))
    ignore = np.zeros((H, W), bool)
    ignore[90:100, 120:140] = True
    base = specular_mask(image)
    grown = unreliable_pixels(image, None, ignore, clearance_px=3)
    assert (grown & ~ignore).sum() > base.sum()
    assert grown[base].all() and grown[ignore].all()
    d = distance_to(50.0, 50.0)
    m = margin_px(H, W)
    assert grown[d <= 3.0 + m + 3 - 1].all()
    assert not (grown & ~ignore)[d > 3.0 + m + 3 + 1.5].any()


def test_tracks_start_clear_of_highlights() -> None:
    import cv2

    from arthrosplat.slam.tracking import (
        SPECULAR_CLEARANCE_PX,
        excluded_pixels,
        sample_points,
    )

    rng = np.random.default_rng(5)
    coarse = rng.uniform(0.5, 0.9, size=(H // 8, W // 8, 1)).astype(np.float32)
    level = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)[..., None]
    image = np.clip(level * np.array([235.0, 120.0, 95.0]), 0, 255).astype(np.uint8)
    centres = [(30.0 + 25.0 * k, 30.0 + 15.0 * (k % 3)) for k in range(5)]
    for cx, cy in centres:
        paint_disc(image, cx, cy, 2.5, (255, 255, 255))
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    fov = np.ones((H, W), bool)
    near = np.min([distance_to(cx, cy) for cx, cy in centres], axis=0) <= 2.5 + margin_px(H, W) + SPECULAR_CLEARANCE_PX
    c = lambda uv: near[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)]
    everywhere = sample_points(gray, fov, np.zeros((0, 2)), 200, 5.0)
    assert c(everywhere).sum() >= len(centres)          # the highlights are the strongest corners
    clear = sample_points(gray, fov & ~excluded_pixels(image, fov), np.zeros((0, 2)), 200, 5.0)
    assert len(clear) > 20 and not c(clear).any()
