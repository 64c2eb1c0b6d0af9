"""QA overlays: CT slices through the bone with the mesh's cross-section drawn on them."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from ctfix.atomic import atomic_file
from ctfix.mesh import Mesh
from ctfix.volume import Volume

WINDOW_HU = (-300.0, 1500.0)
# view -> (array axis cut, image row axis, image column axis, flip rows)
_VIEWS = {
    "axial": (0, 1, 2, False),  # rows j (anterior up), columns i: radiological
    "coronal": (1, 0, 2, True),  # rows k (superior up), columns i
    "sagittal": (2, 0, 1, True),  # rows k (superior up), columns j
}


@dataclass(frozen=True)
class QASlices:
    """The CT slices the overlays show, cut so the volume can be freed before meshing ends.

    Attributes
    ----------
    slices : dict
        View name -> ``(index, image)``: the slice index along the view's cut axis and
        the 2D HU array, in the volume's ``[z, y, x]`` axes minus the cut one.
    affine : numpy.ndarray
        4x4 voxel (i, j, k) to LPS mm of the volume the slices came from.
    """

    slices: dict
    affine: np.ndarray


def cut_slices(volume: Volume, mesh: Mesh) -> QASlices:
    """Copy the axial, coronal and sagittal slices through the mesh's median vertex."""
    verts_zyx = volume.lps_to_index(mesh.vertices)[:, ::-1]
    slices = {}
    for view, (axis, _, _, _) in _VIEWS.items():
        index = int(np.clip(np.rint(np.median(verts_zyx[:, axis])), 0, volume.hu.shape[axis] - 1))
        slices[view] = (index, np.take(volume.hu, index, axis=axis).copy())
    return QASlices(slices, volume.affine.copy())


def overlay_slice(qa: QASlices, mesh: Mesh, view: str, min_pixels: int = 512, max_pixels: int = 1600) -> np.ndarray:
    """Render one CT slice with the mesh contour, as a BGR uint8 image in mm aspect.

    Parameters
    ----------
    qa : QASlices
        The slices (see :func:`cut_slices`).
    mesh : Mesh
        Mesh in the volume's LPS mm frame.
    view : str
        ``"axial"``, ``"coronal"`` or ``"sagittal"``.
    min_pixels, max_pixels : int
        The shorter side is drawn with about ``min_pixels`` pixels, unless that would
        make the longer side exceed ``max_pixels``.
    """
    axis, row_ax, col_ax, flip = _VIEWS[view]
    index, hu = qa.slices[view]
    inv = np.linalg.inv(qa.affine)
    verts_zyx = (mesh.vertices @ inv[:3, :3].T + inv[:3, 3])[:, ::-1]
    img = hu.astype(np.float32)
    if row_ax > col_ax:
        img = img.T
    lo, hi = WINDOW_HU
    gray = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    spacing_zyx = np.linalg.norm(qa.affine[:3, :3], axis=0)[::-1]
    h_mm, w_mm = gray.shape[0] * spacing_zyx[row_ax], gray.shape[1] * spacing_zyx[col_ax]
    # Output pixels per mm: the shorter side gets min_pixels, the longer at most max_pixels.
    per_mm = min(min_pixels / min(h_mm, w_mm), max_pixels / max(h_mm, w_mm))
    sy, sx = spacing_zyx[row_ax] * per_mm, spacing_zyx[col_ax] * per_mm
    out = cv2.resize(
        gray, (int(round(gray.shape[1] * sx)), int(round(gray.shape[0] * sy))), interpolation=cv2.INTER_LINEAR
    )
    out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    normal = np.zeros(3)
    normal[axis] = 1.0
    origin = np.zeros(3)
    origin[axis] = index
    tm = trimesh.Trimesh(verts_zyx, mesh.faces, process=False)
    segments = trimesh.intersections.mesh_plane(tm, plane_normal=normal, plane_origin=origin)
    if len(segments):
        # Pixel centres: voxel index v maps to (v + 0.5) * scale - 0.5 in the resized image.
        rows = (segments[:, :, row_ax] + 0.5) * sy - 0.5
        cols = (segments[:, :, col_ax] + 0.5) * sx - 0.5
        pts = np.stack([cols, rows], axis=-1)
        pts = np.rint(pts * 16).astype(np.int32)  # 4 fractional bits for sub-pixel lines
        cv2.polylines(out, list(pts), isClosed=False, color=(0, 200, 255), thickness=1, lineType=cv2.LINE_AA, shift=4)
    if flip:
        out = np.ascontiguousarray(out[::-1])
    label = f"{view} slice {index}  ({len(segments)} contour segments)"
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_overlays(qa: QASlices | Volume, mesh: Mesh, folder: str | os.PathLike) -> dict[str, Path]:
    """Write ``axial.png``, ``coronal.png`` and ``sagittal.png`` into ``folder``.

    ``qa`` is a :class:`QASlices` or a whole :class:`~ctfix.volume.Volume` (then cut
    through the mesh's median vertex).
    """
    if isinstance(qa, Volume):
        qa = cut_slices(qa, mesh)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for view in _VIEWS:
        image = overlay_slice(qa, mesh, view)
        path = folder / f"{view}.png"
        with atomic_file(path) as tmp:
            if not cv2.imwrite(str(tmp), image):
                raise OSError(f"{path}: could not write PNG")
        paths[view] = path
    return paths
