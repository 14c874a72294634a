"""Similar tissue colours for the phantom (``PhantomConfig(tissue_colours="similar")``, issue 25).

In the default phantom the cruciate ligaments are salmon-white and fibrous, the synovium and the
fat pad red and yellow with vessels: colour alone tells a ligament from its neighbours, and an
annotation tool that leans on colour looks better than it would in a real knee, where the
ligaments, the synovium over them and the fat pad are close in colour under the scope's warm light.

``similar`` gives the ligaments (ACL, PCL), the synovium (capsule, roof) and the fat pad *one*
solid texture — the same tone, the same noise layers and vessel networks at the same scales, so the
same texture statistics — and only a small tint per material (:data:`TINTS`): their mean albedos
differ by a few CIE ΔE units (:func:`albedo_delta_e`, documented in ``docs/phantom.md``). With
``texture="fine"`` those three materials also share one fine detail (the synovium's vessels and
villi, no fat lobules), instead of fibres on the ligaments and lobules on the fat pad.

The change is a multiplicative factor on the albedo (the ``detail`` input of ``shading.shade``):
target / base albedo per hit point, so lighting, speculars and exposure are those of the default
phantom, and cartilage and menisci are untouched. The default (``distinct``) never calls this
module, so its output stays byte-identical.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from arthrosplat.phantom.anatomy import MATERIAL_FAT, MATERIAL_LIGAMENT, MATERIAL_SYNOVIUM, PART_NAMES
from arthrosplat.phantom.shading import _albedo, _layer, _mix, _vessels, fibre_frames, material_table

#: The shared tone (linear RGB albedo) of ligament, synovium and fat pad under ``similar``: between
#: the default ligament (0.78, 0.52, 0.42) and the default synovium at half fat (0.71, 0.33, 0.16).
TONE = (0.74, 0.42, 0.30)

#: Per-material tint on :data:`TONE` (rows: ligament, synovium, fat pad): a few ΔE units apart.
TINTS = np.array(
    [
        [1.02, 1.00, 1.00],  # ligament (ACL, PCL)
        [1.00, 0.90, 0.88],  # synovium (capsule, roof)
        [0.98, 1.03, 0.90],  # fat pad
    ]
)

#: Materials whose albedo ``similar`` replaces.
SIMILAR_MATERIALS = (MATERIAL_LIGAMENT, MATERIAL_SYNOVIUM, MATERIAL_FAT)


@njit(cache=True, inline="always")
def _shared(x: float, y: float, z: float, footprint: float) -> tuple:
    """The shared texture's linear RGB albedo at one point (before the tint): the synovium's noise
    layers and vessel networks on :data:`TONE`."""
    level = (
        1.0
        + 0.5 * _layer(x, y, z, 0.5, 42, footprint)
        + 0.4 * _layer(x, y, z, 3.0, 43, footprint)
        + 0.3 * _layer(x, y, z, 0.18, 47, footprint)
    )
    big = _vessels(x, y, z, 7.0, 0.045, 44, footprint)
    small = _vessels(x, y, z, 1.8, 0.07, 45, footprint)
    capillary = _vessels(x, y, z, 0.6, 0.09, 46, footprint)
    vessel = max(big, 0.75 * small, 0.4 * capillary)
    return (
        _mix(0.74 * level, 0.25, vessel),
        _mix(0.42 * level, 0.01, vessel),
        _mix(0.30 * level, 0.02, vessel),
    )


@njit(cache=True, parallel=True)
def _factors(
    points: np.ndarray,
    parts: np.ndarray,
    materials: np.ndarray,
    frames: np.ndarray,
    footprint: np.ndarray,
    tints: np.ndarray,
    out: np.ndarray,
) -> None:
    for i in prange(points.shape[0]):
        part = parts[i]
        if part <= 0:
            continue
        material = materials[part]
        if material != MATERIAL_LIGAMENT and material != MATERIAL_SYNOVIUM and material != MATERIAL_FAT:
            continue
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        br, bg, bb = _albedo(material, part, x, y, z, frames, footprint[i])
        tr, tg, tb = _shared(x, y, z, footprint[i])
        row = material - MATERIAL_LIGAMENT
        out[i, 0] = tr * tints[row, 0] / max(br, 1e-6)
        out[i, 1] = tg * tints[row, 1] / max(bg, 1e-6)
        out[i, 2] = tb * tints[row, 2] / max(bb, 1e-6)


def similar_detail(
    detail: np.ndarray, points: np.ndarray, parts: np.ndarray, footprint: np.ndarray, texture: str
) -> np.ndarray:
    """``shade``'s detail factor ``[N, 3]`` with ligament, synovium and fat pad given the shared albedo.

    Args:
        detail: ``[N, 3]`` the default detail (ones, or ``texture.fine_detail``'s).
        points: ``[N, 3]`` world hit points (mm); ``parts``: ``[N]`` part ids (0: no hit);
        footprint: ``[N]`` mm per pixel on the surface.
        texture: ``none`` or ``fine`` (then the three materials share the synovium's fine detail).

    Returns:
        A new ``[N, 3]`` float64 factor: the base albedo times it is the shared one.
    """
    from arthrosplat.phantom.texture import _synovium

    points = np.ascontiguousarray(points, dtype=np.float64)
    parts = np.ascontiguousarray(parts, dtype=np.int64)
    footprint = np.ascontiguousarray(footprint, dtype=np.float64)
    materials = material_table(max(PART_NAMES))
    factor = np.ones((len(points), 3))
    _factors(points, parts, materials, fibre_frames(), footprint, TINTS, factor)
    out = np.asarray(detail, dtype=np.float64) * factor
    if texture == "fine":
        rows = np.flatnonzero(np.isin(materials[np.clip(parts, 0, None)], SIMILAR_MATERIALS) & (parts > 0))
        out[rows] = factor[rows] * _synovium(points[rows], footprint[rows], 0, -0.15)
    return out


def _srgb_to_lab(linear: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) ``[N, 3]`` of linear sRGB ``[N, 3]`` in 0..1."""
    rgb = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    m = np.array(
        [[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750], [0.0193339, 0.1191920, 0.9503041]]
    )
    xyz = rgb @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)


def delta_e2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference ``[N]`` of L*a*b* colours ``[N, 3]`` (Sharma et al. 2005)."""
    L1, a1, b1 = np.asarray(lab1, dtype=np.float64).reshape(-1, 3).T
    L2, a2, b2 = np.asarray(lab2, dtype=np.float64).reshape(-1, 3).T
    c_bar = (np.hypot(a1, b1) + np.hypot(a2, b2)) / 2
    g = 0.5 * (1 - np.sqrt(c_bar**7 / (c_bar**7 + 25.0**7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    dL, dC = L2 - L1, c2p - c1p
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(c1p * c2p == 0, 0.0, dh)
    dH = 2 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh / 2))
    L_bar, c_bar_p = (L1 + L2) / 2, (c1p + c2p) / 2
    h_sum = h1p + h2p
    h_bar = np.where(
        c1p * c2p == 0,
        h_sum,
        np.where(np.abs(h1p - h2p) <= 180, h_sum / 2, np.where(h_sum < 360, (h_sum + 360) / 2, (h_sum - 360) / 2)),
    )
    t = (
        1
        - 0.17 * np.cos(np.radians(h_bar - 30))
        + 0.24 * np.cos(np.radians(2 * h_bar))
        + 0.32 * np.cos(np.radians(3 * h_bar + 6))
        - 0.20 * np.cos(np.radians(4 * h_bar - 63))
    )
    sl = 1 + 0.015 * (L_bar - 50) ** 2 / np.sqrt(20 + (L_bar - 50) ** 2)
    sc, sh = 1 + 0.045 * c_bar_p, 1 + 0.015 * c_bar_p * t
    rt = (
        -2
        * np.sqrt(c_bar_p**7 / (c_bar_p**7 + 25.0**7))
        * np.sin(np.radians(60 * np.exp(-(((h_bar - 275) / 25) ** 2))))
    )
    return np.sqrt((dL / sl) ** 2 + (dC / sc) ** 2 + (dH / sh) ** 2 + rt * (dC / sc) * (dH / sh))


def mean_albedo(
    tissue_colours: str, samples: int = 4000, footprint_mm: float = 0.05, seed: int = 0
) -> dict[str, np.ndarray]:
    """Mean linear albedo ``[3]`` per structure (``acl``, ``pcl``, ``synovium``, ``fat_pad``) over
    points sampled on a box around the notch with each material's texture (``footprint_mm``:
    every layer resolved), base albedo × the option's factor."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-15.0, 15.0, size=(samples, 3))
    footprint = np.full(samples, footprint_mm)
    frames = fibre_frames()
    materials = material_table(max(PART_NAMES))
    out = {}
    for name in ("acl", "pcl", "synovium", "fat_pad"):
        part = next((p for p, n in PART_NAMES.items() if n == name), None)
        if part is None:
            continue
        parts = np.full(samples, part, dtype=np.int64)
        base = np.stack([_albedo_at(materials[part], part, p, frames, f) for p, f in zip(points, footprint)])
        factor = np.ones((samples, 3))
        if tissue_colours == "similar":
            factor = similar_detail(factor, points, parts, footprint, "none")
        out[name] = (base * factor).mean(axis=0)
    return out


def _albedo_at(material: int, part: int, p: np.ndarray, frames: np.ndarray, footprint: float) -> np.ndarray:
    return np.array(_albedo(int(material), int(part), float(p[0]), float(p[1]), float(p[2]), frames, float(footprint)))


def albedo_delta_e(tissue_colours: str, samples: int = 4000) -> dict[str, float]:
    """CIEDE2000 between the mean albedos (as sRGB colours) of the ACL and each neighbour
    (``pcl``, ``synovium``, ``fat_pad``), and CIE76 (``*_cie76``)."""
    means = mean_albedo(tissue_colours, samples)
    lab = {k: _srgb_to_lab(v[None])[0] for k, v in means.items()}
    out = {}
    for other in ("pcl", "synovium", "fat_pad"):
        if other in lab and "acl" in lab:
            out[f"acl_{other}"] = float(delta_e2000(lab["acl"][None], lab[other][None])[0])
            out[f"acl_{other}_cie76"] = float(np.linalg.norm(lab["acl"] - lab[other]))
    return out
