"""3D Slicer ``.seg.nrrd`` segmentations, read and written with slicerio.

Segment names, label values and layers come from the header (``Segment<N>_Name``,
``_LabelValue``, ``_Layer``); overlapping segments are a 4D array (layer first). The NRRD
``space`` may be left-posterior-superior or right-anterior-superior: slicerio's
``ijkToLPS`` already maps RAS files to LPS (x and y negated).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import slicerio

from ctfix.atomic import atomic_file
from ctfix.errors import InputError
from ctfix.structures.model import Segmentation, check_affine, crop_labels, select_names


def is_seg_nrrd(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a ``.seg.nrrd``, or an ``.nrrd`` whose header has segment fields."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".seg.nrrd"):
        return True
    if not name.endswith(".nrrd"):
        return False
    try:
        import nrrd

        header = nrrd.read_header(str(path))
    except Exception:  # pynrrd raises several types for non-NRRD bytes; then it is no segmentation
        return False
    return any(key.startswith("Segment0_") for key in header)


def _reason(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return (text[-1] if text else type(exc).__name__)[:200]


def read_seg_nrrd(path: str | os.PathLike, select=None) -> Segmentation:
    """Read a 3D Slicer segmentation.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.seg.nrrd`` file.
    select : list of str, optional
        Segment names to read (default: all non-empty segments).

    Returns
    -------
    Segmentation
        One structure per segment, ``layer`` and ``color`` from the header.

    Raises
    ------
    InputError
        Unreadable file, a space other than LPS/RAS, no segments, a non-finite or
        degenerate geometry, an unknown or empty selected segment.
    """
    path = Path(path)
    try:
        import nrrd

        has_space = "space" in nrrd.read_header(str(path))
        seg = slicerio.read_segmentation(str(path))
    except Exception as exc:  # slicerio and pynrrd raise OSError, ValueError, KeyError, NRRDError...
        raise InputError(path, f"not a readable 3D Slicer segmentation ({_reason(exc)})") from None
    voxels = seg.get("voxels")
    if voxels is None or voxels.ndim not in (3, 4):
        raise InputError(path, "a segmentation must hold a 3D label array or 4D layers of them")
    segments = seg.get("segments") or []
    if not segments:
        raise InputError(path, "the segmentation has no segments")
    affine = check_affine(seg["ijkToLPS"], path)
    layers = voxels if voxels.ndim == 4 else voxels[np.newaxis]
    if not np.issubdtype(layers.dtype, np.integer):
        raise InputError(path, f"segment labels must be integers, not {layers.dtype}")
    names = [str(s.get("name", s.get("id", f"Segment_{i}"))) for i, s in enumerate(segments)]
    chosen = select_names(names, select, path)
    warnings: list[str] = []
    if not has_space:
        warnings.append("the NRRD header names no space (LPS or RAS); its axes were taken as LPS")
    if len(set(names)) < len(names):
        warnings.append("several segments share a name; their files get numbered suffixes")
    by_layer: dict[int, list] = {}
    for name, s in zip(names, segments):
        if select is None or name in chosen:
            by_layer.setdefault(int(s.get("layer", 0)), []).append((name, s))
    found = {}
    for layer, members in by_layer.items():
        if not 0 <= layer < len(layers):
            raise InputError(path, f"segment {members[0][0]!r} is in layer {layer}, but the file has {len(layers)}")
        # Within a layer every segment has its own label value: one pass over the layer.
        table = {int(s.get("labelValue", 1)): name for name, s in members}
        colors = {int(s.get("labelValue", 1)): s["color"] for _, s in members if "color" in s}
        labels_zyx = layers[layer].T  # slicerio reads (i, j, k); the transposed view is [z, y, x]
        subset = None if select is None else chosen
        for structure in crop_labels(labels_zyx, affine, table, str(path), subset, path, layer, colors, warnings):
            found[(layer, structure.label)] = structure
    ordered = [
        found[key] for key in ((int(s.get("layer", 0)), int(s.get("labelValue", 1))) for s in segments) if key in found
    ]
    if select is not None:
        ordered.sort(key=lambda st: chosen.index(st.name))
    if not ordered:
        raise InputError(path, "every segment is empty")
    return Segmentation(str(path), "seg.nrrd", tuple(layers.shape[1:][::-1]), affine, ordered, None, warnings)


def write_seg_nrrd(
    path: str | os.PathLike,
    masks_zyx: list[np.ndarray],
    names: list[str],
    affine: np.ndarray,
    colors: list | None = None,
) -> Path:
    """Write masks as a 3D Slicer segmentation (atomically), one segment each.

    Disjoint masks share layer 0 with label values 1, 2, ...; a mask overlapping an earlier
    one goes to the first layer where it overlaps nothing (slicerio's ``add_segment``), as
    3D Slicer stores overlapping segments.

    Parameters
    ----------
    path : str or os.PathLike
        Output ``.seg.nrrd``.
    masks_zyx : list of numpy.ndarray
        bool ``[z, y, x]`` masks on one grid.
    names : list of str
        Segment names (also their IDs).
    affine : numpy.ndarray
        4x4 index-to-LPS affine of the grid.
    colors : list, optional
        RGB in 0..1 per segment.

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    shape_ijk = masks_zyx[0].shape[::-1]
    seg = slicerio.create_segmentation(shape_ijk, np.asarray(affine, np.float64))
    for k, (mask, name) in enumerate(zip(masks_zyx, names)):
        fields = {"id": name, "name": name}
        if colors is not None:
            fields["color"] = [float(c) for c in colors[k]]
        slicerio.add_segment(seg, np.asarray(mask, bool).T, fields)
    seg["containedRepresentationNames"] = ["Binary labelmap"]
    with atomic_file(path) as tmp:
        slicerio.write_segmentation(str(tmp), seg)
    return path
