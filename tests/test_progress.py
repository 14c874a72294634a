"""Progress bars: no ETA before a step has been timed, and compile time never enters it (issue 30)."""

from __future__ import annotations

import io
import re
import time
from pathlib import Path

from arthrosplat.progress import progress_bar

SRC = Path(__file__).resolve().parents[1] / "src" / "arthrosplat"


def test_no_eta_until_a_step_is_timed_and_the_first_step_stays_out_of_it():
    """The first step of a stage can hold ~50 s of kernel compilation: tqdm alone then showed ETAs
    of 50:47 for a stage that takes a minute."""
    bar = progress_bar(total=100, file=io.StringIO(), mininterval=0)
    assert "<?" in str(bar)  # nothing done
    time.sleep(0.5)  # the first step, compiling
    bar.update(1)
    assert "<?, ?it/s]" in str(bar)
    for _ in range(5):
        time.sleep(0.01)
        bar.update(1)
    # Timed from the first step: ~0.01 s a step, so 94 steps left are about a second, not 0.1 s × 94.
    assert bar.format_dict["rate"] > 20
    eta = re.search(r"<(\d+):(\d+)", str(bar))
    assert eta is not None and 60 * int(eta.group(1)) + int(eta.group(2)) <= 3, str(bar)
    bar.close()


def test_every_bar_in_src_comes_from_the_factory():
    """One factory, so every stage's bar behaves alike."""
    direct = sorted(
        str(path.relative_to(SRC))
        for path in SRC.rglob("*.py")
        if path.name != "progress.py" and re.search(r"^\s*(from tqdm import|import tqdm)", path.read_text(), re.M)
    )
    assert direct == [], direct
