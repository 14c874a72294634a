"""The optional parts of arthrosplat and the extra that installs each.

The core (ingest, SLAM, the CPU rasterizer, training, AR) needs only the dependencies of
``pyproject.toml``; heavier parts come with an extra (``pip install 'arthrosplat[viewer]'``).
Their imports sit inside the functions that use them, wrapped in :func:`optional_imports`, so a
missing one is a clear ``ArthrosplatError`` naming the extra instead of a traceback.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from arthrosplat.errors import ArthrosplatError

# Top-level module → (distribution on PyPI, extra of arthrosplat that installs it).
EXTRAS: dict[str, tuple[str, str]] = {
    "transformers": ("transformers", "depth"),
    "viser": ("viser", "viewer"),
    "evo": ("evo", "eval"),
    "embreex": ("embreex", "eval"),
    "skimage": ("scikit-image", "eval"),
    "matplotlib": ("matplotlib", "eval"),
    "gsplat": ("gsplat", "gpu"),
    "ray": ("ray", "batch"),
}


def missing_extra(exc: ModuleNotFoundError, purpose: str | None = None) -> ArthrosplatError | None:
    """The error to show for ``exc`` when it is an optional dependency that is not installed,
    else ``None`` (a genuinely broken install stays an ordinary exception)."""
    root = (exc.name or "").split(".")[0]
    if root not in EXTRAS:
        return None
    distribution, extra = EXTRAS[root]
    what = f"{purpose} needs" if purpose else "this command needs"
    return ArthrosplatError(
        f"{what} the optional package {distribution}, which is not installed: pip install 'arthrosplat[{extra}]'"
    )


@contextmanager
def optional_imports(purpose: str) -> Iterator[None]:
    """Turn a missing optional dependency imported in this block into an ``ArthrosplatError``
    that says what needs it (``purpose``) and which extra installs it."""
    try:
        yield
    except ModuleNotFoundError as exc:
        error = missing_extra(exc, purpose)
        if error is None:
            raise
        raise error from exc
