"""AR tools: measurement, calibration and annotation on the trained model.

Reads ``RUN/splat.ply`` and the trajectory; writes ``RUN/ar/`` JSON (calibration, measurements,
landmarks, labels) and ``RUN/annotations/NAME/%06d.png``. See ``docs/architecture.md``.
"""
