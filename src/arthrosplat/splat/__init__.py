"""Splat: the differentiable Gaussian rasterizer and the trainer of the 3D Gaussian model.

Reads the ingest, SLAM and depth artefacts; writes ``RUN/splat.ply`` (standard 3DGS PLY),
``RUN/points.ply`` and ``RUN/splat/`` (checkpoints, held-out renders). See
``docs/architecture.md``.
"""
