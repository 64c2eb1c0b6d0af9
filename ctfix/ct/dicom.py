"""DICOM series: find them in a folder and read one into a :class:`~ctfix.volume.Volume`.

DICOM geometry is rebuilt from the per-slice tags rather than trusted to a series reader:
slices are ordered by ImagePositionPatient projected on the slice normal (not by
InstanceNumber), the slice spacing comes from those positions (not SliceThickness),
PixelSpacing is read as [row spacing, column spacing], and a gantry tilt (slice origins
drifting within the slice plane) or uneven gaps are resampled onto an orthogonal,
uniform grid, or refused under ``strict``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ctfix.ct.hu import check_memory, quiet_itk, to_int16_hu
from ctfix.errors import InputError
from ctfix.volume import Volume

# Positions in DICOM headers are often rounded to 0.01 mm or so; below this a gap or a
# drift is rounding, not geometry.
POSITION_TOL_MM = 0.02
MIN_SERIES_SLICES = 3


@dataclass
class DicomSeries:
    """One DICOM series found in a folder.

    Attributes
    ----------
    uid : str
        SeriesInstanceUID.
    files : list of pathlib.Path
        Image files of the series (unsorted).
    description : str
        SeriesDescription, or "".
    """

    uid: str
    files: list[Path] = field(default_factory=list)
    description: str = ""
    modality: str = ""
    rows: int = 0
    columns: int = 0

    @property
    def n_slices(self) -> int:
        return len(self.files)


def has_dicm_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def scan_dicom_folder(folder: str | os.PathLike, skip_unreadable: bool = False) -> tuple[list[DicomSeries], list[str]]:
    """Group the DICOM image files below ``folder`` by series.

    Files that are not DICOM (no preamble and unparseable), and DICOM objects that are
    not images (DICOMDIR, reports), are skipped. A file that is DICOM but cannot be read
    (a corrupt or truncated header, an image object without its geometry) is an error,
    not something to skip silently and interpolate over, unless ``skip_unreadable``.

    Parameters
    ----------
    folder : str or os.PathLike
        Folder searched recursively.
    skip_unreadable : bool
        Skip unreadable DICOM files too, with a note (the gap they leave is then
        resampled, and said so in the volume's warnings).

    Returns
    -------
    series : list of DicomSeries
        Most slices first.
    skipped : list of str
        One note per skipped file.

    Raises
    ------
    InputError
        A corrupt DICOM file (named in the error).
    """
    import pydicom  # here, not at the top: a command that reads no DICOM need not import it

    folder = Path(folder)
    by_uid: dict[str, DicomSeries] = {}
    skipped: list[str] = []

    def unreadable(path: Path, reason: str) -> None:
        if not skip_unreadable:
            raise InputError(path, f"{reason} (--skip-unreadable skips such files)")
        skipped.append(f"{path.name}: unreadable, {reason}")

    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        magic = has_dicm_magic(path)
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=True, force=not magic)
        except Exception as exc:
            if magic:
                unreadable(path, f"corrupt DICOM file ({type(exc).__name__}: {exc})")
            else:
                skipped.append(f"{path.name}: not DICOM")
            continue
        try:
            _add_slice(path, ds, magic, by_uid, skipped, unreadable)
        except InputError:
            raise
        except Exception as exc:  # pydicom parses values lazily: a corrupt one raises, of many types, on access
            unreadable(path, f"corrupt DICOM header ({type(exc).__name__}: {exc})")
    return sorted(by_uid.values(), key=lambda s: -s.n_slices), skipped


def _add_slice(path: Path, ds, magic: bool, by_uid: dict, skipped: list, unreadable) -> None:
    """File ``ds`` under its series in ``by_uid``, or note why it is not an image slice."""
    sop_class = ds.get("SOPClassUID") or getattr(ds, "file_meta", {}).get("MediaStorageSOPClassUID")
    if magic and (sop_class is None or len(ds) == 0):
        unreadable(path, "corrupt DICOM file (no SOP class; header unreadable)")
        return
    if int(ds.get("NumberOfFrames", 1) or 1) > 1:
        raise InputError(
            path,
            "multi-frame (enhanced) DICOM is not supported yet; convert it to NIfTI "
            "(e.g. with dcm2niix) and pass that file",
        )
    if "Rows" not in ds or "ImagePositionPatient" not in ds or "SeriesInstanceUID" not in ds:
        if "Image Storage" in getattr(sop_class, "name", ""):
            # An image object without its geometry: a header cut short, not a report.
            unreadable(path, "truncated or corrupt DICOM image header (no Rows/ImagePositionPatient/series)")
        else:
            skipped.append(f"{path.name}: not a DICOM image slice")
        return
    uid = str(ds.SeriesInstanceUID)
    series = by_uid.setdefault(
        uid,
        DicomSeries(
            uid,
            description=str(ds.get("SeriesDescription", "")),
            modality=str(ds.get("Modality", "")),
            rows=int(ds.Rows),
            columns=int(ds.Columns),
        ),
    )
    series.files.append(path)


def _select_series(folder: Path, series: list[DicomSeries], series_uid: str | None, warnings: list[str]) -> DicomSeries:
    if not series:
        raise InputError(folder, "no DICOM image series found")
    if series_uid == "largest":
        return series[0]
    if series_uid is not None:
        for s in series:
            if s.uid == series_uid:
                return s
        raise InputError(folder, f"no series with UID {series_uid} (found: {', '.join(s.uid for s in series)})")
    # Scouts and localizers (one or two slices) cannot form a volume; they are not a choice.
    volumes = [s for s in series if s.n_slices >= MIN_SERIES_SLICES]
    for s in series:
        if s.n_slices < MIN_SERIES_SLICES:
            warnings.append(f"ignored series {s.uid} ({s.n_slices} slice(s), too few for a volume)")
    if len(volumes) > 1:
        listing = "; ".join(
            f"{s.uid} ({s.n_slices} slices{', ' + s.description if s.description else ''})" for s in volumes
        )
        raise InputError(
            folder, f"{len(volumes)} series found, choose one with --series UID (or --series largest): {listing}"
        )
    if not volumes:
        raise InputError(folder, f"no series with at least {MIN_SERIES_SLICES} slices")
    return volumes[0]


@dataclass
class SliceGeometry:
    """Geometry of a sorted DICOM series.

    Attributes
    ----------
    row_cos, col_cos, normal : numpy.ndarray
        Unit LPS directions of increasing column index (i), row index (j), and the
        slice normal row_cos x col_cos.
    spacing_ij_mm : numpy.ndarray
        In-plane spacing along i (column spacing) and j (row spacing).
    positions_mm : numpy.ndarray
        (K, 3) ImagePositionPatient of the sorted slices.
    """

    row_cos: np.ndarray
    col_cos: np.ndarray
    normal: np.ndarray
    spacing_ij_mm: np.ndarray
    positions_mm: np.ndarray

    @property
    def along_normal_mm(self) -> np.ndarray:
        return self.positions_mm @ self.normal

    @property
    def in_plane_drift_mm(self) -> np.ndarray:
        """(K, 2) drift of each slice origin within the slice plane, along i and j."""
        s = self.along_normal_mm
        d = self.positions_mm - self.positions_mm[0] - np.outer(s - s[0], self.normal)
        return np.stack([d @ self.row_cos, d @ self.col_cos], axis=1)

    @property
    def tilt_deg(self) -> float:
        s = self.along_normal_mm
        if len(s) < 2 or s[-1] == s[0]:
            return 0.0
        drift = np.linalg.norm(self.in_plane_drift_mm[-1])
        return float(np.degrees(np.arctan2(drift, s[-1] - s[0])))


def _read_slice_geometry(files: list[Path]) -> tuple[list[Path], SliceGeometry, dict]:
    import pydicom

    headers = []
    for f in files:
        try:
            headers.append(pydicom.dcmread(f, stop_before_pixels=True))
        except Exception as exc:
            raise InputError(f, f"corrupt DICOM file ({type(exc).__name__}: {exc})") from None
    parsed = [_slice_numbers(f, ds) for f, ds in zip(files, headers)]
    first, (rows, columns, iop, spacing, _) = headers[0], parsed[0]
    for f, (r, c, o, ps, _) in zip(files, parsed):
        if (r, c) != (rows, columns):
            raise InputError(f, f"slice is {r}x{c}, the series is {rows}x{columns}")
        if not np.allclose(o, iop, atol=1e-4):
            raise InputError(f, "slice orientation differs from the rest of the series")
        if not np.allclose(ps, spacing, atol=1e-5):
            raise InputError(f, "pixel spacing differs from the rest of the series")
    row_cos, col_cos = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
    normal = np.cross(row_cos, col_cos)
    if np.linalg.norm(normal) < 1e-6:
        raise InputError(files[0], "ImageOrientationPatient's row and column directions are parallel")
    normal /= np.linalg.norm(normal)
    row_spacing, col_spacing = (float(v) for v in spacing)
    positions = np.asarray([numbers[4] for numbers in parsed])
    order = np.argsort(positions @ normal, kind="stable")
    s_sorted = (positions @ normal)[order]
    dup = np.flatnonzero(np.diff(s_sorted) < POSITION_TOL_MM)
    if len(dup):
        a, b = files[order[dup[0]]], files[order[dup[0] + 1]]
        raise InputError(
            b,
            f"slice at the same position ({s_sorted[dup[0]]:.2f} mm) as {a.name}: "
            "two acquisitions or repeated slices in one series",
        )
    geometry = SliceGeometry(row_cos, col_cos, normal, np.array([col_spacing, row_spacing]), positions[order])
    try:
        meta = {
            "series_uid": str(first.SeriesInstanceUID),
            "series_description": str(first.get("SeriesDescription", "")),
            "manufacturer": str(first.get("Manufacturer", "")),
            "modality": str(first.get("Modality", "")),
            "slice_thickness_mm": _optional_float(files[0], first, "SliceThickness"),
            "gantry_tilt_tag_deg": _optional_float(files[0], first, "GantryDetectorTilt"),
            "transfer_syntax": str(getattr(first.file_meta, "TransferSyntaxUID", "")),
        }
    except InputError:
        raise
    except Exception as exc:  # as in _slice_numbers
        raise InputError(files[0], f"unreadable DICOM header ({type(exc).__name__}: {exc})") from None
    return [files[i] for i in order], geometry, meta


def _slice_numbers(path: Path, ds) -> tuple:
    """``(rows, columns, orientation (6,), pixel spacing (2,), position (3,))`` of a slice.

    Raises
    ------
    InputError
        A tag missing, unparseable (a corrupt value reads as text that is no number) or
        not finite, naming the file.
    """
    for tag in ("ImageOrientationPatient", "PixelSpacing", "ImagePositionPatient"):
        if tag not in ds:
            raise InputError(path, f"DICOM slice has no {tag}")
    try:
        numbers = (
            int(ds.Rows),
            int(ds.Columns),
            np.asarray(ds.ImageOrientationPatient, np.float64).reshape(6),
            np.asarray(ds.PixelSpacing, np.float64).reshape(2),
            np.asarray(ds.ImagePositionPatient, np.float64).reshape(3),
        )
    except Exception as exc:  # pydicom parses values lazily: a corrupt one raises, of many types, on access
        raise InputError(path, f"unreadable DICOM geometry ({type(exc).__name__}: {exc})") from None
    if not all(np.isfinite(a).all() for a in numbers[2:]) or (numbers[3] <= 0).any() or min(numbers[:2]) < 1:
        raise InputError(path, "DICOM geometry is not finite or not positive (orientation, spacing, position, size)")
    return numbers


def _optional_float(path: Path, ds, tag: str) -> float | None:
    if ds.get(tag) in (None, ""):
        return None
    try:
        value = float(ds.get(tag))
    except Exception as exc:  # as in _slice_numbers
        raise InputError(path, f"unreadable DICOM {tag} ({exc})") from None
    return value if np.isfinite(value) else None


def _decodes(path: Path) -> bool:
    try:
        with quiet_itk():
            sitk.ReadImage(str(path), sitk.sitkFloat32)
        return True
    except RuntimeError:
        return False


def _read_pixels(files: list[Path]) -> np.ndarray:
    """Stack the slices' HU (rescale slope/intercept applied by GDCM) as float32 [k, j, i]."""
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(f) for f in files])
    reader.SetOutputPixelType(sitk.sitkFloat32)
    try:
        with quiet_itk():
            return sitk.GetArrayFromImage(reader.Execute())
    except RuntimeError:
        pass
    # The series reader names no file; find the one that fails.
    for f in files:
        try:
            with quiet_itk():
                sitk.ReadImage(str(f), sitk.sitkFloat32)
        except RuntimeError as exc:
            reason = str(exc).strip().splitlines()[-1][:160]
            raise InputError(f, f"cannot decode DICOM pixel data (truncated or unsupported: {reason})") from None
    raise InputError(files[0].parent, "cannot decode the DICOM series")


def _resample_to_uniform(
    stack: np.ndarray, geometry: SliceGeometry, target_step_mm: float, fill_hu: float
) -> tuple[np.ndarray, int]:
    """Resample slices at uneven, drifting positions onto an orthogonal uniform grid.

    Output slice m lies on the plane through ``P0 + (s0 + m * step) * n`` with the
    in-plane axes of the series; each is linearly interpolated along the normal from
    its two neighbouring source slices after shifting them by their in-plane drift.
    """
    from scipy import ndimage

    s = geometry.along_normal_mm - geometry.along_normal_mm[0]
    n_out = int(round(s[-1] / target_step_mm)) + 1
    step = s[-1] / (n_out - 1)
    drift_px = geometry.in_plane_drift_mm / geometry.spacing_ij_mm  # (K, 2) along i, j
    has_drift = np.abs(geometry.in_plane_drift_mm).max() > POSITION_TOL_MM
    out = np.empty((n_out,) + stack.shape[1:], dtype=np.float32)
    for m in range(n_out):
        sm = m * step
        k = int(np.clip(np.searchsorted(s, sm, side="right") - 1, 0, len(s) - 2))
        w = float(np.clip((sm - s[k]) / (s[k + 1] - s[k]), 0.0, 1.0))
        acc = np.zeros(stack.shape[1:], dtype=np.float32)
        for kk, wk in ((k, 1.0 - w), (k + 1, w)):
            if wk == 0.0:
                continue
            src = stack[kk]
            if has_drift:
                # Source pixel (i, j) of slice kk sits at target pixel (i, j) + drift.
                src = ndimage.shift(
                    src, shift=(drift_px[kk, 1], drift_px[kk, 0]), order=1, mode="constant", cval=fill_hu
                )
            acc += np.float32(wk) * src
        out[m] = acc
    return out, n_out


def read_dicom_series(
    folder: str | os.PathLike,
    series_uid: str | None = None,
    strict: bool = False,
    max_bytes: int | None = None,
    skip_unreadable: bool = False,
) -> Volume:
    """Read one DICOM series from a folder.

    Parameters
    ----------
    folder : str or os.PathLike
        Folder holding the series (searched recursively).
    series_uid : str, optional
        SeriesInstanceUID to read, or ``"largest"`` for the series with most slices.
        Required when the folder holds more than one volume series.
    strict : bool
        Refuse missing slices, uneven gaps and gantry tilt instead of resampling them.
    max_bytes : int, optional
        Memory budget for the volume and the stages' working set (default: available RAM).
    skip_unreadable : bool
        Leave out DICOM files whose header or pixels cannot be read (named in the
        warnings) instead of refusing the series.

    Returns
    -------
    Volume
        int16 HU with an orthogonal affine; ``meta`` records tilt, resampling and warnings.

    Raises
    ------
    InputError
        No series, ambiguous series, corrupt or truncated slices, inconsistent slices,
        uneven spacing under ``strict``, too large for memory, non-finite values.
    """
    folder = Path(folder)
    warnings: list[str] = []
    series, skipped = scan_dicom_folder(folder, skip_unreadable)
    chosen = _select_series(folder, series, series_uid, warnings)
    check_memory(folder, chosen.rows * chosen.columns * chosen.n_slices, max_bytes)
    files = chosen.files
    if skip_unreadable:
        decodable = [f for f in files if _decodes(f)]
        skipped += [f"{f.name}: unreadable pixel data" for f in files if f not in decodable]
        files = decodable
    if skipped:
        warnings.append(f"skipped {len(skipped)} file(s): {'; '.join(skipped[:5])}")
    files, geometry, meta = _read_slice_geometry(files)

    s = geometry.along_normal_mm
    gaps = np.diff(s)
    step = float(np.median(gaps))
    uneven = np.abs(gaps - step) > max(POSITION_TOL_MM, 0.01 * step)
    tilt = geometry.tilt_deg
    drift = np.abs(geometry.in_plane_drift_mm).max() > POSITION_TOL_MM
    problems = []
    if uneven.any():
        missing = np.rint(gaps[uneven] / step).astype(int) - 1
        where = np.flatnonzero(uneven)
        if (missing >= 1).any():
            first = where[np.argmax(missing >= 1)]
            problems.append(
                f"{int(missing[missing >= 1].sum())} missing slice(s) (first gap of "
                f"{gaps[first]:.2f} mm after {files[first].name}, expected {step:.2f} mm)"
            )
        else:
            problems.append(f"uneven slice gaps {gaps.min():.3f}..{gaps.max():.3f} mm")
    if drift:
        problems.append(f"gantry tilt of {tilt:.2f} deg (slice origins drift in-plane)")
    if problems and strict:
        raise InputError(folder, "; ".join(problems) + " (refused under --strict)")

    stack = _read_pixels(files)
    fill_hu = float(min(stack.min(), -1024.0))
    if problems:
        stack, n_out = _resample_to_uniform(stack, geometry, step, fill_hu)
        warnings.append(
            "; ".join(problems) + f": resampled to {n_out} slices at uniform "
            f"{(s[-1] - s[0]) / (n_out - 1):.3f} mm on an orthogonal grid"
        )
        step = (s[-1] - s[0]) / (n_out - 1) if n_out > 1 else step
    affine = np.eye(4)
    affine[:3, 0] = geometry.row_cos * geometry.spacing_ij_mm[0]
    affine[:3, 1] = geometry.col_cos * geometry.spacing_ij_mm[1]
    affine[:3, 2] = geometry.normal * step
    affine[:3, 3] = geometry.positions_mm[0]
    meta.update(
        {
            "source": str(folder),
            "format": "dicom",
            "n_source_slices": len(files),
            "slice_spacing_mm": step,
            "gantry_tilt_deg": tilt,
            "resampled": bool(problems),
            "warnings": warnings,
        }
    )
    if meta["slice_thickness_mm"] is not None and abs(meta["slice_thickness_mm"] - step) > 0.05:
        warnings.append(
            f"SliceThickness {meta['slice_thickness_mm']:g} mm differs from the slice "
            f"spacing {step:.3f} mm (overlapping or gapped slices); spacing is used"
        )
    return Volume(hu=to_int16_hu(folder, stack, 1.0, 0.0), affine=affine, meta=meta)
