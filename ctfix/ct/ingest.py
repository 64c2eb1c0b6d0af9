"""Read a CT, whatever its form (a DICOM folder or file, NIfTI, NRRD, MHA/MHD), into a
:class:`~ctfix.volume.Volume` in Hounsfield units with its voxel-to-LPS geometry; see
:mod:`ctfix.ct.dicom` and :mod:`ctfix.ct.image_file` for the readers.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ctfix.bounds import grid_refusal
from ctfix.ct.dicom import has_dicm_magic, read_dicom_series, scan_dicom_folder
from ctfix.ct.image_file import IMAGE_SUFFIXES, is_image_file, read_image_file
from ctfix.errors import InputError, refuse_special_file
from ctfix.volume import Volume

__all__ = ["describe", "read_volume", "scan_dicom_folder"]


def read_volume(
    path: str | os.PathLike,
    series_uid: str | None = None,
    strict: bool = False,
    max_bytes: int | None = None,
    skip_unreadable: bool = False,
) -> Volume:
    """Read a CT from a DICOM folder or a NIfTI/NRRD/MHA file.

    Parameters
    ----------
    path : str or os.PathLike
        A folder of DICOM files, a single DICOM file (its folder's series is read), or an
        image file.
    series_uid, strict, max_bytes, skip_unreadable
        See :func:`read_dicom_series`.

    Returns
    -------
    Volume

    Raises
    ------
    InputError
        With the path and the problem, for every input that cannot be used.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    refuse_special_file(path)
    if path.is_dir():
        if not any(p.is_file() for p in path.rglob("*")):
            raise InputError(path, "folder is empty")
        return _checked(read_dicom_series(path, series_uid, strict, max_bytes, skip_unreadable), path)
    if is_image_file(path):
        return read_image_file(path, max_bytes)
    if has_dicm_magic(path):
        return _checked(read_dicom_series(path.parent, series_uid, strict, max_bytes, skip_unreadable), path)
    raise InputError(path, f"not a CT image (expected a DICOM folder or one of {', '.join(IMAGE_SUFFIXES)})")


def _checked(volume: Volume, path: Path) -> Volume:
    """``volume``, unless its grid is absurd (:func:`ctfix.bounds.grid_refusal`)."""
    refusal = grid_refusal(volume.affine, volume.shape_ijk)
    if refusal:
        raise InputError(path, refusal)
    return volume


def describe(volume: Volume) -> dict:
    """Summary of a volume for ``ctfix info``: geometry, spacing, tilt, HU range."""
    spacing = volume.spacing_mm
    corner_lps = volume.index_to_lps(np.array([0, 0, 0]))
    far_lps = volume.index_to_lps(np.array(volume.shape_ijk) - 1)
    return {
        "source": volume.meta.get("source"),
        "format": volume.meta.get("format"),
        "series_uid": volume.meta.get("series_uid"),
        "series_description": volume.meta.get("series_description"),
        "manufacturer": volume.meta.get("manufacturer"),
        "shape_ijk": list(volume.shape_ijk),
        "spacing_mm": [float(v) for v in spacing],
        "slice_thickness_mm": volume.meta.get("slice_thickness_mm"),
        "direction": (volume.affine[:3, :3] / spacing).round(6).tolist(),
        "origin_lps_mm": corner_lps.round(4).tolist(),
        "far_corner_lps_mm": far_lps.round(4).tolist(),
        "gantry_tilt_deg": volume.meta.get("gantry_tilt_deg", 0.0),
        "resampled": volume.meta.get("resampled", False),
        "hu_min": int(volume.hu.min()),
        "hu_max": int(volume.hu.max()),
        "warnings": list(volume.warnings),
    }
