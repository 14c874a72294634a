"""What moves in front of the anatomy: a metal instrument, floating debris and bubbles, camera shake.

All of it is off by default (``PhantomConfig.instruments``, ``debris``, ``blurred_frames``) and
seeded, and every part has its ground truth (``gt/instrument/``, ``gt/instrument.json``,
``gt/debris/``, ``gt/debris.json``, ``gt/blurred_frames.json``), so that the robust stages can be
checked against it.

- **Instrument** (a shaver / probe: a capsule, ``INSTRUMENT_RADIUS_MM`` thick): it comes in from
  another portal, so in the camera's view it enters from one side of the field of view, reaches
  towards the centre and leaves again, twice over the sequence, its tip 6–10 mm in front of the lens
  (the anatomy is ≥ 6 mm away, usually 20–40 mm). Its pose is recorded per frame in world mm
  (tip, base, radius): the union of these capsules is the swept volume in which a static
  reconstruction must hold no opaque Gaussian.
- **Debris and bubbles**: small spheres (0.15–0.4 mm) drifting slowly in the saline (world frame),
  placed a few millimetres in front of the scope along its path so that they are seen; half are
  bubbles (bright, whitish, shiny), half tissue fragments (reddish, matte).
- **Blurred frames**: a seeded subset of frames is blurred by a linear kernel (camera shake during
  the exposure, 3–6 % of the image width long) inside the field stop; the ground-truth pose stays
  the frame's.

Both objects are shaded with the scope's light (point light by the lens, spot profile, 1/r²,
Lambert plus a Blinn–Phong lobe) so that they are lit like the tissue behind them. Ray casting is
analytic (capsule and spheres, vectorised numpy, per field-stop pixel) and composited with the
tissue by depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

INSTRUMENT_RADIUS_MM = 1.2
#: Instrument albedo (brushed steel) and Blinn–Phong strength, exponent.
_METAL = (np.array([0.25, 0.26, 0.28]), 1.5, 40.0)
_BUBBLE = (np.array([0.80, 0.82, 0.80]), 1.8, 60.0)
_FRAGMENT = (np.array([0.70, 0.40, 0.34]), 0.2, 20.0)


@dataclass(frozen=True)
class InstrumentPath:
    """Per frame: tip and base of the instrument's axis ``[N, 3]`` (world mm) and its radius (mm)."""

    tips: np.ndarray
    bases: np.ndarray
    radius_mm: float


def instrument_path(T_world_cam: np.ndarray, times: np.ndarray, seed: int, fov_deg: float) -> InstrumentPath:
    """The instrument's seeded pose per frame, for camera poses ``T_world_cam [N, 4, 4]`` at ``times [N]`` s.

    In the camera frame the tip lies on a ray at angle ``ρ`` (in units of the field of view's half
    width) from the axis, along a direction ``φ`` that wanders slowly; ``ρ`` swings between 0.15
    (near the centre) and 1.6 (out of view) twice over the sequence.
    """
    rng = np.random.default_rng([seed, 1301])
    duration = max(float(times[-1] - times[0]), 1e-6)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    phi0 = rng.uniform(0.0, 2.0 * np.pi)
    u = (times - times[0]) / duration
    rho = 0.15 + 1.45 * (0.5 + 0.5 * np.cos(2.0 * np.pi * 2.0 * u + phase))
    phi = phi0 + 0.5 * np.sin(2.0 * np.pi * u + rng.uniform(0.0, 2.0 * np.pi))
    depth = 8.0 + 2.0 * np.sin(2.0 * np.pi * 1.3 * u + rng.uniform(0.0, 2.0 * np.pi))
    half = math.tan(math.radians(fov_deg) / 2.0)
    direction = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    tip_cam = np.concatenate([direction * (rho * half * depth)[:, None], depth[:, None]], axis=1)
    # The shaft runs out of the view and back towards the lens plane (the other portal).
    base_depth = np.full_like(depth, 3.0)
    base_cam = np.concatenate([direction * (2.2 * half * base_depth)[:, None], base_depth[:, None]], axis=1)
    R = T_world_cam[:, :3, :3]
    t = T_world_cam[:, :3, 3]
    tips = np.einsum("nij,nj->ni", R, tip_cam) + t
    bases = np.einsum("nij,nj->ni", R, base_cam) + t
    return InstrumentPath(tips, bases, INSTRUMENT_RADIUS_MM)


@dataclass(frozen=True)
class Debris:
    """Floating particles: centres at time 0 ``[K, 3]`` (world mm), velocities ``[K, 3]`` (mm/s),
    radii ``[K]`` (mm) and kind ``[K]`` (0: bubble, 1: tissue fragment)."""

    centres: np.ndarray
    velocities: np.ndarray
    radii: np.ndarray
    kinds: np.ndarray

    def at(self, time: float) -> np.ndarray:
        return self.centres + self.velocities * time


def debris_field(count: int, T_world_cam: np.ndarray, times: np.ndarray, seed: int, fov_deg: float) -> Debris:
    """``count`` seeded particles, each put 8–18 mm in front of the scope, inside the view, at a
    random frame and drifting at 0.5–2 mm/s from there."""
    rng = np.random.default_rng([seed, 1302])
    frames = rng.integers(0, len(times), size=count)
    depth = rng.uniform(8.0, 18.0, size=count)
    half = math.tan(math.radians(fov_deg) / 2.0)
    offset = rng.uniform(-0.6, 0.6, size=(count, 2)) * half * depth[:, None]
    cam = np.concatenate([offset, depth[:, None]], axis=1)
    R = T_world_cam[frames, :3, :3]
    seen_at = np.einsum("nij,nj->ni", R, cam) + T_world_cam[frames, :3, 3]
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    velocities = direction * rng.uniform(0.5, 2.0, size=(count, 1))
    centres = seen_at - velocities * times[frames, None]
    return Debris(centres, velocities, rng.uniform(0.15, 0.4, size=count), (np.arange(count) % 2).astype(np.int64))


def blurred_frame_kernels(frames: int, fraction: float, width: int, seed: int) -> dict[int, np.ndarray]:
    """A seeded ``fraction`` of the frames (never the first two, which start SLAM) → its normalised
    linear blur kernel ``[k, k]`` float64 (camera shake: 3–6 % of ``width`` long, any direction)."""
    import cv2

    rng = np.random.default_rng([seed, 1303])
    count = int(round(fraction * frames))
    candidates = np.arange(2, frames)
    chosen = np.sort(rng.choice(candidates, size=min(count, len(candidates)), replace=False))
    kernels: dict[int, np.ndarray] = {}
    for index in chosen:
        length = rng.uniform(0.03, 0.06) * width
        angle = rng.uniform(0.0, np.pi)
        size = int(math.ceil(length)) | 1
        kernel = np.zeros((size, size), dtype=np.float32)
        c = size // 2
        dx, dy = 0.5 * length * math.cos(angle), 0.5 * length * math.sin(angle)
        # Anti-aliased line, then normalised: the shake's path during the exposure.
        shift = 8
        scale = 1 << shift
        cv2.line(
            kernel,
            (round((c - dx + 0.5) * scale), round((c - dy + 0.5) * scale)),
            (round((c + dx + 0.5) * scale), round((c + dy + 0.5) * scale)),
            1.0,
            1,
            cv2.LINE_AA,
            shift,
        )
        kernels[int(index)] = kernel.astype(np.float64) / kernel.sum()
    return kernels


def blur_inside(radiance: np.ndarray, mask: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Convolve ``radiance [H, W, 3]`` with ``kernel`` inside the field stop ``mask [H, W]``
    (normalised convolution: the black outside does not bleed in), 0 outside."""
    import cv2

    weight = mask.astype(np.float64)
    blurred = cv2.filter2D(radiance * weight[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
    norm = cv2.filter2D(weight, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    return np.where(mask[..., None], blurred / np.maximum(norm, 1e-9)[..., None], 0.0)


def _ray_capsule(rays: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit ``t [N]`` (inf: miss) and outward unit normal ``[N, 3]`` of rays ``t · rays``
    from the origin (camera frame, z-component 1, so ``t`` is z-depth) on the capsule ``a``–``b``."""
    ba = b - a
    oa = -a
    baba = ba @ ba
    bard = rays @ ba
    baoa = ba @ oa
    rdoa = rays @ oa
    rdrd = np.einsum("ij,ij->i", rays, rays)
    oaoa = oa @ oa
    qa = baba * rdrd - bard * bard
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa * baoa - radius * radius * baba
    h = qb * qb - qa * qc
    t = np.full(len(rays), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_body = (-qb - np.sqrt(h)) / qa
        y = baoa + t_body * bard
        body = (h >= 0.0) & (y > 0.0) & (y < baba) & (t_body > 0.0)
        t[body] = t_body[body]
        for centre in (a, b):
            oc = -centre
            hb = rays @ oc
            hc = oc @ oc - radius * radius
            hh = hb * hb - rdrd * hc
            t_cap = (-hb - np.sqrt(hh)) / rdrd
            cap = (hh >= 0.0) & (t_cap > 0.0) & (t_cap < t)
            t[cap] = t_cap[cap]
    points = rays * np.where(np.isfinite(t), t, 0.0)[:, None]
    along = np.clip(((points - a) @ ba) / baba, 0.0, 1.0)
    normal = points - (a + along[:, None] * ba)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return t, normal


def _ray_spheres(rays: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit ``t [N]`` (inf: miss) and the sphere index ``[N]`` of rays ``t · rays`` (camera
    frame, z-component 1) on spheres ``centres [K, 3]``, ``radii [K]``."""
    t = np.full(len(rays), np.inf)
    which = np.full(len(rays), -1, dtype=np.int64)
    rdrd = np.einsum("ij,ij->i", rays, rays)
    for k in np.flatnonzero(centres[:, 2] > -radii):
        hb = -(rays @ centres[k])
        hc = centres[k] @ centres[k] - radii[k] ** 2
        hh = hb * hb - rdrd * hc
        with np.errstate(invalid="ignore"):
            t_k = (-hb - np.sqrt(hh)) / rdrd
        hit = (hh >= 0.0) & (t_k > 0.0) & (t_k < t)
        t[hit] = t_k[hit]
        which[hit] = k
    return t, which


def _shade(
    points: np.ndarray,
    normals: np.ndarray,
    albedo: np.ndarray,
    strength: np.ndarray,
    exponent: np.ndarray,
    light: np.ndarray,
    power: float,
    spot_exponent: float,
    ambient: float,
) -> np.ndarray:
    """Linear radiance ``[N, 3]`` of camera-frame ``points`` lit by the scope's light at ``light``
    (camera frame; eye at the origin, spot axis +z), as ``shading.shade`` lights tissue."""
    to_light = light - points
    r2 = np.einsum("ij,ij->i", to_light, to_light)
    to_light /= np.sqrt(r2)[:, None]
    to_eye = -points / np.linalg.norm(points, axis=1, keepdims=True)
    n = np.where(np.einsum("ij,ij->i", normals, to_eye)[:, None] < 0.0, -normals, normals)
    cos_in = np.clip(np.einsum("ij,ij->i", n, to_light), 0.0, None)
    irradiance = power * np.clip(-to_light[:, 2], 0.0, None) ** spot_exponent / r2
    half = to_light + to_eye
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    cos_h = np.clip(np.einsum("ij,ij->i", n, half), 0.0, None)
    spec = strength * cos_h**exponent * cos_in
    return albedo * (irradiance * (cos_in + ambient))[:, None] + (spec * irradiance)[:, None]


@dataclass
class Overlay:
    """Transient content of one frame, per field-stop pixel: z-depth ``[N]`` (inf: none),
    linear radiance ``[N, 3]`` and which object (0 none, 1 instrument, 2 debris) ``[N]``."""

    depth: np.ndarray
    radiance: np.ndarray
    kind: np.ndarray


def render_overlay(
    rays_cam: np.ndarray,
    T_world_cam: np.ndarray,
    light_offset_mm: float,
    power: float,
    spot_exponent: float,
    ambient: float,
    instrument: tuple[np.ndarray, np.ndarray, float] | None,
    debris: Debris | None,
    time: float,
) -> Overlay:
    """Ray-cast the instrument (tip, base world mm, radius) and the debris at ``time`` for the
    field-stop rays ``rays_cam [N, 3]`` (camera frame, z = 1) of camera pose ``T_world_cam``."""
    n = len(rays_cam)
    depth = np.full(n, np.inf)
    kind = np.zeros(n, dtype=np.int64)
    radiance = np.zeros((n, 3))
    R = T_world_cam[:3, :3]
    t = T_world_cam[:3, 3]
    light = np.array([0.0, light_offset_mm, 0.0])
    if instrument is not None:
        tip, base, radius = instrument
        t_i, normal = _ray_capsule(rays_cam, R.T @ (tip - t), R.T @ (base - t), radius)
        hit = np.isfinite(t_i)
        if hit.any():
            albedo, strength, exponent = _METAL
            radiance[hit] = _shade(
                rays_cam[hit] * t_i[hit, None],
                normal[hit],
                albedo,
                np.full(hit.sum(), strength),
                np.full(hit.sum(), exponent),
                light,
                power,
                spot_exponent,
                ambient,
            )
            depth[hit] = t_i[hit]
            kind[hit] = 1
    if debris is not None and len(debris.radii):
        centres = (debris.at(time) - t) @ R
        t_d, which = _ray_spheres(rays_cam, centres, debris.radii)
        hit = np.isfinite(t_d) & (t_d < depth)
        if hit.any():
            points = rays_cam[hit] * t_d[hit, None]
            normal = points - centres[which[hit]]
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            kinds = debris.kinds[which[hit]]
            table = (_BUBBLE, _FRAGMENT)
            albedo = np.stack([table[k][0] for k in kinds])
            strengths = np.array([table[k][1] for k in kinds])
            exponents = np.array([table[k][2] for k in kinds])
            radiance[hit] = _shade(points, normal, albedo, strengths, exponents, light, power, spot_exponent, ambient)
            depth[hit] = t_d[hit]
            kind[hit] = 2
    return Overlay(depth, radiance, kind)
