"""Test-session set-up and the session fixtures several test files share.

The builders the test files share (scenes, run folders, synthetic frames) live in ``tests/helpers/``
(``from helpers.ar_runs import make_run``); no test module imports another, nor this file
(``test_code_health.py`` checks it).
"""

from __future__ import annotations

import pytest

import arthrosplat  # noqa: F401  - sets OMP_WAIT_POLICY before torch or numba start their OpenMP runtime


@pytest.fixture(scope="session")
def tiny_phantom_32(tmp_path_factory):
    """A 32-frame 192x160 phantom: about the smallest on which SLAM initialises with margin (at 160x128
    the frames hold only ~70 trackable corners against the 60 a two-view initialisation needs)."""
    from arthrosplat.phantom import PhantomConfig, generate

    out = tmp_path_factory.mktemp("phantom32")
    generate(out, PhantomConfig(frames=32, width=192, height=160))
    return out
