"""Process-wide tuning that a front end (CLI, benchmark) may opt into."""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def retain_freed_memory(threshold_bytes: int = 1 << 30) -> bool:
    """Keep freed memory in the heap for reuse instead of returning it to the OS.

    glibc serves every allocation above 32 MiB with a fresh ``mmap`` and unmaps it on
    free, so each large temporary pays its page faults again. On virtual machines where a
    first touch costs milliseconds per megabyte, that dominates stages that allocate and
    free volume-sized arrays. Peak RSS is unchanged; RSS just does not shrink after a
    peak. A no-op (returns False) where glibc's ``mallopt`` is unavailable.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, threshold_bytes)) and bool(mallopt(_M_TRIM_THRESHOLD, threshold_bytes))
