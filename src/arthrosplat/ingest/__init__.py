"""Ingest: a video or image folder plus ``camera.json`` → working-resolution frames.

Reads the user's input; writes ``RUN/frames/%06d.png`` (undistorted, resized, named by input
frame index), ``RUN/frames.json``, ``RUN/camera.json`` (working intrinsics) and ``RUN/mask.png``
(the scope's field-of-view disc). See ``docs/architecture.md``.
"""
