"""Seeded 3D gradient noise for the phantom's solid textures and surface relief.

Hand-written with numba because the renderer evaluates several octaves at every pixel of every
frame (≈ 10⁵ points × 10 octaves per frame); numpy would allocate an array per lattice corner
and octave and be about 20× slower. The lattice hash is an integer mix, so the same ``seed``
gives bit-identical values on every run and machine.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _hash(ix: int, iy: int, iz: int, seed: int) -> int:
    """A 32-bit hash of one lattice corner (integer multiply–xorshift mixing)."""
    h = (ix * 0x8DA6B343 + iy * 0xD8163841 + iz * 0xCB1AB31F + seed * 0x165667B1) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x2C1B3C6D) & 0xFFFFFFFF
    h ^= h >> 12
    h = (h * 0x297A2D39) & 0xFFFFFFFF
    h ^= h >> 15
    return h


@njit(cache=True, inline="always")
def _corner(ix: int, iy: int, iz: int, seed: int, fx: float, fy: float, fz: float) -> float:
    """Dot product of the corner's pseudo-random gradient with the offset ``(fx, fy, fz)``."""
    h = _hash(ix, iy, iz, seed)
    # Three 10-bit fields → a gradient in [-1, 1]^3 (not normalised: the spread of lengths is
    # harmless for texture and saves a square root per corner).
    gx = ((h & 1023) / 511.5) - 1.0
    gy = (((h >> 10) & 1023) / 511.5) - 1.0
    gz = (((h >> 20) & 1023) / 511.5) - 1.0
    return gx * fx + gy * fy + gz * fz


@njit(cache=True, inline="always")
def _fade(t: float) -> float:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@njit(cache=True)
def noise3(x: float, y: float, z: float, seed: int) -> float:
    """Gradient noise at one point, roughly in ``[-1, 1]`` (std ≈ 0.2), C² smooth, period-free."""
    x0 = math.floor(x)
    y0 = math.floor(y)
    z0 = math.floor(z)
    fx = x - x0
    fy = y - y0
    fz = z - z0
    ix = int(x0)
    iy = int(y0)
    iz = int(z0)
    u = _fade(fx)
    v = _fade(fy)
    w = _fade(fz)
    c000 = _corner(ix, iy, iz, seed, fx, fy, fz)
    c100 = _corner(ix + 1, iy, iz, seed, fx - 1.0, fy, fz)
    c010 = _corner(ix, iy + 1, iz, seed, fx, fy - 1.0, fz)
    c110 = _corner(ix + 1, iy + 1, iz, seed, fx - 1.0, fy - 1.0, fz)
    c001 = _corner(ix, iy, iz + 1, seed, fx, fy, fz - 1.0)
    c101 = _corner(ix + 1, iy, iz + 1, seed, fx - 1.0, fy, fz - 1.0)
    c011 = _corner(ix, iy + 1, iz + 1, seed, fx, fy - 1.0, fz - 1.0)
    c111 = _corner(ix + 1, iy + 1, iz + 1, seed, fx - 1.0, fy - 1.0, fz - 1.0)
    x00 = c000 + u * (c100 - c000)
    x10 = c010 + u * (c110 - c010)
    x01 = c001 + u * (c101 - c001)
    x11 = c011 + u * (c111 - c011)
    y0v = x00 + v * (x10 - x00)
    y1v = x01 + v * (x11 - x01)
    return y0v + w * (y1v - y0v)


@njit(cache=True)
def fbm3(x: float, y: float, z: float, seed: int, octaves: int) -> float:
    """Fractal sum of ``octaves`` noise layers (lacunarity 2, gain 0.5), normalised to ≈ ``[-1, 1]``."""
    total = 0.0
    amplitude = 1.0
    norm = 0.0
    frequency = 1.0
    for octave in range(octaves):
        total += amplitude * noise3(x * frequency, y * frequency, z * frequency, seed + 101 * octave)
        norm += amplitude
        amplitude *= 0.5
        frequency *= 2.0
    return 2.0 * total / norm


@njit(cache=True, parallel=True)
def fbm3_points(points: np.ndarray, scale: float, seed: int, octaves: int) -> np.ndarray:
    """:func:`fbm3` at ``points [N, 3]`` (mm) with feature size ``scale`` (mm) → ``[N]`` float64."""
    out = np.empty(points.shape[0])
    inv = 1.0 / scale
    for i in prange(points.shape[0]):
        out[i] = fbm3(points[i, 0] * inv, points[i, 1] * inv, points[i, 2] * inv, seed, octaves)
    return out
