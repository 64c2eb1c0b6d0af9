"""Named structures on a patient grid: what every segmentation reader returns.

A :class:`Structure` keeps its mask cropped to its own bounding box (a TotalSegmentator
run has over a hundred structures; a full-grid mask each would be gigabytes), with the
crop's own index-to-LPS affine, so it is a :class:`ctfix.volume.Mask` by itself and
``offset_ijk`` places it back in the segmentation's grid.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ctfix.bounds import coordinate_refusal, spacing_refusal
from ctfix.errors import InputError
from ctfix.text import name_refusal, quoted
from ctfix.volume import Mask

# The affine's columns span a parallelepiped at least this fraction of the box of their
# lengths (their lengths are bounded by ctfix.bounds).
MIN_ORTHOGONALITY = 1e-3
MAX_FIND_OBJECTS_LABEL = 1 << 16


@dataclass(eq=False)
class Structure:
    """One named structure.

    Attributes
    ----------
    name : str
        The name it has in its source (segment name, file stem or label-table name).
    label : int
        Its value in the source's label array (1 for a per-structure mask file).
    source : str
        The file it was read from.
    mask : numpy.ndarray
        bool ``[z, y, x]``, cropped to the structure's bounding box.
    affine : numpy.ndarray
        4x4 float64, index (i, j, k) = (x, y, z) of the crop to LPS mm.
    offset_ijk : tuple of int
        Index of the crop's first voxel in the segmentation's grid.
    layer : int
        3D Slicer layer (overlapping segments are stored in separate layers); 0 otherwise.
    color : tuple of float or None
        RGB in 0..1 when the source has one.
    """

    name: str
    label: int
    source: str
    mask: np.ndarray
    affine: np.ndarray
    offset_ijk: tuple = (0, 0, 0)
    layer: int = 0
    color: tuple | None = None

    @property
    def voxels(self) -> int:
        return int(np.count_nonzero(self.mask))

    @property
    def spacing_mm(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def voxel_volume_mm3(self) -> float:
        return float(abs(np.linalg.det(self.affine[:3, :3])))

    @property
    def mask_volume_mm3(self) -> float:
        """Voxel count times voxel volume (unbiased for the true volume under random placement)."""
        return self.voxels * self.voxel_volume_mm3

    def to_mask(self) -> Mask:
        """The cropped mask as a :class:`ctfix.volume.Mask`."""
        return Mask(self.mask, self.affine)


@dataclass(eq=False)
class Segmentation:
    """Structures read from one segmentation.

    Attributes
    ----------
    source : str
        The file or folder read.
    format : str
        ``"seg.nrrd"``, ``"totalsegmentator_folder"``, ``"nifti_label_xml"`` or ``"label_map"``.
    shape_zyx : tuple of int
        The segmentation grid's array shape.
    affine : numpy.ndarray
        4x4 index (i, j, k) to LPS mm of the whole grid.
    structures : list of Structure
    table : str or None
        The label table used (a sidecar file), if any.
    warnings : list of str
        Things the reader skipped or guessed (empty unselected structures, unnamed labels).
    """

    source: str
    format: str
    shape_zyx: tuple
    affine: np.ndarray
    structures: list = field(default_factory=list)
    table: str | None = None
    warnings: list = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.structures]

    def get(self, name: str) -> Structure:
        """The structure called ``name``.

        Raises
        ------
        KeyError
            If there is none.
        """
        for s in self.structures:
            if s.name == name:
                return s
        raise KeyError(name)

    def corners_lps_mm(self) -> np.ndarray:
        """(8, 3) outer corners of the grid (voxel faces, not centres) in LPS mm."""
        return grid_corners_lps_mm(self.affine, self.shape_zyx)


def grid_corners_lps_mm(affine: np.ndarray, shape_zyx) -> np.ndarray:
    """(8, 3) outer corners (index -0.5 and n - 0.5 on each axis) of a grid in LPS mm."""
    n_ijk = np.asarray(shape_zyx[::-1], np.float64)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    ijk = corners * n_ijk - 0.5
    return ijk @ np.asarray(affine)[:3, :3].T + np.asarray(affine)[:3, 3]


def check_affine(affine: np.ndarray, path: str | os.PathLike) -> np.ndarray:
    """Refuse a non-finite or degenerate index-to-LPS affine.

    Raises
    ------
    InputError
        Non-finite entries, voxel edges or an origin out of bounds
        (:mod:`ctfix.bounds`), or (nearly) coplanar axes.
    """
    affine = np.asarray(affine, np.float64)
    if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
        raise InputError(path, "the voxel-to-patient geometry has non-finite entries (NaN or infinity)")
    m = affine[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    refusal = spacing_refusal(spacing) or coordinate_refusal(affine[:3, 3], "the grid's origin")
    if refusal:
        raise InputError(path, refusal)
    if abs(np.linalg.det(m)) < MIN_ORTHOGONALITY * float(np.prod(spacing)):
        raise InputError(path, "the voxel-to-patient geometry is degenerate (its axes are coplanar)")
    return affine


def check_names(names: list[str], path: str | os.PathLike, where: list[str]) -> None:
    """Refuse names a fixture could not bind to exactly: one that is not one line of
    printable text (:func:`ctfix.text.name_refusal`), or one that several structures share.

    Parameters
    ----------
    names : list of str
        Every name in the source, selected or not.
    path : str or os.PathLike
        The file errors name.
    where : list of str
        Where each name comes from, for the message (``"Segment3"``, ``"label 2"``).

    Raises
    ------
    InputError
        Listing every shared name with where each of its copies comes from, or naming
        the first unusable name.
    """
    for name, origin in zip(names, where):
        refusal = name_refusal(name)
        if refusal:
            raise InputError(path, f"the name of {origin} {refusal}: {quoted(name)}")
    origins: dict[str, list[str]] = {}
    for name, origin in zip(names, where):
        origins.setdefault(name, []).append(origin)
    shared = {name: o for name, o in origins.items() if len(o) > 1}
    if shared:
        listed = "; ".join(f"{name!r}: {', '.join(o)}" for name, o in shared.items())
        raise InputError(
            path, f"several structures share a name ({listed}): rename them so that each name is one structure"
        )


def select_names(available: list[str], select, path: str | os.PathLike) -> list[str]:
    """The names to read: all of ``available`` (unique, see :func:`check_names`) or the
    ones asked for, in the order asked.

    Raises
    ------
    InputError
        A name that is not there (the message lists the names there).
    """
    if select is None:
        return list(available)
    if isinstance(select, str):
        select = [select]
    wanted = list(dict.fromkeys(select))
    missing = [n for n in wanted if n not in available]
    if missing:
        listed = ", ".join(repr(n) for n in dict.fromkeys(available)) or "none"
        raise InputError(
            path, f"no structure named {', '.join(map(repr, missing))}; the structures there are: {listed}"
        )
    return wanted


def crop_labels(
    labels_zyx: np.ndarray,
    affine: np.ndarray,
    table: dict,
    source: str,
    selected: list[str] | None,
    path: str | os.PathLike,
    layer: int = 0,
    colors: dict | None = None,
    warnings: list | None = None,
) -> list[Structure]:
    """One cropped :class:`Structure` per named label of a label array.

    Parameters
    ----------
    labels_zyx : numpy.ndarray
        Integer labels ``[z, y, x]``; 0 is background.
    affine : numpy.ndarray
        4x4 index-to-LPS affine of the array.
    table : dict
        Label value -> name (only these labels are read).
    source : str
        Recorded as each structure's source.
    selected : list of str or None
        Names to keep (already checked against the table); ``None`` for all.
    path : str or os.PathLike
        The file errors name.
    layer : int
        Recorded on each structure.
    colors : dict, optional
        Label value -> RGB in 0..1.
    warnings : list, optional
        Receives one line per unselected empty label (they are skipped).

    Raises
    ------
    InputError
        A selected label with no voxel.
    """
    labels_zyx = np.asarray(labels_zyx)
    if labels_zyx.dtype.kind == "b":
        labels_zyx = labels_zyx.view(np.uint8)
    wanted = {v: n for v, n in table.items() if selected is None or n in selected}
    if max(wanted, default=0) <= MAX_FIND_OBJECTS_LABEL:
        # One pass over the array for every label's bounding box.
        boxes = ndimage.find_objects(np.where(labels_zyx < 0, 0, labels_zyx) if labels_zyx.min() < 0 else labels_zyx)
        box_of = {v: boxes[v - 1] if 0 < v <= len(boxes) else None for v in wanted}
    else:  # find_objects lists every value up to the largest: one pass per label instead
        box_of = {v: bounding_box(labels_zyx == v) for v in wanted}
    out = []
    for value, name in wanted.items():
        box = box_of[value]
        if box is None:
            if selected is not None:
                raise InputError(path, f"structure {name!r} is empty: no voxel has label {value}")
            if warnings is not None:
                warnings.append(f"structure {name!r} (label {value}) is empty and was skipped")
            continue
        out.append(
            make_structure(name, value, source, labels_zyx[box] == value, affine, box, layer, (colors or {}).get(value))
        )
    return out


def make_structure(name, label, source, mask_zyx, affine, box, layer=0, color=None) -> Structure:
    """A :class:`Structure` from a mask cropped by ``box`` (``[z, y, x]`` slices) of a grid with ``affine``."""
    offset_ijk = np.array([box[2].start, box[1].start, box[0].start], np.float64)
    crop_affine = np.array(affine, np.float64)
    crop_affine[:3, 3] = affine[:3, 3] + affine[:3, :3] @ offset_ijk
    return Structure(
        name=str(name),
        label=int(label),
        source=str(source),
        mask=np.ascontiguousarray(mask_zyx, dtype=bool),
        affine=crop_affine,
        offset_ijk=tuple(int(v) for v in offset_ijk),
        layer=int(layer),
        color=None if color is None else tuple(float(c) for c in color),
    )


def present_labels(labels: np.ndarray) -> list[int]:
    """The positive values of an integer label array, ascending (one pass over it)."""
    labels = np.asarray(labels)
    if labels.size == 0 or labels.max() <= 0:
        return []
    if labels.dtype.kind == "b":
        return [1]
    if labels.max() <= MAX_FIND_OBJECTS_LABEL:
        boxes = ndimage.find_objects(np.where(labels < 0, 0, labels) if labels.min() < 0 else labels)
        return [v for v, box in enumerate(boxes, start=1) if box is not None]
    return [int(v) for v in np.unique(labels) if v > 0]


def bounding_box(mask_zyx: np.ndarray) -> tuple | None:
    """``[z, y, x]`` slices around the True voxels, or None when there are none."""
    boxes = ndimage.find_objects(np.asarray(mask_zyx, bool).view(np.uint8))
    return boxes[0] if boxes else None


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def file_stems(names: list[str]) -> list[str]:
    """Safe, unique file stems for structure names.

    Runs of characters other than letters, digits, ``.``, ``_`` and ``-`` (spaces,
    slashes, colons) become one ``_``; leading and trailing ``._-`` go (no hidden files);
    an empty result becomes ``structure``. Stems equal ignoring case (one file on a
    case-insensitive file system) get ``_2``, ``_3``, ... in order.

    Parameters
    ----------
    names : list of str

    Returns
    -------
    list of str
        One stem per name, in order.
    """
    stems, used = [], set()
    for name in names:
        base = _UNSAFE.sub("_", name).strip("._-") or "structure"
        stem, k = base, 2
        while stem.lower() in used:
            stem, k = f"{base}_{k}", k + 1
        used.add(stem.lower())
        stems.append(stem)
    return stems
