"""QA pictures of a structure: its mask with the mesh contour on three slices through it.

Drawn with the bone QA's :func:`ctfix.ct.qa.overlay_slice`: the mask (grey inside, black
outside) stands in for the CT, cut through the mesh's median vertex; the three views are
put side by side in one PNG.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ctfix.atomic import atomic_file
from ctfix.ct.qa import WINDOW_HU, cut_slices, overlay_slice
from ctfix.mesh import Mesh
from ctfix.structures.model import Structure
from ctfix.volume import Volume

VIEWS = ("axial", "coronal", "sagittal")
MARGIN_VOXELS = 4
INSIDE_HU = 900  # mid-grey in the bone QA's window


def mask_volume(structure: Structure, margin: int = MARGIN_VOXELS) -> Volume:
    """The structure's mask as a pseudo-CT (``INSIDE_HU`` inside, the window's floor outside),
    padded by ``margin`` voxels, with the matching affine."""
    hu = np.full([n + 2 * margin for n in structure.mask.shape], int(WINDOW_HU[0]), np.int16)
    hu[tuple(slice(margin, margin + n) for n in structure.mask.shape)][structure.mask] = INSIDE_HU
    affine = structure.affine.copy()
    affine[:3, 3] -= affine[:3, :3] @ np.full(3, float(margin))
    return Volume(hu=hu, affine=affine, meta={"source": structure.source})


def structure_overlay(structure: Structure, mesh: Mesh, min_pixels: int = 256, max_pixels: int = 640) -> np.ndarray:
    """BGR uint8 image: axial, coronal and sagittal overlays side by side, titled with the name."""
    qa = cut_slices(mask_volume(structure), mesh)
    views = [overlay_slice(qa, mesh, view, min_pixels, max_pixels) for view in VIEWS]
    height = max(v.shape[0] for v in views)
    padded = [
        cv2.copyMakeBorder(v, 0, height - v.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(40, 40, 40)) for v in views
    ]
    title = np.full((28, sum(p.shape[1] for p in padded), 3), 40, np.uint8)
    text = f"{structure.name} (label {structure.label}): mask grey, mesh contour orange"
    cv2.putText(title, text, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([title, np.hstack(padded)])


def write_structure_qa(structure: Structure, mesh: Mesh, path: str | os.PathLike) -> Path:
    """Write :func:`structure_overlay` as a PNG, atomically.

    Raises
    ------
    OSError
        If the PNG cannot be written.
    """
    path = Path(path)
    image = structure_overlay(structure, mesh)
    with atomic_file(path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise OSError(f"{path}: could not write PNG")
    return path
