"""Registration: accuracy on simulated digitizer data, robustness, and every bad input."""

import json

import numpy as np
import pytest
from conftest import run_cli

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import apply_transform, load_mesh
from ctfix.register.io import read_fiducials, read_points
from ctfix.register.paired import check_fiducials, paired_point, predicted_tre
from ctfix.register.register import register
from ctfix.register.scan import outer_surface, random_rotation, simulate_scan, tre
from ctfix.register.transform import from_rt, load_itk_tfm, load_json, save_itk_tfm


@pytest.fixture(scope="module")
def skull(segmented_phantom):
    out, _ = segmented_phantom
    mesh = load_mesh(out / "bone.ply")
    return mesh, CovarianceTree.build(outer_surface(mesh))


def test_paired_point_recovers_pose_and_fixes_reflection():
    rng = np.random.default_rng(0)
    moving = rng.normal(0, 30, (6, 3))
    R = random_rotation(rng)
    fixed = moving @ R.T + [5.0, -3.0, 2.0]
    T = paired_point(fixed, moving)
    np.testing.assert_allclose(apply_transform(T, moving), fixed, atol=1e-9)
    assert np.linalg.det(T[:3, :3]) > 0
    mirrored = fixed * [-1, 1, 1]  # no proper rotation fits: still a rotation, never a reflection
    assert np.linalg.det(paired_point(mirrored, moving)[:3, :3]) == pytest.approx(1.0)


def test_predicted_tre_matches_monte_carlo():
    rng = np.random.default_rng(1)
    fid = np.array([[0, 0, 0], [60, 0, 0], [0, 50, 0], [10, 10, 40], [50, 40, 20]], float)
    target = np.array([[30.0, 20.0, -40.0]])
    fle = 0.3
    errs = []
    for _ in range(3000):
        noisy = fid + rng.normal(0, fle / np.sqrt(3), fid.shape)
        T = paired_point(fid, noisy)
        errs.append(np.linalg.norm(apply_transform(T, target) - target))
    mc = np.sqrt(np.mean(np.square(errs)))
    assert predicted_tre(fid, target, fle)[0] == pytest.approx(mc, rel=0.08)


@pytest.mark.parametrize("angle", [5, 15, 30, 45, 60])
def test_icp_succeeds_to_sixty_degrees_with_ten_mm_offset(skull, angle):
    mesh, tree = skull
    errors = []
    for seed in range(4):
        scan = simulate_scan(mesh, rotation_deg=angle, offset_mm=10.0, seed=seed)
        reg = register(tree, scan.points, method="icp")
        e = tre(reg.T_mesh_from_points, scan.T_points_from_mesh, scan.targets_mesh)
        assert reg.passed, reg.reasons
        assert e.max() < 0.5, (angle, seed, e)
        errors.append(np.median(e))
    assert np.median(errors) <= 0.15


def test_any_rotation_with_global_start_and_outliers(skull):
    mesh, tree = skull
    medians = []
    for seed, angle in enumerate([90, 135, 180, None, None]):
        scan = simulate_scan(mesh, rotation_deg=angle, outliers=0.05, seed=10 + seed)
        reg = register(tree, scan.points)  # auto: no fiducials, so the global start decides
        e = tre(reg.T_mesh_from_points, scan.T_points_from_mesh, scan.targets_mesh)
        assert reg.passed, reg.reasons
        assert e.max() < 0.5, e
        assert not reg.inlier[scan.is_outlier].any()  # outliers are recognised as such
        medians.append(np.median(e))
    assert np.median(medians) <= 0.15, medians


def test_any_rotation_with_fiducials(skull):
    mesh, tree = skull
    medians = []
    for seed in range(5, 10):
        scan = simulate_scan(mesh, rotation_deg=None, seed=seed)
        reg = register(
            tree,
            scan.points,
            fiducials_mesh=scan.fiducials_mesh,
            fiducials_points=scan.fiducials_points,
            targets_mesh=scan.targets_mesh,
        )
        assert reg.passed and reg.method == "fiducials+icp"
        e = tre(reg.T_mesh_from_points, scan.T_points_from_mesh, scan.targets_mesh)
        assert e.max() < 0.5
        assert reg.fre_mm < 0.5 and len(reg.predicted_tre_mm) == len(scan.targets_mesh)
        medians.append(np.median(e))
    assert np.median(medians) <= 0.15, medians


def test_non_overlapping_cloud_fails_the_verdict(skull):
    mesh, tree = skull
    rng = np.random.default_rng(2)
    blob = rng.normal(0, 15, (200, 3)) + mesh.vertices.mean(axis=0)  # a cloud that is not this surface
    reg = register(tree, blob, method="icp")
    assert not reg.passed and any("within" in r for r in reg.reasons)


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 3)), "at least 3"),
        (np.zeros((1, 3)), "at least 3"),
        (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), "NaN"),
        (np.ones((10, 3)), "coincide"),
    ],
)
def test_bad_clouds(skull, points, message):
    _, tree = skull
    with pytest.raises(InputError, match=message):
        register(tree, points)


def test_points_in_metres_are_detected(skull):
    mesh, tree = skull
    scan = simulate_scan(mesh, seed=0)
    with pytest.raises(InputError, match="metres"):
        register(tree, scan.points / 1000.0)


@pytest.mark.parametrize(
    "fid, message",
    [
        (np.array([[0, 0, 0], [10, 0, 0.0]]), "at least 3"),
        (np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0.0]]), "collinear"),
        (np.array([[0, 0, 0], [0, 0, 0], [0, 10, 0.0]]), "coincide"),
    ],
)
def test_bad_fiducial_configurations(fid, message):
    with pytest.raises(InputError, match=message):
        check_fiducials(fid)


def test_mismatched_fiducial_labels(skull):
    mesh, tree = skull
    scan = simulate_scan(mesh, seed=1)
    fp = dict(scan.fiducials_points)
    fp["X9"] = fp.pop("F1")
    with pytest.raises(InputError, match="labels do not match"):
        register(tree, scan.points, fiducials_mesh=scan.fiducials_mesh, fiducials_points=fp)


def test_point_and_fiducial_formats(tmp_path):
    (tmp_path / "p.csv").write_text("x,y,z\n1,2,3\n4,5,6\n7,8,9.5\n")
    (tmp_path / "p.xyz").write_text("1 2 3 0 0 1\n4 5 6 0 0 1\n7 8 9.5 0 0 1\n")
    a, b = read_points(tmp_path / "p.csv"), read_points(tmp_path / "p.xyz")
    np.testing.assert_allclose(a.points, b.points)
    assert b.normals is not None and a.normals is None
    (tmp_path / "f.fcsv").write_text(
        "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        "1,1,2,3,0,0,0,1,1,1,0,A,,\n2,4,5,6,0,0,0,1,1,1,0,B,,\n"
    )
    (tmp_path / "f.mrk.json").write_text(
        json.dumps(
            {
                "markups": [
                    {
                        "coordinateSystem": "RAS",
                        "controlPoints": [
                            {"label": "A", "position": [-1, -2, 3]},
                            {"label": "B", "position": [-4, -5, 6]},
                        ],
                    }
                ]
            }
        )
    )
    f1, f2 = read_fiducials(tmp_path / "f.fcsv"), read_fiducials(tmp_path / "f.mrk.json")
    np.testing.assert_allclose(f1["A"], f2["A"])  # RAS converted to LPS
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2,3\n4,oops,6\n")
    with pytest.raises(InputError, match="not numeric"):
        read_points(tmp_path / "bad.csv")
    (tmp_path / "empty.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with pytest.raises(InputError, match="no points"):
        read_points(tmp_path / "empty.ply")


def test_cli_bad_mesh_is_one_line(tmp_path):
    bad = tmp_path / "oob.ply"
    bad.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    )
    pts = tmp_path / "p.csv"
    pts.write_text("1,2,3\n4,5,6\n7,8,9\n")
    for args in (
        ["register", bad, pts, "-o", tmp_path / "r"],
        ["build", bad, "-o", tmp_path / "t.npz"],
        ["simulate", bad, "-o", tmp_path / "s"],
    ):
        proc = run_cli(*args)
        assert proc.returncode != 0 and proc.stderr.count("\n") == 1, proc.stderr
        assert "oob.ply" in proc.stderr and "outside the 3 vertices" in proc.stderr


def test_itk_transform_round_trip(tmp_path):
    T = from_rt(random_rotation(np.random.default_rng(3)), [1.0, -2.0, 3.0])
    save_itk_tfm(T, tmp_path / "t.tfm")
    np.testing.assert_allclose(load_itk_tfm(tmp_path / "t.tfm"), T, atol=1e-12)
    import SimpleITK as sitk

    # ITK maps fixed (mesh) to moving (points): the file holds T_points_from_mesh.
    itk = sitk.ReadTransform(str(tmp_path / "t.tfm"))
    p = np.array([10.0, 20.0, 30.0])
    np.testing.assert_allclose(itk.TransformPoint(p.tolist()), apply_transform(np.linalg.inv(T), p[None])[0], atol=1e-9)


def test_cli_phantom_scan_and_register(tmp_path, segmented_phantom):
    out, _ = segmented_phantom
    pts = tmp_path / "scan" / "points.ply"
    run_cli(
        "phantom-scan",
        out / "bone.ply",
        "-o",
        pts,
        "--rotation-deg",
        "40",
        "--outliers",
        "0.05",
        "--seed",
        "3",
        check=True,
    )
    reg_dir = tmp_path / "reg"
    run_cli("register", out / "bone.ply", pts, "-o", reg_dir, check=True)
    for name in (
        "T_mesh_from_points.json",
        "T_mesh_from_points.tfm",
        "registered_points.ply",
        "residuals.png",
        "manifest.json",
    ):
        assert (reg_dir / name).is_file(), name
    T = load_json(reg_dir / "T_mesh_from_points.json")
    truth = load_json(tmp_path / "scan" / "points.truth.json")
    mesh = load_mesh(out / "bone.ply")
    targets = mesh.vertices.mean(axis=0)[None]
    assert np.linalg.norm(apply_transform(T, apply_transform(np.linalg.inv(truth), targets)) - targets) < 0.3
    m = json.loads((reg_dir / "manifest.json").read_text())["metrics"]
    assert m["passed"] and m["inlier_fraction"] > 0.9
    # A failed registration exits non-zero and writes no transform, unless --allow-poor.
    bad = tmp_path / "far.csv"
    bad.write_text("x,y,z\n" + "\n".join(f"{500 + i},{i % 7},{i % 5}" for i in range(50)) + "\n")
    proc = run_cli("register", out / "bone.ply", bad, "-o", tmp_path / "r2", "--method", "icp")
    assert proc.returncode == 4 and "registration failed" in proc.stderr
    assert not (tmp_path / "r2").exists()  # nothing at all: no manifest that could pass for a registration
    proc = run_cli("register", out / "bone.ply", bad, "-o", tmp_path / "r3", "--method", "icp", "--allow-poor")
    assert proc.returncode == 0 and (tmp_path / "r3" / "T_mesh_from_points.json").exists()


def test_simulated_scans_touch_only_the_outer_surface():
    # A shell with an insert inside (like the DICOM head phantom): the insert's upper
    # faces are in the cap region, but no probe reaches them.
    import trimesh

    from ctfix.mesh import Mesh

    outer = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    insert = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    insert.vertices += [0.0, 0.0, 30.0]
    both = trimesh.util.concatenate([outer, insert])
    mesh = Mesh(both.vertices, both.faces)
    scan = simulate_scan(mesh, n_points=300, noise_mm=0.0, seed=4)
    radius = np.linalg.norm(apply_transform(np.linalg.inv(scan.T_points_from_mesh), scan.points), axis=1)
    assert np.all(radius > 49.0), radius.min()
    fiducials = np.array(list(scan.fiducials_mesh.values()))
    assert np.all(np.linalg.norm(fiducials, axis=1) > 49.0)
