"""arthrosplat: monocular arthroscopy video to a dense 3D Gaussian model with AR tools.

Stages (each a sub-package with a small functional core and a ``main(conf, paths)`` entry):
``ingest`` → ``slam`` → ``depth`` → ``splat`` → ``ar`` / ``viewer`` → ``evaluate``;
``phantom`` renders a synthetic knee with full ground truth. See ``docs/architecture.md``.
"""

__version__ = "0.1.0"

import os as _os

# PyTorch and numba each bring an OpenMP runtime whose idle threads spin by default and steal
# the cores the other is computing on (measured: 784 → 295 ms per 50k-Gaussian training step on
# 2 cores). Passive waiting must be chosen before either runtime starts; a user's setting wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
