"""The phantom's fine texture option: seeded and deterministic, energy at the 1–3 px scale that
the smooth base textures lack, and a phantom that still renders with it."""

from __future__ import annotations

import numpy as np
import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.io import read_image
from arthrosplat.phantom import PhantomConfig, generate
from arthrosplat.phantom.texture import fine_detail, value_noise, worley


def _surface_points(n: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    points = rng.uniform(-20.0, 20.0, (n, 3))
    parts = rng.integers(0, 12, n)
    return points, parts, np.full(n, 0.05)


def test_detail_is_deterministic_per_seed_and_changes_with_it():
    points, parts, footprint = _surface_points()
    a = fine_detail(points, parts, footprint, seed=3)
    b = fine_detail(points.copy(), parts.copy(), footprint.copy(), seed=3)
    c = fine_detail(points, parts, footprint, seed=4)
    assert a.shape == (len(points), 3) and np.isfinite(a).all() and (a > 0).all()
    assert np.array_equal(a, b)
    hit = parts > 0
    assert np.abs(a[hit] - c[hit]).mean() > 0.05
    assert np.array_equal(a[~hit], np.ones_like(a[~hit]))      # no hit: untouched
    # Real contrast: the detail spreads the albedo by tens of percent, not a faint ripple.
    assert np.std(a[hit]) > 0.15


def test_noise_primitives_match_their_definitions():
    rng = np.random.default_rng(0)
    p = rng.uniform(-5, 5, (500, 3))
    n = value_noise(p, 1)
    assert n.min() >= -1.0 and n.max() <= 1.0 and abs(n.mean()) < 0.15
    # Value noise interpolates lattice values: at integer points it equals the corner value,
    # and is continuous between them.
    lattice = np.floor(p)
    assert np.allclose(value_noise(lattice + 1e-9, 1), value_noise(lattice, 1), atol=1e-6)
    f1, f2, _ = worley(p, 2)
    # Brute force over the 5x5x5 block of cells: the 3x3x3 search must find the same nearest points.
    cell = np.floor(p).astype(np.int64)
    from arthrosplat.phantom.texture import _hash

    best = np.full(len(p), np.inf)
    for dx in range(-2, 3):
        for dy in range(-2, 3):
            for dz in range(-2, 3):
                c = cell + np.array([dx, dy, dz])
                h = _hash(c[:, 0], c[:, 1], c[:, 2], 2)
                jitter = np.stack([(h >> np.uint32(s)) & np.uint32(1023) for s in (0, 10, 20)], axis=1) / 1023.0
                best = np.minimum(best, np.linalg.norm(c + jitter - p, axis=1))
    assert np.allclose(f1, best) and (f2 >= f1).all()


def _band_power(image: np.ndarray, lo: float, hi: float) -> float:
    """Mean spectral power of ``image [S, S]`` at radial frequencies in [lo, hi) cycles/px."""
    window = np.hanning(image.shape[0])[:, None] * np.hanning(image.shape[1])[None, :]
    spectrum = np.abs(np.fft.fft2((image - image.mean()) * window)) ** 2
    fy = np.fft.fftfreq(image.shape[0])[:, None]
    fx = np.fft.fftfreq(image.shape[1])[None, :]
    radius = np.hypot(fy, fx)
    return float(spectrum[(radius >= lo) & (radius < hi)].mean())


def test_fine_texture_adds_energy_at_the_pixel_scale():
    """Radiance of the same view at 384x320, base vs fine: features of 1–3 px (periods 2–6 px) carry
    about 2.8x the power (measured), while coarse structure (periods > 20 px) stays about the same."""
    from arthrosplat.phantom.anatomy import build_knee_mesh
    from arthrosplat.phantom.config import Optics
    from arthrosplat.phantom.motion import plan_trajectory
    from arthrosplat.phantom.render import Renderer, scope_camera

    optics = Optics()
    knee = build_knee_mesh(0.4)
    camera = scope_camera(384, 320, optics)
    T = plan_trajectory("common", 10, 25.0, 0, view_angle_deg=30.0, margin_mm=3.0).T_world_cam[5]
    crops = {}
    for texture in ("none", "fine"):
        renderer = Renderer(knee, camera, optics, texture=texture)
        radiance = renderer.radiance(renderer.trace(T), T)
        luminance = radiance @ np.array([0.2126, 0.7152, 0.0722]) / renderer.brightness(radiance)
        crops[texture] = luminance[160 - 96:160 + 96, 192 - 96:192 + 96]     # inside the field stop
    fine_ratio = _band_power(crops["fine"], 1 / 6, 1 / 2) / _band_power(crops["none"], 1 / 6, 1 / 2)
    coarse_ratio = _band_power(crops["fine"], 0.0, 1 / 20) / _band_power(crops["none"], 0.0, 1 / 20)
    assert fine_ratio > 2.0, fine_ratio
    assert 0.6 < coarse_ratio < 1.6, coarse_ratio


def test_textured_phantom_renders_and_rejects_unknown_texture(tmp_path):
    conf = PhantomConfig(frames=2, width=192, height=160, texture="fine")
    summary = generate(tmp_path / "fine", conf)
    assert summary["config"]["texture"] == "fine" and summary["frames"] == 2
    fine = read_image(tmp_path / "fine" / "frames" / "000000.png")
    generate(tmp_path / "none", PhantomConfig(frames=2, width=192, height=160))
    base = read_image(tmp_path / "none" / "frames" / "000000.png")
    assert fine.shape == base.shape == (160, 192, 3)
    inside = read_image(tmp_path / "fine" / "gt" / "fov_mask.png", unchanged=True) > 0
    assert np.abs(fine.astype(int) - base.astype(int))[inside].mean() > 0.5
    assert np.array_equal(np.load(tmp_path / "fine" / "gt" / "depth" / "000000.npy"),
                          np.load(tmp_path / "none" / "gt" / "depth" / "000000.npy"))
    with pytest.raises(ArthrosplatError, match="unknown texture"):
        PhantomConfig(texture="coarse").validate()
