"""ctfix build, query and simulate from the command line."""

import json

import numpy as np
import trimesh
from conftest import run_cli


def test_build_query_simulate(tmp_path, segmented_phantom):
    out, _ = segmented_phantom
    tree = tmp_path / "tree.npz"
    proc = run_cli("build", out / "bone.ply", "-o", tree, "--json", check=True)
    report = json.loads(proc.stdout)
    assert report["watertight"] and report["nodes"] > 0 and report["depth"] > 0
    proc = run_cli("query", tree, out / "bone.ply", "0", "0", "80", "--radius", "6", "--json", check=True)
    q = json.loads(proc.stdout)
    assert q["closest"]["distance_mm"] > 0
    # From the closest point itself every feature within 6 mm is listed, the nearest at 0.
    x, y, z = (f"{v:.9f}" for v in q["closest"]["point_mm"])
    near = json.loads(run_cli("query", tree, out / "bone.ply", x, y, z, "--radius", "6", "--json", check=True).stdout)
    distances = [f["distance_mm"] for f in near["features_within"]]
    assert len(distances) > 3 and max(distances) <= 6.0 + 1e-9 and min(distances) < 1e-6
    assert len({(f["feature"], f["id"]) for f in near["features_within"]}) == len(distances)  # each once
    proc = run_cli("query", tree, out / "bone.stl", "0", "0", "80")  # STL merges vertices in another order
    assert proc.returncode != 0 and "built for mesh" in proc.stderr
    sim = tmp_path / "sim"
    proc = run_cli(
        "simulate",
        tree,
        "-o",
        sim,
        "--scenario",
        "slide",
        "--duration",
        "0.5",
        "--tool-radius",
        "0.5",
        "--quiet",
        check=True,
    )
    data = np.load(sim / "trajectory.npz")
    for key in ("t", "q", "tip_mm", "mode", "active_rows", "tick_us"):
        assert key in data.files
    assert data["q"].shape == (500, 5) and data["tip_mm"].shape == (500, 3)
    metrics = json.loads((sim / "metrics.json").read_text())
    assert metrics["penetration_mm"]["max"] <= 0.05
    for key in ("median", "p99", "max"):
        assert metrics["tick_us"][key] > 0
    for name in ("distance.png", "ticks.png", "path.png"):
        assert (sim / name).stat().st_size > 1000


def test_simulate_bad_inputs(tmp_path, segmented_phantom):
    out, _ = segmented_phantom
    for args, needle in ((["--scenario", "dance"], "--scenario"), (["--solver", "magic"], "--solver")):
        proc = run_cli("simulate", out / "bone.ply", "-o", tmp_path / "s", *args)
        assert proc.returncode != 0 and needle in proc.stderr and "Traceback" not in proc.stderr
        assert not (tmp_path / "s").exists()
    proc = run_cli("simulate", tmp_path / "missing.npz", "-o", tmp_path / "s")
    assert proc.returncode != 0 and "missing.npz" in proc.stderr
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    sphere.invert()  # inside out, as another tool might export it
    sphere.export(tmp_path / "inverted.stl")
    proc = run_cli("build", tmp_path / "inverted.stl", "-o", tmp_path / "t.npz", "--json")
    assert proc.returncode == 0 and json.loads(proc.stdout)["inside_out"]
    proc = run_cli("simulate", tmp_path / "inverted.stl", "-o", tmp_path / "s")
    assert proc.returncode != 0 and "inverted.stl: mesh is inside out" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "s").exists()
