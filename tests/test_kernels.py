"""The one line before the numba kernels compile (issue 30: a first run was a silent minute)."""

from __future__ import annotations

import importlib.util
import logging
import sys

from arthrosplat.kernels import announce_compilation, cache_is_cold

KERNELS = '''
from numba import njit


@njit(cache=True)
def _helper(x):
    return x + 1.0


@njit(cache=True)
def entry(x):
    return _helper(x) * 2.0
'''


def _module(tmp_path, name):
    path = tmp_path / f"{name}.py"
    path.write_text(KERNELS)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_a_cold_cache_is_announced_once_and_a_warm_one_not_at_all(tmp_path, caplog, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    module = _module(tmp_path, "arthrosplat_test_kernels_cold")
    assert cache_is_cold([module])
    with caplog.at_level(logging.INFO, logger="arthrosplat.kernels"):
        announce_compilation("the test's kernels", [module], seconds=1)
        announce_compilation("the test's kernels", [module], seconds=1)  # once per process
    assert [r.getMessage() for r in caplog.records] == [
        "compiling the test's kernels (first run on this machine only, about 1 s; cached for later runs)"
    ]
    assert module.entry(1.0) == 4.0  # compiles and writes the cache; the inlined helper gets none
    assert not cache_is_cold([module])
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="arthrosplat.kernels"):
        announce_compilation("the test's kernels, warm", [module], seconds=1)
    assert caplog.records == []


def test_a_module_without_cached_kernels_is_never_cold():
    import arthrosplat.io

    assert not cache_is_cold([arthrosplat.io])
