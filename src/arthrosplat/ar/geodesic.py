"""Geodesic distance along the reconstructed surface seen in one view.

The surface is the model's rendered expected-depth map of a camera: every pixel with a surface
is a vertex (its unprojected point), joined to its 8 neighbours unless the depth jumps between
them (an occlusion edge, not surface). Dijkstra on that graph (SciPy) finds the route between
the two picked points — around holes and over ridges — but a grid path is longer than the true
geodesic (up to 8 % on a plane, the octile metric). The route is therefore shortened as a
string on the surface: resampled to a few vertices, each interior vertex moved to the midpoint
of its neighbours and put back on the surface along its camera ray, until it stops moving; then
the vertex count is doubled and the relaxation repeated. On a plane this converges to the
straight segment, so the geodesic equals the Euclidean distance there; on a curved surface it
converges to a locally shortest path, never shorter than the chord.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arthrosplat.geometry import invert_pose, project_points, transform_points


@dataclass(frozen=True)
class GeodesicPath:
    """A path on the surface: ``points [M, 3]`` (world, run units), its ``length``, and the unit
    tangents at its two ends (``start_tangent``, ``end_tangent`` ``[3]``, pointing along the path)."""

    points: np.ndarray
    length: float
    start_tangent: np.ndarray
    end_tangent: np.ndarray


def _unproject_pixels(K: np.ndarray, T_world_cam: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return transform_points(T_world_cam, cam)


def _grid_graph(depth: np.ndarray, max_relative_jump: float):
    """8-neighbour pixel graph of the finite pixels of ``depth``; edges across depth jumps left out."""
    H, W = depth.shape
    valid = np.isfinite(depth)
    ids = np.arange(H * W).reshape(H, W)
    rows, cols = [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, H - dr), slice(max(0, -dc), W - max(0, dc)))
        b = (slice(dr, H), slice(max(0, dc), W + min(0, dc)))
        za, zb = depth[a], depth[b]
        with np.errstate(invalid="ignore"):
            ok = valid[a] & valid[b] & (np.abs(za - zb) <= max_relative_jump * np.minimum(za, zb))
        rows.append(ids[a][ok])
        cols.append(ids[b][ok])
    return np.concatenate(rows), np.concatenate(cols)


def _resample(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` points evenly spaced by arc length along the polyline ``points [M, 3]``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], count, axis=0)
    targets = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(targets, s, points[:, i]) for i in range(3)], axis=1)


class _Surface:
    """Puts camera-frame points back on the depth-map surface along their rays (bilinear depth)."""

    def __init__(self, depth: np.ndarray, K: np.ndarray) -> None:
        self.depth, self.K = depth, K

    def snap(self, points: np.ndarray) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        K = self.K
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * points[:, 0] / points[:, 2] + K[0, 2]
            v = K[1, 1] * points[:, 1] / points[:, 2] + K[1, 2]
        z = map_coordinates(self.depth, [v - 0.5, u - 0.5], order=1, mode="nearest")
        ok = np.isfinite(z) & (z > 0) & (points[:, 2] > 0)
        out = points.copy()
        out[ok] *= (z[ok] / points[ok, 2])[:, None]
        return out


def shorten_on_surface(
    path: np.ndarray, surface: _Surface, final_vertices: int = 64, tolerance: float = 1e-7, max_iterations: int = 400
) -> np.ndarray:
    """Coarse-to-fine string shortening of ``path [M, 3]`` (camera frame, ends fixed) on ``surface``."""
    vertices = min(8, final_vertices)
    current = _resample(path, vertices)
    current[1:-1] = surface.snap(current[1:-1])
    scale = np.linalg.norm(current[-1] - current[0]) + 1e-300
    while True:
        for _ in range(max_iterations):
            moved = surface.snap(0.5 * (current[:-2] + current[2:]))
            step = np.max(np.abs(moved - current[1:-1])) if len(moved) else 0.0
            current[1:-1] = moved
            if step <= tolerance * scale:
                break
        if vertices >= final_vertices:
            return current
        midpoints = surface.snap(0.5 * (current[:-1] + current[1:]))
        refined = np.empty((2 * len(current) - 1, 3))
        refined[0::2] = current
        refined[1::2] = midpoints
        current = refined
        vertices = len(current)


def surface_geodesic(
    depth: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    p1: np.ndarray,
    p2: np.ndarray,
    *,
    max_relative_jump: float = 0.1,
    final_vertices: int = 64,
    pixels_per_vertex: float = 2.0,
) -> GeodesicPath | None:
    """The shortest path between ``p1`` and ``p2`` (world ``[3]``) on the surface of a depth map.

    Args:
        depth: ``[H, W]`` expected z-depth of the camera (run units), ``nan`` where no surface.
        K: ``[3, 3]`` intrinsics; ``T_world_cam``: ``[4, 4]`` camera→world pose of the render.
        max_relative_jump: neighbours whose depths differ by more than this fraction are not joined.
        final_vertices: most vertices of the shortened path.
        pixels_per_vertex: least spacing of its vertices in pixels of the route, so that the
            path does not follow the pixel-scale ripple of a rendered depth map.

    Returns:
        The path, or ``None`` when the two points do not lie on one connected visible surface.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    p1 = np.asarray(p1, dtype=np.float64).reshape(3)
    p2 = np.asarray(p2, dtype=np.float64).reshape(3)
    if not (np.isfinite(p1).all() and np.isfinite(p2).all()):
        return None
    T_cam_world = invert_pose(T_world_cam)
    uv, z = project_points(K, T_cam_world, np.stack([p1, p2]))
    valid = np.isfinite(depth)
    nodes = []
    for point_uv in uv:
        node = _nearest_valid_pixel(valid, point_uv)
        if node is None:
            return None
        nodes.append(node)
    start, end = nodes
    if start == end:
        chord = p2 - p1
        length = float(np.linalg.norm(chord))
        tangent = chord / length if length > 0 else np.zeros(3)
        return GeodesicPath(np.stack([p1, p2]), length, tangent, tangent)

    rows, cols = _grid_graph(depth, max_relative_jump)
    vv, uu = np.divmod(np.arange(H * W), W)
    pixel_uv = np.stack([uu + 0.5, vv + 0.5], axis=1)
    z_all = np.where(valid.ravel(), depth.ravel(), 1.0)
    world = _unproject_pixels(K, T_world_cam, pixel_uv, z_all)
    weights = np.linalg.norm(world[rows] - world[cols], axis=1) + 1e-12
    graph = coo_matrix((weights, (rows, cols)), shape=(H * W, H * W)).tocsr()
    # Routes longer than a few chords are not wanted; the limit keeps Dijkstra local.
    limit = 4.0 * float(np.linalg.norm(world[end] - world[start])) + 1e-9
    distances, predecessors = dijkstra(graph, directed=False, indices=start, return_predecessors=True, limit=limit)
    if not np.isfinite(distances[end]):
        return None
    route = [end]
    while route[-1] != start:
        route.append(int(predecessors[route[-1]]))
    route = route[::-1]
    # The picks may sit slightly off the rendered surface (they are refined by the Gaussians):
    # shorten between their feet on the surface, then blend the offset along the path, scaling
    # each vertex along its ray by a ratio going linearly from the first pick's to the second's.
    surface = _Surface(depth, K)
    ends_cam = transform_points(T_cam_world, np.stack([p1, p2]))
    feet = surface.snap(ends_cam)
    polyline = np.concatenate([feet[:1], transform_points(T_cam_world, world[route[1:-1]]), feet[1:]], axis=0)
    vertices = int(np.clip(len(route) / pixels_per_vertex, 3, final_vertices))
    shortened_cam = shorten_on_surface(polyline, surface, vertices)
    ratios = ends_cam[:, 2] / feet[:, 2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(shortened_cam, axis=0), axis=1))])
    fraction = arc / arc[-1] if arc[-1] > 0 else np.linspace(0.0, 1.0, len(arc))
    shortened_cam *= (ratios[0] + (ratios[1] - ratios[0]) * fraction)[:, None]
    shortened_cam[0], shortened_cam[-1] = ends_cam[0], ends_cam[1]
    shortened = transform_points(T_world_cam, shortened_cam)
    segments = np.diff(shortened, axis=0)
    length = float(np.sum(np.linalg.norm(segments, axis=1)))
    nonzero = [s for s in segments if np.linalg.norm(s) > 0]
    if not nonzero:
        return GeodesicPath(shortened, length, np.zeros(3), np.zeros(3))
    return GeodesicPath(
        shortened, length, nonzero[0] / np.linalg.norm(nonzero[0]), nonzero[-1] / np.linalg.norm(nonzero[-1])
    )


def _nearest_valid_pixel(valid: np.ndarray, uv: np.ndarray, radius: int = 3) -> int | None:
    """Flat index of the valid pixel containing ``uv`` or the nearest within ``radius`` pixels."""
    H, W = valid.shape
    if not np.isfinite(uv).all():
        return None
    c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
    best, best_d = None, np.inf
    for rr in range(max(0, r - radius), min(H, r + radius + 1)):
        for cc in range(max(0, c - radius), min(W, c + radius + 1)):
            if valid[rr, cc]:
                d = (cc + 0.5 - uv[0]) ** 2 + (rr + 0.5 - uv[1]) ** 2
                if d < best_d:
                    best, best_d = rr * W + cc, d
    return best
