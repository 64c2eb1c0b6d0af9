"""Hostile input: geometry never silently wrong, garbage never reported as success,
every size bounded, every refusal one line.

The fuzz cases drive the command line in this process (``ctfix_cli.main.main`` with its
arguments), so a few hundred of them fit in the test budget; the named cases run the
installed ``ctfix`` as a user would.
"""

import functools
import json
import struct
import sys
import tempfile
import zlib
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import trimesh
from conftest import ROOT, examples, run_cli
from dicom_series import write_series
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ctfix_cli.main import main


def cli(capsys, *args) -> tuple[int, str, str]:
    """Run ``ctfix ARGS`` in this process: (exit code, stdout, stderr)."""
    argv = sys.argv
    sys.argv = ["ctfix", *map(str, args)]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = argv
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_refusal(code: int, err: str, *needles) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code != 0 and len(lines) == 1, err
    assert lines[0].startswith("ctfix: error: ") and "Traceback" not in err, err
    for needle in needles:
        assert str(needle) in lines[0], lines[0]


# -- geometry never silently wrong ----------------------------------------------------


def _nifti(path, affine, pixdim_z=None, qform=True):
    data = np.full((24, 24, 16), -1000, np.int16)
    data[6:18, 6:18, 4:12] = 1200
    img = nib.Nifti1Image(data, affine)
    img.header.set_sform(affine, code=1)
    if not qform:
        img.header.set_qform(None, code=0)
    if pixdim_z is not None:
        img.header["pixdim"][3] = pixdim_z
    nib.save(img, str(path))
    return path


def test_nifti_with_zero_pixdim_uses_the_sform(tmp_path, capsys):
    affine = np.diag([0.8, 0.9, 1.5, 1.0])
    path = _nifti(tmp_path / "pix0.nii.gz", affine, pixdim_z=0.0, qform=False)
    code, out, err = cli(capsys, "info", path, "--json")
    assert code == 0, err
    np.testing.assert_allclose(json.loads(out)["spacing_mm"], [0.8, 0.9, 1.5], rtol=1e-6)
    assert "header's transform" in " ".join(json.loads(out)["warnings"])


def test_dicom_with_a_truncated_header_is_named_not_interpolated(tmp_path, capsys):
    info = write_series(tmp_path / "s", n_slices=8)
    bad = info["files"][4]
    bad.write_bytes(bad.read_bytes()[:400])  # cut inside the header: no Rows, no position
    code, _, err = cli(capsys, "segment", tmp_path / "s", "-o", tmp_path / "out", "-q")
    assert_one_line_refusal(code, err, bad.name, "--skip-unreadable")
    assert not (tmp_path / "out").exists()
    code, out, err = cli(capsys, "info", tmp_path / "s", "--json")
    assert code != 0
    # With --skip-unreadable the gap it leaves is resampled and said so.
    code, out, err = cli(capsys, "segment", tmp_path / "s", "-o", tmp_path / "out", "--skip-unreadable", "--json")
    assert code == 0, err
    warnings = " ".join(json.loads(out)["warnings"])
    assert bad.name in warnings and "missing slice" in warnings


@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj"])
def test_meshes_with_nan_vertices_are_refused_in_every_format(tmp_path, capsys, suffix):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    v = sphere.vertices.copy()
    v[7] = np.nan
    path = tmp_path / f"nan{suffix}"
    trimesh.Trimesh(v, sphere.faces, process=False).export(path)
    for args in (["build", path, "-o", tmp_path / "t.npz"], ["simulate", path, "-o", tmp_path / "sim"]):
        code, _, err = cli(capsys, *args)
        assert_one_line_refusal(code, err, path.name, "non-finite")
    assert not (tmp_path / "t.npz").exists() and not (tmp_path / "sim").exists()


def test_inside_out_mesh_is_refused_by_register(tmp_path, capsys):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    sphere.export(tmp_path / "ok.stl")
    code, _, err = cli(capsys, "phantom-scan", tmp_path / "ok.stl", "-o", tmp_path / "p.ply", "--region", "all")
    assert code == 0, err
    sphere.invert()
    sphere.export(tmp_path / "inverted.stl")
    code, _, err = cli(capsys, "register", tmp_path / "inverted.stl", tmp_path / "p.ply", "-o", tmp_path / "reg")
    assert_one_line_refusal(code, err, "inverted.stl", "inside out")
    assert not (tmp_path / "reg").exists()


@pytest.mark.parametrize("scale, needle", [(0.001, "in metres"), (1e30, "beyond")])
def test_simulate_refuses_meshes_not_in_millimetres(tmp_path, capsys, scale, needle):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    if scale > 1:
        sphere.apply_translation([scale, 0.0, 0.0])
    else:
        sphere.apply_scale(scale)
    sphere.export(tmp_path / "m.stl")
    code, _, err = cli(capsys, "simulate", tmp_path / "m.stl", "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "m.stl", needle)


# -- garbage never success, sizes bounded, one line -----------------------------------


@pytest.mark.parametrize(
    "args, needle",
    [
        (["phantom-scan", "m.stl", "-o", "p.ply", "--rotation-deg", "nan"], "--rotation-deg must be a finite"),
        (["phantom-scan", "m.stl", "-o", "p.ply", "--points", "1000000000"], "--points = 1000000000 is outside"),
        (["simulate", "m.stl", "-o", "s", "--duration", "1000000"], "--duration-s = 1000000.0 is outside"),
        (["simulate", "m.stl", "-o", "s", "--rate", "inf"], "--rate-hz must be a finite"),
        (["simulate", "m.stl", "-o", "s", "--rate", "abc"], "--rate"),
        (["simulate", "m.stl", "-o", "s", "--tool-radius", "1e6"], "--tool-radius-mm = 1000000.0 is outside"),
        (["build", "m.stl", "-o", "t.npz", "--leaf-size", "0"], "--leaf-size = 0 is outside"),
        (["segment", "x.nii", "-o", "o", "--max-error-mm", "nan"], "--max-error-mm must be a finite"),
        (["segment", "x.nii", "-o", "o", "--bogus"], "No such option"),
        (["query", "t.npz", "m.stl", "0", "nan", "80"], "not finite"),
    ],
)
def test_bad_values_are_one_line_before_any_work(tmp_path, capsys, monkeypatch, args, needle):
    monkeypatch.chdir(tmp_path)
    code, _, err = cli(capsys, *args)
    assert_one_line_refusal(code, err, needle)
    assert not any(tmp_path.iterdir())


def test_query_takes_negative_coordinates(tmp_path, capsys):
    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(tmp_path / "m.stl")
    assert cli(capsys, "build", tmp_path / "m.stl", "-o", tmp_path / "t.npz")[0] == 0
    code, out, err = cli(capsys, "query", tmp_path / "t.npz", tmp_path / "m.stl", "0", "-30", "-1", "--json")
    assert code == 0, err
    assert json.loads(out)["closest"]["signed_distance_mm"] == pytest.approx(np.hypot(30, 1) - 20.0, abs=0.2)


def test_truncated_tree_file_is_one_line(tmp_path, capsys):
    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(tmp_path / "m.stl")
    assert cli(capsys, "build", tmp_path / "m.stl", "-o", tmp_path / "t.npz")[0] == 0
    cut = tmp_path / "cut.npz"
    cut.write_bytes((tmp_path / "t.npz").read_bytes()[:5000])
    code, _, err = cli(capsys, "simulate", cut, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "cut.npz")


def test_bad_points_file_is_refused_before_the_ct_chain(tmp_path):
    (tmp_path / "points.csv").write_text("x,y,z\n1,2\nnot,a,number\n")
    out = tmp_path / "run"
    proc = run_cli(
        "run", ROOT / "pipelines" / "default.toml", ROOT / "data" / "phantom_head.nii.gz", "-o", out,
        "--points", tmp_path / "points.csv",
    )  # fmt: skip
    assert proc.returncode != 0 and proc.stderr.count("\n") == 1 and "points.csv" in proc.stderr, proc.stderr
    assert not (out / "segment").exists()


# -- fuzz: mutated files through the command line --------------------------------------

FUZZ = settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _mutate(data: bytes, flips: list[tuple[int, int]], cut: int | None) -> bytes:
    buf = bytearray(data)
    for at, value in flips:
        buf[at % len(buf)] = value
    return bytes(buf[:cut] if cut is not None else buf)


@functools.cache
def _small_file(kind: str) -> bytes:
    """A small valid file of each kind the fuzz cases mutate (cached: not a fixture, so a
    failing case's report does not print its bytes)."""
    folder = Path(tempfile.mkdtemp())
    if kind == ".nii":
        return _nifti(folder / "small.nii", np.diag([1.0, 1.0, 2.0, 1.0])).read_bytes()
    trimesh.creation.icosphere(subdivisions=1, radius=20.0).export(folder / f"s{kind}")
    return (folder / f"s{kind}").read_bytes()


@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, 347), st.integers(0, 255)), min_size=1, max_size=6))
def test_fuzz_nifti_headers(tmp_path, capsys, flips):
    path = tmp_path / "fuzz.nii"
    path.write_bytes(_mutate(_small_file(".nii"), flips, None))
    code, out, err = cli(capsys, "info", path, "--json")
    if code == 0:
        summary = json.loads(out)
        spacing = np.asarray(summary["spacing_mm"])
        assert np.isfinite(spacing).all() and (spacing > 0).all(), summary
    else:
        assert_one_line_refusal(code, err, "fuzz.nii")


@FUZZ
@given(
    suffix=st.sampled_from([".stl", ".ply", ".obj"]),
    flips=st.lists(st.tuples(st.integers(0, 1 << 16), st.integers(0, 255)), max_size=8),
    cut=st.one_of(st.none(), st.integers(0, 4000)),
)
def test_fuzz_mesh_files(tmp_path, capsys, suffix, flips, cut):
    here = Path(tempfile.mkdtemp(dir=tmp_path))  # tmp_path is shared by every example
    path = here / f"fuzz{suffix}"
    path.write_bytes(_mutate(_small_file(suffix), flips, cut))
    out = here / "tree.npz"
    code, stdout, err = cli(capsys, "build", path, "-o", out, "--json")
    if code == 0:
        assert out.is_file() and json.loads(stdout)["faces"] > 0
    else:
        assert_one_line_refusal(code, err, f"fuzz{suffix}")
        assert not out.exists()


@FUZZ
@given(text=st.text(alphabet="0123456789,.-eEnaif \n#xyz", max_size=300))
def test_fuzz_point_files(tmp_path, capsys, text):
    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(tmp_path / "m.stl")
    (tmp_path / "p.csv").write_text(text)
    code, _, err = cli(capsys, "register", tmp_path / "m.stl", tmp_path / "p.csv", "-o", tmp_path / "reg")
    if code != 4:  # 4: a well-formed cloud that does not register; its own verdict line
        assert code != 0
        assert_one_line_refusal(code, err)


@FUZZ
@given(text=st.text(max_size=200))
def test_fuzz_pipeline_files(tmp_path, capsys, text):
    path = tmp_path / "p.toml"
    path.write_text(text)
    code, out, err = cli(capsys, "run", path, ROOT / "data" / "phantom_head.nii.gz", "--print-config")
    if code != 0:
        assert_one_line_refusal(code, err, "p.toml")


def test_fuzz_binary_stl_counts(tmp_path, capsys):
    # A binary STL whose triangle count promises far more than the file holds.
    header = b"\0" * 80 + struct.pack("<I", 2**31 - 1) + zlib.compress(b"x")[:10]
    (tmp_path / "huge.stl").write_bytes(header)
    code, _, err = cli(capsys, "build", tmp_path / "huge.stl", "-o", tmp_path / "t.npz")
    assert_one_line_refusal(code, err, "huge.stl")


@functools.cache
def _small_image(suffix: str) -> bytes:
    import SimpleITK as sitk

    arr = np.full((8, 10, 12), -1000, np.int16)
    arr[2:6, 3:7, 4:8] = 1200
    path = Path(tempfile.mkdtemp()) / f"small{suffix}"
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing((0.8, 0.9, 2.0))
    sitk.WriteImage(image, str(path), useCompression=False)
    return path.read_bytes()


@FUZZ
@given(
    suffix=st.sampled_from([".mha", ".nrrd"]),
    flips=st.lists(st.tuples(st.integers(0, 300), st.integers(32, 126)), min_size=1, max_size=6),
    cut=st.one_of(st.none(), st.integers(0, 600)),
)
def test_fuzz_mha_and_nrrd_headers(tmp_path, capsys, suffix, flips, cut):
    path = Path(tempfile.mkdtemp(dir=tmp_path)) / f"fuzz{suffix}"
    path.write_bytes(_mutate(_small_image(suffix), flips, cut))
    code, out, err = cli(capsys, "info", path, "--json")
    if code == 0:
        spacing = np.asarray(json.loads(out)["spacing_mm"])
        assert np.isfinite(spacing).all() and (spacing > 0).all()
    else:
        assert_one_line_refusal(code, err, f"fuzz{suffix}")


@functools.cache
def _small_series() -> Path:
    folder = Path(tempfile.mkdtemp()) / "series"
    write_series(folder, n_slices=5, size=24)
    return folder


@FUZZ
@given(
    victim=st.integers(0, 4),
    flips=st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=6),
    cut=st.one_of(st.none(), st.integers(0, 3000)),
)
def test_fuzz_dicom_slices(tmp_path, capsys, victim, flips, cut):
    import shutil

    folder = Path(tempfile.mkdtemp(dir=tmp_path)) / "series"
    shutil.copytree(_small_series(), folder)
    bad = sorted(folder.iterdir())[victim]
    bad.write_bytes(_mutate(bad.read_bytes(), flips, cut))
    code, out, err = cli(capsys, "info", folder, "--json")
    if code == 0:
        assert json.loads(out)["shape_ijk"][:2] == [24, 24]
    else:
        assert_one_line_refusal(code, err, "series")


@pytest.mark.parametrize("index", ["99", "-5"])
def test_obj_faces_outside_the_vertices_are_refused(tmp_path, capsys, index):
    path = tmp_path / "bad.obj"
    path.write_text(f"v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nf 1 2 3\nf 1 3 4\nf 1 {index} 2\n")
    code, _, err = cli(capsys, "build", path, "-o", tmp_path / "t.npz")
    assert_one_line_refusal(code, err, "bad.obj")
    assert not (tmp_path / "t.npz").exists()
