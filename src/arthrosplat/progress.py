"""The one progress-bar factory of arthrosplat (every tqdm bar in ``src/`` comes from here).

A bar shows no ETA and no rate until a step has been timed: the first step of a stage may include
the one-off compilation of the numba kernels (about 50 s on a cold cache), which tqdm's own rate
would turn into ETAs of ``2:48:58``. The rate is measured from the first step seen completed, so
that compile time never enters it. ``TQDM_DISABLE`` (the CLI's ``-q``) still switches bars off.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tqdm import tqdm


class _TimedFromFirstStep(tqdm):
    """A tqdm bar whose rate (and so ETA) counts only the steps after the first one it saw done."""

    # (steps, time) when a step was first seen completed; a class default, because tqdm's __init__
    # may already display the bar before this class's own initialisation could run.
    _origin: tuple[float, float] | None = None

    @property
    def format_dict(self) -> dict[str, Any]:
        values = super().format_dict
        if self.disable:
            return values
        steps, now = values["n"], self._time()
        if self._origin is None and steps > values["initial"]:
            self._origin = (steps, now)
        if self._origin is None or steps <= self._origin[0] or now <= self._origin[1]:
            values["rate"] = 0  # tqdm prints "?" for the ETA and the rate
        else:
            values["rate"] = (steps - self._origin[0]) / (now - self._origin[1])
        return values


def progress_bar(iterable: Iterable[Any] | None = None, **options: Any) -> tqdm:
    """``tqdm(iterable, **options)`` whose ETA appears only once a step has been timed (see the module)."""
    return _TimedFromFirstStep(iterable, **options)
