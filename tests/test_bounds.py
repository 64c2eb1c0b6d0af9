"""Work bounded and said: absurd magnitudes are one-line refusals naming the file before
any work, and large inputs are cut to a stated maximum with a warning.

Every case goes through the command line in this process (``ctfix_cli.main.main``) and
checks the exit code, the one line and that nothing was written.
"""

import numpy as np
import pytest
import trimesh
from test_hostile import assert_one_line_refusal, cli

from ctfix.sim.plots import PLOTTED_FIXTURES, nearest_fixtures


def _listing(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def _spheres_set(folder, n, radius_mm=2.0, spacing_mm=10.0):
    """A fixture set of ``n`` keep-out spheres on a line (one shared mesh file each)."""
    lines = ["[tool]", "burr_radius_mm = 0.5", ""]
    for i in range(n):
        name = f"s{i}.stl"
        sphere = trimesh.creation.icosphere(subdivisions=1, radius=radius_mm)
        sphere.apply_translation([spacing_mm * i, 0.0, 0.0]).export(folder / name)
        lines += ["[[fixture]]", f'mesh = "{name}"', 'role = "keep_out"', "margin_mm = 0.5", ""]
    (folder / "set.toml").write_text("\n".join(lines))
    return folder / "set.toml"


def test_a_fixture_set_beyond_the_maximum_is_refused_before_any_tree(tmp_path, capsys):
    tables = "".join(f'[[fixture]]\nmesh = "m{i}.stl"\nrole = "keep_out"\nmargin_mm = 0.5\n' for i in range(101))
    (tmp_path / "big.toml").write_text(tables)  # no mesh exists: refused before any is read
    code, _, err = cli(capsys, "simulate", "--fixtures", tmp_path / "big.toml", "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "big.toml", "101 [[fixture]] tables", "at most 100")
    assert _listing(tmp_path) == ["big.toml"]


def test_nearest_fixtures_are_the_smallest_clearances_in_order():
    clearance = np.array([[5.0, 0.3, 9.0, 0.3, 2.0], [4.0, 0.2, 8.0, 0.4, 3.0]])
    assert nearest_fixtures(clearance, 3).tolist() == [1, 3, 4]  # 0.2, 0.3, 2.0
    assert nearest_fixtures(clearance).tolist() == [1, 3, 4, 0, 2]


def test_simulate_reports_the_nearest_fixtures_of_a_large_set(tmp_path, capsys):
    path = _spheres_set(tmp_path, PLOTTED_FIXTURES + 3)
    code, out, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim", "--duration", "0.02")
    assert code == 0, err
    fixture_lines = [ln for ln in out.splitlines() if "(keep_out): min clearance" in ln]
    assert len(fixture_lines) == PLOTTED_FIXTURES
    assert "... and 3 farther fixtures (all in metrics.json)" in out
    assert {"distance.png", "path.png", "metrics.json"} <= set(_listing(tmp_path / "sim"))


# -- absurd magnitudes: one line naming the file, nothing written ----------------------


@pytest.fixture
def inputs(tmp_path):
    """Small inputs, sane and absurd: an ellipsoid mesh in mm, points on it, and copies
    1e9 mm away or 1e-9 of the size; NIfTI CTs and label maps with absurd grids."""
    import json

    import nibabel as nib

    ellipsoid = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    ellipsoid.apply_scale([1.0, 0.8, 0.6])
    ellipsoid.export(tmp_path / "m.stl")
    ellipsoid.copy().apply_translation([1e9, 0.0, 0.0]).export(tmp_path / "far.ply")
    ellipsoid.copy().apply_scale(1e-9).export(tmp_path / "tiny.ply")
    points, _ = trimesh.sample.sample_surface(ellipsoid, 300, seed=1)

    def table(name, xyz):
        np.savetxt(tmp_path / name, xyz, delimiter=",", header="x,y,z", comments="")

    table("p.csv", points)
    table("p_far.csv", points + [1e9, 0.0, 0.0])
    table("p_tiny.csv", points * 1e-9)
    table("p_same.csv", np.repeat(points[:1], 10, axis=0))
    (tmp_path / "fid.csv").write_text("label,x,y,z\nA,30,0,0\nB,0,25,0\nC,0,0,20\nD,-30,0,0\n")
    (tmp_path / "fid_far.csv").write_text("label,x,y,z\nA,1e9,0,0\nB,0,25,0\nC,0,0,20\nD,-30,0,0\n")
    T = np.eye(4)
    T[:3, 3] = [1e12, 0.0, 0.0]
    (tmp_path / "T_far.json").write_text(json.dumps({"name": "T_mesh_from_robot", "matrix": T.tolist()}))
    for name, spacing, origin in [("tiny_voxels", 1e-9, 0.0), ("huge_voxels", 1e6, 0.0), ("far_origin", 0.5, 1e9)]:
        affine = np.diag([spacing, spacing, spacing, 1.0])
        affine[0, 3] = origin
        ct = np.full((24, 24, 16), -1000, np.int16)
        ct[6:18, 6:18, 4:12] = 1200
        image = nib.Nifti1Image(ct, affine)
        image.header.set_sform(affine, code=1)
        nib.save(image, str(tmp_path / f"ct_{name}.nii.gz"))
        nib.save(nib.Nifti1Image((ct > 0).astype(np.uint8), affine), str(tmp_path / f"seg_{name}.nii.gz"))
        (tmp_path / f"seg_{name}.json").write_text('{"1": "facial_nerve"}')
    return tmp_path


REFUSALS = {
    "register, points 1e9 mm away (issue 21)": (
        ["register", "m.stl", "p_far.csv", "-o", "out"],
        ["p_far.csv", "points reach 1e+09 mm, beyond 100000 mm"],
    ),
    "register, a cloud 1e-9 of the mesh": (
        ["register", "m.stl", "p_tiny.csv", "-o", "out"],
        ["p_tiny.csv", "not points on it in millimetres (nor in metres)"],
    ),
    "register, coincident points": (["register", "m.stl", "p_same.csv", "-o", "out"], ["p_same.csv", "all 10 points"]),
    "register, a mesh 1e9 mm away": (["register", "far.ply", "p.csv", "-o", "out"], ["far.ply", "beyond 100000 mm"]),
    "register, fiducials 1e9 mm away": (
        ["register", "m.stl", "p.csv", "-o", "out", "--fiducials-mesh", "fid_far.csv", "--fiducials-points", "fid.csv"],
        ["fid_far.csv", "fiducials reach 1e+09 mm"],
    ),
    "build, a mesh 1e9 mm away": (["build", "far.ply", "-o", "t.npz"], ["far.ply", "mesh coordinates reach 1e+09"]),
    "build, a mesh 1e-9 mm across": (["build", "tiny.ply", "-o", "t.npz"], ["tiny.ply", "mm across, under 0.001 mm"]),
    "query, a point 1e9 mm away": (["query", "t.npz", "m.stl", "1e9", "0", "0"], ["query point", "beyond 100000 mm"]),
    "query, a radius of 1e300 mm": (["query", "t.npz", "m.stl", "0", "0", "0", "--radius", "1e300"], ["--radius"]),
    "phantom-scan, a mesh 1e9 mm away": (["phantom-scan", "far.ply", "-o", "s.ply"], ["far.ply", "beyond 100000"]),
    "simulate, --rate 1e12": (["simulate", "m.stl", "-o", "out", "--rate", "1e12"], ["--rate-hz = 1000000000000.0"]),
    "simulate, a mesh 1e-9 mm across": (["simulate", "tiny.ply", "-o", "out"], ["tiny.ply", "under 0.001 mm"]),
    "info, 1e-9 mm voxels": (["info", "ct_tiny_voxels.nii.gz"], ["ct_tiny_voxels.nii.gz", "voxel spacing [1e-09"]),
    "info, 1e6 mm voxels": (["info", "ct_huge_voxels.nii.gz"], ["ct_huge_voxels.nii.gz", "outside 0.001..100 mm"]),
    "segment, 1e-9 mm voxels": (
        ["segment", "ct_tiny_voxels.nii.gz", "-o", "out", "-q"],
        ["ct_tiny_voxels.nii.gz", "voxel spacing"],
    ),
    "segment, an origin 1e9 mm away": (
        ["segment", "ct_far_origin.nii.gz", "-o", "out", "-q"],
        ["ct_far_origin.nii.gz", "the volume's corners reach 1e+09 mm"],
    ),
    "structures, 1e-9 mm voxels": (
        ["structures", "seg_tiny_voxels.nii.gz", "-o", "out"],
        ["seg_tiny_voxels.nii.gz", "voxel spacing [1e-09"],
    ),
    "structures, an origin 1e9 mm away": (
        ["structures", "seg_far_origin.nii.gz", "-o", "out"],
        ["seg_far_origin.nii.gz", "reach 1e+09 mm"],
    ),
    "serve, a registration translated by 1e12 mm": (
        ["serve", "m.stl", "--registration", "T_far.json"],
        ["T_far.json", "translation's components reach 1e+12 mm"],
    ),
    "serve, --rate 1e12": (
        ["serve", "m.stl", "--rate", "1e12"],
        ["--rate-hz = 1000000000000.0", "outside 10.0..100000.0"],
    ),
    "serve, --tool-radius 1e12": (["serve", "m.stl", "--tool-radius", "1e12"], ["--tool-radius"]),
    "batch, --scan-timeout 1e300": (
        ["batch", "pipeline.toml", ".", "-o", "out", "--scan-timeout", "1e300"],
        ["--scan-timeout", "at most 1e+06, not 1e+300"],
    ),
    "run, --points 1e9 mm away, before the CT chain": (
        ["run", "pipeline.toml", "ct.nii.gz", "-o", "out", "--points", "p_far.csv"],
        ["p_far.csv", "points reach 1e+09 mm"],
    ),
}


@pytest.mark.parametrize("case", REFUSALS)
def test_absurd_magnitudes_are_one_line_refusals(inputs, capsys, monkeypatch, case):
    from conftest import ROOT

    args, needles = REFUSALS[case]
    monkeypatch.chdir(inputs)
    if "t.npz" in args[:2]:
        assert cli(capsys, "build", "m.stl", "-o", "t.npz")[0] == 0
    if "pipeline.toml" in args:
        (inputs / "pipeline.toml").write_bytes((ROOT / "pipelines" / "default.toml").read_bytes())
        (inputs / "ct.nii.gz").symlink_to(ROOT / "data" / "phantom_head.nii.gz")
    before = _listing(inputs)
    code, _, err = cli(capsys, *args)
    assert_one_line_refusal(code, err, *needles)
    assert code == 2
    assert _listing(inputs) == before


# -- large clouds: cut to a stated maximum, said, with progress --------------------------


def test_a_cloud_beyond_max_points_is_subsampled_with_a_warning(inputs, capsys):
    import json

    from ctfix.register.io import read_points

    out = inputs / "reg"
    args = ["register", inputs / "m.stl", inputs / "p.csv", "-o", out, "--method", "icp", "--max-points", "100"]
    code, stdout, err = cli(capsys, *args, "--json")
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [
        "ctfix: warning: 300 points: registered on a seeded random subsample of 100 (--max-points); "
        "the residuals and outputs are theirs"
    ]
    report = json.loads(stdout)
    assert report["passed"] and (report["n_points"], report["n_points_registered"]) == (300, 100)
    registered = read_points(out / "registered_points.ply").points
    assert len(registered) == 100
    # Deterministic: the same subsample, to the bit, on a second run.
    assert cli(capsys, *args)[0] == 0
    np.testing.assert_array_equal(read_points(out / "registered_points.ply").points, registered)


def test_register_reports_its_steps_to_a_callback(inputs, capsys):
    from ctfix.register.stage import STEPS, run_register

    seen = []
    reg, _ = run_register(inputs / "m.stl", inputs / "p.csv", inputs / "reg", method="icp", progress=seen.append)
    assert reg.passed and capsys.readouterr() == ("", "")  # the library reports, it never prints
    assert seen == ["read", "outer surface", "tree", "icp", "write"] and set(seen) <= set(STEPS)


def test_run_batch_refuses_a_scan_timeout_that_would_overflow_its_waits(tmp_path):
    from ctfix.pipeline.batch import run_batch

    with pytest.raises(ValueError, match="at most 1e[+]06, not 1e[+]300"):
        run_batch(tmp_path / "p.toml", tmp_path, tmp_path / "out", scan_timeout=1e300)
    assert not (tmp_path / "out").exists()
