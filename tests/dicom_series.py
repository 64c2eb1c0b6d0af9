"""Write synthetic CT DICOM series from an analytic volume, for ingest tests.

The scene: air, a soft-tissue box, and a bone sphere of known centre and radius, so a
reader's geometry can be checked in LPS millimetres whatever its grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

SPHERE_CENTER_LPS = np.array([6.0, -4.0, 12.0])
SPHERE_RADIUS_MM = 14.0
BONE_HU, TISSUE_HU, AIR_HU = 1200.0, 40.0, -1000.0


def scene_hu(points_lps: np.ndarray) -> np.ndarray:
    """HU of the analytic scene at LPS points, with a 0.5 mm linear edge on the sphere."""
    d = np.linalg.norm(points_lps - SPHERE_CENTER_LPS, axis=-1)
    in_box = np.all(np.abs(points_lps - np.array([0.0, 0.0, 10.0])) < np.array([40.0, 40.0, 40.0]), axis=-1)
    hu = np.where(in_box, TISSUE_HU, AIR_HU)
    w = np.clip((SPHERE_RADIUS_MM - d) / 0.5 + 0.5, 0.0, 1.0)
    return hu + w * (BONE_HU - hu)


def write_series(
    folder: Path,
    n_slices: int = 30,
    step_mm: float = 2.0,
    size: int = 96,
    pixel_mm: float = 1.0,
    tilt_deg: float = 0.0,
    drop: tuple[int, ...] = (),
    gaps_mm: np.ndarray | None = None,
    slope: float = 1.0,
    intercept: float = -1024.0,
    compress: str | None = None,
    series_uid: str | None = None,
    shuffle_instance: bool = True,
    seed: int = 0,
) -> dict:
    """Write one series; returns its UID and geometry.

    Parameters
    ----------
    tilt_deg : float
        Gantry tilt: the slice plane is rotated about the L axis while slices stack
        along S, as a tilted gantry acquires them.
    drop : tuple of int
        Slice indices to leave out (missing slices).
    gaps_mm : array, optional
        Explicit positions along S (uneven spacing); overrides ``step_mm``.
    compress : str, optional
        Transfer syntax UID to compress the pixels with (RLE Lossless natively, JPEG 2000
        through pylibjpeg-openjpeg).
    shuffle_instance : bool
        Give InstanceNumbers in a scrambled order, so only positions sort correctly.
    """
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    uid = series_uid or generate_uid()
    study = generate_uid()
    t = np.deg2rad(tilt_deg)
    row = np.array([1.0, 0.0, 0.0])
    col = np.array([0.0, np.cos(t), -np.sin(t)])
    z = np.asarray(gaps_mm, float) if gaps_mm is not None else np.arange(n_slices) * step_mm
    z = z - z.mean() + 10.0
    half = (size - 1) / 2 * pixel_mm
    order = rng.permutation(len(z)) if shuffle_instance else np.arange(len(z))
    jj, ii = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    written = []
    for k, zk in enumerate(z):
        if k in drop:
            continue
        origin = np.array([-half, -half * np.cos(t), zk + half * np.sin(t)])
        pts = origin + ii[..., None] * pixel_mm * row + jj[..., None] * pixel_mm * col
        hu = scene_hu(pts)
        stored = np.rint((hu - intercept) / slope).astype(np.int16)
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(folder / f"slice{k:03d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID = study
        ds.SeriesInstanceUID = uid
        ds.Modality = "CT"
        ds.Manufacturer = "ctfix-test"
        ds.SeriesDescription = f"synthetic tilt {tilt_deg:g}"
        ds.PatientName = "Phantom^Sphere"
        ds.PatientID = "0"
        ds.InstanceNumber = int(order[k]) + 1
        ds.ImagePositionPatient = [f"{v:.6f}" for v in origin]
        ds.ImageOrientationPatient = [f"{v:.8f}" for v in np.concatenate([row, col])]
        ds.PixelSpacing = [pixel_mm, pixel_mm]
        ds.SliceThickness = step_mm
        ds.GantryDetectorTilt = tilt_deg
        ds.Rows = ds.Columns = size
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 16
        ds.HighBit = 15
        ds.PixelRepresentation = 1
        ds.RescaleSlope = f"{slope:g}"
        ds.RescaleIntercept = f"{intercept:g}"
        ds.PixelData = stored.tobytes()
        if compress:
            ds.compress(compress)
        ds.save_as(folder / f"slice{k:03d}.dcm", enforce_file_format=True)
        written.append(folder / f"slice{k:03d}.dcm")
    return {"uid": uid, "files": written, "positions_s": z}


def sphere_centroid_lps(hu: np.ndarray, affine: np.ndarray, threshold: float = 620.0) -> tuple[np.ndarray, float]:
    """Centroid (LPS mm) and volume (mm^3) of the voxels above ``threshold``."""
    kk, jj, ii = np.nonzero(hu > threshold)
    ijk = np.stack([ii, jj, kk], axis=1).astype(float)
    p = ijk @ affine[:3, :3].T + affine[:3, 3]
    return p.mean(axis=0), len(ijk) * abs(np.linalg.det(affine[:3, :3]))
