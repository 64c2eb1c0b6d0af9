"""CT chain on the synthetic phantom: accuracy against the analytic bone surface."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from ctfix.ct.deviation import surface_deviation
from ctfix.ct.ingest import read_volume
from ctfix.ct.phantom import PhantomParams, synthesize, true_surface_mesh
from ctfix.mesh import load_mesh
from ctfix.mesh.topology import is_closed_manifold


def test_bundled_phantom_is_what_the_generator_makes(phantom_path):
    bundled = read_volume(phantom_path)
    fresh = synthesize(PhantomParams())
    assert np.array_equal(bundled.hu, fresh.hu)
    np.testing.assert_allclose(bundled.affine, fresh.affine, atol=1e-5)
    assert phantom_path.stat().st_size < 2 * 2**20


def test_phantom_has_realistic_tissue_values():
    v = synthesize()
    assert v.hu.dtype == np.int16
    assert not np.allclose(v.affine[:3, :3] / v.spacing_mm, np.eye(3))  # non-identity direction
    assert len(set(np.round(v.spacing_mm, 3))) > 1  # anisotropic
    air = v.hu[0, :5, :5]
    assert abs(air.mean() + 1000) < 15 and 10 < air.std() < 30
    assert v.hu.max() > 1200


def test_segment_mesh_matches_true_surface(segmented_phantom):
    out, _ = segmented_phantom
    mesh = load_mesh(out / "bone.stl")
    assert is_closed_manifold(mesh)
    dev = surface_deviation(mesh, true_surface_mesh(PhantomParams()))
    # Targets of the CT chain on the phantom: mean <= 0.25 mm, 95th percentile <= 0.5 mm.
    for side in ("to_reference", "from_reference"):
        assert dev[side]["mean_mm"] <= 0.25, dev
        assert dev[side]["p95_mm"] <= 0.5, dev


def test_segment_outputs_and_manifest(segmented_phantom, phantom_path):
    out, _ = segmented_phantom
    for name in (
        "bone.stl",
        "bone.ply",
        "mask.nii.gz",
        "manifest.json",
        "qa/axial.png",
        "qa/coronal.png",
        "qa/sagittal.png",
    ):
        assert (out / name).is_file(), name
    m = json.loads((out / "manifest.json").read_text())
    assert m["frame"] == {"coordinates": "LPS", "units": "mm"}
    assert len(m["inputs"]["ct"]["sha256"]) == 64
    mesh = m["metrics"]["mesh"]
    assert mesh["watertight"] and mesh["manifold"]
    assert mesh["reduction"] >= 0.9
    assert mesh["hausdorff_mm"] <= 0.2
    assert mesh["components"] == 2 and mesh["genus"] == -1  # outer table and the cranial cavity
    assert mesh["volume_mm3"] > 0
    assert {"ingest", "segment", "surface", "repair"} <= set(m["timings_s"])
    assert "numpy" in m["versions"]
    # The manifest hashes the mesh as the PLY holds it; the STL holds the same triangles.
    ply, stl = load_mesh(out / "bone.ply"), load_mesh(out / "bone.stl")
    assert ply.sha256() == m["outputs"]["mesh_sha256"]
    tri_ply = np.sort(np.sort(ply.vertices[ply.faces].reshape(-1, 9), axis=1), axis=0)
    tri_stl = np.sort(np.sort(stl.vertices[stl.faces].reshape(-1, 9), axis=1), axis=0)
    np.testing.assert_array_equal(tri_ply, tri_stl)


def test_mask_keeps_the_volume_geometry(segmented_phantom, phantom_path):
    out, _ = segmented_phantom
    from ctfix.volume import read_mask

    src, mask = sitk.ReadImage(str(phantom_path)), sitk.ReadImage(str(out / "mask.nii.gz"))
    loaded = read_mask(out / "mask.nii.gz")
    np.testing.assert_allclose(loaded.affine, read_volume(phantom_path).affine, atol=1e-4)
    assert loaded.data.dtype == bool and loaded.data.any()
    assert src.GetSize() == mask.GetSize()
    np.testing.assert_allclose(src.GetSpacing(), mask.GetSpacing(), atol=1e-6)
    np.testing.assert_allclose(src.GetOrigin(), mask.GetOrigin(), atol=1e-4)
    np.testing.assert_allclose(src.GetDirection(), mask.GetDirection(), atol=1e-6)


def test_mesh_vertices_are_in_patient_mm(segmented_phantom):
    out, _ = segmented_phantom
    mesh = load_mesh(out / "bone.stl")
    center = np.asarray(PhantomParams().center_lps_mm)
    r = np.linalg.norm(mesh.vertices - center, axis=1)
    assert 25 < r.min() and r.max() < 80  # the 0.8-scale skull, around its LPS centre


@pytest.mark.parametrize("target", [2000])
def test_target_faces(tmp_path, phantom_path, target):
    from conftest import run_cli

    run_cli("segment", phantom_path, "-o", tmp_path / "o", "--target-faces", target, "--quiet", check=True)
    m = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert abs(m["metrics"]["mesh"]["faces"] - target) <= 0.05 * target
    assert m["metrics"]["mesh"]["watertight"]
