"""Builders and fixtures the test modules share (no test module imports another, nor ``conftest``;
``test_code_health.py`` checks it). Test modules import them as ``from helpers.ar_runs import make_run``
(``tests/`` is on ``sys.path`` under pytest). One module per topic:

- ``ar_runs``: analytic Gaussian scenes (a floor with a red patch), run folders as the pipeline leaves
  them, their stage records, the CLI run in-process, labels agreeing with their masks.
- ``browser``: headless Chromium over the DevTools protocol (the viewer's browser tests).
- ``calibration_problem``: a bundle-adjustment problem with a known focal length and k1, and the SLAM result holding it.
- ``cli_contract``: every command's flags, defaults and help as data (``tests/data/cli_contract.json``).
- ``densify``: toy Gaussian models and one fake training step for the densification strategies.
- ``depth_runs``: a run folder as ingest and slam leave it, from a slanted plane (the depth stage).
- ``depth_anything``: a tiny random Depth Anything checkpoint.
- ``eval_runs``: a run with a known answer (the phantom's ground truth through a known similarity).
- ``label_images``: a frame with one bright disc and its true mask.
- ``photometric_scenes``: a plane of Gaussians under a known light and exposure.
- ``raster_scenes``: random Gaussian scenes and cameras for the rasterizer.
- ``reference_rasterizer``: the dense float64 reference the rasterizer is checked against.
- ``scope_frames``: synthetic scope frames in a field-stop disc, and the ingest inputs made of them.
- ``segment_scenes``: closed surfel objects (a ligament on a table and its neighbours) for 3D segmentation.
- ``stereo_scenes``: textured planes ray-cast from known poses, for stereo depth.
- ``train_scenes``: a synthetic training scene and a small, fast trainer configuration.
"""
