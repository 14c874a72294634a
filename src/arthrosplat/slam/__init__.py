"""SLAM: point tracking → PnP-RANSAC poses → keyframes → sliding-window bundle adjustment.

Reads the ingest artefacts; writes ``RUN/sparse/`` (COLMAP model of the keyframes),
``RUN/trajectory.tum`` (every registered frame, camera→world), ``RUN/keyframes.json``,
``RUN/tracks.npz`` and ``RUN/slam.json``. See ``docs/architecture.md``.

Modules: ``config`` (``SlamConfig``, the options' flags), ``tracking`` (illumination
normalisation, the ``PointTracker`` interface, pyramidal LK), ``multiview`` (two-view
initialisation, triangulation, PnP), ``bundle`` (sparse bundle adjustment), ``bundle_intrinsics``
(bundle adjustment that refines the focal length and ``k1`` too), ``relocalise`` (descriptors and
similarities), ``segment`` (one connected map), ``localise`` (a frame's pose against it,
relocalisation), ``merge`` (the merge of segments), ``state`` (the loop's inputs, state and
result), ``system`` (the SLAM loop, ``run_slam``), ``finish`` (merge, global BA and final
localisation at the end), ``sparse_map`` (the keyframe map and its COLMAP model), ``autocalib``
and ``autok1`` (``--camera auto``, ``--auto-k1``), ``stage`` (``main`` writing the run folder),
``cli``. See ``docs/slam.md``.

Public API, imported lazily so that ``arthrosplat --help`` does not load NumPy or OpenCV:

- :class:`SparseMap`, :func:`save_sparse_map`, :func:`load_sparse_map` — the keyframe map and
  its COLMAP binary model.
- :func:`load_trajectory` — every registered frame's camera→world pose from ``trajectory.tum``.
- :class:`SlamConfig`, :func:`main` (the stage), :func:`run_slam` (the in-memory core),
  :class:`PointTracker`, :class:`LKTracker`.
"""

from __future__ import annotations

from arthrosplat._lazy import lazy_exports

_EXPORTS = {
    "SparseMap": "sparse_map",
    "save_sparse_map": "sparse_map",
    "load_sparse_map": "sparse_map",
    "load_trajectory": "sparse_map",
    "SlamConfig": "config",
    "SlamResult": "state",
    "run_slam": "system",
    "main": "stage",
    "PointTracker": "tracking",
    "LKTracker": "tracking",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
