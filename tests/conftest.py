"""Test-session set-up shared by every test file."""

import arthrosplat  # noqa: F401  - sets OMP_WAIT_POLICY before torch or numba start their OpenMP runtime
