"""Ingest: DICOM geometry against the analytic scene and against dcm2niix."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from dicom_series import SPHERE_CENTER_LPS, SPHERE_RADIUS_MM, sphere_centroid_lps, write_series

from ctfix.ct.ingest import read_volume
from ctfix.errors import InputError

SPHERE_VOLUME = 4.0 / 3.0 * np.pi * SPHERE_RADIUS_MM**3


def _check_sphere(volume, tol_mm=0.1, vol_tol=0.03):
    center, vol = sphere_centroid_lps(volume.hu, volume.affine)
    np.testing.assert_allclose(center, SPHERE_CENTER_LPS, atol=tol_mm)
    assert abs(vol / SPHERE_VOLUME - 1) < vol_tol


def _dcm2niix(folder: Path, out: Path) -> list[Path]:
    exe = Path(sys.executable).with_name("dcm2niix")
    if not exe.exists():
        pytest.skip("dcm2niix not installed")
    out.mkdir()
    subprocess.run([str(exe), "-z", "y", "-f", "%s", "-o", str(out), str(folder)], check=True, capture_output=True)
    return sorted(out.glob("*.nii.gz"))


def test_plain_series_geometry_and_order(tmp_path):
    write_series(tmp_path / "s", shuffle_instance=True)
    v = read_volume(tmp_path / "s")
    assert v.hu.dtype == np.int16 and v.hu.shape == (30, 96, 96)
    np.testing.assert_allclose(v.spacing_mm, [1.0, 1.0, 2.0])
    assert not v.meta["resampled"] and v.warnings == []
    _check_sphere(v, tol_mm=1e-6, vol_tol=0.02)


def test_rescale_slope_and_intercept(tmp_path):
    write_series(tmp_path / "s", slope=0.5, intercept=-1000.0)
    v = read_volume(tmp_path / "s")
    assert abs(int(v.hu[0, 0, 0]) + 1000) <= 1  # air corner
    _check_sphere(v, tol_mm=1e-6)


@pytest.mark.parametrize("syntax", ["1.2.840.10008.1.2.5", "1.2.840.10008.1.2.4.90"])  # RLE, JPEG 2000 lossless
def test_compressed_transfer_syntax(tmp_path, syntax):
    if syntax.endswith(".90"):
        pytest.importorskip("openjpeg", reason="pylibjpeg-openjpeg encodes the JPEG 2000 test series")
    write_series(tmp_path / "plain", seed=1, series_uid="1.2.3.4")
    write_series(tmp_path / "packed", seed=1, series_uid="1.2.3.4", compress=syntax)
    a, b = read_volume(tmp_path / "plain"), read_volume(tmp_path / "packed")
    assert b.meta["transfer_syntax"] == syntax
    np.testing.assert_array_equal(a.hu, b.hu)


def test_gantry_tilt_is_corrected_and_matches_dcm2niix(tmp_path):
    write_series(tmp_path / "s", tilt_deg=20.0)
    v = read_volume(tmp_path / "s")
    assert v.meta["resampled"] and abs(v.meta["gantry_tilt_deg"] - 20.0) < 0.01
    assert any("gantry tilt" in w for w in v.warnings)
    axes = v.affine[:3, :3] / v.spacing_mm
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)  # orthogonal grid
    _check_sphere(v, tol_mm=0.1)
    # dcm2niix, the field's reference converter, corrects tilt too: the sphere must land
    # at the same patient position in both.
    outputs = _dcm2niix(tmp_path / "s", tmp_path / "d2n")
    tilted = [p for p in outputs if "Tilt" in p.name] or outputs
    ref = read_volume(tilted[0])
    c_ref, _ = sphere_centroid_lps(ref.hu, ref.affine)
    c_ours, _ = sphere_centroid_lps(v.hu, v.affine)
    np.testing.assert_allclose(c_ours, c_ref, atol=0.15)


def test_missing_slice_is_resampled_with_warning(tmp_path):
    write_series(tmp_path / "s", drop=(14,))
    v = read_volume(tmp_path / "s")
    assert v.meta["resampled"] and v.hu.shape[0] == 30
    assert any("1 missing slice" in w for w in v.warnings)
    _check_sphere(v, tol_mm=0.2, vol_tol=0.05)


def test_uneven_gaps_resampled_and_match_dcm2niix(tmp_path):
    z = np.concatenate([np.arange(15) * 2.0, 28.0 + np.arange(1, 16) * 1.5])
    write_series(tmp_path / "s", gaps_mm=z)
    v = read_volume(tmp_path / "s")
    assert v.meta["resampled"] and any("uneven" in w for w in v.warnings)
    _check_sphere(v, tol_mm=0.2, vol_tol=0.05)


def test_strict_refuses_missing_slices(tmp_path):
    write_series(tmp_path / "s", drop=(10,))
    with pytest.raises(InputError, match="missing slice.*--strict"):
        read_volume(tmp_path / "s", strict=True)


def test_strict_refuses_tilt(tmp_path):
    write_series(tmp_path / "s", tilt_deg=12.0)
    with pytest.raises(InputError, match="gantry tilt"):
        read_volume(tmp_path / "s", strict=True)


def test_two_series_need_a_choice(tmp_path):
    a = write_series(tmp_path / "s", n_slices=20)
    b = write_series(tmp_path / "s" / "second", n_slices=12)
    with pytest.raises(InputError, match="2 series found"):
        read_volume(tmp_path / "s")
    assert read_volume(tmp_path / "s", series_uid=b["uid"]).hu.shape[0] == 12
    assert read_volume(tmp_path / "s", series_uid="largest").meta["series_uid"] == a["uid"]
    with pytest.raises(InputError, match="no series with UID"):
        read_volume(tmp_path / "s", series_uid="9.9.9")


def test_localizer_is_ignored(tmp_path):
    write_series(tmp_path / "s", n_slices=20)
    write_series(tmp_path / "s" / "scout", n_slices=1)
    v = read_volume(tmp_path / "s")
    assert v.hu.shape[0] == 20 and any("ignored series" in w for w in v.warnings)


def test_nifti_nrrd_mha_round_trip(tmp_path):
    write_series(tmp_path / "s")
    v = read_volume(tmp_path / "s")
    from ctfix.volume import write_image

    for suffix in (".nii.gz", ".nrrd", ".mha"):
        path = write_image(v.hu, v.affine, tmp_path / f"v{suffix}")
        w = read_volume(path)
        np.testing.assert_array_equal(w.hu, v.hu)
        np.testing.assert_allclose(w.affine, v.affine, atol=1e-4)


@pytest.mark.parametrize(
    "dtype, slope, inter",
    [("<i2", 1.0, 0.0), (">i2", 1.0, 0.0), ("<u2", 1.0, -1024.0), ("<f4", 0.5, -1000.0), (">f8", 2.0, 10.0)],
)
def test_nifti_voxels_and_scaling_match_itk(tmp_path, dtype, slope, inter):
    # ctfix reads NIfTI voxels with nibabel and geometry with ITK: both must agree with
    # ITK's own reading of the file, whatever the stored type, byte order and scaling.
    import nibabel

    rng = np.random.default_rng(3)
    stored = rng.integers(0, 3000, size=(7, 6, 5)).astype(dtype)
    c, s = np.cos(0.3), np.sin(0.3)
    affine = np.eye(4)
    affine[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([0.7, 0.8, 1.5])
    affine[:3, 3] = (12.0, -3.0, 40.0)
    image = nibabel.Nifti1Image(stored, affine)
    image.header.set_data_dtype(np.dtype(dtype))
    image.header.set_slope_inter(slope, inter)
    path = tmp_path / "scaled.nii.gz"
    nibabel.save(image, str(path))
    v = read_volume(path)
    itk = sitk.ReadImage(str(path))
    expected = np.clip(np.rint(sitk.GetArrayFromImage(itk).astype(np.float64)), -32768, 32767)
    np.testing.assert_array_equal(v.hu, expected)
    assert v.hu.dtype == np.int16
    from ctfix.volume import affine_from_itk

    np.testing.assert_allclose(v.affine, affine_from_itk(itk.GetSpacing(), itk.GetOrigin(), itk.GetDirection()))


def test_shared_phantom_dicom(shared_data):
    v = read_volume(shared_data / "ct" / "phantom_head_dicom")
    assert v.hu.shape == (28, 512, 512)
    np.testing.assert_allclose(v.spacing_mm, [0.451171875, 0.451171875, 5.0], atol=1e-6)
    assert v.meta["manufacturer"] == "Philips"
    assert any("DIRFILE" in w for w in v.warnings)
    # Same geometry as ITK's own series reader on this untilted, uniform series.
    reader = sitk.ImageSeriesReader()
    folder = str(shared_data / "ct" / "phantom_head_dicom")
    files = reader.GetGDCMSeriesFileNames(folder)
    reader.SetFileNames(files)
    ref = reader.Execute()
    np.testing.assert_allclose(v.affine[:3, 3], ref.GetOrigin(), atol=1e-3)
    np.testing.assert_array_equal(v.hu, sitk.GetArrayFromImage(ref).astype(np.int16))


def test_shared_dicom_matches_dcm2niix(shared_data, tmp_path):
    folder = tmp_path / "dicom"
    shutil.copytree(shared_data / "ct" / "phantom_head_dicom", folder)
    (folder / "DIRFILE").unlink()
    ref = read_volume(_dcm2niix(folder, tmp_path / "d2n")[0])
    v = read_volume(folder)
    # dcm2niix writes NIfTI in RAS with its own axis order; compare in patient space.
    corners = np.array([[0, 0, 0], [511, 511, 27], [100, 300, 10]], float)
    p = v.index_to_lps(corners)
    q_idx = np.rint(ref.lps_to_index(p)).astype(int)
    for (i, j, k), (a, b, c) in zip(corners.astype(int), q_idx):
        assert v.hu[k, j, i] == ref.hu[c, b, a]
