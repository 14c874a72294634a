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
- ``session``: :class:`~arthrosplat.ar.session.ArRun`, the tools on a run folder (a facade over the
  modules below), with ``measure_points`` / ``annotate_mask`` for ``arthrosplat.evaluate``.
- ``context``: :class:`~arthrosplat.ar.context.RunContext`, the run's data loaded (and verified) once.
- ``pick_check``: checked picking (refusals, snapping, relayering, calibrated σ).
- ``measurements``: measurements and the scale's calibration on a run.
- ``labels``: 3D labels from prompts (``segment3d``), their storage and masks; ``label_export``:
  a label's mask folder committed with its record, overlay videos.
- ``landmarks``: landmarks and their tracks.
- ``store``: the one record store (dataclass records, stamped, written atomically under the AR lock);
  ``records``: the AR lock, recovery of interrupted writes, stage verification.
- ``cli``: ``arthrosplat measure``, ``calibrate``, ``annotate``, ``landmark``.
"""
