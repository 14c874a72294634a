"""Ingest: a video or image folder plus ``camera.json`` → working-resolution frames.

Reads the user's input; writes ``RUN/frames/%06d.png`` (undistorted, resized, named by input
frame index), ``RUN/frames.json``, ``RUN/camera.json`` (working intrinsics) and ``RUN/mask.png``
(the scope's field-of-view disc). See ``docs/architecture.md``.

Modules: ``config`` (:class:`IngestConfig`, each setting with its flag), ``source`` (video / image
folder, ``START:STOP[:STEP]`` selection), ``rectify``
(resize + undistortion to the working pinhole camera), ``mask`` (field-stop detection),
``stage`` (``main`` and the readers), ``cli`` (the command and the shared input options),
``specular`` (highlights), ``quality`` (bad frames), ``user_masks`` (``--masks DIR``).
See ``docs/ingest.md``.

Public API, imported lazily so that ``arthrosplat --help`` does not load NumPy or OpenCV:

- :class:`IngestConfig`, :func:`main` (the stage),
- :func:`load_frames`, :func:`load_mask`, :func:`read_frames_index` (for later stages),
- :func:`detect_fov_mask`, :func:`detect_field_stop`, :class:`FieldStop` (the pure detector),
- :func:`specular_mask` (per-frame specular highlights),
- :func:`add_ingest_arguments`, :func:`ingest_config_from_args` (shared CLI options).
"""

from __future__ import annotations

from arthrosplat._lazy import lazy_exports

_EXPORTS = {
    "IngestConfig": "config",
    "main": "stage",
    "load_frames": "stage",
    "load_mask": "stage",
    "read_frames_index": "stage",
    "detect_fov_mask": "mask",
    "detect_field_stop": "mask",
    "FieldStop": "mask",
    "specular_mask": "specular",
    "add_ingest_arguments": "cli",
    "ingest_config_from_args": "cli",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
