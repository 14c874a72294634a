"""Test-session set-up shared by every test file."""

import arthrosplat  # noqa: F401  - sets OMP_WAIT_POLICY before torch or numba start their OpenMP runtime

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_phantom_32(tmp_path_factory):
    """A 32-frame 160x128 phantom: the smallest on which SLAM initialises (seconds to render)."""
    from arthrosplat.phantom import PhantomConfig, generate

    out = tmp_path_factory.mktemp("phantom32")
    generate(out, PhantomConfig(frames=32, width=160, height=128))
    return out
