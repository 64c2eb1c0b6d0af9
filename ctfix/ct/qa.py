"""QA overlays: CT slices through the bone with the mesh's cross-section drawn on them."""

from __future__ import annotations

import os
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
    "axial": (0, 1, 2, False),     # rows j (anterior up), columns i: radiological
    "coronal": (1, 0, 2, True),    # rows k (superior up), columns i
    "sagittal": (2, 0, 1, True),   # rows k (superior up), columns j
}


def overlay_slice(volume: Volume, mesh: Mesh, view: str, index: int | None = None,
                  min_pixels: int = 512, max_pixels: int = 1600) -> np.ndarray:
    """Render one CT slice with the mesh contour, as a BGR uint8 image in mm aspect.

    Parameters
    ----------
    volume : Volume
        The CT.
    mesh : Mesh
        Mesh in the volume's LPS mm frame.
    view : str
        ``"axial"``, ``"coronal"`` or ``"sagittal"``.
    index : int, optional
        Slice index along the cut axis; default through the mesh's centre.
    min_pixels, max_pixels : int
        The shorter side is drawn with about ``min_pixels`` pixels, unless that would
        make the longer side exceed ``max_pixels``.
    """
    axis, row_ax, col_ax, flip = _VIEWS[view]
    verts_zyx = volume.lps_to_index(mesh.vertices)[:, ::-1]
    if index is None:
        index = int(np.clip(np.rint(np.median(verts_zyx[:, axis])), 0, volume.hu.shape[axis] - 1))
    img = np.take(volume.hu, index, axis=axis).astype(np.float32)
    if row_ax > col_ax:
        img = img.T
    lo, hi = WINDOW_HU
    gray = np.clip((img - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    spacing_zyx = volume.spacing_mm[::-1]
    h_mm, w_mm = gray.shape[0] * spacing_zyx[row_ax], gray.shape[1] * spacing_zyx[col_ax]
    # Output pixels per mm: the shorter side gets min_pixels, the longer at most max_pixels.
    per_mm = min(min_pixels / min(h_mm, w_mm), max_pixels / max(h_mm, w_mm))
    sy, sx = spacing_zyx[row_ax] * per_mm, spacing_zyx[col_ax] * per_mm
    out = cv2.resize(gray, (int(round(gray.shape[1] * sx)), int(round(gray.shape[0] * sy))),
                     interpolation=cv2.INTER_LINEAR)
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
        cv2.polylines(out, list(pts), isClosed=False, color=(0, 200, 255), thickness=1,
                      lineType=cv2.LINE_AA, shift=4)
    if flip:
        out = np.ascontiguousarray(out[::-1])
    label = f"{view} slice {index}  ({len(segments)} contour segments)"
    cv2.putText(out, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_overlays(volume: Volume, mesh: Mesh, folder: str | os.PathLike) -> dict[str, Path]:
    """Write ``axial.png``, ``coronal.png`` and ``sagittal.png`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    for view in _VIEWS:
        image = overlay_slice(volume, mesh, view)
        path = folder / f"{view}.png"
        with atomic_file(path) as tmp:
            if not cv2.imwrite(str(tmp), image):
                raise OSError(f"{path}: could not write PNG")
        paths[view] = path
    return paths
