"""The knee-joint cavity as an implicit surface, in millimetres, and its labelled triangle mesh.

World frame (right knee, slightly flexed, tibia horizontal): **x** lateral, **y** anterior,
**z** proximal (towards the hip); the origin lies in the joint space between the condyles.
Every anatomical part is a solid with an approximate signed distance ``d_i(p)`` (mm, negative
inside the tissue); the capsule is the solid *outside* a folded ellipsoidal joint capsule. The
free space the arthroscope moves in is where every ``d_i > 0``; its distance is the smooth
minimum of the ``d_i``, which also rounds the junctions (ligament insertions, meniscal rims) the
way soft tissue does. The zero level set, meshed by marching cubes, is one closed, watertight
surface whose interior is the joint cavity; each face carries the label of the nearest part.

The parts' distances are lower bounds of the true Euclidean distance (maxima of plane distances,
scaled height fields) except for the ellipsoid approximation, which is tight to a few per cent
near the surface; clearance checks on the final mesh use the mesh itself.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arthrosplat.errors import ArthrosplatError

log = logging.getLogger(__name__)

#: Part id → name, as written to ``gt/labels.json`` (0 is "none": outside the field stop).
PART_NAMES: dict[int, str] = {
    1: "femoral_condyle_medial",
    2: "femoral_condyle_lateral",
    3: "femoral_trochlea",
    4: "tibial_plateau",
    5: "meniscus_medial",
    6: "meniscus_lateral",
    7: "acl",
    8: "pcl",
    9: "synovium",
    10: "patella",
    11: "fat_pad",
}

#: Which procedural material each part wears (see ``shading.py``).
MATERIAL_CARTILAGE, MATERIAL_MENISCUS, MATERIAL_LIGAMENT, MATERIAL_SYNOVIUM, MATERIAL_FAT = range(5)
PART_MATERIAL: dict[int, int] = {
    1: MATERIAL_CARTILAGE,
    2: MATERIAL_CARTILAGE,
    3: MATERIAL_CARTILAGE,
    4: MATERIAL_CARTILAGE,
    5: MATERIAL_MENISCUS,
    6: MATERIAL_MENISCUS,
    7: MATERIAL_LIGAMENT,
    8: MATERIAL_LIGAMENT,
    9: MATERIAL_SYNOVIUM,
    10: MATERIAL_CARTILAGE,
    11: MATERIAL_FAT,
}

# --- dimensions (mm) -------------------------------------------------------------------------
CAPSULE_CENTRE = np.array([0.0, 6.0, 6.0])
CAPSULE_RADII = np.array([37.0, 35.0, 27.0])
CAPSULE_FOLD_MM = 1.3  # amplitude of the synovial folds on the capsule wall
CAPSULE_FOLD_SCALE_MM = 6.0

CONDYLE_MEDIAL = (np.array([-17.0, -7.0, 15.0]), np.array([10.5, 17.0, 13.0]))
CONDYLE_LATERAL = (np.array([17.0, -6.0, 15.5]), np.array([10.0, 16.0, 13.0]))
TROCHLEA_BOX = (np.array([-27.0, -26.0, 23.0]), np.array([27.0, 10.0, 60.0]))  # notch roof at z = 22
PATELLA = (np.array([0.0, 40.0, 19.0]), np.array([13.0, 6.0, 11.0]))
FAT_PAD = (np.array([-2.0, 36.0, -5.0]), np.array([13.0, 6.0, 6.0]))

PLATEAU_Z = -7.0
ACL = (np.array([-2.0, 5.0, -4.0]), np.array([8.0, -15.0, 17.0]), 3.5)  # tibia → lateral condyle
PCL = (np.array([0.0, -21.0, -5.0]), np.array([-8.0, 0.0, 15.0]), 4.0)  # tibia → medial condyle


@dataclass(frozen=True)
class Meniscus:
    """A C-shaped wedge on the plateau: polar coordinates about ``centre`` (AP axis stretched)."""

    centre: tuple[float, float]
    inner_mm: float
    outer_mm: float
    rim_height_mm: float
    gap_angle: float  # direction of the opening (radians, 0 = +x)
    gap_half_width: float  # radians


MENISCUS_MEDIAL = Meniscus((-16.0, -3.0), 7.0, 14.5, 5.2, 0.0, np.radians(38.0))
MENISCUS_LATERAL = Meniscus((16.0, -2.0), 6.5, 13.5, 4.8, np.pi, np.radians(22.0))
MENISCUS_AP_STRETCH = 1.25
MENISCUS_EDGE_MM = 0.6  # thickness of the free inner edge
SMOOTH_UNION_MM = 1.2  # fillet radius where parts meet


# --- signed-distance primitives (all vectorised over points [N, 3]) ---------------------------
def _ellipsoid(p: np.ndarray, centre: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Approximate signed distance to an ellipsoid (exact zero set; gradient-normalised)."""
    q = (p - centre) / radii
    k0 = np.linalg.norm(q, axis=1)
    k1 = np.linalg.norm(q / radii, axis=1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    q = np.abs(p - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - radius


def plateau_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height ``z`` (mm) of the tibial plateau: two shallow bowls and the intercondylar eminence."""
    return PLATEAU_Z + 0.008 * (np.abs(x) - 16.0) ** 2 + 0.004 * y**2 + 3.5 * np.exp(-((x / 3.5) ** 2) - (y / 9.0) ** 2)


def _plateau_gradient(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    bump = 3.5 * np.exp(-((x / 3.5) ** 2) - (y / 9.0) ** 2)
    gx = 0.016 * (np.abs(x) - 16.0) * np.sign(x) - bump * 2.0 * x / 3.5**2
    gy = 0.008 * y - bump * 2.0 * y / 9.0**2
    return gx, gy


def _tibia(p: np.ndarray) -> np.ndarray:
    gx, gy = _plateau_gradient(p[:, 0], p[:, 1])
    return (p[:, 2] - plateau_height(p[:, 0], p[:, 1])) / np.sqrt(1.0 + gx**2 + gy**2)


def _meniscus(p: np.ndarray, m: Meniscus) -> np.ndarray:
    dx = p[:, 0] - m.centre[0]
    dy = (p[:, 1] - m.centre[1]) / MENISCUS_AP_STRETCH
    rho = np.hypot(dx, dy)
    z_rel = p[:, 2] - plateau_height(p[:, 0], p[:, 1])
    slope = (m.rim_height_mm - MENISCUS_EDGE_MM) / (m.outer_mm - m.inner_mm)
    top = MENISCUS_EDGE_MM + slope * (rho - m.inner_mm)
    # A rounded wedge: the free edge and the rim are filleted rather than knife-sharp.
    wedge = _smooth_max(m.inner_mm - rho, (z_rel - top) / np.sqrt(1.0 + slope**2), 1.0)
    wedge = _smooth_max(wedge, rho - m.outer_mm, 1.0)
    wedge = np.maximum(wedge, -z_rel - 2.0)  # reaches into the tibia: no seam below
    angle = np.angle(np.exp(1j * (np.arctan2(dy, dx) - m.gap_angle)))
    gap = (m.gap_half_width - np.abs(angle)) * np.maximum(rho, 1e-6)
    return _smooth_max(wedge, gap, 1.5)


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def _smooth_max(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smooth_min(-a, -b, k)


def part_distances(points: np.ndarray) -> np.ndarray:
    """Approximate signed distances ``[P, N]`` (mm, < 0 inside the tissue) of ``points [N, 3]``.

    Row ``i`` belongs to part id ``i + 1`` of :data:`PART_NAMES`.
    """
    from arthrosplat.phantom.noise import fbm3_points

    p = np.ascontiguousarray(points, dtype=np.float64)
    folds = CAPSULE_FOLD_MM * fbm3_points(p, CAPSULE_FOLD_SCALE_MM, 7, 4)
    rows = [
        _ellipsoid(p, *CONDYLE_MEDIAL),
        _ellipsoid(p, *CONDYLE_LATERAL),
        _box(p, *TROCHLEA_BOX),
        _tibia(p),
        _meniscus(p, MENISCUS_MEDIAL),
        _meniscus(p, MENISCUS_LATERAL),
        _segment(p, *ACL),
        _segment(p, *PCL),
        -_ellipsoid(p, CAPSULE_CENTRE, CAPSULE_RADII) + folds,
        _ellipsoid(p, *PATELLA),
        _ellipsoid(p, *FAT_PAD) + 0.5 * folds,
    ]
    return np.stack(rows)


def free_space_distance(points: np.ndarray) -> np.ndarray:
    """Approximate distance ``[N]`` (mm) from ``points [N, 3]`` to the nearest tissue.

    Positive inside the joint cavity's free space, negative inside tissue or outside the capsule.
    """
    d = part_distances(points)
    out = d[0]
    for row in d[1:]:
        out = _smooth_min(out, row, SMOOTH_UNION_MM)
    return out


def free_space_gradient(points: np.ndarray, step: float = 0.05) -> np.ndarray:
    """Unit gradient ``[N, 3]`` of :func:`free_space_distance` (central differences): the
    surface normal pointing out of the tissue, into the cavity."""
    grads = []
    for axis in range(3):
        offset = np.zeros(3)
        offset[axis] = step
        grads.append(free_space_distance(points + offset) - free_space_distance(points - offset))
    g = np.stack(grads, axis=1)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class KneeMesh:
    """The labelled cavity surface.

    ``vertices [V, 3]`` float64 mm (world); ``faces [F, 3]`` int64, wound so that face normals
    point out of the tissue into the cavity; ``face_labels [F]`` int32 part ids;
    ``vertex_normals [V, 3]`` unit shading normals (the implicit surface's gradient, into the
    cavity).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    vertex_normals: np.ndarray

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


def _grid_bounds() -> tuple[np.ndarray, np.ndarray]:
    margin = CAPSULE_FOLD_MM + 2.0
    return CAPSULE_CENTRE - CAPSULE_RADII - margin, CAPSULE_CENTRE + CAPSULE_RADII + margin


def _cache_file(voxel_mm: float) -> Path | None:
    """Where a built mesh is kept between runs, keyed by the source that defines it.

    ``$ARTHROSPLAT_CACHE`` (default ``~/.cache/arthrosplat``); set it to an empty string to
    disable the cache.
    """
    root = os.environ.get("ARTHROSPLAT_CACHE", str(Path.home() / ".cache" / "arthrosplat"))
    if not root:
        return None
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for name in ("anatomy.py", "noise.py"):
        digest.update((here / name).read_bytes())
    digest.update(f"{voxel_mm:.6f}".encode())
    return Path(root) / "phantom" / f"knee-{digest.hexdigest()[:16]}.npz"


@functools.lru_cache(maxsize=2)
def build_knee_mesh(voxel_mm: float = 0.4) -> KneeMesh:
    """The knee mesh at ``voxel_mm`` resolution: from the cache when it was built before
    (per process and on disk, see :func:`_cache_file`), else by :func:`mesh_knee`."""
    from arthrosplat.io import load_npz, save_npz

    cache = _cache_file(voxel_mm)
    if cache is not None and cache.is_file():
        try:
            data = load_npz(cache, "cached knee mesh")
            return KneeMesh(data["vertices"], data["faces"], data["face_labels"], data["vertex_normals"])
        except (ArthrosplatError, KeyError):
            log.warning("ignoring unreadable mesh cache %s", cache)
    knee = mesh_knee(voxel_mm)
    if cache is not None:
        try:
            save_npz(
                cache,
                vertices=knee.vertices,
                faces=knee.faces,
                face_labels=knee.face_labels,
                vertex_normals=knee.vertex_normals,
            )
        except OSError as exc:
            log.warning("could not cache the knee mesh at %s: %s", cache, exc)
    return knee


def _distance_volume(
    lo: np.ndarray, hi: np.ndarray, voxel_mm: float, coarse_factor: int = 4, band_mm: float = 3.0
) -> np.ndarray:
    """:func:`free_space_distance` on the grid ``lo + voxel_mm · (i, j, k)`` covering ``[lo, hi]``.

    Evaluated exactly only in a band around the surface: a grid ``coarse_factor`` times coarser
    is evaluated first and trilinearly upsampled, and only fine nodes whose upsampled value is
    within ``band_mm`` of zero are recomputed (≈ 25 % of them). Far from the surface only the sign
    matters to marching cubes, and the distance there changes by at most ~1 mm per mm, so the
    band (> the coarse cell's half diagonal, 1.4 mm) cannot miss a surface.
    """
    from scipy.ndimage import map_coordinates

    shape = tuple(int(round((hi[i] - lo[i]) / voxel_mm)) + 1 for i in range(3))
    coarse_step = voxel_mm * coarse_factor
    coarse_shape = tuple((n - 1) // coarse_factor + 2 for n in shape)
    coarse_axes = [lo[i] + coarse_step * np.arange(coarse_shape[i]) for i in range(3)]
    coarse_grid = np.stack(np.meshgrid(*coarse_axes, indexing="ij"), axis=-1).reshape(-1, 3)
    coarse = free_space_distance(coarse_grid).reshape(coarse_shape)
    index = np.meshgrid(*[np.arange(n) / coarse_factor for n in shape], indexing="ij", sparse=False)
    volume = map_coordinates(coarse, index, order=1, mode="nearest")
    near = np.flatnonzero(np.abs(volume) < band_mm)
    ijk = np.stack(np.unravel_index(near, shape), axis=1)
    flat = volume.reshape(-1)
    chunk = 1 << 20
    for start in range(0, len(near), chunk):
        flat[near[start : start + chunk]] = free_space_distance(lo + voxel_mm * ijk[start : start + chunk])
    return volume


def mesh_knee(voxel_mm: float) -> KneeMesh:
    """Mesh the cavity surface by marching cubes on a ``voxel_mm`` grid.

    Only the largest connected surface (the cavity itself) is kept: sealed pockets of free
    space inside tissue cannot be seen from the cavity.
    """
    import trimesh
    from skimage.measure import marching_cubes

    lo, hi = _grid_bounds()
    volume = _distance_volume(lo, hi, voxel_mm)
    verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(voxel_mm,) * 3)
    verts = verts + lo
    mesh = trimesh.Trimesh(verts, faces, process=True)
    parts = mesh.split(only_watertight=False)
    mesh = max(parts, key=lambda m: len(m.faces))
    # Wind faces so that their normals point into the cavity (up the distance gradient).
    centroids = mesh.triangles_center
    if np.mean(np.einsum("ij,ij->i", mesh.face_normals, free_space_gradient(centroids))) < 0:
        mesh.invert()
    labels = np.argmin(part_distances(mesh.triangles_center), axis=0).astype(np.int32) + 1
    # The implicit gradient is smoother than the facets' normals, but at creases (smooth-union
    # seams, meniscal rims) central differences straddle the kink: there the mesh's own
    # angle-weighted vertex normal is the right one.
    normals = free_space_gradient(np.asarray(mesh.vertices))
    facet_normals = np.asarray(mesh.vertex_normals)
    crease = np.einsum("ij,ij->i", normals, facet_normals) < np.cos(np.radians(20.0))
    normals[crease] = facet_normals[crease]
    log.info("knee mesh: %d vertices, %d faces, watertight=%s", len(mesh.vertices), len(mesh.faces), mesh.is_watertight)
    return KneeMesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        face_labels=labels,
        vertex_normals=normals,
    )
