"""SLAM: point tracking → PnP-RANSAC poses → keyframes → sliding-window bundle adjustment.

Reads the ingest artefacts; writes ``RUN/sparse/`` (COLMAP model of the keyframes),
``RUN/trajectory.tum`` (every registered frame, camera→world), ``RUN/keyframes.json``,
``RUN/tracks.npz`` and ``RUN/slam.json``. See ``docs/architecture.md``.

Public API:

- :class:`SparseMap`, :func:`save_sparse_map`, :func:`load_sparse_map` — the keyframe map and
  its COLMAP binary model (``sparse_map``).
- :func:`load_trajectory` — every registered frame's camera→world pose from ``trajectory.tum``.
"""

from arthrosplat.slam.sparse_map import SparseMap, load_sparse_map, load_trajectory, save_sparse_map

__all__ = ["SparseMap", "load_sparse_map", "load_trajectory", "save_sparse_map"]
