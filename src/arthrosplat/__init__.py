"""arthrosplat: monocular arthroscopy video to a dense 3D Gaussian model with AR tools.

Stages (each a sub-package with a small functional core and a ``main(conf, paths)`` entry):
``ingest`` → ``slam`` → ``depth`` → ``splat`` → ``ar`` / ``viewer`` → ``evaluate``;
``phantom`` renders a synthetic knee with full ground truth. See ``docs/architecture.md``.
"""

__version__ = "0.1.0"
