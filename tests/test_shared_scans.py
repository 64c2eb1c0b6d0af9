"""Real scans from ../shared/data: watertight manifold meshes of plausible size, and the
default pipeline end to end."""

import json

import pytest
from conftest import ROOT, built_once, run_cli

from ctfix.mesh import load_mesh
from ctfix.mesh.topology import is_closed_manifold


def _assert_watertight_mesh(out, min_cm3, max_cm3, min_reduction):
    mesh = load_mesh(out / "bone.stl")
    assert is_closed_manifold(mesh)
    m = json.loads((out / "manifest.json").read_text())["metrics"]["mesh"]
    assert m["watertight"] and m["manifold"]
    assert min_cm3 <= m["volume_mm3"] / 1000 <= max_cm3, m["volume_mm3"]
    assert m["hausdorff_mm"] <= 0.2 + 1e-9 or m["faces"] < m["faces_raw"]
    # No face crosses another: head_ct had 18 crossing pairs from smoothing, the DICOM
    # phantom 3 from decimation.
    assert m["self_intersecting_pairs"] == 0
    # Quadric decimation pinches thin bone into non-manifold edges and collapses its small
    # tunnels past the bound; the faces around each such place are kept (ctfix.ct.repair).
    assert m["reduction"] >= min_reduction, m["reduction"]


@pytest.mark.parametrize(
    "name, options, min_cm3, max_cm3, min_reduction",
    [
        # Lumbar spine, pelvis, femoral heads: at 3 mm voxels no decimation holds 0.2 mm.
        ("pelvis_ct.nii.gz", [], 250, 4000, 0.0),
        # The skull-like shell of the head phantom, 889,876 raw faces (its default bound's
        # result is in docs/benchmarks.md, real scans): one decimation, to 180,000 faces, pinches,
        # tears and folds it in some 250 places, which three rounds repair.
        ("phantom_head_dicom", ["--target-faces", "180000"], 50, 2000, 0.78),
    ],
)
def test_real_scan_gives_watertight_mesh(shared_data, tmp_path, name, options, min_cm3, max_cm3, min_reduction):
    out = tmp_path / "out"
    run_cli("segment", shared_data / "ct" / name, "-o", out, "--quiet", *options, check=True)
    _assert_watertight_mesh(out, min_cm3, max_cm3, min_reduction)


@pytest.fixture(scope="module")
def head_ct_run(shared_data, tmp_path_factory):
    """The default pipeline on head_ct, once per session (its segment stage is ``ctfix
    segment`` with the default options)."""

    def build(folder):
        args = ["run", ROOT / "pipelines" / "default.toml", shared_data / "ct" / "head_ct.nii.gz", "-o", folder]
        run_cli(*args, "--set", "evaluate.duration_s=0.5", "-q", check=True)

    return built_once(tmp_path_factory, "head_ct_run", build)


def test_head_ct_gives_watertight_mesh(head_ct_run):
    _assert_watertight_mesh(head_ct_run / "segment", 150, 1500, 0.45)  # adult skull and facial bones


def test_default_pipeline_runs_to_the_end_on_the_real_head_ct(head_ct_run):
    # Its simulated scan (seed 0, 30 degrees) left plain ICP 13 degrees off; the
    # restarts of a failed local answer register it.
    reg = json.loads((head_ct_run / "register" / "manifest.json").read_text())["metrics"]
    assert reg["passed"], reg["reasons"]
    metrics = json.loads((head_ct_run / "evaluate" / "metrics.json").read_text())
    assert metrics["registration_error_mm_at_tip"] < 0.5
    assert metrics["penetration_true_mm"]["max"] < 0.5


def test_unsmoothed_mesh_keeps_the_fixture_working_on_the_real_head_ct(shared_data, tmp_path):
    # temporal_bone: no smoothing. Faces turned over by refinement used to fold the
    # surface; at a fold the tip, outside, read -0.5 mm and the fixture held for 1,185
    # of 3,000 ticks of the slide simulation.
    out = tmp_path / "run"
    run_cli(
        "run",
        ROOT / "pipelines" / "temporal_bone.toml",
        shared_data / "ct" / "head_ct.nii.gz",
        "-o",
        out,
        "-q",
        check=True,
    )
    metrics = json.loads((out / "evaluate" / "metrics.json").read_text())
    assert metrics["fail_safe_stops"] == 0
    assert metrics["penetration_mm"]["max"] < 0.05
    # 1,267 pairs of faces still crossed after the turned-over faces were sent back.
    mesh = json.loads((out / "segment" / "manifest.json").read_text())["metrics"]["mesh"]
    assert mesh["self_intersecting_pairs"] == 0
