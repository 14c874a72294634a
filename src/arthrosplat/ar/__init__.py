"""AR tools: measurement, calibration and annotation on the trained model.

Reads ``RUN/splat.ply`` and the trajectory; writes ``RUN/ar/`` JSON (calibration, measurements,
landmarks, labels) and ``RUN/annotations/NAME/%06d.png``. See ``docs/architecture.md`` and
``docs/ar.md``.

Unlike the reference Unity tools, which take every splat whose projected centre falls near the
click or inside the mask, these tools ask the rasterizer which Gaussians are *visible* (their
blending weights: hidden ones have none), so they act on the visible surface only.

Modules:

- ``model``: :class:`~arthrosplat.ar.model.GaussianModel` (``splat.ply`` activated), renders of
  expected depth, per-Gaussian blending weights over weighted pixels (one backward pass), label
  coverage.
- ``picking``: pixel or world ray → visible surface point with a 1σ (``pick_pixels``, ``pick_rays``).
- ``geodesic``: shortest path along the rendered surface of a view (``surface_geodesic``).
- ``measure``: distance uncertainties, the run's :class:`~arthrosplat.ar.measure.Scale`
  (calibration, else the evaluation's ``RUN/eval/alignment.json``, else arbitrary units).
- ``annotate``: prompt → mask (GrabCut, SAM via ``transformers`` from local weights), mask →
  Gaussians, label → masks, landmark projection, overlay drawing.
- ``pixels``: input-pixel ↔ working-pixel mapping (scale and undistortion from ``frames.json``).
- ``session``: :class:`~arthrosplat.ar.session.ArRun`, the tools on a run folder, with
  ``measure_points`` / ``annotate_mask`` for ``arthrosplat.evaluate``.
- ``cli``: ``arthrosplat measure``, ``calibrate``, ``annotate``, ``landmark``.
"""
