"""The registration's covariance (ctfix.register.uncertainty), each against an independent truth:
the closed-form predicted TRE, Monte Carlo over simulated FLE and scans, chi-square limits."""

import json

import numpy as np
import pytest
from conftest import run_cli
from scipy.stats import chi2

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh, apply_transform, load_mesh, save_mesh
from ctfix.register.icp import icp, robust_weights
from ctfix.register.paired import paired_point, predicted_tre
from ctfix.register.register import register
from ctfix.register.scan import outer_faces, outer_surface, random_rotation, simulate_scan, write_scan
from ctfix.register.transform import covariance_record, from_rt, load_covariance, load_json, save_json
from ctfix.register.uncertainty import (
    displacement_covariance,
    displacement_jacobian,
    icp_covariance,
    normal_sigma_mm,
    paired_covariance,
    radius_cdf,
    radius_quantiles_mm,
    recentre,
    surface_radius_quantiles_mm,
)

FIDUCIALS = np.array([[0, 0, 0], [60, 0, 0], [0, 50, 0], [10, 10, 40], [50, 40, 20]], float)


@pytest.fixture(scope="module")
def skull(segmented_phantom):
    out, _ = segmented_phantom
    mesh = load_mesh(out / "bone.ply")
    return mesh, CovarianceTree.build(outer_surface(mesh)), outer_faces(mesh)


def test_paired_covariance_reproduces_the_predicted_tre():
    rng = np.random.default_rng(3)
    for _ in range(20):
        fid = rng.normal(0, 40, (int(rng.integers(3, 9)), 3))
        targets = rng.normal(0, 80, (10, 3))
        S, c = paired_covariance(fid, 0.4)
        rms = np.sqrt(np.trace(displacement_covariance(S, c, targets), axis1=1, axis2=2))
        np.testing.assert_allclose(rms, predicted_tre(fid, targets, 0.4), rtol=1e-10)


def test_paired_covariance_matches_monte_carlo_with_anisotropic_fle():
    """Every entry of the 3x3 displacement covariance at a target, against 4000 simulated
    registrations with per-fiducial anisotropic FLE (the Danilchenko-Fitzpatrick case)."""
    rng = np.random.default_rng(4)
    W = np.array([np.diag(rng.uniform(0.01, 0.2, 3)) for _ in FIDUCIALS])
    target = np.array([[30.0, 20.0, -40.0]])
    S, c = paired_covariance(FIDUCIALS, W)
    predicted = displacement_covariance(S, c, target)[0]
    errors = []
    for _ in range(4000):
        noisy = FIDUCIALS + np.einsum("nij,nj->ni", np.sqrt(W), rng.normal(size=FIDUCIALS.shape))
        T = paired_point(noisy, FIDUCIALS)  # maps the true fiducials onto their noisy copies
        errors.append(apply_transform(T, target)[0] - target[0])
    observed = np.cov(np.array(errors).T)
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    assert np.abs(observed - predicted).max() <= 0.1 * scale.max()
    np.testing.assert_allclose(np.diag(observed), np.diag(predicted), rtol=0.1)


def test_displacement_model_against_brute_force():
    """J S J^T, recentring and sigma_n against the displacement of sampled small motions."""
    rng = np.random.default_rng(5)
    M = rng.normal(size=(6, 6)) * 0.002
    S = M @ M.T + np.diag([1e-6] * 3 + [0.01] * 3)
    c, c2 = np.array([10.0, -5, 3]), np.array([-40.0, 20, 7])
    x = rng.normal(0, 50, (5, 3))
    theta = rng.multivariate_normal(np.zeros(6), S, 200_000)
    d = np.cross(theta[:, None, :3], x - c) + theta[:, None, 3:]  # (samples, points, 3)
    C = displacement_covariance(S, c, x)
    for i in range(len(x)):
        np.testing.assert_allclose(np.cov(d[:, i].T), C[i], rtol=0.03, atol=0.03 * np.abs(C[i]).max())
    np.testing.assert_allclose(displacement_covariance(recentre(S, c, c2), c2, x), C, rtol=1e-9, atol=1e-12)
    n = rng.normal(size=(5, 3))
    unit = n / np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(normal_sigma_mm(S, c, x, n) ** 2, np.einsum("ni,nij,nj->n", unit, C, unit))
    assert displacement_jacobian(x, c).shape == (5, 3, 6)


def test_radius_quantiles_are_exact():
    np.testing.assert_allclose(radius_quantiles_mm(np.eye(3), 0.99) ** 2, chi2.ppf(0.99, 3), rtol=1e-9)
    np.testing.assert_allclose(radius_quantiles_mm(np.diag([4.0, 0, 0]), 0.95) ** 2, 4 * chi2.ppf(0.95, 1), rtol=1e-9)
    np.testing.assert_allclose(radius_cdf(np.array([2.0, 2.0, 2.0]), 3.0), chi2.cdf(4.5, 3), rtol=1e-10)
    rng = np.random.default_rng(6)
    A = rng.normal(size=(3, 3)) * [1.0, 0.3, 0.05]
    C = A @ A.T
    samples = np.linalg.norm(rng.multivariate_normal(np.zeros(3), C, 1_000_000), axis=1)
    for p in (0.95, 0.99):
        assert radius_quantiles_mm(C, p) == pytest.approx(np.quantile(samples, p), rel=4e-3)
    M = rng.normal(size=(300, 3, 3)) * rng.uniform(0.01, 1, (300, 1, 3))
    Cs = M @ M.transpose(0, 2, 1)
    np.testing.assert_allclose(surface_radius_quantiles_mm(Cs, 0.99), radius_quantiles_mm(Cs, 0.99), rtol=5e-4)


def _calibration(skull, region, trials, seed0):
    mesh, tree, reach = skull
    m2 = []
    for seed in range(seed0, seed0 + trials):
        rng = np.random.default_rng(seed)
        scan = simulate_scan(
            mesh, 150, rng.uniform(0.2, 0.5), region, outliers=0.05, rotation_deg=20.0, seed=seed, reachable=reach
        )
        T0 = np.linalg.inv(scan.T_points_from_mesh) @ from_rt(random_rotation(rng, 5.0), rng.normal(size=3) * 3)
        reg = register(tree, scan.points, method="icp", T_init=T0)
        if not reg.passed:
            continue  # never handed to the runtime
        d = apply_transform(reg.T_mesh_from_points @ scan.T_points_from_mesh, scan.targets_mesh) - scan.targets_mesh
        C = displacement_covariance(reg.covariance, reg.about_mm, scan.targets_mesh)
        m2.extend(np.einsum("ni,ni->n", d, np.linalg.solve(C, d[..., None])[..., 0]))
    return np.array(m2)


@pytest.mark.parametrize("region", ["half", "lateral"])
def test_icp_covariance_is_calibrated_on_the_phantom(skull, region):
    """Squared Mahalanobis distances of the true error at the scan's 7 targets, over simulated
    scans (0.2-0.5 mm noise, 5 % outliers); the 200-scan figures: bench_uncertainty.py --calibration."""
    m2 = _calibration(skull, region, 40, 100)
    assert len(m2) >= 7 * 15  # passed the verdict: half 40 of 40, lateral 17 to 25 of 40
    assert np.mean(m2 <= chi2.ppf(0.99, 3)) >= 0.97
    assert 0.5 * chi2.median(3) <= np.median(m2) <= 2.0 * chi2.median(3)


def test_a_flat_patch_shows_its_sliding_translation():
    """Points on a 40 x 40 mm patch of a large flat plate: nothing fixes the translation along
    the patch (nor the turn about its normal), and the covariance must say so."""
    g = np.linspace(-200, 200, 41)
    X, Y = np.meshgrid(g, g)
    top = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    idx = np.arange(X.size).reshape(X.shape)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]
    faces = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    plate = Mesh(top, faces)
    tree = CovarianceTree.build(plate)
    rng = np.random.default_rng(7)
    points = np.c_[rng.uniform(-20, 20, (300, 2)), rng.normal(0, 0.2, 300)]
    result = icp(tree, points, np.eye(4))
    S, c, _ = icp_covariance(tree, points, result.T, robust_weights(result.residuals, _params()))
    sd = np.sqrt(np.diag(S))
    assert sd[3] > 10.0 and sd[4] > 10.0  # mm, along the patch
    assert sd[5] < 0.05  # along its normal: 300 points at 0.2 mm
    assert sd[2] > 0.1  # rad, the turn about the normal
    assert normal_sigma_mm(S, c, [[0.0, 0, 0]], [[1.0, 0, 0]])[0] > 10.0


def _params():
    from ctfix.register.icp import ICPParams

    return ICPParams()


GOOD = covariance_record(np.diag([1e-6] * 3 + [0.01] * 3), [1.0, 2.0, 3.0], "test")


def test_transform_json_round_trip(tmp_path):
    rng = np.random.default_rng(8)
    A = rng.normal(size=(6, 6))
    record = covariance_record(A @ A.T, [4.0, 5.0, 6.0], "surface point-to-plane")
    save_json(np.eye(4), tmp_path / "T.json", extra={"covariance": record})
    S, about, method = load_covariance(tmp_path / "T.json")
    np.testing.assert_array_equal(S, A @ A.T)
    np.testing.assert_array_equal(about, [4.0, 5.0, 6.0])
    assert method == "surface point-to-plane"
    np.testing.assert_array_equal(load_json(tmp_path / "T.json"), np.eye(4))
    save_json(np.eye(4), tmp_path / "old.json")
    assert load_covariance(tmp_path / "old.json") is None  # older files and OpenIGTLink carry none


def _with(key, value):
    return {**GOOD, key: value}


NOT_PSD = np.diag([1e-6] * 3 + [0.01] * 3)
NOT_PSD[3, 3] = -0.01
ASYMMETRIC = np.diag([1e-6] * 3 + [0.01] * 3)
ASYMMETRIC[3, 4] = 0.001
WITH_NAN = np.diag([1e-6] * 3 + [0.01] * 3)
WITH_NAN[0, 0] = np.nan


@pytest.mark.parametrize(
    "record, message",
    [
        (_with("matrix", ASYMMETRIC.tolist()), "not symmetric"),
        (_with("matrix", NOT_PSD.tolist()), "not positive semidefinite"),
        (_with("matrix", np.eye(3).tolist()), "6x6, not 3x3"),
        (_with("matrix", WITH_NAN.tolist()), "NaN"),
        (_with("matrix", [[1, 2], [3]]), "numbers"),
        (_with("order", ["tx", "ty", "tz", "rx", "ry", "rz"]), "order must be"),
        (_with("units", ["deg", "mm"]), "units must be"),
        (_with("about_mm", [1.0, 2.0]), "about_mm"),
        ({k: v for k, v in GOOD.items() if k != "method"}, "lacks method"),
        ([1, 2, 3], "must be a table"),
    ],
)
def test_bad_covariance_is_refused_in_one_line(tmp_path, record, message):
    path = tmp_path / "T.json"
    path.write_text(json.dumps({"name": "T_mesh_from_points", "matrix": np.eye(4).tolist(), "covariance": record}))
    for load in (load_json, load_covariance):
        with pytest.raises(InputError, match=message) as info:
            load(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)


def _structures_folder(folder, centre):
    folder.mkdir()
    corners = centre + 4.0 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    save_mesh(Mesh(corners, np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])), folder / "nerve.ply")
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": "nerve", "ply": "nerve.ply"}]}))


def test_register_prints_and_records_the_tre_quantiles(skull, tmp_path):
    mesh, _, _ = skull
    scan = simulate_scan(mesh, 200, 0.3, "cap", outliers=0.05, rotation_deg=10.0, seed=3)
    write_scan(scan, tmp_path / "scan" / "points.ply")
    _structures_folder(tmp_path / "structures", mesh.vertices.mean(axis=0) + [30.0, 0, 0])
    mesh_path = tmp_path / "bone.ply"
    save_mesh(mesh, mesh_path)
    out = tmp_path / "reg"
    args = ["register", mesh_path, tmp_path / "scan" / "points.ply", "-o", out]
    targets = tmp_path / "scan" / "points.targets.csv"
    proc = run_cli(*args, "--targets", targets, "--structures", tmp_path / "structures")
    assert proc.returncode == 0, proc.stderr
    assert "target 1: TRE 95 %" in proc.stdout and "nerve: largest TRE on its surface 95 %" in proc.stdout
    q = json.loads((out / "manifest.json").read_text())["metrics"]["tre_quantiles_mm"]
    assert len(q["targets"]) == len(scan.targets_mesh)
    S, about, _ = load_covariance(out / "T_mesh_from_points.json")
    expected = radius_quantiles_mm(displacement_covariance(S, about, scan.targets_mesh), 0.99)
    np.testing.assert_allclose([t["p99"] for t in q["targets"]], expected, rtol=1e-6)  # targets CSV rounding
    assert all(t["p95"] < t["p99"] for t in q["targets"])
    assert q["structures"]["nerve"]["p99_max"] > q["structures"]["nerve"]["p95_max"] > 0

    bad = tmp_path / "not_structures"
    bad.mkdir()
    proc = run_cli(*args[:-1], tmp_path / "reg2", "--structures", bad)
    assert proc.returncode != 0
    assert proc.stderr.strip().count("\n") == 0 and "no structures.json" in proc.stderr
    assert not (tmp_path / "reg2").exists()
