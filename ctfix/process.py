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


def open3d():
    """Open3D, imported on first use (it costs about a second), its console logger set to
    errors only: its colour-coded warnings (e.g. "voxel_size is too small") would reach the
    user's terminal, and ctfix reports what matters itself. ``CTFIX_DEBUG=1`` keeps them."""
    import os

    import open3d as o3d

    if not os.environ.get("CTFIX_DEBUG"):
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d
