"""3D Slicer ``.seg.nrrd`` segmentations, read and written with slicerio.

Segment names, label values and layers come from the header (``Segment<N>_Name``,
``_LabelValue``, ``_Layer``); overlapping segments are a 4D array (layer first). The NRRD
``space`` may be left-posterior-superior or right-anterior-superior: slicerio's
``ijkToLPS`` already maps RAS files to LPS (x and y negated).
"""

from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

import numpy as np
import slicerio

from ctfix.atomic import atomic_file
from ctfix.errors import InputError
from ctfix.structures.model import (
    Segmentation,
    check_affine,
    check_names,
    crop_labels,
    present_labels,
    select_names,
)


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


_SEGMENT_FIELD = re.compile(rb"Segment([0-9]+)_(.+?):=(.*)")
MAX_HEADER_BYTES = 1 << 24


def header_segment_text(path: str | os.PathLike) -> dict[int, dict[str, str]]:
    """Every segment's ``Name`` and ``ID`` header fields, decoded as UTF-8, by segment index.

    pynrrd reads header lines as ASCII and drops every other byte (``神経`` would come
    back empty, ``nerf_é`` as ``nerf_``); 3D Slicer writes UTF-8.

    Returns
    -------
    dict
        ``{index: {"Name": ..., "ID": ...}}`` with an entry (perhaps empty) for every
        index that has any ``Segment<index>_*`` field.

    Raises
    ------
    InputError
        A name or ID that is not UTF-8.
    """
    fields: dict[int, dict[str, str]] = {}
    read = 0
    with open(path, "rb") as fh:
        while read < MAX_HEADER_BYTES:
            line = fh.readline(MAX_HEADER_BYTES - read)
            read += len(line)
            line = line.rstrip(b"\r\n")
            if not line:  # the blank line before attached data, or the end of a detached header
                break
            match = _SEGMENT_FIELD.fullmatch(line)
            if match is None:
                continue
            index, key = int(match[1]), match[2].decode("utf-8", "replace")
            entry = fields.setdefault(index, {})
            if key in ("Name", "ID"):
                try:
                    entry[key] = match[3].decode("utf-8")
                except UnicodeDecodeError:
                    raise InputError(path, f"Segment{index}_{key} is not UTF-8 text") from None
    return fields


def read_seg_nrrd(path: str | os.PathLike, select=None) -> Segmentation:
    """Read a 3D Slicer segmentation.

    Segment names are UTF-8. Voxels whose label value no segment of their layer claims
    (a header that lost a segment's ``Segment<N>_*`` fields) are read as ``label_<value>``
    (``layer<L>_label_<value>`` beyond layer 0), with a warning, so no voxel is dropped
    silently.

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
        degenerate geometry, a name that is not one line of UTF-8 text or that two
        segments share (:func:`~ctfix.structures.model.check_names`), two segments with
        one label value in one layer, an unknown or empty selected segment.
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
    segments = [dict(s) for s in seg.get("segments") or []]
    if not segments:
        raise InputError(path, "the segmentation has no segments")
    affine = check_affine(seg["ijkToLPS"], path)
    layers = voxels if voxels.ndim == 4 else voxels[np.newaxis]
    if not np.issubdtype(layers.dtype, np.integer):
        raise InputError(path, f"segment labels must be integers, not {layers.dtype}")
    text = header_segment_text(path)
    if len(text) != len(segments):
        raise InputError(
            path, f"its Segment<N>_* header fields give {len(text)} segments, but {len(segments)} were read from them"
        )
    # slicerio lists segments in the order of their header index.
    where = [f"Segment{index}" for index in sorted(text)]
    names = [
        text[index].get("Name") or text[index].get("ID") or str(s["id"]) for index, s in zip(sorted(text), segments)
    ]
    owner: dict[tuple[int, int], str] = {}
    for name, origin, s in zip(names, where, segments):
        key = (int(s.get("layer", 0)), int(s.get("labelValue", 1)))
        told = f"{origin} ({name!r}{'' if 'labelValue' in s else ', no LabelValue field: 1 assumed'})"
        if key in owner:
            raise InputError(
                path,
                f"{owner[key]} and {told} both have label value {key[1]} in layer {key[0]}: "
                "their voxels cannot be told apart",
            )
        owner[key] = told
    warnings: list[str] = []
    for layer, labels in enumerate(layers):
        unclaimed = [v for v in present_labels(labels) if (layer, v) not in owner]
        if unclaimed:
            prefix = "" if layer == 0 else f"layer{layer}_"
            extra = [f"{prefix}label_{v}" for v in unclaimed]
            warnings.append(
                f"label values {', '.join(map(str, unclaimed))} in layer {layer} belong to no segment (the header "
                f"lacks their Segment<N>_* fields); read as {', '.join(extra)}"
            )
            names += extra
            where += [f"unclaimed label {v} of layer {layer}" for v in unclaimed]
            segments += [{"labelValue": v, "layer": layer} for v in unclaimed]
    check_names(names, path, where)
    chosen = select_names(names, select, path)
    if not has_space:
        warnings.append("the NRRD header names no space (LPS or RAS); its axes were taken as LPS")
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
    3D Slicer stores overlapping segments. Names are written as UTF-8, as Slicer does.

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

    Raises
    ------
    InputError
        A name that is not one line of text or that two segments share
        (:func:`~ctfix.structures.model.check_names`): the file could not be read back.
    """
    path = Path(path)
    names = list(names)
    check_names(names, path, [f"segment {k + 1}" for k in range(len(names))])
    # pynrrd writes header lines as ASCII: each name goes in as an ASCII token, replaced
    # by the name's UTF-8 bytes once the file is written.
    tokens = [f"ctfix-name-{k}-{uuid.uuid4().hex}" for k in range(len(names))]
    shape_ijk = masks_zyx[0].shape[::-1]
    seg = slicerio.create_segmentation(shape_ijk, np.asarray(affine, np.float64))
    for k, (mask, token) in enumerate(zip(masks_zyx, tokens)):
        fields = {"id": token, "name": token}
        if colors is not None:
            fields["color"] = [float(c) for c in colors[k]]
        slicerio.add_segment(seg, np.asarray(mask, bool).T, fields)
    seg["containedRepresentationNames"] = ["Binary labelmap"]
    with atomic_file(path) as tmp:
        slicerio.write_segmentation(str(tmp), seg)
        data = tmp.read_bytes()
        end = data.index(b"\n\n") + 1  # the header ends at the first blank line
        header = data[:end]
        for token, name in zip(tokens, names):
            header = header.replace(token.encode("ascii"), name.encode("utf-8"))
        tmp.write_bytes(header + data[end:])
    return path
