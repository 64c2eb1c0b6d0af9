"""The shaft held off a decimated copy of each structure (ctfix.structures.proxy):
the copy's distance bound against dense samples measured by the covariance tree (not
Open3D, which the bound uses), the shaft kept clear of the true meshes by Open3D, and
the compiled tick against the Python reference with proxies."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from conftest import ROOT, run_cli
from open3d_oracle import open3d_shaft_clearance
from test_compiled_tick import AGREE, lockstep
from test_fixture_set import SCENE_TOML, build_scene
from test_shaft import TOLERANCE_MM

import ctfix.runtime.virtual_fixtures.set as fixture_set_module
from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh, load_mesh, save_mesh
from ctfix.mesh.sampling import surface_samples
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.run import SimConfig
from ctfix.sim.scenarios import make_set_scenario
from ctfix.sim.set_run import simulate_set
from ctfix.structures import run_structures
from ctfix.structures.meshing import MeshParams
from ctfix.structures.proxy import COVER_FRACTION, distance_bound_mm, shaft_proxy

SEG = ROOT / "data" / "phantom_head_structures.seg.nrrd"

# The nerve and the tube held off proxies; 0.2 mm, since the capsules' long slivers need
# many nodes for a bound.
PROXY_TOML = SCENE_TOML.replace("margin_mm = 1.0\n", "margin_mm = 1.0\nshaft_proxy_mm = 0.2\n").replace(
    'mesh = "extra/tube.stl"\nrole = "keep_out"\n', 'mesh = "extra/tube.stl"\nrole = "keep_out"\nshaft_proxy_mm = 0.2\n'
)


@pytest.fixture(scope="module")
def proxy_scene(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("proxy_scene"), PROXY_TOML)


def _bumpy_ball(seed: int) -> Mesh:
    m = trimesh.creation.icosphere(subdivisions=5, radius=8.0)
    v = np.asarray(m.vertices, float)
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(4, 3))
    bumps = sum(0.4 * np.sin(v @ kk) for kk in k)
    return Mesh(v * (1.0 + 0.05 * bumps / 8.0)[:, None], np.asarray(m.faces))


def _distances(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    return CovarianceTree.build(mesh).closest_points(points)["distance"]


@pytest.mark.parametrize("seed", [0, 1])
def test_every_point_of_the_surface_lies_within_the_bound_of_its_proxy(seed):
    surface = _bumpy_ball(seed)
    proxy, bound = shaft_proxy(surface, 0.1)
    assert proxy.n_faces < 0.5 * surface.n_faces and bound > 0
    d = _distances(surface_samples(surface, 300_000, seed=seed + 10), proxy)
    assert d.max() <= bound
    # A bound, not a guess: within the grid's covering radius of what the samples see.
    assert bound <= d.max() + COVER_FRACTION * 0.1 + 0.01


def test_the_bound_of_a_shifted_copy_is_the_shift():
    m = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    surface = Mesh(np.asarray(m.vertices, float), np.asarray(m.faces))
    shifted = Mesh(surface.vertices + [0.3, 0.0, 0.0], surface.faces)
    bound = distance_bound_mm(surface, shifted, 0.02)
    assert 0.3 - 1e-9 <= bound <= 0.3 + 0.02 + 1e-3
    assert _distances(surface_samples(surface, 100_000), shifted).max() <= bound


def test_the_lever_keeps_the_shaft_off_the_true_meshes_with_proxies(proxy_scene):
    fs, meshes = proxy_scene
    proxies = dict(zip(fs.names, fs.shaft_proxies))
    assert proxies["cavity"] is None and proxies["stapes"] is None  # a keep-in region; none asked for
    for name in ("nerve", "tube"):
        tree, bound = proxies[name]
        assert tree.topology.n_faces < fs.trees[fs.names.index(name)].topology.n_faces and 0 < bound < 0.3
    res = simulate_set(fs, SimConfig(scenario="lever", duration_s=1.5, seed=2))
    assert res.metrics["fail_safe_stops"] == 0
    nearest = np.inf
    for spec, sign in zip(fs.fixtures, fs.signs):
        if sign < 0:
            continue
        mesh = meshes[{"stapes": "ball"}.get(spec.name, spec.name)]
        offset = fs.tool.shaft_radius_mm + spec.margin_mm
        clearance = open3d_shaft_clearance(mesh.vertices, mesh.faces, res.tip_mm, res.shaft_end_mm, offset)
        assert clearance.min() >= -TOLERANCE_MM, (spec.name, clearance.min())
        nearest = min(nearest, clearance.min())
    assert nearest <= 1.0  # the lever does bring the shaft to a structure
    # The simulation's own exact check of the shaft, on the fixtures' meshes.
    assert res.metrics["shaft"]["min_clearance_mm"] >= -1e-9


def test_the_compiled_tick_agrees_with_proxies(proxy_scene):
    fs = proxy_scene[0]
    control = fs.control_config(ControlConfig())
    for lever in (False, True):
        sc = make_set_scenario(fs, 3.0, np.random.default_rng(2), tool=control.tool, lever=lever)
        worst, seen = lockstep(lambda T: fs.mesh_fixtures(T), sc, control, 2500)
        assert "fixture" in seen and worst <= AGREE, (lever, seen)


def test_a_proxy_for_a_keep_in_region_is_refused(tmp_path):
    text = SCENE_TOML.replace('role = "keep_in"\n', 'role = "keep_in"\nshaft_proxy_mm = 0.1\n')
    with pytest.raises(InputError, match="fixture cavity: shaft_proxy_mm is for keep-out fixtures"):
        build_scene(tmp_path, text)


def test_a_proxy_tolerance_out_of_range_is_refused(tmp_path):
    text = PROXY_TOML.replace("shaft_proxy_mm = 0.2", "shaft_proxy_mm = 5.0", 1)
    with pytest.raises(InputError, match="shaft_proxy_mm"):
        build_scene(tmp_path, text)


# A structures folder with the sinus's proxy stored (ctfix structures --shaft-proxy-mm), and
# a set holding the shaft off it.
STORED_TOML = """\
structures = "s"

[tool]
burr_radius_mm = 0.5
shaft_radius_mm = 0.6
shaft_length_mm = 60.0

[[fixture]]
structure = "facial_nerve"
role = "keep_out"
margin_mm = 0.5

[[fixture]]
structure = "sigmoid_sinus"
role = "keep_out"
margin_mm = 0.5
shaft_proxy_mm = 0.2
"""


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    folder = tmp_path_factory.mktemp("stored")
    record = run_structures(
        SEG,
        folder / "s",
        ["facial_nerve", "sigmoid_sinus"],
        params=MeshParams(smoothing_iterations=2),
        shaft_proxy_mm=0.2,
        shaft_proxy_select=["sigmoid_sinus"],
    )
    (folder / "set.toml").write_text(STORED_TOML)
    return folder, {r["name"]: r for r in record["structures"]}


def test_a_set_loads_the_proxy_ctfix_structures_stored(stored, monkeypatch):
    folder, records = stored
    assert "shaft_proxy" not in records["facial_nerve"]  # not selected
    entry = records["sigmoid_sinus"]["shaft_proxy"]
    assert entry["tolerance_mm"] == 0.2 and entry["faces"] < 0.5 * records["sigmoid_sinus"]["faces"]
    surface = load_mesh(folder / "s" / records["sigmoid_sinus"]["ply"])
    proxy = load_mesh(folder / "s" / entry["ply"])
    # The recorded bound is the stored file's (its vertices rounded as PLY stores them),
    # and it holds on dense samples measured by the covariance tree.
    assert distance_bound_mm(surface, proxy, COVER_FRACTION * 0.2) == entry["bound_mm"]
    assert _distances(surface_samples(surface, 200_000, seed=3), proxy).max() <= entry["bound_mm"]

    def no_build(*args):
        raise AssertionError("the stored proxy was built again")

    monkeypatch.setattr(fixture_set_module, "shaft_proxy", no_build)
    fs = load_fixture_set(folder / "set.toml")
    tree, bound = fs.shaft_proxies[1]
    assert fs.shaft_proxies[0] is None and bound == entry["bound_mm"]
    np.testing.assert_array_equal(tree.mesh.faces, proxy.faces)
    # Another tolerance than the stored one is built as the set loads.
    monkeypatch.undo()
    (folder / "other.toml").write_text(STORED_TOML.replace("shaft_proxy_mm = 0.2", "shaft_proxy_mm = 0.3"))
    other = load_fixture_set(folder / "other.toml").shaft_proxies[1]
    assert other is not None and other[0].topology.n_faces <= tree.topology.n_faces


def test_an_edited_stored_proxy_is_refused(stored, tmp_path):
    folder, records = stored
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    name = records["sigmoid_sinus"]["shaft_proxy"]["ply"]
    proxy = load_mesh(copy / "s" / name)
    save_mesh(Mesh(proxy.vertices * 0.9, proxy.faces), copy / "s" / name)
    with pytest.raises(InputError, match="not the shaft proxy .* records for 'sigmoid_sinus'.*SHA-256 differs"):
        load_fixture_set(copy / "set.toml")


def _edit_proxy_records(folder, edit) -> None:
    index = folder / "s" / "structures.json"
    record = json.loads(index.read_text())
    edit({r["name"]: r for r in record["structures"]})
    index.write_text(json.dumps(record))


@pytest.mark.parametrize(
    "edit, needle",
    [
        # The nerve's record naming the sinus's proxy (its file and SHA-256 intact).
        (
            lambda r: r["facial_nerve"].update(shaft_proxy=dict(r["sigmoid_sinus"]["shaft_proxy"])),
            "a vertex of the structure lies .* mm from it, beyond the recorded bound .*not this structure's proxy",
        ),
        (lambda r: r["sigmoid_sinus"]["shaft_proxy"].update(bound_mm=1e-6), "beyond the recorded bound 1e-06 mm"),
        (lambda r: r["sigmoid_sinus"]["shaft_proxy"].update(bound_mm=1e9), "more than 2 x its tolerance 0.2 mm"),
    ],
)
def test_a_stored_proxy_that_is_not_the_structures_is_refused(stored, tmp_path, edit, needle):
    folder, _ = stored
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    _edit_proxy_records(copy, edit)
    both = STORED_TOML.replace("margin_mm = 0.5\n\n[[fixture]]", "margin_mm = 0.5\nshaft_proxy_mm = 0.2\n\n[[fixture]]")
    (copy / "set.toml").write_text(both)
    with pytest.raises(InputError, match=needle):
        load_fixture_set(copy / "set.toml")


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--shaft-proxy-select", "sigmoid_sinus"], "shaft_proxy_select needs shaft_proxy_mm"),
        (["--shaft-proxy-mm", "0.2", "--shaft-proxy-select", "stapes"], "shaft proxies asked for stapes"),
        (["--shaft-proxy-mm", "2"], "shaft-proxy-mm"),
    ],
)
def test_ctfix_structures_refuses_bad_proxy_options(tmp_path, extra, needle):
    out = tmp_path / "out"
    proc = run_cli("structures", SEG, "-o", out, "--select", "sigmoid_sinus", *extra)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode != 0 and len(lines) == 1 and needle in lines[0], proc.stderr
    assert not out.exists()
