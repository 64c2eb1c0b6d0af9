"""Volumes and masks with their exact voxel-to-patient geometry.

Arrays are indexed ``[z, y, x]`` (slice, row, column), as SimpleITK and NIfTI readers
return them. The affine maps a voxel index ``(i, j, k) = (x, y, z)`` (column, row,
slice) to patient LPS millimetres: ``p_lps_mm = affine @ [i, j, k, 1]``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from ctfix.atomic import atomic_file
from ctfix.errors import InputError


def affine_from_itk(spacing, origin, direction) -> np.ndarray:
    """Build the index-to-LPS affine from ITK geometry.

    Parameters
    ----------
    spacing : sequence of 3 float
        Voxel size in mm along i, j, k.
    origin : sequence of 3 float
        LPS mm position of voxel (0, 0, 0).
    direction : sequence of 9 float
        Row-major 3x3 matrix whose columns are the unit i, j, k axes in LPS.

    Returns
    -------
    numpy.ndarray
        4x4 float64 affine.
    """
    affine = np.eye(4)
    affine[:3, :3] = np.asarray(direction, dtype=np.float64).reshape(3, 3) * np.asarray(spacing, dtype=np.float64)
    affine[:3, 3] = origin
    return affine


def itk_geometry(affine: np.ndarray) -> tuple[tuple, tuple, tuple]:
    """Split an affine into ITK spacing, origin and direction.

    Raises
    ------
    ValueError
        If the axes are not orthogonal (ITK and NIfTI cannot store a sheared grid).
    """
    m = np.asarray(affine, dtype=np.float64)[:3, :3]
    spacing = np.linalg.norm(m, axis=0)
    direction = m / spacing
    if not np.allclose(direction.T @ direction, np.eye(3), atol=1e-6):
        raise ValueError("affine axes are not orthogonal; resample before writing")
    return tuple(spacing), tuple(np.asarray(affine)[:3, 3]), tuple(direction.ravel())


@dataclass
class Volume:
    """A CT volume in Hounsfield units.

    Attributes
    ----------
    hu : numpy.ndarray
        int16 ``[z, y, x]`` Hounsfield units (float32 only after resampling).
    affine : numpy.ndarray
        4x4 float64, voxel index (i, j, k) = (x, y, z) to LPS mm.
    meta : dict
        Source metadata: ``source``, ``format``, ``series_uid``, ``manufacturer``,
        ``slice_thickness_mm``, ``gantry_tilt_deg``, ``resampled``, ``warnings``.
    """

    hu: np.ndarray
    affine: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def spacing_mm(self) -> np.ndarray:
        """Voxel size in mm along i, j, k (x, y, z)."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def shape_ijk(self) -> tuple[int, int, int]:
        """Voxel counts along i, j, k."""
        return tuple(int(n) for n in self.hu.shape[::-1])

    @property
    def warnings(self) -> list[str]:
        return self.meta.setdefault("warnings", [])

    def index_to_lps(self, ijk: np.ndarray) -> np.ndarray:
        """Map voxel indices ``(..., 3)`` in (i, j, k) order to LPS mm."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def lps_to_index(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Map LPS mm points ``(..., 3)`` to fractional voxel indices (i, j, k)."""
        inv = np.linalg.inv(self.affine)
        return np.asarray(points_lps_mm, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]


@dataclass
class Mask:
    """A binary mask on a volume's grid.

    Attributes
    ----------
    data : numpy.ndarray
        bool ``[z, y, x]``.
    affine : numpy.ndarray
        4x4 float64, same convention and value as the volume it came from.
    """

    data: np.ndarray
    affine: np.ndarray

    @property
    def spacing_mm(self) -> np.ndarray:
        return np.linalg.norm(self.affine[:3, :3], axis=0)


@dataclass
class PackedMask:
    """A :class:`Mask` stored as bits (``numpy.packbits`` of its C-order data): 1/8 of the
    bytes, so a CT-sized mask can stay at hand while the volume-sized stages run.

    Attributes
    ----------
    bits : numpy.ndarray
        uint8, ``ceil(nz * ny * nx / 8)`` bytes, most significant bit first.
    shape : tuple of int
        ``(nz, ny, nx)``.
    affine : numpy.ndarray
        4x4 voxel (i, j, k) to LPS mm.
    """

    bits: np.ndarray
    shape: tuple
    affine: np.ndarray

    @classmethod
    def pack(cls, mask: Mask) -> "PackedMask":
        return cls(np.packbits(mask.data), tuple(int(n) for n in mask.data.shape), mask.affine)

    def planes(self, z0: int, z1: int) -> np.ndarray:
        """bool ``[z1 - z0, ny, nx]``: planes ``z0 .. z1 - 1`` unpacked."""
        plane = self.shape[1] * self.shape[2]
        first, count = z0 * plane, (z1 - z0) * plane
        lo = first // 8
        raw = np.unpackbits(self.bits[lo : (first + count + 7) // 8])
        return raw[first - 8 * lo : first - 8 * lo + count].view(bool).reshape(z1 - z0, *self.shape[1:])

    def unpack(self) -> Mask:
        return Mask(self.planes(0, self.shape[0]), self.affine)


def to_itk(array: np.ndarray, affine: np.ndarray) -> sitk.Image:
    """Wrap a ``[z, y, x]`` array and its affine as a SimpleITK image."""
    image = sitk.GetImageFromArray(array)
    spacing, origin, direction = itk_geometry(affine)
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    image.SetDirection(direction)
    return image


def write_image(array: np.ndarray, affine: np.ndarray, path: str | os.PathLike) -> Path:
    """Write an array with its geometry to NIfTI, NRRD or MHA (by extension), atomically.

    Parameters
    ----------
    array : numpy.ndarray
        ``[z, y, x]``; bool is stored as uint8.
    affine : numpy.ndarray
        4x4 index-to-LPS affine with orthogonal axes.
    path : str or os.PathLike
        Output file; its suffix picks the format.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    path = Path(path)
    if array.dtype == bool:
        array = array.view(np.uint8)  # same bytes: no copy of a volume-sized mask
    with atomic_file(path) as tmp:
        if tmp.name.lower().endswith((".nii", ".nii.gz")):
            _write_nifti(array, affine, tmp)
        else:
            sitk.WriteImage(to_itk(array, affine), str(tmp), useCompression=True)
    return path


def _write_nifti(array: np.ndarray, affine: np.ndarray, path: Path) -> None:
    # nibabel writes the voxels slab by slab from the array itself; ITK would first copy
    # the whole array into an image. NIfTI's frame is RAS: flip the L and P axes.
    import nibabel

    itk_geometry(affine)  # refuses a sheared grid, as ITK would
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ np.asarray(affine, np.float64)
    image = nibabel.Nifti1Image(array.T, ras)  # [x, y, z]: a view, no copy
    image.set_qform(ras, code=1)
    image.set_sform(ras, code=1)
    image.header.set_xyzt_units("mm")
    nibabel.save(image, str(path))


def read_mask(path: str | os.PathLike) -> Mask:
    """Read a mask written by :func:`write_image` (non-zero is inside).

    Raises
    ------
    InputError
        If the file cannot be read as an image.
    """
    try:
        image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise InputError(path, f"not a readable image ({str(exc).strip().splitlines()[-1]})") from None
    affine = affine_from_itk(image.GetSpacing(), image.GetOrigin(), image.GetDirection())
    return Mask(sitk.GetArrayFromImage(image) != 0, affine)
