"""Hounsfield-unit arrays as every CT reader returns them, the memory check before a
volume is read, and ITK's console chatter kept off."""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator

import numpy as np
import psutil
import SimpleITK as sitk

from ctfix.errors import InputError

# Working memory of the stages after ingest, as a multiple of the int16 volume.
WORKING_SET_FACTOR = 4.0


def check_memory(path, n_voxels: int, max_bytes: int | None) -> None:
    """Refuse a volume whose processing would not fit ``max_bytes`` (default: available RAM)."""
    need = int(n_voxels * 2 * WORKING_SET_FACTOR)
    limit = max_bytes if max_bytes is not None else psutil.virtual_memory().available
    if need > limit:
        raise InputError(
            path,
            f"volume of {n_voxels:,} voxels needs about {need / 2**30:.1f} GiB "
            f"to process, more than the {limit / 2**30:.1f} GiB available",
        )


def to_int16_hu(path, values: np.ndarray, slope: float, inter: float, planes: int = 16) -> np.ndarray:
    """``rint(values * slope + inter)`` as int16 ``[z, y, x]``, a few planes at a time.

    Stored int16 without scaling is returned as it is, not copied. Scaled or floating
    values are clipped to the int16 range; unscaled integers outside it are refused.
    """
    if values.dtype == np.int16 and slope == 1.0 and inter == 0.0:
        return values if values.flags.writeable else values.copy()
    scaled = slope != 1.0 or inter != 0.0 or np.issubdtype(values.dtype, np.floating)
    if not scaled:
        lo, hi = int(values.min()), int(values.max())
        if lo < -32768 or hi > 32767:
            raise InputError(path, f"values {lo}..{hi} do not fit Hounsfield units in int16")
    out = np.empty(values.shape, np.int16)
    for z in range(0, values.shape[0], planes):
        chunk = values[z : z + planes].astype(np.float64) * slope + inter
        if not np.all(np.isfinite(chunk)):
            raise InputError(path, "image contains non-finite values (NaN or infinity)")
        out[z : z + planes] = np.clip(np.rint(chunk), -32768, 32767)
    return out


def itk_reason(exc: Exception) -> str:
    """The last line of an ITK exception, which says what went wrong."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    return (lines[-1] if lines else type(exc).__name__)[:200]


@contextlib.contextmanager
def quiet_itk() -> Iterator[list[str]]:
    """ITK's own warnings off while reading (e.g. non-uniform sampling, which ctfix
    detects and reports itself in the volume's warnings), and what its C libraries print
    on stderr (niftilib's "setting 0 dims to 1") caught instead of reaching the console.

    Yields
    ------
    list of str
        Filled, when the block ends, with the lines the libraries printed.
    """
    said: list[str] = []
    before = sitk.ProcessObject_GetGlobalWarningDisplay()
    sitk.ProcessObject_SetGlobalWarningDisplay(False)
    with tempfile.TemporaryFile() as sink:
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sitk.ProcessObject_SetGlobalWarningDisplay(before)
            sink.seek(0)
            said.extend(ln.strip() for ln in sink.read().decode(errors="replace").splitlines() if ln.strip())
