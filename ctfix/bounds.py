"""Magnitudes beyond which a number is a slip of units or garbage, not anatomy.

A coordinate of 1e9 mm, a voxel of 1e-9 mm or a registration that moves the anatomy by
1e12 mm is finite, so no NaN check catches it, yet every later step is wrong (float32
files lose the shape, the global search and Open3D fail on it, a fixture is placed a
million kilometres away). Readers refuse such values with one line naming the file.
"""

from __future__ import annotations

import numpy as np

# 100 m from the origin: no scanner, tracker or robot frame puts anatomy farther out.
MAX_COORDINATE_MM = 1e5
# Voxel edges: finer than any micro-CT (a few micrometres), coarser than any CT slice.
MIN_SPACING_MM, MAX_SPACING_MM = 1e-3, 100.0
# Smaller than a micro-CT voxel, a surface or a cloud cannot be anatomy in millimetres.
MIN_EXTENT_MM = 1e-3


def coordinate_refusal(values_mm, what: str = "coordinates") -> str | None:
    """Why ``values_mm`` cannot be positions in millimetres, or None.

    Parameters
    ----------
    values_mm : array_like
        Coordinates (or translations), mm; assumed finite.
    what : str
        What they are, for the message (``"points"``, ``"the translation"``).

    Returns
    -------
    str or None
        ``"<what> reach 1e+09 mm, beyond 100000 mm (100 m) from the origin: ..."``.
    """
    values = np.asarray(values_mm, float)
    reach = float(np.abs(values).max()) if values.size else 0.0
    if reach <= MAX_COORDINATE_MM:
        return None
    return (
        f"{what} reach {reach:.3g} mm, beyond {MAX_COORDINATE_MM:g} mm (100 m) from the origin: "
        "not millimetres in a scanner's, tracker's or robot's frame"
    )


def extent_refusal(points_mm, what: str = "mesh") -> str | None:
    """Why points spanning less than :data:`MIN_EXTENT_MM` cannot be anatomy in
    millimetres, or None (``what`` names them in the message)."""
    extent = float(np.linalg.norm(np.ptp(np.asarray(points_mm, float), axis=0)))
    if extent >= MIN_EXTENT_MM:
        return None
    return f"{what} is {extent:.3g} mm across, under {MIN_EXTENT_MM:g} mm: not millimetres"


def spacing_refusal(spacing_mm) -> str | None:
    """Why voxel edges ``spacing_mm`` cannot be a CT's or a segmentation's, or None."""
    spacing = np.asarray(spacing_mm, float)
    said = "[" + ", ".join(f"{v:.3g}" for v in spacing) + "]"
    if spacing.min() == 0.0:
        return f"the voxel-to-patient geometry is degenerate (voxel spacing {said} mm)"
    if spacing.min() < MIN_SPACING_MM or spacing.max() > MAX_SPACING_MM:
        return f"voxel spacing {said} mm is outside {MIN_SPACING_MM:g}..{MAX_SPACING_MM:g} mm: not millimetres"
    return None


def grid_refusal(affine, shape_ijk) -> str | None:
    """Why a voxel grid cannot be a scan in millimetres, or None: voxel edges outside
    :data:`MIN_SPACING_MM`..:data:`MAX_SPACING_MM` or corners beyond
    :data:`MAX_COORDINATE_MM`.

    Parameters
    ----------
    affine : array_like
        4x4 voxel index (i, j, k) to LPS mm; assumed finite.
    shape_ijk : sequence of int
        Voxels along i, j, k.
    """
    affine = np.asarray(affine, float)
    spacing = spacing_refusal(np.linalg.norm(affine[:3, :3], axis=0))
    if spacing:
        return spacing
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * (
        np.asarray(shape_ijk, float) - 1
    )
    return coordinate_refusal(corners @ affine[:3, :3].T + affine[:3, 3], "the volume's corners")


__all__ = [
    "MAX_COORDINATE_MM",
    "MAX_SPACING_MM",
    "MIN_SPACING_MM",
    "MIN_EXTENT_MM",
    "coordinate_refusal",
    "extent_refusal",
    "grid_refusal",
    "spacing_refusal",
]
