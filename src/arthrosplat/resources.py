"""What the machine can hold: a size check before a stage allocates, so that an impossible option
is one clear message instead of the kernel's out-of-memory killer ending the process silently."""

from __future__ import annotations

import os

from arthrosplat.errors import ArthrosplatError

GIB = 1 << 30


def physical_memory_bytes() -> int:
    """This machine's physical memory in bytes (POSIX ``sysconf``; the limit of a cgroup is not read)."""
    return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))


def check_memory(need_bytes: float, what: str, fix: str) -> None:
    """Refuse work that needs more memory than the machine has.

    Args:
        need_bytes: an estimate of the peak memory the work allocates, bytes.
        what: the work, as the message names it (``"ingest at 100000x83333"``).
        fix: what the user can change (``"lower --long-side"``).

    Raises:
        ArthrosplatError: ``need_bytes`` exceeds the physical memory.

    >>> check_memory(1e3, "a tiny job", "nothing")
    """
    have = physical_memory_bytes()
    if need_bytes > have:
        raise ArthrosplatError(
            f"{what} needs about {need_bytes / GIB:,.1f} GiB of memory but this machine has "
            f"{have / GIB:,.1f} GiB; {fix}"
        )
