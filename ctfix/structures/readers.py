"""Read critical structures from the segmentations users have.

- a 3D Slicer ``.seg.nrrd`` (:mod:`ctfix.structures.slicer`);
- a TotalSegmentator output folder: one binary mask ``<name>.nii.gz`` per structure;
- TotalSegmentator's ``--ml`` multi-label NIfTI, whose label table is XML in a NIfTI
  header extension (``<Label Key="1" ...><![CDATA[name]]></Label>``);
- any label map (NIfTI, NRRD, MHA) with a table beside it: ``<stem>.json``
  (``{"1": "facial_nerve"}``) or a 3D Slicer colour table ``<stem>.ctbl`` / ``<stem>.txt``
  (``value name r g b a`` lines, ``#`` comments); several tables beside one map must agree.

Names are UTF-8 text on one line, unique within a segmentation (a fixture names exactly one
structure).

Geometry comes from SimpleITK's readers (LPS, as :mod:`ctfix.ct.ingest` reads a CT), so a
segmentation and the CT it was made on agree to the last digit.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ctfix.errors import InputError, refuse_special_file
from ctfix.structures.model import Segmentation, check_affine, check_names, crop_labels, select_names
from ctfix.structures.slicer import is_seg_nrrd, read_seg_nrrd
from ctfix.volume import affine_from_itk

TABLE_SUFFIXES = (".json", ".ctbl", ".txt")
_IMAGE_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")
_LABEL_XML = re.compile(rb"<Label\b([^>]*)>\s*(?:<!\[CDATA\[(.*?)\]\]>|([^<]*))\s*</Label>", re.S)
_ATTRIBUTE = re.compile(rb'(\w+)\s*=\s*"([^"]*)"')


def read_segmentation(path: str | os.PathLike, select=None) -> Segmentation:
    """Read named structures from any supported segmentation.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.seg.nrrd``, a folder of per-structure ``<name>.nii.gz`` masks, a NIfTI with a
        TotalSegmentator XML label table, or a label map with a ``.json`` / ``.ctbl`` /
        ``.txt`` table beside it.
    select : list of str, optional
        Structure names to read, in this order. Without it every non-empty structure is
        read (empty ones are skipped with a warning).

    Returns
    -------
    Segmentation

    Raises
    ------
    InputError
        Missing or unreadable input, a label map without a table, a non-finite or
        degenerate geometry, a selected name that is not there (the message lists those
        that are) or whose structure is empty.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    refuse_special_file(path)
    if path.is_dir():
        return read_mask_folder(path, select)
    if is_seg_nrrd(path):
        return read_seg_nrrd(path, select)
    if path.name.lower().endswith(_IMAGE_SUFFIXES):
        return read_label_map(path, select)
    raise InputError(
        path,
        "not a segmentation (expected a .seg.nrrd, a folder of <name>.nii.gz masks, "
        "or a NIfTI/NRRD/MHA label map with a label table)",
    )


def image_stem(path: str | os.PathLike) -> str:
    """File name without its image suffix (``a.nii.gz`` -> ``a``)."""
    name = Path(path).name
    for suffix in _IMAGE_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return Path(name).stem


def read_label_image(path: str | os.PathLike, fractions: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """An integer label array ``[z, y, x]`` and its index-to-LPS affine.

    Parameters
    ----------
    path : str or os.PathLike
    fractions : bool
        Return floating-point values as they are (a binary mask stored as float, to be
        thresholded by the caller) instead of refusing non-integer ones.

    Raises
    ------
    InputError
        Unreadable, not a 3D scalar image, non-integer (unless ``fractions``) or non-finite
        values, degenerate geometry.
    """
    try:
        image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        from ctfix.ct.image_file import nifti_grid_refusal

        lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
        reason = f"not a readable image ({(lines[-1] if lines else 'unknown error')[:200]})"
        raise InputError(path, nifti_grid_refusal(Path(path)) or reason) from None
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(path, f"a label map must be scalar, not {image.GetNumberOfComponentsPerPixel()} components")
    if image.GetDimension() != 3:
        raise InputError(path, f"a label map must be 3D, not {image.GetDimension()}D (size {image.GetSize()})")
    affine = check_affine(affine_from_itk(image.GetSpacing(), image.GetOrigin(), image.GetDirection()), path)
    labels = sitk.GetArrayFromImage(image)
    del image
    if labels.dtype.kind == "f":
        if not np.all(np.isfinite(labels)):
            raise InputError(path, "the label map holds non-finite values (NaN or infinity)")
        if fractions:
            return labels, affine
        rounded = np.rint(labels)
        if not np.array_equal(rounded, labels):
            raise InputError(path, "the label map holds non-integer values (a probability map is not a label map)")
        if rounded.size and (rounded.min() < -(2**31) or rounded.max() >= 2**31):
            raise InputError(path, "label values do not fit 32-bit integers")
        labels = rounded.astype(np.int32)
    elif labels.dtype.kind not in "iub":
        raise InputError(path, f"unsupported label type {labels.dtype}")
    return labels, affine


def nifti_xml_table(path: str | os.PathLike) -> tuple[dict, dict] | None:
    """The label table TotalSegmentator stores as XML in a NIfTI header extension.

    Returns
    -------
    tuple of dict or None
        ``({value: name}, {value: (r, g, b)})``, or None when the file has no such extension.
    """
    if ".nii" not in Path(path).name.lower():
        return None
    import nibabel

    try:
        header = nibabel.load(str(path)).header
    except Exception:  # a corrupt header is reported by the image reader, with its reason
        return None
    for ext in getattr(header, "extensions", []):
        content = ext.get_content()
        content = content if isinstance(content, bytes) else str(content).encode("utf-8", "replace")
        # A regular expression, not an XML parser: the table is flat, and no entity in an
        # untrusted header gets expanded.
        table, colors = {}, {}
        for attrs, cdata, text in _LABEL_XML.findall(content):
            fields = {k.decode(): v.decode("utf-8", "replace") for k, v in _ATTRIBUTE.findall(attrs)}
            try:
                value = int(fields["Key"])
            except (KeyError, ValueError):
                raise InputError(path, "the NIfTI label table has a <Label> without an integer Key") from None
            try:
                name = (cdata or text).decode("utf-8").strip()
            except UnicodeDecodeError:
                raise InputError(path, f"the NIfTI label table's name of label {value} is not UTF-8 text") from None
            table[value] = name
            try:
                colors[value] = tuple(float(fields[c]) for c in ("Red", "Green", "Blue"))
            except (KeyError, ValueError):
                pass
        if table:
            return table, colors
    return None


def sidecar_tables(path: str | os.PathLike) -> list[Path]:
    """Every ``<stem>.json``, ``<stem>.ctbl`` and ``<stem>.txt`` beside a label map, in that order."""
    path = Path(path)
    candidates = (path.with_name(image_stem(path) + suffix) for suffix in TABLE_SUFFIXES)
    return [c for c in candidates if c.is_file()]


def agreeing_tables(tables: list[tuple[str, dict, dict]], path: str | os.PathLike) -> tuple[dict, dict]:
    """One label table from several that must say the same.

    Parameters
    ----------
    tables : list of tuple
        ``(where, {value: name}, {value: rgb})`` per table found, the first one the
        reference.
    path : str or os.PathLike
        The label map, for the message.

    Returns
    -------
    tuple of dict
        The names, and the colours of the first table that has any.

    Raises
    ------
    InputError
        Two tables that name a label differently, or where only one names it; the
        message names both tables and the first label they disagree on.
    """
    (first, names, _), colors = tables[0], next((c for _, _, c in tables if c), {})
    for other, other_names, _ in tables[1:]:
        for value in sorted(set(names) | set(other_names)):
            a, b = names.get(value), other_names.get(value)
            if a != b:
                said = " and ".join(
                    f"{n!r} in {w}" if n is not None else f"absent from {w}" for w, n in ((first, a), (other, b))
                )
                raise InputError(
                    path, f"its label tables disagree: label {value} is {said}; make them agree or keep one"
                )
    return names, colors


def read_label_table(path: str | os.PathLike) -> tuple[dict, dict]:
    """Read a ``.json`` table or a 3D Slicer colour table.

    A JSON table maps values to names (``{"1": "facial_nerve"}``) or names to values
    (``{"facial_nerve": 1}``). A colour table has ``value name r g b a`` lines (colours
    0..255, names without spaces), ``#`` comments; value 0 (background) is ignored.

    Returns
    -------
    tuple of dict
        ``({value: name}, {value: (r, g, b) in 0..1})``.

    Raises
    ------
    InputError
        Unreadable or malformed table, or a table naming no label.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the label table ({type(exc).__name__})") from None
    table, colors = {}, {}
    if path.suffix.lower() == ".json":
        try:
            raw = json.loads(text)
        except ValueError as exc:
            raise InputError(path, f"not valid JSON ({exc})") from None
        if not isinstance(raw, dict):
            raise InputError(path, 'a JSON label table must be an object such as {"1": "facial_nerve"}')
        for key, value in raw.items():
            if isinstance(value, str) and re.fullmatch(r"\s*-?\d+\s*", str(key)):
                table[int(key)] = value
            elif isinstance(value, int) and not isinstance(value, bool):
                table[value] = str(key)
            else:
                raise InputError(path, f"entry {key!r}: {value!r} is neither value -> name nor name -> value")
    else:
        for number, line in enumerate(text.splitlines(), 1):
            tokens = line.split("#", 1)[0].split()
            if not tokens:
                continue
            try:
                value = int(tokens[0])
            except ValueError:
                raise InputError(path, f"line {number}: {tokens[0]!r} is not an integer label value") from None
            if len(tokens) < 2:
                raise InputError(path, f"line {number}: label {value} has no name")
            rgba = tokens[-4:] if len(tokens) >= 6 else []
            try:
                rgb = tuple(float(c) / 255.0 for c in rgba[:3])
            except ValueError:
                rgb, rgba = (), []
            name = " ".join(tokens[1 : len(tokens) - len(rgba)])
            table[value] = name
            if rgb:
                colors[value] = rgb
    table.pop(0, None)
    negative = [v for v in table if v < 0]
    if negative:
        raise InputError(path, f"label values must be positive, not {negative[0]}")
    if not table:
        raise InputError(path, "the label table names no label")
    return table, colors


def read_label_map(path: str | os.PathLike, select=None) -> Segmentation:
    """Read a label map and its table: the NIfTI header's XML, or a sidecar file.

    When there are several (XML and ``<stem>.json``, or ``<stem>.json`` and
    ``<stem>.ctbl``), they must name every label alike. Labels present in the image but
    missing from the table are read as ``label_<value>`` (with a warning), so no voxel is
    silently dropped.

    Raises
    ------
    InputError
        No table, tables that disagree (naming both), unreadable image or table, a name
        that is not one line of text or that two labels share, an unknown or empty
        selected name.
    """
    path = Path(path)
    xml = nifti_xml_table(path)
    sidecars = sidecar_tables(path)
    found = [] if xml is None else [("its NIfTI header", *xml)]
    found += [(str(t), *read_label_table(t)) for t in sidecars]
    if not found:
        stem = image_stem(path)
        raise InputError(
            path,
            f'a label map needs a label table: {stem}.json ({{"1": "name"}}) or a 3D Slicer colour '
            f"table {stem}.ctbl / {stem}.txt beside it (none found)",
        )
    table, colors = agreeing_tables(found, path)
    fmt = "nifti_label_xml" if xml is not None else "label_map"
    table_path = None if xml is not None else sidecars[0]
    labels, affine = read_label_image(path)
    warnings: list[str] = []
    present = np.unique(labels)
    present = present[present > 0]
    unnamed = [int(v) for v in present if int(v) not in table]
    if unnamed:
        warnings.append(f"labels {', '.join(map(str, unnamed))} are not in the table; read as label_<value>")
        table = {**table, **{v: f"label_{v}" for v in unnamed}}
    names = list(table.values())
    check_names(names, path, [f"label {v}" for v in table])
    chosen = None if select is None else select_names(names, select, path)
    structures = crop_labels(labels, affine, table, str(path), chosen, path, 0, colors, warnings)
    if chosen is not None:
        structures.sort(key=lambda s: chosen.index(s.name))
    if not structures:
        raise InputError(path, "no labelled voxel: every structure in the table is empty")
    table_file = None if table_path is None else str(table_path)
    return Segmentation(str(path), fmt, tuple(labels.shape), affine, structures, table_file, warnings)


def read_mask_folder(folder: str | os.PathLike, select=None) -> Segmentation:
    """Read a TotalSegmentator output folder: one binary mask per structure.

    Every ``*.nii.gz`` / ``*.nii`` in the folder (not below it) is one structure named
    after its file stem; non-zero voxels (float masks: >= 0.5) are inside. All masks must
    share one grid.

    Raises
    ------
    InputError
        No mask files, an unreadable mask, masks on different grids, an unknown or empty
        selected name.
    """
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().endswith((".nii.gz", ".nii")))
    if not files:
        raise InputError(folder, "no <name>.nii.gz masks in the folder")
    check_names([image_stem(p) for p in files], folder, [p.name for p in files])
    by_name = {image_stem(p): p for p in files}
    chosen = select_names(list(by_name), select, folder)
    structures, warnings = [], []
    shape = affine = first = None
    for name in chosen:
        file = by_name[name]
        labels, file_affine = read_label_image(file, fractions=True)
        if shape is None:
            shape, affine, first = labels.shape, file_affine, file
        elif labels.shape != shape or not np.allclose(file_affine, affine, atol=1e-4):
            raise InputError(file, f"its grid differs from {first.name}'s (all masks of a folder share one grid)")
        inside = labels >= 0.5 if labels.dtype.kind == "f" else labels != 0
        del labels
        subset = None if select is None else chosen
        structures.extend(crop_labels(inside, affine, {1: name}, str(file), subset, file, warnings=warnings))
    if not structures:
        raise InputError(folder, "every mask in the folder is empty")
    return Segmentation(str(folder), "totalsegmentator_folder", tuple(shape), affine, structures, None, warnings)
