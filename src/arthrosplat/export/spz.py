"""Niantic's SPZ format (version 3): a gzip-compressed, quantised 3D Gaussian model.

Written from the format's public description (nianticlabs/spz, README and ``load-spz.cc``). The
uncompressed stream is a 16-byte little-endian header

``magic u32 = 0x5053474e ("NGSP"), version u32 = 3, count u32, sh_degree u8, fractional_bits u8,
flags u8, reserved u8``

followed by one array per attribute, all Gaussians at a time:

* positions ``[N, 3]`` as 24-bit signed fixed point with ``fractional_bits`` fractional bits
  (resolution ``2^-fractional_bits``, range ``±2^(23 - fractional_bits)``);
* alphas ``[N]`` uint8: ``round(sigmoid(opacity logit) · 255)``;
* colours ``[N, 3]`` uint8: the DC SH coefficient as ``round(dc · 0.15 · 255 + 127.5)``;
* scales ``[N, 3]`` uint8: ``round((log σ + 10) · 16)`` (a quantum of 1/16 in log scale);
* rotations ``[N]`` uint32: the quaternion's "smallest three" — the index of its largest
  component (xyzw order) in the top 2 bits, then each other component, largest made positive,
  as a sign bit and 9 bits of ``|q_i| / √½``;
* higher SH ``[N, K − 1, 3]`` uint8 (coefficient-major, colour inner): ``round(c · 128) + 128``
  rounded to buckets of 8 for band 1 (5 bits) and of 16 for the bands above (4 bits).

**Coordinates.** SPZ stores RUB (x right, y up, z back: OpenGL, three.js); arthrosplat's world,
like 3DGS PLY, is RDF (OpenCV: x right, y down, z forward). The conversion is the rotation by
180° about x, ``(x, y, z) → (x, −y, −z)``: positions flip y and z, quaternions ``(w, x, y, z) →
(w, x, −y, −z)``, scales are unchanged (they live in each Gaussian's own frame), and each SH
coefficient is multiplied by the sign its basis function takes under the flip (:data:`SH_FLIP`).
Readers (Niantic's library, SuperSplat, Spark) convert back to their own system on load.
"""

from __future__ import annotations

import gzip
import struct

import numpy as np

from arthrosplat.errors import ArthrosplatError

SPZ_MAGIC = 0x5053474E  # "NGSP" in file order
SPZ_VERSION = 3
COLOR_SCALE = 0.15  # SPZ's scale of the DC coefficient, so slightly out-of-gamut colours survive
SH1_BUCKET = 1 << (8 - 5)  # band 1 keeps 5 of 8 bits
SH_REST_BUCKET = 1 << (8 - 4)  # bands 2 and 3 keep 4 bits
MAX_FRACTIONAL_BITS = 23
MIN_FRACTIONAL_BITS = 4  # below this the format's authors reject a file as too coarse
# Sign of each real SH basis function (3DGS order, bands 1..3) under (x, y, z) -> (x, -y, -z):
# band 1 ~ (y, z, x); band 2 ~ (xy, yz, 3z²-1, xz, x²-y²); band 3 ~ (y(3x²-y²), xyz, y(5z²-1),
# z(5z²-3), x(5z²-1), z(x²-y²), x(x²-3y²)).
SH_FLIP = np.array([-1, -1, 1] + [-1, 1, 1, -1, 1] + [-1, 1, -1, -1, 1, -1, 1], dtype=np.float64)
_SH_DEGREE_OF_REST = {0: 0, 3: 1, 8: 2, 15: 3}


def fractional_bits_for(means: np.ndarray) -> int:
    """The most fractional bits whose 24-bit range still holds every coordinate of ``means [N, 3]``."""
    extent = float(np.max(np.abs(means))) if means.size else 0.0
    if extent == 0.0:
        return MAX_FRACTIONAL_BITS
    # A coordinate c fits when |c| · 2^bits rounds to at most 2^23 - 1.
    bits = int(np.floor(np.log2((2**23 - 1) / (extent + 0.5 ** (MAX_FRACTIONAL_BITS + 1)))))
    if bits < MIN_FRACTIONAL_BITS:
        raise ArthrosplatError(
            f"the model reaches {extent:.4g} units from the origin, beyond SPZ's fixed-point range "
            f"(±{2 ** (23 - MIN_FRACTIONAL_BITS)}); export it as --format ply"
        )
    return min(bits, MAX_FRACTIONAL_BITS)


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.clip(np.round(values), 0, 255).astype(np.uint8)


def _pack_positions(means_rub: np.ndarray, bits: int) -> np.ndarray:
    """``[N, 3]`` → ``[N · 9]`` bytes: each coordinate a little-endian 24-bit two's complement."""
    fixed = np.round(means_rub * float(1 << bits)).astype(np.int64).reshape(-1)
    unsigned = (fixed & 0xFFFFFF).astype(np.uint32)
    return np.stack([(unsigned >> shift) & 0xFF for shift in (0, 8, 16)], axis=1).astype(np.uint8).reshape(-1)


def _pack_rotations(quats_wxyz_rub: np.ndarray) -> np.ndarray:
    """``[N, 4]`` wxyz → ``[N · 4]`` bytes of the smallest-three encoding (little-endian uint32)."""
    q = np.asarray(quats_wxyz_rub, dtype=np.float64)
    q = q / np.clip(np.linalg.norm(q, axis=1, keepdims=True), 1e-12, None)
    xyzw = q[:, [1, 2, 3, 0]]
    largest = np.argmax(np.abs(xyzw), axis=1)
    rows = np.arange(len(xyzw))
    # q and -q are the same rotation: make the dropped component positive, so its sign need not be stored.
    xyzw = xyzw * np.where(xyzw[rows, largest] < 0, -1.0, 1.0)[:, None]
    packed = largest.astype(np.uint32)
    for component in range(4):
        kept = largest != component
        value = xyzw[:, component]
        magnitude = np.floor(511.0 * np.abs(value) / np.sqrt(0.5) + 0.5).astype(np.uint32)
        sign = (value < 0).astype(np.uint32)
        packed = np.where(kept, (packed << 10) | (sign << 9) | np.minimum(magnitude, 511), packed)
    return packed.astype("<u4").view(np.uint8)


def _pack_sh(sh_rest_rub: np.ndarray) -> np.ndarray:
    """``[N, K − 1, 3]`` → ``[N · (K − 1) · 3]`` bytes, band 1 at 5 bits and the rest at 4."""
    quantised = np.round(sh_rest_rub * 128.0) + 128.0
    bucket = np.full(sh_rest_rub.shape[1], SH_REST_BUCKET, dtype=np.float64)
    bucket[:3] = SH1_BUCKET
    bucket = bucket[None, :, None]
    # Integer division of a non-negative value, as the reference packer's int arithmetic does.
    quantised = np.floor((quantised + bucket // 2) / bucket) * bucket
    return np.clip(quantised, 0, 255).astype(np.uint8).reshape(-1)


def encode_spz(gaussians: dict[str, np.ndarray]) -> bytes:
    """A model as :func:`arthrosplat.splat.ply.read_gaussian_ply` returns it → the bytes of an SPZ file.

    Args:
        gaussians: ``means [N, 3]`` (RDF world, run units), ``quats [N, 4]`` wxyz, ``scales [N, 3]``
            log σ, ``opacities [N]`` logits, ``sh0 [N, 1, 3]``, ``shN [N, K − 1, 3]`` with
            ``K − 1`` in 0, 3, 8, 15.

    Returns the gzip-compressed SPZ version 3 stream, in RUB (see the module docstring).
    """
    means = np.asarray(gaussians["means"], dtype=np.float64).reshape(-1, 3)
    count = len(means)
    quats = np.asarray(gaussians["quats"], dtype=np.float64).reshape(count, 4)
    scales = np.asarray(gaussians["scales"], dtype=np.float64).reshape(count, 3)
    opacities = np.asarray(gaussians["opacities"], dtype=np.float64).reshape(count)
    sh0 = np.asarray(gaussians["sh0"], dtype=np.float64).reshape(count, 3)
    sh_rest = np.asarray(gaussians["shN"], dtype=np.float64).reshape(count, -1, 3)
    degree = _SH_DEGREE_OF_REST.get(sh_rest.shape[1])
    if degree is None:
        raise ArthrosplatError(f"{sh_rest.shape[1]} higher SH coefficients is no SH degree SPZ stores (3, 8 or 15)")
    for name, values in (("means", means), ("quats", quats), ("scales", scales), ("opacities", opacities)):
        if not np.all(np.isfinite(values)):
            raise ArthrosplatError(
                f"the model's {name} hold NaN or infinite values; retrain it (`arthrosplat splat --force`)"
            )
    rdf_to_rub = np.array([1.0, -1.0, -1.0])
    bits = fractional_bits_for(means)
    header = struct.pack("<IIIBBBB", SPZ_MAGIC, SPZ_VERSION, count, degree, bits, 0, 0)
    body = [
        _pack_positions(means * rdf_to_rub, bits),
        _to_uint8(255.0 / (1.0 + np.exp(-opacities))),
        _to_uint8(sh0 * (COLOR_SCALE * 255.0) + 0.5 * 255.0).reshape(-1),
        _to_uint8((scales + 10.0) * 16.0).reshape(-1),
        _pack_rotations(quats * np.array([1.0, 1.0, -1.0, -1.0])),
        _pack_sh(sh_rest * SH_FLIP[: sh_rest.shape[1], None]),
    ]
    return gzip.compress(header + b"".join(part.tobytes() for part in body), compresslevel=9, mtime=0)
