"""Pseudo depth: per-keyframe disparity or depth, scale recovery ``D = A/d + B``, D2NT normals.

Reads the ingest and SLAM artefacts; writes ``RUN/depth/`` (depth ``.npy`` in SLAM units,
confidence, camera-frame normals, ``summary.json``). See ``docs/architecture.md``.
"""
