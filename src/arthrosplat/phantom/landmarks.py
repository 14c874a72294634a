"""Named surface points and distances on the knee mesh, ground truth for AR measurements.

The paper's headline AR tool measures the intercondylar notch. Its width here is taken at the
notch entrance (y = 4 mm, 12 mm above the joint line origin): the two points where a mediolateral
line from the notch centre meets the medial and the lateral condyle's inner wall.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from arthrosplat.phantom.anatomy import PART_NAMES, KneeMesh

NOTCH_CENTRE = np.array([0.0, 4.0, 12.0])


def knee_landmarks(knee: KneeMesh, intersector: Any = None) -> dict[str, Any]:
    """``{"points": {name: [x, y, z]}, "distances_mm": {name: {"from", "to", "mm"}}, "description"}``,
    points on the mesh in world millimetres. ``intersector``: a trimesh ray intersector of
    ``knee`` to reuse (one is built otherwise)."""
    if intersector is None:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        intersector = RayMeshIntersector(knee.trimesh())
    origins = np.stack([NOTCH_CENTRE, NOTCH_CENTRE])
    directions = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    _, ray_index, faces = intersector.intersects_location(origins, directions, multiple_hits=False)
    walls = {}
    for ray, face in zip(ray_index, faces):
        name = PART_NAMES[int(knee.face_labels[face])]
        expected = ("femoral_condyle_medial", "femoral_condyle_lateral")[int(ray)]
        if name != expected:
            raise RuntimeError(f"notch landmark ray {ray} met {name}, not {expected}: the anatomy changed")
        # Embree reports float32 positions; the exact hit is on the face's plane.
        a, b, c = knee.vertices[knee.faces[face]]
        normal = np.cross(b - a, c - a)
        t = normal @ (a - origins[ray]) / (normal @ directions[ray])
        walls["notch_medial_wall" if ray == 0 else "notch_lateral_wall"] = origins[ray] + t * directions[ray]
    width = float(np.linalg.norm(walls["notch_medial_wall"] - walls["notch_lateral_wall"]))
    return {
        "description": "world mm; notch width at the notch entrance, along x from the notch centre "
        f"{NOTCH_CENTRE.tolist()} to the inner walls of the medial and lateral condyles",
        "points": {name: point.tolist() for name, point in walls.items()},
        "distances_mm": {"notch_width": {"from": "notch_medial_wall", "to": "notch_lateral_wall", "mm": width}},
    }
