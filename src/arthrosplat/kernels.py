"""One line before the numba kernels compile, so that a first run's silent minute is explained.

The kernels are compiled on first use and cached on disk (``@njit(cache=True)``: ``*.nbi``/``*.nbc``
in ``__pycache__`` or ``NUMBA_CACHE_DIR``); later runs load them in milliseconds. A stage calls
:func:`announce_compilation` before its first kernel call: it logs one INFO line when the kernels it
is about to use have no cache yet, and nothing otherwise.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from types import ModuleType

log = logging.getLogger(__name__)

# What was announced in this process, so a stage called twice says it once.
_announced: set[str] = set()


def cache_is_cold(modules: Iterable[ModuleType]) -> bool:
    """Whether none of the cached numba kernels in ``modules`` has its on-disk cache yet.

    A kernel only ever called from other kernels (inlined) never gets a cache file of its own, so
    "none cached" is the sign of a first run; a partly cached set (a kernel a new option needs)
    compiles in seconds. Read from numba's cache index path, a private attribute of its dispatcher:
    a numba that lays its cache out otherwise gives ``False``, so the worst case is a missing
    message, never a false one.

    >>> import arthrosplat.depth.fill as fill
    >>> cache_is_cold([fill]) in (True, False)
    True
    """
    indexes = [
        index
        for module in modules
        for value in vars(module).values()
        if isinstance(
            index := getattr(getattr(getattr(value, "_cache", None), "_cache_file", None), "_index_path", None), str
        )
    ]
    return bool(indexes) and not any(os.path.exists(index) for index in indexes)


def announce_compilation(what: str, modules: Iterable[ModuleType], seconds: float) -> None:
    """Log ``compiling …`` once per process when the kernels of ``modules`` are not cached yet.

    ``what`` names the kernels for the user ("the rasterizer's CPU kernels"); ``seconds`` is the
    compile time measured on 2 cores, quoted as an order of magnitude.
    """
    if what in _announced or not cache_is_cold(modules):
        return
    _announced.add(what)
    log.info("compiling %s (first run on this machine only, about %.0f s; cached for later runs)", what, seconds)
