"""Evaluation: the paper's protocol against ground truth (alignment, geometry, rendering,
trajectory, measurement and annotation accuracy).

Reads a finished run and a ground-truth folder; writes ``RUN/eval/``. See ``docs/evaluation.md``.
"""
