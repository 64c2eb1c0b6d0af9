"""Read a CT (DICOM series, NIfTI, NRRD, MHA/MHD) into a :class:`~ctfix.volume.Volume`.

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
import psutil
import pydicom
import SimpleITK as sitk
from scipy import ndimage

from ctfix.errors import InputError
from ctfix.volume import Volume, affine_from_itk

IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")
# Positions in DICOM headers are often rounded to 0.01 mm or so; below this a gap or a
# drift is rounding, not geometry.
POSITION_TOL_MM = 0.02
MIN_SERIES_SLICES = 3

# ITK prints its own warnings (e.g. non-uniform sampling) to stderr; ctfix detects and
# reports those conditions itself, in the volume's warnings.
sitk.ProcessObject_SetGlobalWarningDisplay(False)
# Working memory of the stages after ingest, as a multiple of the int16 volume.
WORKING_SET_FACTOR = 4.0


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


def is_image_file(path: Path) -> bool:
    """Whether ``path`` has one of the single-file image suffixes ctfix reads."""
    name = path.name.lower()
    return any(name.endswith(s) for s in IMAGE_SUFFIXES)


def _has_dicm_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


def scan_dicom_folder(folder: str | os.PathLike) -> tuple[list[DicomSeries], list[str]]:
    """Group the DICOM image files below ``folder`` by series.

    Files that are not DICOM (no preamble and unparseable), and DICOM objects that are
    not images (DICOMDIR, reports), are skipped. A file that claims to be DICOM but
    cannot be parsed is an error, not something to skip silently.

    Parameters
    ----------
    folder : str or os.PathLike
        Folder searched recursively.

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
    folder = Path(folder)
    by_uid: dict[str, DicomSeries] = {}
    skipped: list[str] = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        magic = _has_dicm_magic(path)
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=True, force=not magic)
        except Exception as exc:
            if magic:
                raise InputError(path, f"corrupt DICOM file ({type(exc).__name__}: {exc})") from None
            skipped.append(f"{path.name}: not DICOM")
            continue
        sop_class = ds.get("SOPClassUID") or getattr(ds, "file_meta", {}).get("MediaStorageSOPClassUID")
        if magic and (sop_class is None or len(ds) == 0):
            raise InputError(path, "corrupt DICOM file (no SOP class; header unreadable)")
        if int(ds.get("NumberOfFrames", 1) or 1) > 1:
            raise InputError(
                path,
                "multi-frame (enhanced) DICOM is not supported yet; convert it to NIfTI "
                "(e.g. with dcm2niix) and pass that file",
            )
        if "Rows" not in ds or "ImagePositionPatient" not in ds or "SeriesInstanceUID" not in ds:
            skipped.append(f"{path.name}: not a DICOM image slice")
            continue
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
    return sorted(by_uid.values(), key=lambda s: -s.n_slices), skipped


def _check_memory(path, n_voxels: int, max_bytes: int | None) -> None:
    need = int(n_voxels * 2 * WORKING_SET_FACTOR)
    limit = max_bytes if max_bytes is not None else psutil.virtual_memory().available
    if need > limit:
        raise InputError(
            path,
            f"volume of {n_voxels:,} voxels needs about {need / 2**30:.1f} GiB "
            f"to process, more than the {limit / 2**30:.1f} GiB available",
        )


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
    headers = []
    for f in files:
        try:
            headers.append(pydicom.dcmread(f, stop_before_pixels=True))
        except Exception as exc:
            raise InputError(f, f"corrupt DICOM file ({type(exc).__name__}: {exc})") from None
    first = headers[0]
    for f, ds in zip(files, headers):
        for tag in ("ImageOrientationPatient", "PixelSpacing", "ImagePositionPatient"):
            if tag not in ds:
                raise InputError(f, f"DICOM slice has no {tag}")
        if (ds.Rows, ds.Columns) != (first.Rows, first.Columns):
            raise InputError(f, f"slice is {ds.Rows}x{ds.Columns}, the series is {first.Rows}x{first.Columns}")
        if not np.allclose(
            np.asarray(ds.ImageOrientationPatient, float), np.asarray(first.ImageOrientationPatient, float), atol=1e-4
        ):
            raise InputError(f, "slice orientation differs from the rest of the series")
        if not np.allclose(np.asarray(ds.PixelSpacing, float), np.asarray(first.PixelSpacing, float), atol=1e-5):
            raise InputError(f, "pixel spacing differs from the rest of the series")
    iop = np.asarray(first.ImageOrientationPatient, dtype=np.float64)
    row_cos, col_cos = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
    normal = np.cross(row_cos, col_cos)
    normal /= np.linalg.norm(normal)
    row_spacing, col_spacing = (float(v) for v in first.PixelSpacing)
    positions = np.asarray([np.asarray(ds.ImagePositionPatient, np.float64) for ds in headers])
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
    meta = {
        "series_uid": str(first.SeriesInstanceUID),
        "series_description": str(first.get("SeriesDescription", "")),
        "manufacturer": str(first.get("Manufacturer", "")),
        "modality": str(first.get("Modality", "")),
        "slice_thickness_mm": float(first.SliceThickness) if first.get("SliceThickness") not in (None, "") else None,
        "gantry_tilt_tag_deg": float(first.GantryDetectorTilt)
        if first.get("GantryDetectorTilt") not in (None, "")
        else None,
        "transfer_syntax": str(getattr(first.file_meta, "TransferSyntaxUID", "")),
    }
    return [files[i] for i in order], geometry, meta


def _read_pixels(files: list[Path]) -> np.ndarray:
    """Stack the slices' HU (rescale slope/intercept applied by GDCM) as float32 [k, j, i]."""
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(f) for f in files])
    reader.SetOutputPixelType(sitk.sitkFloat32)
    try:
        return sitk.GetArrayFromImage(reader.Execute())
    except RuntimeError:
        pass
    # The series reader names no file; find the one that fails.
    for f in files:
        try:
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
    folder: str | os.PathLike, series_uid: str | None = None, strict: bool = False, max_bytes: int | None = None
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
    series, skipped = scan_dicom_folder(folder)
    chosen = _select_series(folder, series, series_uid, warnings)
    if skipped:
        warnings.append(f"skipped {len(skipped)} non-image file(s): {'; '.join(skipped[:5])}")
    _check_memory(folder, chosen.rows * chosen.columns * chosen.n_slices, max_bytes)
    files, geometry, meta = _read_slice_geometry(chosen.files)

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
    return Volume(hu=_array_to_int16_hu(folder, stack, 1.0, 0.0), affine=affine, meta=meta)


def read_image_file(path: str | os.PathLike, max_bytes: int | None = None) -> Volume:
    """Read a NIfTI, NRRD or MHA/MHD file (geometry in LPS from SimpleITK's header reader;
    NIfTI voxels with nibabel, the others with SimpleITK).

    Raises
    ------
    InputError
        Unreadable file, not 3D, too large for memory, non-finite values.
    """
    path = Path(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise InputError(path, f"not a readable image ({_itk_reason(exc)})") from None
    size = reader.GetSize()
    if len(size) != 3 or min(size) < 2:
        raise InputError(path, f"expected a 3D volume, got size {size}")
    if reader.GetNumberOfComponents() != 1:
        raise InputError(path, f"expected a scalar volume, got {reader.GetNumberOfComponents()} components")
    _check_memory(path, int(np.prod(size)), max_bytes)
    if ".nii" in path.name.lower():
        hu = _read_nifti_hu(path)
        spacing, origin, direction = reader.GetSpacing(), reader.GetOrigin(), reader.GetDirection()
    else:
        try:
            image = reader.Execute()
        except RuntimeError as exc:
            raise InputError(path, f"cannot read image data, truncated or corrupt ({_itk_reason(exc)})") from None
        hu = _array_to_int16_hu(path, sitk.GetArrayViewFromImage(image), 1.0, 0.0)
        spacing, origin, direction = image.GetSpacing(), image.GetOrigin(), image.GetDirection()
        del image
    affine = affine_from_itk(spacing, origin, direction)
    meta = {
        "source": str(path),
        "format": path.name.split(".", 1)[-1].lower(),
        "gantry_tilt_deg": 0.0,
        "resampled": False,
        "slice_spacing_mm": float(spacing[2]),
        "warnings": [],
    }
    return Volume(hu=hu, affine=affine, meta=meta)


def _read_nifti_hu(path: Path) -> np.ndarray:
    """NIfTI voxels as int16 HU ``[z, y, x]``, read once into one buffer.

    Geometry comes from ITK's header reader, voxels from nibabel: ITK's NIfTI reader holds
    two copies of the volume while reading, zero-fills a truncated file and turns NaN into
    0, all without a word; nibabel reads the payload into one buffer and reports a short file.
    """
    import gzip
    import zlib

    import nibabel

    try:
        image = nibabel.load(str(path))  # parses the header only
        proxy = image.dataobj
        # The proxy's offset, not the header's: dcm2niix may store vox_offset 0 in a .nii.
        slope, inter, offset = float(proxy.slope), float(proxy.inter), int(proxy.offset)
        shape, dtype = tuple(int(n) for n in proxy.shape), proxy.dtype
        raw = np.empty(int(np.prod(shape)), dtype)
        buffer = memoryview(raw.view(np.uint8))
        # Chunked readinto: a gzip stream's readinto would first read the whole payload
        # into a temporary bytes object, a second copy of the volume.
        with (gzip.open if path.name.lower().endswith(".gz") else open)(path, "rb") as fh:
            fh.seek(offset)
            filled = 0
            while filled < len(buffer) and (n := fh.readinto(buffer[filled : filled + (1 << 24)])):
                filled += n
    except (OSError, EOFError, ValueError, zlib.error, gzip.BadGzipFile) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(path, f"truncated or corrupt file ({reason[:200]})") from None
    if filled < len(buffer):
        raise InputError(path, f"truncated file: {filled:,} bytes of image data, {len(buffer):,} expected")
    raw = raw.reshape(shape[:3], order="F")  # NIfTI stores x fastest; trailing unit dimensions go
    if not raw.dtype.isnative:
        raw = raw.byteswap(inplace=True).view(raw.dtype.newbyteorder("="))
    return _array_to_int16_hu(path, raw.T, slope, inter)


def _array_to_int16_hu(path, values: np.ndarray, slope: float, inter: float, planes: int = 16) -> np.ndarray:
    """``rint(values * slope + inter)`` as int16 ``[z, y, x]``, a few planes at a time.

    Stored int16 without scaling is returned as it is, not copied. Scaled or floating
    values are clipped to the int16 range; unscaled integers outside it are refused.
    """
    if values.dtype == np.int16 and slope == 1.0 and inter == 0.0:
        return values if values.flags.writeable else values.copy()
    scaled = slope != 1.0 or inter != 0.0 or np.issubdtype(values.dtype, np.floating)
    if not scaled:
        lo, hi = int(values.min()), int(values.max())
        if lo < -32768 or hi > 32767:
            raise InputError(path, f"values {lo}..{hi} do not fit Hounsfield units in int16")
    out = np.empty(values.shape, np.int16)
    for z in range(0, values.shape[0], planes):
        chunk = values[z : z + planes].astype(np.float64) * slope + inter
        if not np.all(np.isfinite(chunk)):
            raise InputError(path, "image contains non-finite values (NaN or infinity)")
        out[z : z + planes] = np.clip(np.rint(chunk), -32768, 32767)
    return out


def _itk_reason(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    return (lines[-1] if lines else type(exc).__name__)[:200]


def read_volume(
    path: str | os.PathLike, series_uid: str | None = None, strict: bool = False, max_bytes: int | None = None
) -> Volume:
    """Read a CT from a DICOM folder or a NIfTI/NRRD/MHA file.

    Parameters
    ----------
    path : str or os.PathLike
        A folder of DICOM files, a single DICOM file (its folder's series is read), or an
        image file.
    series_uid, strict, max_bytes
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
    if path.is_dir():
        if not any(p.is_file() for p in path.rglob("*")):
            raise InputError(path, "folder is empty")
        return read_dicom_series(path, series_uid, strict, max_bytes)
    if is_image_file(path):
        return read_image_file(path, max_bytes)
    if _has_dicm_magic(path):
        return read_dicom_series(path.parent, series_uid, strict, max_bytes)
    raise InputError(path, f"not a CT image (expected a DICOM folder or one of {', '.join(IMAGE_SUFFIXES)})")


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
