"""Procedural tissue appearance and the scope's lighting, evaluated per ray hit with numba.

The textures are *solid* (functions of the world position in mm), so a surface point looks the
same from every view apart from lighting: what a tracker or a stereo matcher needs. Feature sizes
run from ~6 mm down to ~0.15 mm, so that between 5 and 40 mm viewing distance (≈ 5–40 px per mm
at the default intrinsics) every frame has texture at the pixel scale:

- **cartilage** (condyles, trochlea, plateau, patella): ivory white with faint blue-yellow
  mottling, fine fibrillation pits;
- **meniscus**: brighter, smoother white with circumferential collagen fibres;
- **ligament** (ACL, PCL): fibrous striations along the ligament's axis, a pink synovial sheath
  with thin vessels;
- **synovium** (capsule) and **fat pad**: pink-red villous tissue with branching vessels at two
  scales and yellowish fat lobules (more fat on the fat pad).

Lighting is a point light at the scope tip: radiance = albedo · E + specular, with irradiance
``E = I · spot(angle to the optical axis) · cos(incidence) / r²`` and a Blinn–Phong lobe for the
wet surface (strength and sharpness per material). Values are linear RGB before exposure.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from arthrosplat.phantom.anatomy import (
    ACL,
    MATERIAL_CARTILAGE,
    MATERIAL_FAT,
    MATERIAL_LIGAMENT,
    MATERIAL_MENISCUS,
    MENISCUS_AP_STRETCH,
    MENISCUS_LATERAL,
    MENISCUS_MEDIAL,
    PART_MATERIAL,
    PCL,
)
from arthrosplat.phantom.noise import fbm3, noise3

#: Specular strength and Blinn–Phong exponent per material (wet cartilage and meniscus shine most).
SPECULAR = np.array(
    [
        [0.9, 80.0],  # cartilage
        [1.1, 100.0],  # meniscus
        [0.6, 60.0],  # ligament
        [0.4, 40.0],  # synovium
        [0.3, 30.0],  # fat
    ]
)


def material_table(max_part: int) -> np.ndarray:
    """Material index per part id ``[max_part + 1]`` int64 (index 0 unused)."""
    table = np.zeros(max_part + 1, dtype=np.int64)
    for part, material in PART_MATERIAL.items():
        table[part] = material
    return table


def fibre_frames() -> np.ndarray:
    """Per-structure geometry the textures need ``[4, 3]``: ACL axis, PCL axis (unit), and the
    medial and lateral meniscus centres ``(x, y, AP stretch)`` (mm, mm, 1)."""
    acl = ACL[1] - ACL[0]
    pcl = PCL[1] - PCL[0]
    return np.array(
        [
            acl / np.linalg.norm(acl),
            pcl / np.linalg.norm(pcl),
            [MENISCUS_MEDIAL.centre[0], MENISCUS_MEDIAL.centre[1], MENISCUS_AP_STRETCH],
            [MENISCUS_LATERAL.centre[0], MENISCUS_LATERAL.centre[1], MENISCUS_AP_STRETCH],
        ]
    )


@njit(cache=True, inline="always")
def _smoothstep(a: float, b: float, x: float) -> float:
    t = min(max((x - a) / (b - a), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True, inline="always")
def _mix(a: float, b: float, t: float) -> float:
    return a + (b - a) * t


@njit(cache=True, inline="always")
def _band(scale: float, footprint: float) -> float:
    """Weight of a texture layer with feature size ``scale`` seen at ``footprint`` mm per pixel:
    layers finer than ~2 px fade out instead of aliasing into flicker (a cheap level of detail)."""
    return _smoothstep(1.0, 2.5, scale / footprint)


@njit(cache=True, inline="always")
def _layer(x: float, y: float, z: float, scale: float, seed: int, footprint: float) -> float:
    w = _band(scale, footprint)
    if w <= 0.0:
        return 0.0
    return w * noise3(x / scale, y / scale, z / scale, seed)


@njit(cache=True)
def _vessels(x: float, y: float, z: float, scale: float, width: float, seed: int, footprint: float) -> float:
    """Branching vessel density in [0, 1]: thin valleys of domain-warped noise (ridged noise)."""
    w = _band(width * scale * 4.0, footprint)
    if w <= 0.0:
        return 0.0
    wx = x + 0.6 * scale * noise3(x / scale + 5.2, y / scale, z / scale, seed + 7)
    wy = y + 0.6 * scale * noise3(x / scale, y / scale + 1.3, z / scale, seed + 8)
    wz = z + 0.6 * scale * noise3(x / scale, y / scale, z / scale + 9.1, seed + 9)
    n = abs(noise3(wx / scale, wy / scale, wz / scale, seed))
    # Zero sets of noise are closed loops; a second, coarser field thins and interrupts them so
    # the network reads as branching vessels of varying calibre rather than rings.
    presence = noise3(x / (2.5 * scale), y / (2.5 * scale), z / (2.5 * scale), seed + 3)
    calibre = width * (0.45 + 1.1 * _smoothstep(-0.15, 0.35, presence))
    fade = _smoothstep(-0.25, 0.05, presence)
    return w * fade * (1.0 - _smoothstep(0.0, calibre, n))


@njit(cache=True)
def _albedo(material: int, part: int, x: float, y: float, z: float, frames: np.ndarray, footprint: float) -> tuple:
    """Linear RGB albedo of one surface point (mm, world frame) seen at ``footprint`` mm/pixel."""
    if material == MATERIAL_CARTILAGE:
        level = (
            1.0
            + 0.35 * _layer(x, y, z, 4.0, 11, footprint)
            + 0.30 * _layer(x, y, z, 1.2, 12, footprint)
            + 0.30 * _layer(x, y, z, 0.4, 13, footprint)
            + 0.25 * _layer(x, y, z, 0.15, 14, footprint)
        )
        pits = _smoothstep(0.3, 0.55, _layer(x, y, z, 0.3, 15, footprint) / 0.5)
        level -= 0.25 * pits
        tint = noise3(x / 8.0, y / 8.0, z / 8.0, 16)
        return (level * (0.80 + 0.05 * tint), level * (0.66 + 0.03 * tint), level * (0.50 - 0.08 * tint))
    if material == MATERIAL_MENISCUS:
        row = 2 if part == 5 else 3
        dx = x - frames[row, 0]
        dy = (y - frames[row, 1]) / frames[row, 2]
        rho = math.sqrt(dx * dx + dy * dy)
        arc = math.atan2(dy, dx) * 10.0  # arc length at a 10 mm radius
        # Circumferential collagen: fine across the fibres (radius, height), coarse along them.
        fibre_w = _band(0.3, footprint)
        fibres = fibre_w * noise3(rho / 0.3, arc / 4.0, z / 0.3, 21)
        level = (
            1.0 + 0.5 * fibres + 0.25 * _layer(x, y, z, 2.0, 22, footprint) + 0.2 * _layer(x, y, z, 0.15, 23, footprint)
        )
        return (0.85 * level, 0.74 * level, 0.60 * level)
    if material == MATERIAL_LIGAMENT:
        row = 0 if part == 7 else 1
        ax = frames[row, 0]
        ay = frames[row, 1]
        az = frames[row, 2]
        along = x * ax + y * ay + z * az
        # Coordinates across the fibres are fine, along them coarse: long striations.
        px = x - along * ax
        py = y - along * ay
        pz = z - along * az
        fibre_w = _band(0.25, footprint)
        fibres = fibre_w * noise3(px / 0.25 + along / 5.0, py / 0.25, pz / 0.25 + along / 4.0, 31)
        bundles = noise3(px / 1.5, py / 1.5 + along / 12.0, pz / 1.5, 32)
        vessel = _vessels(x, y, z, 3.0, 0.05, 33, footprint)
        level = 1.0 + 0.6 * fibres + 0.35 * bundles + 0.2 * _layer(x, y, z, 0.6, 34, footprint)
        r = level * 0.78
        g = level * 0.52
        b = level * 0.42
        return (_mix(r, 0.40, 0.7 * vessel), _mix(g, 0.05, 0.7 * vessel), _mix(b, 0.05, 0.7 * vessel))
    # MATERIAL_SYNOVIUM and MATERIAL_FAT
    fat_amount = _smoothstep(0.05, 0.45, fbm3(x / 8.0, y / 8.0, z / 8.0, 41, 3))
    if material == MATERIAL_FAT:
        fat_amount = 0.35 + 0.65 * fat_amount
    level = (
        1.0
        + 0.5 * _layer(x, y, z, 0.5, 42, footprint)
        + 0.4 * _layer(x, y, z, 3.0, 43, footprint)
        + 0.3 * _layer(x, y, z, 0.18, 47, footprint)
    )
    r = _mix(0.62, 0.80, fat_amount) * level
    g = _mix(0.13, 0.52, fat_amount) * level
    b = _mix(0.11, 0.20, fat_amount) * level
    big = _vessels(x, y, z, 7.0, 0.045, 44, footprint)
    small = _vessels(x, y, z, 1.8, 0.07, 45, footprint)
    capillary = _vessels(x, y, z, 0.6, 0.09, 46, footprint)
    vessel = max(big, 0.75 * small, 0.4 * capillary)
    return (_mix(r, 0.25, vessel), _mix(g, 0.01, vessel), _mix(b, 0.02, vessel))


@njit(cache=True, inline="always")
def _light_geometry(
    point: np.ndarray,
    normal: np.ndarray,
    light: np.ndarray,
    eye: np.ndarray,
    axis: np.ndarray,
    power: float,
    spot_exponent: float,
) -> tuple[float, float, float]:
    """For one surface point: cosine of incidence, irradiance of the spot light, and the cosine
    between the normal and the Blinn–Phong half vector (what ``shade`` and ``specular_radiance`` share)."""
    lx = light[0] - point[0]
    ly = light[1] - point[1]
    lz = light[2] - point[2]
    r2 = lx * lx + ly * ly + lz * lz
    r = math.sqrt(r2)
    lx /= r
    ly /= r
    lz /= r
    vx = eye[0] - point[0]
    vy = eye[1] - point[1]
    vz = eye[2] - point[2]
    vn = math.sqrt(vx * vx + vy * vy + vz * vz)
    nx, ny, nz = normal[0], normal[1], normal[2]
    cos_in = max(nx * lx + ny * ly + nz * lz, 0.0)
    cos_axis = max(-(lx * axis[0] + ly * axis[1] + lz * axis[2]), 0.0)
    irradiance = power * cos_axis**spot_exponent / r2
    hx = lx + vx / vn
    hy = ly + vy / vn
    hz = lz + vz / vn
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    cos_h = max((nx * hx + ny * hy + nz * hz) / hn, 0.0)
    return cos_in, irradiance, cos_h


@njit(cache=True, parallel=True)
def shade(
    points: np.ndarray,
    normals: np.ndarray,
    parts: np.ndarray,
    light: np.ndarray,
    eye: np.ndarray,
    axis: np.ndarray,
    power: float,
    spot_exponent: float,
    ambient: float,
    materials: np.ndarray,
    specular: np.ndarray,
    frames: np.ndarray,
    depth: np.ndarray,
    inv_focal: float,
    detail: np.ndarray,
) -> np.ndarray:
    """Linear RGB radiance ``[N, 3]`` of hit points lit by the scope's point light.

    Args:
        points: ``[N, 3]`` world hit points (mm).
        normals: ``[N, 3]`` unit shading normals facing the camera.
        parts: ``[N]`` part ids (0: no hit → black).
        light: ``[3]`` light position (mm); ``eye``: ``[3]`` camera centre; ``axis``: ``[3]``
            unit optical axis (the light's spot axis).
        power: light intensity (radiance of a white Lambertian patch facing the light at 1 mm).
        spot_exponent: emission ∝ cos(angle to axis) ** spot_exponent.
        ambient: fraction of light reaching every point regardless of geometry (inter-reflection).
        depth: ``[N]`` z-depth (mm); with ``inv_focal`` (1/f, px⁻¹) it gives each pixel's footprint
            on the surface, which fades texture layers too fine to resolve.
        detail: ``[N, 3]`` multiplicative albedo detail (``texture.fine_detail``; ones: none).
    """
    out = np.zeros((points.shape[0], 3))
    for i in prange(points.shape[0]):
        part = parts[i]
        if part <= 0:
            continue
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        cos_in, irradiance, cos_h = _light_geometry(points[i], normals[i], light, eye, axis, power, spot_exponent)
        material = materials[part]
        ar, ag, ab = _albedo(material, part, px, py, pz, frames, depth[i] * inv_focal)
        ar, ag, ab = ar * detail[i, 0], ag * detail[i, 1], ab * detail[i, 2]
        # The wet film's sheen varies over the surface, so highlights break up as they do in vivo.
        wet = 0.6 + 0.4 * noise3(px / 1.2, py / 1.2, pz / 1.2, 51)
        spec = specular[material, 0] * wet * cos_h ** specular[material, 1] * cos_in
        diffuse = irradiance * cos_in + ambient * irradiance
        out[i, 0] = ar * diffuse + spec * irradiance
        out[i, 1] = ag * diffuse + spec * irradiance
        out[i, 2] = ab * diffuse + spec * irradiance
    return out


@njit(cache=True, parallel=True)
def specular_radiance(
    points: np.ndarray,
    normals: np.ndarray,
    parts: np.ndarray,
    light: np.ndarray,
    eye: np.ndarray,
    axis: np.ndarray,
    power: float,
    spot_exponent: float,
    materials: np.ndarray,
    specular: np.ndarray,
) -> np.ndarray:
    """The specular term alone ``[N]`` (linear, the same for R, G and B) of ``shade``'s radiance,
    with the same arguments: what the ground-truth highlight mask is thresholded on."""
    out = np.zeros(points.shape[0])
    for i in prange(points.shape[0]):
        part = parts[i]
        if part <= 0:
            continue
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        cos_in, irradiance, cos_h = _light_geometry(points[i], normals[i], light, eye, axis, power, spot_exponent)
        material = materials[part]
        wet = 0.6 + 0.4 * noise3(px / 1.2, py / 1.2, pz / 1.2, 51)
        out[i] = specular[material, 0] * wet * cos_h ** specular[material, 1] * cos_in * irradiance
    return out
