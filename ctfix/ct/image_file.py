"""NIfTI, NRRD and MHA/MHD CT files into a :class:`~ctfix.volume.Volume`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ctfix.bounds import grid_refusal
from ctfix.ct.hu import check_memory, itk_reason, quiet_itk, to_int16_hu
from ctfix.errors import InputError
from ctfix.volume import Volume, affine_from_itk

IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


def is_image_file(path: Path) -> bool:
    """Whether ``path`` has one of the single-file image suffixes ctfix reads."""
    name = path.name.lower()
    return any(name.endswith(s) for s in IMAGE_SUFFIXES)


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
        with quiet_itk() as said:
            reader.ReadImageInformation()
    except RuntimeError as exc:
        # ITK fails on some absurd NIfTI geometries (origin 1e9 mm: "only supports
        # orthonormal direction cosines"): say what is wrong with them instead.
        raise InputError(path, nifti_grid_refusal(path) or f"not a readable image ({itk_reason(exc)})") from None
    warnings = [f"ITK: {line}" for line in dict.fromkeys(said)]
    size = reader.GetSize()
    if len(size) != 3 or min(size) < 2:
        raise InputError(path, f"expected a 3D volume, got size {size}")
    if reader.GetNumberOfComponents() != 1:
        raise InputError(path, f"expected a scalar volume, got {reader.GetNumberOfComponents()} components")
    check_memory(path, int(np.prod(size)), max_bytes)
    if ".nii" in path.name.lower():
        hu = _read_nifti_hu(path)
        spacing, origin, direction = reader.GetSpacing(), reader.GetOrigin(), reader.GetDirection()
    else:
        try:
            with quiet_itk():
                image = reader.Execute()
        except RuntimeError as exc:
            raise InputError(path, f"cannot read image data, truncated or corrupt ({itk_reason(exc)})") from None
        hu = to_int16_hu(path, sitk.GetArrayViewFromImage(image), 1.0, 0.0)
        spacing, origin, direction = image.GetSpacing(), image.GetOrigin(), image.GetDirection()
        del image
    affine = affine_from_itk(spacing, origin, direction)
    if ".nii" in path.name.lower():
        affine = _nifti_geometry(path, affine, warnings)
    if not np.isfinite(affine).all():
        raise InputError(path, "the voxel-to-patient geometry is not finite")
    refusal = grid_refusal(affine, size)
    if refusal:
        raise InputError(path, refusal)
    if abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise InputError(path, "the voxel-to-patient geometry is degenerate (its axes are coplanar)")
    meta = {
        "source": str(path),
        "format": path.name.split(".", 1)[-1].lower(),
        "gantry_tilt_deg": 0.0,
        "resampled": False,
        "slice_spacing_mm": float(np.linalg.norm(affine[:3, 2])),
        "warnings": warnings,
    }
    return Volume(hu=hu, affine=affine, meta=meta)


def nifti_grid_refusal(path: Path) -> str | None:
    """:func:`~ctfix.bounds.grid_refusal` of a NIfTI header's own transform, or None
    (also when the file is no NIfTI or its header unreadable)."""
    if ".nii" not in path.name.lower():
        return None
    import nibabel

    try:
        header = nibabel.load(str(path)).header
        affine, shape = header.get_best_affine(), header.get_data_shape()[:3]
    except Exception:  # nibabel raises many types for a bad header; ITK's reason stands
        return None
    return grid_refusal(affine, shape) if np.isfinite(affine).all() and len(shape) == 3 else None


def _nifti_geometry(path: Path, itk_affine: np.ndarray, warnings: list[str]) -> np.ndarray:
    """The NIfTI header's own voxel-to-LPS geometry where ITK's reading of it differs.

    ITK rebuilds NIfTI geometry from pixdim and quaternions and turns a zero pixdim into 1
    mm; the header's transform, read as the standard orders it (sform when its code is
    set, else qform: nibabel's ``get_best_affine``), is what the file says.
    """
    import nibabel

    try:
        header_ras = nibabel.load(str(path)).header.get_best_affine()
    except Exception as exc:  # nibabel raises many types for a bad header
        raise InputError(path, f"unreadable NIfTI header ({type(exc).__name__}: {exc})") from None
    header_lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ header_ras
    if np.abs(header_lps - itk_affine).max() <= 1e-3:
        return itk_affine
    if not np.isfinite(header_lps).all():
        raise InputError(path, "the header's voxel-to-patient transform is not finite")
    warnings.append(
        "the NIfTI header's transform (voxel size "
        + " x ".join(f"{v:.4g}" for v in np.linalg.norm(header_lps[:3, :3], axis=0))
        + " mm) is used; ITK read it as "
        + " x ".join(f"{v:.4g}" for v in np.linalg.norm(itk_affine[:3, :3], axis=0))
        + " mm"
    )
    return header_lps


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
    except (
        OSError,
        EOFError,
        ValueError,
        zlib.error,
        gzip.BadGzipFile,
        nibabel.spatialimages.HeaderDataError,
        nibabel.filebasedimages.ImageFileError,
    ) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(path, f"truncated or corrupt file ({reason[:200]})") from None
    if filled < len(buffer):
        raise InputError(path, f"truncated file: {filled:,} bytes of image data, {len(buffer):,} expected")
    raw = raw.reshape(shape[:3], order="F")  # NIfTI stores x fastest; trailing unit dimensions go
    if not raw.dtype.isnative:
        raw = raw.byteswap(inplace=True).view(raw.dtype.newbyteorder("="))
    return to_int16_hu(path, raw.T, slope, inter)
