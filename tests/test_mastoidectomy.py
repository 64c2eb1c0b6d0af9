"""The phantom's mastoidectomy end to end: segmentation -> structures -> fixture set ->
simulation, checked against Open3D on the meshes and against the analytic surfaces."""

import json
import shutil

import numpy as np
import pytest
from conftest import ROOT, run_cli
from open3d_oracle import open3d_signed_distance

from ctfix.mesh import load_mesh
from ctfix.register.transform import load_json
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.structures.phantom import phantom_structures

PIPELINE = ROOT / "pipelines" / "mastoidectomy.toml"
SEGMENTATION = ROOT / "data" / "phantom_head_structures.seg.nrrd"
TOLERANCE_MM = 0.05


@pytest.fixture(scope="module")
def run(mastoid_run):
    return mastoid_run


def _signed_distance(mesh_path, points):
    mesh = load_mesh(mesh_path)
    return open3d_signed_distance(mesh.vertices, mesh.faces, points)


def test_every_stage_ran_and_the_report_shows_the_structures(run):
    out, report = run
    assert [v["status"] for v in report.values()] == ["ran"] * 5
    records = json.loads((out / "structures" / "structures.json").read_text())["structures"]
    assert {r["name"] for r in records} == {"facial_nerve", "sigmoid_sinus", "ear_canal", "mastoid_cavity"}
    assert all(r["watertight"] and r["components"] == 1 for r in records)
    manifest = json.loads((out / "structures" / "manifest.json").read_text())
    assert manifest["metrics"]["geometry"]["ct"] is not None  # checked against the run's CT
    page = (out / "report.html").read_text()
    assert "Critical structures" in page and "facial_nerve" in page and "mastoid_cavity" in page


def test_the_tool_keeps_every_margin_measured_independently(run):
    out, _ = run
    traj = np.load(out / "evaluate" / "trajectory.npz")
    metrics = json.loads((out / "evaluate" / "metrics.json").read_text())
    names = [str(n) for n in traj["fixture_names"]]
    fixture_set = load_fixture_set(
        PIPELINE.parent / "fixture_sets" / "mastoidectomy.toml", structures_dir=out / "structures"
    )
    assert names == fixture_set.names
    r = fixture_set.tool.burr_radius_mm
    tips = traj["tip_mm"]
    truth = {s.name: s for s in phantom_structures()}
    for k, spec in enumerate(fixture_set.fixtures):
        sign = 1.0 if spec.role == "keep_out" else -1.0
        mesh_path = out / "structures" / f"{spec.name}.ply"
        clearance = sign * _signed_distance(mesh_path, tips) - spec.margin_mm - r
        np.testing.assert_allclose(clearance, traj["clearance_mm"][:, k], atol=2e-3)  # float32 Open3D vs exact
        assert clearance.min() >= -TOLERANCE_MM, (spec.name, clearance.min())
        # Against the analytic surface the meshing error adds to it: at most the mesh's own
        # largest distance from the truth.
        mesh_error = np.abs(truth[spec.name].sdf(load_mesh(mesh_path).vertices)).max()
        true_clearance = sign * truth[spec.name].sdf(tips) - spec.margin_mm - r
        assert true_clearance.min() >= -(TOLERANCE_MM + mesh_error), (spec.name, true_clearance.min(), mesh_error)
    assert (traj["clearance_mm"].min(axis=1) <= 1.0).mean() >= 0.2
    for f in metrics["fixtures"]:
        if f.get("slow_zone_ticks"):
            assert f["slow_zone_max_speed_over_cap"] <= 1.1, f
    assert metrics["fail_safe_stops"] == 0


def test_a_pipeline_with_structures_needs_a_segmentation(tmp_path, phantom_path):
    proc = run_cli("run", PIPELINE, phantom_path, "-o", tmp_path / "out")
    assert proc.returncode == 2 and proc.stderr.strip().endswith("stage structures needs --segmentation")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def registered_run(run, tmp_path_factory):
    """The phantom run again with ``[registration] confidence = 0.99`` in its fixture set and
    1 s of simulation: every stage but evaluate is skipped (a copy of ``run``'s folder)."""
    out, _ = run
    base = tmp_path_factory.mktemp("registered")
    (base / "fixture_sets").mkdir()
    shipped = (PIPELINE.parent / "fixture_sets" / "mastoidectomy.toml").read_text()
    (base / "fixture_sets" / "mastoidectomy.toml").write_text(shipped + "\n[registration]\nconfidence = 0.99\n")
    pipeline = PIPELINE.read_text().replace("duration_s = 3.0", "duration_s = 1.0")
    assert pipeline != PIPELINE.read_text()
    (base / "mastoidectomy.toml").write_text(pipeline)
    shutil.copytree(out, base / "out")
    args = ["run", base / "mastoidectomy.toml", ROOT / "data" / "phantom_head.nii.gz", "--segmentation", SEGMENTATION]
    report = json.loads(run_cli(*args, "-o", base / "out", "--json", check=True).stdout)
    return base / "out", report


def test_a_pipeline_inflates_the_set_for_its_own_registration(registered_run):
    out, report = registered_run
    assert [report[s]["status"] for s in ("segment", "structures", "build", "register")] == ["skipped"] * 4
    assert report["evaluate"]["status"] == "ran"
    metrics = json.loads((out / "evaluate" / "metrics.json").read_text())
    reg = metrics["registration"]
    assert reg["file"] == str((out / "register" / "T_mesh_from_points.json").resolve())
    recorded = json.loads((out / "register" / "T_mesh_from_points.json").read_text())["covariance"]
    assert not reg["fallback_used"] and reg["method"] == recorded["method"]
    summary = {s["name"]: s for s in reg["structures"]}
    assert all(0.0 < s["least_mm"] <= s["mean_mm"] <= s["largest_mm"] for s in summary.values())
    # The clearance the controller kept is beyond the inflated margin: the plain one
    # (Open3D) less the closest feature's inflation, within that structure's range.
    traj = np.load(out / "evaluate" / "trajectory.npz")
    fixture_set = load_fixture_set(
        PIPELINE.parent / "fixture_sets" / "mastoidectomy.toml", structures_dir=out / "structures"
    )
    r, tips = fixture_set.tool.burr_radius_mm, traj["tip_mm"]
    truth = load_json(out / "register" / "scan" / "points.truth.json")
    # The tip in the true structures' frame: where the registration put them is off by
    # the simulated scan's error (T_true_from_registered).
    E = truth @ np.linalg.inv(load_json(out / "register" / "T_mesh_from_points.json"))
    tips_true = tips @ E[:3, :3].T + E[:3, 3]
    for k, spec in enumerate(fixture_set.fixtures):
        sign = 1.0 if spec.role == "keep_out" else -1.0
        mesh_path = out / "structures" / f"{spec.name}.ply"
        plain = sign * _signed_distance(mesh_path, tips) - spec.margin_mm - r
        s = summary[spec.name]
        # Where the closest feature differs between the two, only the range holds.
        inflation = plain - traj["clearance_mm"][:, k]
        assert inflation.min() >= s["least_mm"] - 2e-3 and inflation.max() <= s["largest_row_mm"] + 2e-3, spec.name
        assert traj["clearance_mm"][:, k].min() >= -TOLERANCE_MM, spec.name
        true_plain = sign * _signed_distance(mesh_path, tips_true) - spec.margin_mm - r
        np.testing.assert_allclose(true_plain, traj["clearance_true_mm"][:, k], atol=2e-3)
        assert metrics["fixtures"][k]["min_clearance_true_mm"] == pytest.approx(true_plain.min(), abs=2e-3)
    assert metrics["registration_error"]["trials"] == 1


def test_the_report_shows_margin_and_inflation_per_structure(registered_run, tmp_path):
    """The report's table lists per structure margin + inflation; the 3D view colours each
    guarded structure by k sigma_n at its displayed vertices (checked against sampled
    registration errors), one colour bar in mm; the page renders in headless Chromium."""
    from test_report import _chromium, open_in_chromium

    from ctfix.pipeline.view3d import SIGMA, build_figure, vertex_normals

    out, _ = registered_run
    page = (out / "report.html").read_text()
    reg = json.loads((out / "evaluate" / "metrics.json").read_text())["registration"]
    assert "<h3>registration: structures</h3>" in page
    for s in reg["structures"]:
        assert f"<td>{s['name']}</td><td>{s['margin_mm']:.4g}</td><td>{s['least_mm']:.4g}</td>" in page
    figure, layers = build_figure(out)
    coloured = {t["name"]: t for t in figure["data"] if "intensity" in t}
    assert set(coloured) == {s["name"] for s in reg["structures"]}
    assert sum(t["showscale"] for t in coloured.values()) == 1 and all("color" not in t for t in coloured.values())
    S, about = np.array(reg["covariance"]["matrix"]), np.array(reg["covariance"]["about_mm"])
    wv = np.random.default_rng(0).multivariate_normal(np.zeros(6), S, size=20_000)  # (w, v) samples
    for s in reg["structures"]:
        t = coloured[s["name"]]
        v = np.column_stack([t["x"], t["y"], t["z"]]).astype(float)
        f = np.column_stack([t["i"], t["j"], t["k"]])
        rows = np.random.default_rng(1).choice(len(v), 40, replace=False)
        n = vertex_normals(v, f)[rows]
        # The displacement w x (x - c) + v along n, per sample: its spread is sigma_n.
        along = np.einsum("sj,nj->sn", wv[:, :3], np.cross(v[rows] - about, n)) + wv[:, 3:] @ n.T
        np.testing.assert_allclose(t["intensity"][rows], reg["k"] * along.std(axis=0), rtol=0.03)
        assert t["intensity"].max() <= s["largest_row_mm"] + 1e-6  # the rows' bound covers every direction
    assert any(name.startswith(f"facial_nerve margin + burr + {SIGMA}") for name in layers)
    if _chromium() is None:
        pytest.skip("Debian's chromium is not installed")
    seen = open_in_chromium((out / "report.html").resolve(), tmp_path / "profile", tmp_path / "view3d.png")
    assert not seen["console"] and seen["webgl"] and seen["layers"] == layers, seen["console"]
