"""Pseudo depth: per-keyframe disparity or depth, scale recovery ``D = A/d + B``, D2NT normals.

Reads the ingest and SLAM artefacts; writes ``RUN/depth/`` (depth ``.npy`` in SLAM units,
confidence, camera-frame normals, ``summary.json``). See ``docs/architecture.md`` and ``docs/depth.md``.

Modules:

- ``estimator`` — the :class:`DepthEstimator` protocol, :class:`KeyframeViews` (what an estimator
  gets) and :class:`DepthPrediction` (what it returns).
- ``anything`` — :class:`DepthAnythingEstimator`, Depth Anything V2 through ``transformers`` from a
  local ``save_pretrained`` folder or a cached hub id.
- ``stereo`` — :class:`StereoEstimator`, weight-free multi-view plane-sweep stereo on the SLAM poses
  (zero-mean NCC, best-k source aggregation, sub-plane refinement, multi-view consistency).
- ``scale`` — :func:`fit_scale` (Nelder–Mead, ``l2`` / ``huber`` / ``trimmed``), :func:`apply_scale`,
  :func:`normalise_disparity`.
- ``normals`` — :func:`d2nt_normals` (discontinuity-aware D2NT, optional refinement) and the
  finite-difference baseline.
- ``config`` — :class:`DepthConfig` and ``StereoConfig``: every setting with its command-line flag,
  validated on construction.
- ``stage`` — :func:`main` (the stage), :func:`load_depth` (for later stages).
- ``cli`` — the ``depth`` command and the depth options of ``reconstruct`` and ``batch``.

Public API, imported lazily so that ``arthrosplat --help`` does not load NumPy or OpenCV:
:class:`DepthConfig`, :func:`main`, :func:`load_depth`, :class:`DepthEstimator`,
:class:`KeyframeViews`, :class:`DepthPrediction`, :class:`StereoEstimator`,
:class:`DepthAnythingEstimator`, :func:`fit_scale`, :func:`d2nt_normals`.
"""

from __future__ import annotations

from arthrosplat._lazy import lazy_exports

_EXPORTS = {
    "DepthConfig": "config",
    "main": "stage",
    "load_depth": "stage",
    "DepthEstimator": "estimator",
    "KeyframeViews": "estimator",
    "DepthPrediction": "estimator",
    "StereoEstimator": "stereo",
    "DepthAnythingEstimator": "anything",
    "fit_scale": "scale",
    "d2nt_normals": "normals",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
