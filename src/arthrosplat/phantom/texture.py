"""Fine, high-contrast tissue detail for the phantom (``PhantomConfig(texture="fine")``).

The base textures of ``shading.py`` fade every layer finer than ~2 px, so a reconstruction sees
mostly smooth tissue and its PSNR flatters it (issue 14). Real joints carry high-contrast detail
down to the pixel: vessel networks on the synovium, fibrillated cartilage, villi, fat lobules.
This module adds that detail as a per-point multiplicative RGB factor on the albedo, so the light
model, specular lobe and exposure stay those of ``shade``.

Like the base textures the detail is *solid* (a function of the world point in mm), so a surface
point looks the same from every view. Feature sizes are 0.05–0.8 mm: 1–3 px at 10–25 mm viewing
distance at 384×320 (≈ 19 px/mm at 10 mm). A layer fades out only once its feature size falls
below ~1 px (not 2 px as in the base), so the pixel-scale band keeps its energy without
sub-pixel sparkle.

Vectorised numpy over the hit points of each material (value noise and 3D Worley cells with an
integer lattice hash whose linear part is computed once per point, so each cell corner costs only
the finaliser): 0.13 s CPU for the 77 k hit points of a 384×320 frame, against 0.07 s for the
embree trace and 0.05 s for the base shading (measured on a loaded 2-core machine, indicative).
"""

from __future__ import annotations

import numpy as np

from arthrosplat.phantom.anatomy import (
    MATERIAL_CARTILAGE,
    MATERIAL_FAT,
    MATERIAL_LIGAMENT,
    MATERIAL_MENISCUS,
    MATERIAL_SYNOVIUM,
    PART_NAMES,
)

#: Part id of the ACL (its fibres run along the ACL axis; the other ligament is the PCL).
ACL_PART = next(part for part, name in PART_NAMES.items() if name == "acl")

# The lattice hash of ``noise.py`` in uint32 arithmetic (numpy wraps modulo 2³², like the mask).
_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _lattice(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """The linear part of the hash ``[N]`` uint32 of integer lattice corners ``[N]`` int64;
    neighbouring corners differ from it by a constant, so it is computed once per point."""
    with np.errstate(over="ignore"):
        return (
            ix.astype(np.uint32) * _PRIMES[0]
            + iy.astype(np.uint32) * _PRIMES[1]
            + iz.astype(np.uint32) * _PRIMES[2]
            + np.uint32((seed * 0x165667B1) & 0xFFFFFFFF)
        )


def _corner_offset(dx: int, dy: int, dz: int) -> np.uint32:
    return np.uint32((dx * int(_PRIMES[0]) + dy * int(_PRIMES[1]) + dz * int(_PRIMES[2])) & 0xFFFFFFFF)


def _finalise(h: np.ndarray) -> np.ndarray:
    """Multiply–xorshift finaliser of a uint32 array (a new array)."""
    with np.errstate(over="ignore"):
        h = h ^ (h >> np.uint32(15))
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return h


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """32-bit multiply–xorshift hash ``[N]`` uint32 of integer lattice corners ``[N]`` int64."""
    return _finalise(_lattice(ix, iy, iz, seed))


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth (C¹) seeded value noise in [-1, 1], ``[N]`` float64, at points ``p [N, 3]`` given in
    lattice units (one feature per unit)."""
    cell = np.floor(p)
    f = p - cell
    i = cell.astype(np.int64)
    base = _lattice(i[:, 0], i[:, 1], i[:, 2], seed)
    w = f * f * (3.0 - 2.0 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = w[:, 0] if dx else 1.0 - w[:, 0]
        for dy in (0, 1):
            wxy = wx * (w[:, 1] if dy else 1.0 - w[:, 1])
            for dz in (0, 1):
                wz = w[:, 2] if dz else 1.0 - w[:, 2]
                with np.errstate(over="ignore"):
                    corner = _finalise(base + _corner_offset(dx, dy, dz))
                out += wxy * wz * corner
    return out * (2.0 / 4294967295.0) - 1.0


def worley(p: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D cellular noise at ``p [N, 3]`` (lattice units, one jittered feature point per cell).

    Returns ``(f1, f2, cell_hash)``: distances ``[N]`` to the nearest and second-nearest feature
    point (lattice units) and a uint32 hash of the nearest point's cell (a per-cell random id).
    """
    cell = np.floor(p)
    local = p - cell  # position inside the cell, [0, 1)
    i = cell.astype(np.int64)
    base = _lattice(i[:, 0], i[:, 1], i[:, 2], seed)
    f1 = np.full(len(p), np.inf)
    f2 = np.full(len(p), np.inf)
    owner = np.zeros(len(p), dtype=np.uint32)
    bits = np.uint32(1023)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                with np.errstate(over="ignore"):
                    h = _finalise(base + _corner_offset(dx, dy, dz))
                jx = (h & bits) * (1.0 / 1023.0)
                jy = ((h >> np.uint32(10)) & bits) * (1.0 / 1023.0)
                jz = ((h >> np.uint32(20)) & bits) * (1.0 / 1023.0)
                d = np.sqrt((dx + jx - local[:, 0]) ** 2 + (dy + jy - local[:, 1]) ** 2 + (dz + jz - local[:, 2]) ** 2)
                nearer = d < f1
                f2 = np.where(nearer, f1, np.minimum(f2, d))
                owner = np.where(nearer, h, owner)
                f1 = np.where(nearer, d, f1)
    return f1, f2, owner


def _smoothstep(a: float | np.ndarray, b: float | np.ndarray, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _band(size_mm: float, footprint: np.ndarray) -> np.ndarray:
    """Weight ``[N]`` of a layer of feature size ``size_mm`` at ``footprint`` mm/px: full from
    1.5 px, gone below 0.7 px (finer detail would alias into per-frame sparkle)."""
    return _smoothstep(0.7, 1.5, size_mm / np.maximum(footprint, 1e-9))


def _mix(factor: np.ndarray, colour: tuple[float, float, float], weight: np.ndarray) -> np.ndarray:
    """Blend RGB factors ``[N, 3]`` towards ``colour`` by ``weight [N]`` in [0, 1]."""
    return factor + (np.asarray(colour)[None, :] - factor) * weight[:, None]


def _streaks(p: np.ndarray, axis: np.ndarray, across_mm: float, along_mm: float, seed: int) -> np.ndarray:
    """Anisotropic noise ``[N]``: thin streaks ``across_mm`` wide and ``along_mm`` long, running
    along the per-point unit direction ``axis [N, 3]``."""
    along = np.einsum("ij,ij->i", p, axis)
    q = p / across_mm + (1.0 / along_mm - 1.0 / across_mm) * along[:, None] * axis
    return value_noise(q, seed)


def _vessels(p: np.ndarray, scale_mm: float, width: float, seed: int) -> np.ndarray:
    """Branching vessel density ``[N]`` in [0, 1]: the thin zero set of domain-warped noise at
    ``scale_mm``, interrupted by a coarser presence field so that it branches instead of looping."""
    q = p / scale_mm
    warp = np.stack([value_noise(q * 0.5 + o, seed + k) for k, o in enumerate((3.1, 7.7, 1.9), start=1)], axis=1)
    n = np.abs(value_noise(q + 0.8 * warp, seed))
    presence = value_noise(q / 2.5 + 11.3, seed + 5)
    calibre = width * (0.5 + _smoothstep(-0.2, 0.4, presence))
    return _smoothstep(-0.3, 0.0, presence) * (1.0 - _smoothstep(0.3 * calibre, calibre, n))


def _cartilage(p: np.ndarray, footprint: np.ndarray, seed: int) -> np.ndarray:
    """Fibrillated cartilage: fine streaks along a slowly turning direction, fissures, pits."""
    turn = np.stack([value_noise(p / 6.0 + o, seed + k) for k, o in enumerate((0.0, 4.3, 8.9), start=1)], axis=1)
    axis = np.array([0.3, 0.9, 0.3]) + 0.9 * turn
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    fine = _streaks(p, axis, 0.08, 1.2, seed + 10)
    coarse = _streaks(p, axis, 0.25, 3.0, seed + 11)
    level = 1.0 + 0.45 * _band(0.08, footprint) * fine + 0.40 * _band(0.25, footprint) * coarse
    fissure = 1.0 - _smoothstep(0.0, 0.1, np.abs(_streaks(p, axis, 0.4, 2.0, seed + 12)))
    level -= 0.5 * _band(0.06, footprint) * fissure * _smoothstep(-0.2, 0.3, value_noise(p / 3.0, seed + 13))
    f1, _, owner = worley(p / 0.5, seed + 14)
    pitted = (owner & np.uint32(3)) == 0  # one cell in four holds a pit
    level -= 0.5 * _band(0.12, footprint) * pitted * (1.0 - _smoothstep(0.1, 0.35, f1))
    return np.repeat(level[:, None], 3, axis=1) * np.array([1.0, 0.99, 0.97])


def _fibres(p: np.ndarray, axes: np.ndarray, footprint: np.ndarray, seed: int, contrast: float) -> np.ndarray:
    """Collagen fibres along unit ``axes [N, 3]``: grey-level streaks ``[N, 3]``."""
    level = (
        1.0
        + contrast * _band(0.08, footprint) * _streaks(p, axes, 0.08, 2.0, seed)
        + contrast * _band(0.25, footprint) * _streaks(p, axes, 0.25, 4.0, seed + 1)
    )
    return np.repeat(level[:, None], 3, axis=1)


def _synovium(p: np.ndarray, footprint: np.ndarray, seed: int, fat_bias: float) -> np.ndarray:
    """Synovium and fat pad: vessel networks, villi and fat lobules with bright septa."""
    factor = np.ones((len(p), 3))
    fat = _smoothstep(-0.1, 0.4, value_noise(p / 5.0, seed + 20) + fat_bias)
    f1, f2, owner = worley(p / 1.2, seed + 21)
    septum = (1.0 - _smoothstep(0.03, 0.12, f2 - f1)) * _band(0.1, footprint)
    shade = 0.85 + 0.3 * (owner & np.uint32(255)) / 255.0  # lobules differ in tone
    lobule = _mix(factor * shade[:, None], (1.25, 1.2, 1.05), 0.5 * fat)
    factor = factor + (lobule - factor) * fat[:, None]
    factor = _mix(factor, (1.7, 1.6, 1.45), fat * septum)
    villus_zone = _smoothstep(0.0, 0.4, value_noise(p / 2.0 + 5.5, seed + 22)) * (1.0 - fat)
    v1, _, _ = worley(p / 0.4, seed + 23)
    bump = 1.0 - _smoothstep(0.15, 0.6, v1)
    rim = _smoothstep(0.45, 0.7, v1)
    villi = _band(0.12, footprint) * villus_zone
    factor *= (1.0 + villi * (0.6 * bump - 0.45 * rim))[:, None]
    vessels = np.maximum.reduce(
        [
            _vessels(p, 4.0, 0.06, seed + 30) * _band(0.2, footprint),
            0.95 * _vessels(p, 1.5, 0.09, seed + 40) * _band(0.12, footprint),
            0.85 * _vessels(p, 0.6, 0.14, seed + 50) * _band(0.08, footprint),
        ]
    )
    return _mix(factor, (0.45, 0.08, 0.12), vessels)


def fine_detail(points: np.ndarray, parts: np.ndarray, footprint: np.ndarray, seed: int = 0) -> np.ndarray:
    """Multiplicative albedo detail ``[N, 3]`` float64 (1 = unchanged) of surface points.

    Args:
        points: ``[N, 3]`` world hit points (mm).
        parts: ``[N]`` part ids (``anatomy.PART_NAMES``; 0 where nothing was hit → 1).
        footprint: ``[N]`` pixel footprint on the surface (mm per pixel: depth / focal length).
        seed: seeds every pattern; the same seed gives bit-identical detail.
    """
    from arthrosplat.phantom.shading import fibre_frames, material_table

    points = np.asarray(points, dtype=np.float64)
    footprint = np.asarray(footprint, dtype=np.float64)
    materials = material_table(max(PART_NAMES))[np.asarray(parts, dtype=np.int64)]
    materials[np.asarray(parts) <= 0] = -1
    ligament_axes = fibre_frames()[:2]
    out = np.ones((len(points), 3))
    for material in np.unique(materials):
        rows = np.flatnonzero(materials == material)
        p, fp = points[rows], footprint[rows]
        if material == MATERIAL_CARTILAGE:
            out[rows] = _cartilage(p, fp, seed)
        elif material == MATERIAL_MENISCUS:
            # Circumferential fibres run around the vertical axis: along the horizontal tangent.
            tangent = np.stack([-p[:, 1], p[:, 0], np.zeros(len(p))], axis=1)
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
            level = (
                1.0
                + 0.35 * _band(0.08, fp) * _streaks(p, tangent, 0.08, 1.5, seed + 60)
                + 0.3 * _band(0.2, fp) * _streaks(p, tangent, 0.2, 3.0, seed + 61)
            )
            out[rows] = np.repeat(level[:, None], 3, axis=1)
        elif material == MATERIAL_LIGAMENT:
            axis = ligament_axes[np.where(np.asarray(parts)[rows] == ACL_PART, 0, 1)]
            fibres = _fibres(p, axis, fp, seed + 70, 0.4)
            vessels = 0.85 * _vessels(p, 1.5, 0.1, seed + 75) * _band(0.1, fp)
            out[rows] = _mix(fibres, (0.5, 0.1, 0.12), vessels)
        elif material in (MATERIAL_SYNOVIUM, MATERIAL_FAT):
            out[rows] = _synovium(p, fp, seed, 0.5 if material == MATERIAL_FAT else -0.15)
    return out
