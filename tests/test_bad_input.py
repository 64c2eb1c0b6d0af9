"""Every bad input: one line on stderr naming the file, non-zero exit, no output left."""

import os

import numpy as np
import pytest
import SimpleITK as sitk
from conftest import run_cli
from dicom_series import write_series


def _assert_clean_failure(proc, outdir, *needles):
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("ctfix: error: ")
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert str(needle) in lines[0], lines[0]
    assert not outdir.exists(), "a failed run left output behind"
    assert not any(p.name.startswith(f".{outdir.name}.") for p in outdir.parent.iterdir())


def _segment(inp, out, *extra):
    return run_cli("segment", inp, "-o", out, "--quiet", *extra)


def test_missing_path(tmp_path):
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "nope.nii.gz", out), out, "nope.nii.gz", "no such file")


@pytest.mark.parametrize(
    "command, name",
    [("segment", "scan.nii.gz"), ("structures", "labels.seg.nrrd"), ("build", "bone.ply")],
)
def test_a_pipe_is_refused_not_waited_on(tmp_path, command, name):
    # Reading a pipe (or hashing it as a stage's input) would wait for a writer forever.
    fifo = tmp_path / name
    os.mkfifo(fifo)
    out = tmp_path / "out"
    proc = run_cli(command, fifo, "-o", out, isolated=True, timeout=120)
    _assert_clean_failure(proc, out, name, "not a regular file or folder (a pipe, socket or device)")


def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "empty", out), out, "empty", "folder is empty")


def test_non_image_file(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("not a scan\n")
    out = tmp_path / "out"
    _assert_clean_failure(_segment(f, out), out, "notes.txt", "not a CT image")


def test_folder_without_dicom(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "readme").write_text("hello")
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "d", out), out, "no DICOM image series")


def test_corrupt_dicom(tmp_path):
    info = write_series(tmp_path / "s", n_slices=8)
    bad = info["files"][3]
    bad.write_bytes(b"\0" * 128 + b"DICM" + b"\x02\x00\x10\x00garbage" * 3)
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "s", out), out, bad.name, "corrupt DICOM")


def test_truncated_dicom(tmp_path):
    info = write_series(tmp_path / "s", n_slices=8)
    bad = info["files"][5]
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) - 5000])
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "s", out), out, bad.name)


def test_multiframe_dicom_is_refused_clearly(tmp_path):
    import pydicom

    info = write_series(tmp_path / "s", n_slices=4)
    ds = pydicom.dcmread(info["files"][0])
    ds.NumberOfFrames = 2
    ds.PixelData = ds.PixelData * 2
    ds.save_as(info["files"][0])
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "s", out), out, info["files"][0].name, "multi-frame")


def test_two_series_without_choice(tmp_path):
    write_series(tmp_path / "s", n_slices=10)
    write_series(tmp_path / "s" / "b", n_slices=10)
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "s", out), out, "2 series found", "--series")


def test_missing_slices_under_strict(tmp_path):
    write_series(tmp_path / "s", drop=(7,))
    out = tmp_path / "out"
    _assert_clean_failure(_segment(tmp_path / "s", out, "--strict"), out, "missing slice", "--strict")


def test_threshold_selects_nothing(tmp_path, phantom_path):
    out = tmp_path / "out"
    _assert_clean_failure(
        _segment(phantom_path, out, "--hu-min", "5000", "--hu-max", "6000"), out, phantom_path.name, "selects no voxel"
    )


def test_volume_too_large_for_memory(tmp_path, phantom_path):
    out = tmp_path / "out"
    _assert_clean_failure(_segment(phantom_path, out, "--max-memory-gb", "0.001"), out, phantom_path.name, "GiB")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("suffix", [".nii.gz", ".mha"])
def test_non_finite_value(tmp_path, bad, suffix):
    arr = np.full((20, 20, 20), -1000.0, np.float32)
    arr[5:15, 5:15, 5:15] = 1000.0
    arr[10, 10, 10] = bad
    path = tmp_path / f"nonfinite{suffix}"
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(path))
    out = tmp_path / "out"
    _assert_clean_failure(_segment(path, out), out, path.name, "non-finite")


@pytest.mark.parametrize("keep", [3000, 20000, 600000])
def test_truncated_nifti(tmp_path, phantom_path, keep):
    path = tmp_path / "cut.nii.gz"
    path.write_bytes(phantom_path.read_bytes()[:keep])
    out = tmp_path / "out"
    _assert_clean_failure(_segment(path, out), out, "cut.nii.gz", "truncated")


def test_info_errors_are_one_line(tmp_path):
    proc = run_cli("info", tmp_path / "missing")
    assert proc.returncode != 0 and proc.stderr.count("\n") == 1 and "missing" in proc.stderr


def test_failed_run_keeps_previous_output(tmp_path, phantom_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier result")
    proc = _segment(phantom_path, out, "--hu-min", "5000")
    assert proc.returncode != 0
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_output_folder_under_a_file(tmp_path, phantom_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    out = blocker / "out"
    proc = _segment(phantom_path, out)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ctfix: error: "), proc.stderr
    # mkdir of the parent meets the file ("File exists") or a path below it does.
    assert "a_file" in lines[0] and "Errno" not in lines[0], lines[0]
    assert "File exists" in lines[0] or "Not a directory" in lines[0], lines[0]
    assert blocker.read_text() == "not a folder"
