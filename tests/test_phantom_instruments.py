"""The phantom's transient content (``phantom/transient.py``): instrument, debris, speculars,
blurred frames, each checked against an independent computation from its ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from arthrosplat.camera import Camera
from arthrosplat.geometry import read_tum
from arthrosplat.io import read_image
from arthrosplat.phantom import PhantomConfig, generate
from arthrosplat.phantom.transient import _ray_capsule, blurred_frame_kernels

CONF = PhantomConfig(frames=10, width=128, height=112, fps=5.0, motion="common", seed=2, instruments=True,
                     speculars=True, debris=12, blurred_frames=0.3)


def ray_to_segment(rays: np.ndarray, a: np.ndarray, b: np.ndarray, samples: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Per ray from the origin ``[N, 3]``: smallest distance to the segment ``a``–``b`` (densely
    sampled) and the z-depth of the ray's point closest to that sample."""
    points = a[None, :] + np.linspace(0.0, 1.0, samples)[:, None] * (b - a)[None, :]       # [S, 3]
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    along = unit @ points.T                                                                 # [N, S]
    dist2 = (points**2).sum(axis=1)[None, :] - along**2
    best = np.argmin(dist2, axis=1)
    rows = np.arange(len(rays))
    depth = along[rows, best] * unit[:, 2]
    return np.sqrt(np.maximum(dist2[rows, best], 0.0)), depth


def test_ray_capsule_hits_exactly_where_rays_pass_within_the_radius() -> None:
    rng = np.random.default_rng(0)
    rays = np.concatenate([rng.uniform(-0.8, 0.8, size=(4000, 2)), np.ones((4000, 1))], axis=1)
    a = np.array([0.5, -0.3, 8.0])
    b = np.array([6.0, 2.0, 3.0])
    radius = 1.2
    t, normal = _ray_capsule(rays, a, b, radius)
    distance, _ = ray_to_segment(rays, a, b, samples=4000)
    assert np.all(np.isfinite(t[distance < radius - 0.01]))
    assert not np.any(np.isfinite(t[distance > radius + 0.01]))
    hit = np.isfinite(t)
    points = rays[hit] * t[hit, None]
    # Every hit lies on the surface: one radius from the axis, the normal pointing from it.
    surface, _ = ray_to_segment(points, a, b, samples=4000)
    axis_distance = np.array([np.min(np.linalg.norm(a + s * (b - a) - p)) for p, s in
                              zip(points, np.clip(((points - a) @ (b - a)) / ((b - a) @ (b - a)), 0, 1))])
    assert np.allclose(axis_distance, radius, atol=1e-6)
    assert np.allclose(np.linalg.norm(normal[hit], axis=1), 1.0)
    assert surface.shape == (hit.sum(),)


def test_blurred_frame_selection_is_seeded_and_never_the_first_frames() -> None:
    a = blurred_frame_kernels(100, 0.1, 192, seed=4)
    assert sorted(a) == sorted(blurred_frame_kernels(100, 0.1, 192, seed=4))
    assert sorted(a) != sorted(blurred_frame_kernels(100, 0.1, 192, seed=5))
    assert len(a) == 10 and min(a) >= 2
    for kernel in a.values():
        assert kernel.sum() == pytest.approx(1.0)
        assert 0.03 * 192 - 1 <= kernel.shape[0] <= 0.06 * 192 + 2


def test_defaults_write_no_transient_ground_truth(tmp_path: Path) -> None:
    summary = generate(tmp_path, PhantomConfig(frames=2, width=64, height=48))
    assert not any((tmp_path / "gt" / name).exists() for name in
                   ("instrument", "instrument.json", "debris", "specular", "blurred_frames.json"))
    assert "instrument" not in summary["files"]


@pytest.fixture(scope="module")
def phantom(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("instruments")
    generate(out, CONF)
    return out


@pytest.mark.slow
def test_instrument_mask_is_the_capsule_in_front_of_the_tissue(phantom: Path) -> None:
    camera = Camera.load(phantom / "camera.json")
    _, poses = read_tum(phantom / "gt" / "trajectory.tum")
    record = json.loads((phantom / "gt" / "instrument.json").read_text())
    fov = read_image(phantom / "gt" / "fov_mask.png", grayscale=True) > 0
    rays = camera.pixel_rays().reshape(-1, 3)
    visible = []
    for row in record["frames"]:
        i = row["index"]
        mask = read_image(phantom / "gt" / "instrument" / f"{i:06d}.png", grayscale=True) > 0
        tissue = np.load(phantom / "gt" / "depth" / f"{i:06d}.npy").ravel()
        T = poses[i]
        a = T[:3, :3].T @ (np.array(row["tip"]) - T[:3, 3])
        b = T[:3, :3].T @ (np.array(row["base"]) - T[:3, 3])
        distance, depth = ray_to_segment(rays, a, b)
        r = record["radius_mm"]
        inside = fov.ravel() & (distance < r - 0.05) & (depth < tissue - r)
        outside = distance > r + 0.05
        assert mask.ravel()[inside].all()
        assert not mask.ravel()[outside].any()
        assert row["visible_px"] == mask.sum()
        visible.append(mask.sum())
    # It enters and leaves the view.
    assert min(visible) == 0 and max(visible) > 0.02 * fov.sum()


@pytest.mark.slow
def test_debris_masks_are_the_particles_seen(phantom: Path) -> None:
    camera = Camera.load(phantom / "camera.json")
    times, poses = read_tum(phantom / "gt" / "trajectory.tum")
    particles = json.loads((phantom / "gt" / "debris.json").read_text())["particles"]
    rays = camera.pixel_rays().reshape(-1, 3)
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    seen = 0
    for i, (time, T) in enumerate(zip(times, poses)):
        mask = read_image(phantom / "gt" / "debris" / f"{i:06d}.png", grayscale=True).ravel() > 0
        near = np.zeros(len(rays), dtype=bool)
        for p in particles:
            c = T[:3, :3].T @ (np.array(p["centre"]) + np.array(p["velocity"]) * time - T[:3, 3])
            along = unit @ c
            near |= (np.sum(c**2) - along**2 <= (p["radius"] + 0.02) ** 2) & (along > 0)
        assert not mask[~near].any()
        seen += mask.sum()
    assert seen > 0


@pytest.mark.slow
def test_specular_ground_truth_is_bright_and_found_by_the_detector(phantom: Path) -> None:
    from arthrosplat.ingest.specular import specular_mask

    fov = read_image(phantom / "gt" / "fov_mask.png", grayscale=True) > 0
    truth = found = 0
    for i in range(CONF.frames):
        gt = read_image(phantom / "gt" / "specular" / f"{i:06d}.png", grayscale=True) > 0
        image = read_image(phantom / "frames" / f"{i:06d}.png")
        if i in json.loads((phantom / "gt" / "blurred_frames.json").read_text())["frames"]:
            continue
        assert np.all(image[gt].max(axis=1) >= 150)
        truth += gt.sum()
        found += (gt & specular_mask(image, fov)).sum()
    assert truth > 0
    assert found / truth > 0.9
