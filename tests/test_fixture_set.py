"""Fixture sets: TOML parsing and refusals, several fixtures at once, exact margins, slow zones.

Every distance is measured again outside ctfix: Open3D's RaycastingScene on the meshes
and the analytic surfaces (spheres, capsules, boxes) they were made from.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from open3d_oracle import open3d_signed_distance

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh
from ctfix.runtime.control import ControlConfig, FixtureController
from ctfix.runtime.robot import MarkI
from ctfix.runtime.virtual_fixtures.mesh import MeshFixtures
from ctfix.runtime.virtual_fixtures.set import deepest_point, load_fixture_set
from ctfix.sim.run import SimConfig, write_outputs
from ctfix.sim.scenarios import Scenario, Segment
from ctfix.sim.set_run import simulate_set

TOLERANCE_MM = 0.05  # clearance may never fall below minus this
V_MAX = ControlConfig().v_max_mm_s
DT = ControlConfig().dt

# The scene: a box-shaped keep-in cavity holding a nerve (capsule along y), a ball and a
# thin tube (capsule along x), all keep-out.
BOX_MM = np.array([36.0, 36.0, 28.0])
NERVE = {"a": np.array([4.0, -8.0, -4.0]), "b": np.array([4.0, 8.0, -4.0]), "radius": 1.5}
BALL = {"centre": np.array([-7.0, -5.0, 3.0]), "radius": 3.0}
TUBE = {"a": np.array([-8.0, 8.0, 4.0]), "b": np.array([8.0, 8.0, 4.0]), "radius": 1.0}
BURR_MM = 1.0
SCENE_TOML = """
structures = "structures"
[tool]
burr_radius_mm = 1.0
shaft_radius_mm = 2.0
shaft_length_mm = 60.0
[[fixture]]
structure = "cavity"
role = "keep_in"
margin_mm = 0.5
[[fixture]]
structure = "nerve"
role = "keep_out"
margin_mm = 1.0
slow_zone_mm = 3.0
slow_speed_mm_s = 5.0
[[fixture]]
structure = "ball"
role = "keep_out"
margin_mm = 0.5
name = "stapes"
[[fixture]]
mesh = "extra/tube.stl"
role = "keep_out"
margin_mm = 0.75
"""


def capsule(a, b, radius) -> trimesh.Trimesh:
    """A closed capsule from ``a`` to ``b`` (trimesh builds it along z, centred)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    m = trimesh.creation.capsule(height=float(np.linalg.norm(b - a)), radius=radius, count=[32, 32])
    axis = (b - a) / np.linalg.norm(b - a)
    m.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis))
    m.apply_translation((a + b) / 2)
    return m


def scene_meshes() -> dict:
    ball = trimesh.creation.icosphere(subdivisions=4, radius=BALL["radius"])
    ball.apply_translation(BALL["centre"])
    return {
        "cavity": trimesh.creation.box(extents=BOX_MM),
        "nerve": capsule(NERVE["a"], NERVE["b"], NERVE["radius"]),
        "ball": ball,
        "tube": capsule(TUBE["a"], TUBE["b"], TUBE["radius"]),
    }


def write_structures(folder: Path, meshes: dict) -> Path:
    """``<name>.ply`` per mesh and a ``structures.json`` naming them, as ``ctfix structures`` writes."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, m in meshes.items():
        m.export(folder / f"{name}.ply")
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": n} for n in meshes]}))
    return folder


def write_set(folder: Path, text: str, meshes: dict | None = None) -> Path:
    if meshes is not None:
        write_structures(folder / "structures", meshes)
    path = folder / "set.toml"
    path.write_text(text)
    return path


def build_scene(folder: Path, text: str = SCENE_TOML) -> tuple:
    """The scene's set (``text``) written into ``folder`` and loaded, and its meshes by name."""
    meshes = scene_meshes()
    tube = meshes.pop("tube")
    (folder / "extra").mkdir()
    tube.export(folder / "extra" / "tube.stl")
    path = write_set(folder, text, meshes)
    return load_fixture_set(path), {**meshes, "tube": tube}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return build_scene(tmp_path_factory.mktemp("scene"))


def segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def analytic_clearance(tips: np.ndarray) -> np.ndarray:
    """(K, 4) clearance of the burr from the true surfaces, in the set's fixture order."""
    half = BOX_MM / 2
    inside = (half - np.abs(tips)).min(axis=1)  # exact inside a box: the nearest wall
    return np.stack(
        [
            inside - BURR_MM - 0.5,
            segment_distance(tips, NERVE["a"], NERVE["b"]) - NERVE["radius"] - BURR_MM - 1.0,
            np.linalg.norm(tips - BALL["centre"], axis=1) - BALL["radius"] - BURR_MM - 0.5,
            segment_distance(tips, TUBE["a"], TUBE["b"]) - TUBE["radius"] - BURR_MM - 0.75,
        ],
        axis=1,
    )


def open3d_clearance(fixture_set, meshes: dict, tips: np.ndarray) -> np.ndarray:
    """(K, F) clearance measured by Open3D on the files the set was read from."""
    by_name = {"stapes": "ball"}
    cols = []
    for spec, sign, offset in zip(fixture_set.fixtures, fixture_set.signs, fixture_set.offsets_mm):
        mesh = meshes[by_name.get(spec.name, spec.name)]
        cols.append(sign * open3d_signed_distance(mesh.vertices, mesh.faces, tips) - offset)
    return np.stack(cols, axis=1)


# -- parsing and refusals -----------------------------------------------------------------
def test_a_set_reads_its_tool_fixtures_and_trees(scene):
    fs, meshes = scene
    assert fs.names == ["cavity", "nerve", "stapes", "tube"]
    assert [f.role for f in fs.fixtures] == ["keep_in", "keep_out", "keep_out", "keep_out"]
    assert (fs.tool.burr_radius_mm, fs.tool.shaft_radius_mm, fs.tool.shaft_length_mm) == (1.0, 2.0, 60.0)
    np.testing.assert_allclose(fs.offsets_mm, [1.5, 2.0, 1.5, 1.75])
    nerve = fs.fixtures[1]
    assert (nerve.slow_zone_mm, nerve.slow_speed_mm_s, nerve.structure) == (3.0, 5.0, "nerve")
    assert fs.fixtures[3].source.name == "tube.stl" and fs.fixtures[3].structure is None
    for tree, name in zip(fs.trees, ["cavity", "nerve", "ball", "tube"]):
        assert tree.watertight and tree.topology.n_faces == len(meshes[name].faces)
    # The packed trees answer as the meshes they were built from.
    p = np.array([[1.0, 2.0, 3.0], [-7.0, -5.0, 7.5], [4.0, 0.0, -1.0]])
    for tree, name in zip(fs.trees, ["cavity", "nerve", "ball", "tube"]):
        np.testing.assert_allclose(
            tree.closest_points(p)["signed_distance"],
            open3d_signed_distance(meshes[name].vertices, meshes[name].faces, p),
            atol=1e-4,
        )
    # Deepest point of the cavity: its centre region, 14 mm from the nearest wall.
    point, depth = fs.deepest_mm[0]
    assert depth == pytest.approx(14.0, abs=1.0) and np.all(np.abs(point) <= BOX_MM / 2 - depth + 1e-9)


def test_a_tree_file_is_loaded_not_rebuilt(tmp_path, monkeypatch):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    CovarianceTree.build(Mesh(ball.vertices, ball.faces)).save(tmp_path / "ball.npz")
    path = write_set(tmp_path, '[[fixture]]\nmesh = "ball.npz"\nrole = "keep_out"\nmargin_mm = 0.5\n')

    def no_build(*args, **kwargs):
        raise AssertionError("a tree file must be loaded, not built")

    monkeypatch.setattr(CovarianceTree, "build", no_build)
    fs = load_fixture_set(path)
    assert fs.names == ["ball"] and fs.trees[0].topology.n_faces == len(ball.faces)


def test_a_structures_record_may_name_its_mesh_file(tmp_path):
    folder = tmp_path / "structures"
    (folder / "meshes").mkdir(parents=True)
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).export(folder / "meshes" / "ball_lps.stl")
    records = [{"name": "ball", "mesh": "meshes/ball_lps.stl", "label": 4}]
    (folder / "structures.json").write_text(json.dumps({"structures": records}))
    text = 'structures = "structures"\n[[fixture]]\nstructure = "ball"\nrole = "keep_out"\nmargin_mm = 1.0\n'
    fs = load_fixture_set(write_set(tmp_path, text))
    assert fs.fixtures[0].source == folder / "meshes" / "ball_lps.stl" and fs.trees[0].watertight


MINIMAL = '[[fixture]]\nstructure = "ball"\nrole = "keep_out"\nmargin_mm = 1.0\n'
REFUSALS = [
    ("[[fixture]\nstructure = 1", "not a valid TOML file"),
    ('structures = "structures"\ncolour = "red"\n' + MINIMAL, "unknown key colour"),
    ('structures = "structures"\n[tool]\nburr_radius_mm = -1.0\n' + MINIMAL, "tool.burr_radius_mm = -1.0"),
    ('structures = "structures"\n[tool]\nshaft_length_mm = nan\n' + MINIMAL, "tool.shaft_length_mm must be a finite"),
    ('structures = "structures"\n[tool]\ntip = 2.0\n' + MINIMAL, "unknown key tool.tip"),
    ('structures = "structures"\n', "at least one [[fixture]]"),
    ('structures = "structures"\n' + MINIMAL + "colour = 1\n", "fixture ball: unknown key colour"),
    ('structures = "structures"\n' + MINIMAL.replace("1.0", '"wide"'), "fixture ball: margin_mm must be float"),
    ('structures = "structures"\n' + MINIMAL.replace("1.0", "-0.5"), "fixture ball: margin_mm = -0.5"),
    ('structures = "structures"\n' + MINIMAL.replace("1.0", "inf"), "fixture ball: margin_mm must be a finite"),
    ('structures = "structures"\n' + MINIMAL.replace("keep_out", "avoid"), "fixture ball: role must be one of"),
    ('structures = "structures"\n' + MINIMAL.replace('role = "keep_out"\n', ""), "fixture ball: role must be"),
    ('structures = "structures"\n' + MINIMAL.replace("margin_mm = 1.0\n", ""), "fixture ball: margin_mm must be"),
    ('structures = "structures"\n' + MINIMAL.replace('"ball"', '"bal"'), "no structure 'bal'"),
    ('structures = "structures"\n' + MINIMAL + 'mesh = "ball.stl"\n', "fixture ball: give exactly one of"),
    ('[[fixture]]\nmesh = "nowhere.stl"\nrole = "keep_in"\nmargin_mm = 1.0\n', "fixture nowhere: no such mesh file"),
    (MINIMAL, "fixture ball: structure 'ball' needs a structures folder"),
    ('structures = "elsewhere"\n' + MINIMAL, "no such structures folder"),
    ('structures = "structures"\n' + MINIMAL + MINIMAL, "fixture ball: the name is given to two fixtures"),
    ('structures = "structures"\n' + MINIMAL + "slow_zone_mm = 2.0\n", "fixture ball: slow_zone_mm > 0 and slow_spe"),
    ('structures = "structures"\n' + MINIMAL + "slow_speed_mm_s = 2.0\n", "fixture ball: slow_zone_mm > 0 and slow_sp"),
    ('structures = "structures"\n' + MINIMAL + "slow_zone_mm = 2.0\nslow_speed_mm_s = 0.0\n", "slow_speed_mm_s = 0.0"),
]


@pytest.mark.parametrize("text, message", REFUSALS)
def test_bad_sets_are_refused_in_one_sentence_before_any_work(tmp_path, monkeypatch, text, message):
    meshes = {"ball": trimesh.creation.icosphere(subdivisions=2, radius=3.0), "nerve": capsule([0, 0, 0], [5, 0, 0], 1)}
    path = write_set(tmp_path, text, meshes)

    def no_build(*args, **kwargs):
        raise AssertionError("a tree was built before the set was checked")

    monkeypatch.setattr(CovarianceTree, "build", no_build)
    with pytest.raises(InputError) as info:
        load_fixture_set(path)
    err = info.value
    assert Path(err.path) == path and message in err.message, err.message
    assert "\n" not in err.message and err.message.count(". ") == 0
    if "no structure" in message:
        assert "(there are: ball, nerve)" in err.message  # the names that exist


def test_meshes_no_fixture_can_guard_are_refused_naming_the_fixture(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    inverted = ball.copy()
    inverted.invert()
    holed = trimesh.Trimesh(ball.vertices, ball.faces[1:], process=False)
    text = '[[fixture]]\nmesh = "{}.ply"\nrole = "keep_out"\nmargin_mm = 0.5\n'
    for mesh, name, message in ((inverted, "inverted", "inside out"), (holed, "holed", "not watertight")):
        mesh.export(tmp_path / f"{name}.ply")
        path = write_set(tmp_path, text.format(name))
        with pytest.raises(InputError, match=f"fixture {name}: mesh is {message}"):
            load_fixture_set(path)


def test_a_keep_in_region_too_thin_for_the_tool_is_refused(tmp_path):
    slab = {"slab": trimesh.creation.box(extents=(30.0, 30.0, 2.0))}  # 1 mm from its mid-plane to a wall
    text = (
        'structures = "structures"\n[tool]\nburr_radius_mm = {}\n'
        '[[fixture]]\nstructure = "slab"\nrole = "keep_in"\nmargin_mm = {}\n'
    )
    path = write_set(tmp_path, text.format(0.75, 0.5), slab)  # needs 1.25 mm of room on each side
    with pytest.raises(InputError, match=r"fixture slab: the keep-in region is nowhere 2\.5 mm thick"):
        load_fixture_set(path)
    fs = load_fixture_set(write_set(tmp_path, text.format(0.5, 0.4)))  # 0.9 mm: room left
    point, depth = fs.deepest_mm[0]
    assert 0.9 <= depth <= 1.0 and abs(point[2]) <= 0.1
    # The same region as keep-out is not a question of room.
    load_fixture_set(write_set(tmp_path, text.format(0.75, 0.5).replace("keep_in", "keep_out")))


def test_deepest_point_bounds_the_inscribed_ball():
    ball = trimesh.creation.icosphere(subdivisions=4, radius=6.0).apply_translation([1.0, -2.0, 3.0])
    tree = CovarianceTree.build(Mesh(ball.vertices, ball.faces))
    point, depth, bound = deepest_point(tree)
    inscribed = -tree.closest_point([1.0, -2.0, 3.0]).signed_distance  # the centre, a little under 6 mm
    assert depth <= inscribed + 1e-9 and inscribed <= bound + 1e-9 and bound - depth < 2e-3
    np.testing.assert_allclose(point, [1.0, -2.0, 3.0], atol=0.01)
    # A box's deepest points form a plateau (y = 0): the search stops on its budget, still bounded.
    box = trimesh.creation.box(extents=(10.0, 6.0, 20.0))
    point, depth, bound = deepest_point(CovarianceTree.build(Mesh(box.vertices, box.faces)))
    assert depth <= 3.0 + 1e-12 <= bound and bound - depth < 0.05 and abs(point[1]) < 0.05


def test_starts_with_no_way_out_are_refused(tmp_path):
    meshes = {
        "left": trimesh.creation.icosphere(subdivisions=3, radius=3.0).apply_translation([-3.5, 0.0, 0.0]),
        "right": trimesh.creation.icosphere(subdivisions=3, radius=3.0).apply_translation([3.5, 0.0, 0.0]),
        "room": trimesh.creation.box(extents=(4.0, 4.0, 4.0)).apply_translation([0.0, 30.0, 0.0]),
        "shell": trimesh.creation.icosphere(subdivisions=3, radius=9.0).apply_translation([0.0, 30.0, 0.0]),
    }
    fixture = '[[fixture]]\nstructure = "{}"\nrole = "{}"\nmargin_mm = 1.0\n'
    pair = 'structures = "structures"\n' + fixture.format("left", "keep_out") + fixture.format("right", "keep_out")
    path = write_set(tmp_path, pair, meshes)
    # Between two balls 1 mm apart, inside both margins: their pushes oppose.
    with pytest.raises(InputError, match="fixtures left and right contradict at the start") as info:
        load_fixture_set(path, start_mm=[0.0, 0.0, 0.0])
    assert "180 deg apart" in info.value.message
    fs = load_fixture_set(path)
    fs.check_start([0.0, 0.0, 5.0])  # above the gap: clear
    fs.check_start([-3.5, 0.0, 3.6])  # inside one margin, the way out (up) is clear
    # Inside a room that lies wholly in a keep-out margin: leaving one enters the other.
    boxed = 'structures = "structures"\n' + fixture.format("room", "keep_in") + fixture.format("shell", "keep_out")
    with pytest.raises(InputError, match="fixture shell: the start .* mm inside its margin with no way out") as info:
        load_fixture_set(write_set(tmp_path, boxed), start_mm=[0.0, 30.0, 0.0])
    assert "leaving it enters the margin of room" in info.value.message


# -- the runtime ---------------------------------------------------------------------------
def test_random_pushes_keep_every_structure_clear(scene):
    fs, meshes = scene
    res = simulate_set(fs, SimConfig(duration_s=4.0, seed=3))
    m = res.metrics
    assert m["fail_safe_stops"] == 0
    tips = res.tip_mm
    measured = {"open3d": open3d_clearance(fs, meshes, tips), "analytic": analytic_clearance(tips)}
    for how, clearance in measured.items():
        assert clearance.min() >= -TOLERANCE_MM, (how, clearance.min(axis=0))
    # The set's own exact clearances agree with both.
    np.testing.assert_allclose(res.clearance_mm, measured["open3d"], atol=1e-4)
    np.testing.assert_allclose(res.clearance_mm, measured["analytic"], atol=0.02)  # facets: <= 0.013 mm sagitta
    near = (res.clearance_mm <= 1.0).any(axis=1)
    assert near.mean() >= 0.2, near.mean()  # the pushes do work the margins
    per = {f["name"]: f for f in m["fixtures"]}
    engaged = [name for name, f in per.items() if f["ticks_engaged"] > 0]
    assert len(engaged) >= 3, per
    assert m["min_clearance_mm"] == pytest.approx(res.clearance_mm.min())
    # The switch log says which structure engaged, and agrees with the engaged counts.
    logged = {s["name"] for s in res.fixture_switches if s["to_mode"] == "fixture"}
    assert logged == set(engaged)
    assert per["nerve"]["slow_zone_ticks"] > 0 and per["nerve"]["slow_zone_max_speed_over_cap"] <= 1.1


def test_outputs_carry_clearances_and_names(scene, tmp_path):
    fs, _ = scene
    res = simulate_set(fs, SimConfig(duration_s=0.5, seed=1))
    write_outputs(res, fs.meshes, tmp_path / "out")
    data = np.load(tmp_path / "out" / "trajectory.npz")
    assert data["clearance_mm"].shape == (500, 4) and list(data["fixture_names"]) == fs.names
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert [f["name"] for f in metrics["fixtures"]] == fs.names
    for f in metrics["fixtures"]:
        assert {"min_clearance_mm", "ticks_engaged", "ticks_near_margin"} <= set(f)
    assert "fixture_switches" in metrics and "slow_zone_max_speed_mm_s" in metrics["fixtures"][1]
    for name in ("distance.png", "ticks.png", "path.png"):
        assert (tmp_path / "out" / name).stat().st_size > 1000


def test_each_tick_reports_every_fixtures_clearance(scene):
    fs, _ = scene
    robot = MarkI()
    q = robot.home()
    start = np.array([4.0, 0.0, -1.0])  # above the nerve, inside its slow zone
    T_mesh_from_robot = np.eye(4)
    T_mesh_from_robot[:3, 3] = start - robot.tip(q)
    ctl = FixtureController(robot, [fs.mesh_fixtures(T_mesh_from_robot)], fs.control_config(ControlConfig()))
    assert ctl.fixture_names == fs.names
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(400):
        wrench = np.concatenate([rng.normal(0.0, 2.0, 3) - [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
        res = ctl.tick(q, ctl.desired_from_wrench(wrench))
        tip_mesh = T_mesh_from_robot[:3, :3] @ robot.tip(q) + T_mesh_from_robot[:3, 3]
        exact = fs.clearances_mm(tip_mesh)
        looked = np.isfinite(res.clearances_mm)
        np.testing.assert_allclose(res.clearances_mm[looked], exact[looked], atol=1e-9)
        assert res.clearance_mm == (res.clearances_mm.min() if looked.any() else np.inf)
        assert res.nearest_fixture == (int(np.argmin(res.clearances_mm)) if looked.any() else -1)
        assert not (res.engaged & ~looked).any()
        seen.update(np.flatnonzero(res.engaged))
        q = q + res.dq
    assert 1 in seen  # the nerve engaged


def test_far_fixtures_add_no_rows():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    trees = [CovarianceTree.build(Mesh(ball.vertices + [60.0 * k, 0.0, 0.0], ball.faces)) for k in range(4)]
    robot = MarkI()
    q = robot.home()
    T = np.eye(4)
    T[:3, 3] = np.array([0.0, 0.0, 3.4]) - robot.tip(q)  # 0.4 mm above the first ball
    group = MeshFixtures(trees, T, ["keep_out"] * 4, [0.0] * 4, names=list("abcd"))
    res = FixtureController(robot, [group]).tick(q, np.zeros(6))
    assert res.nearest_fixture == 0 and res.engaged.tolist() == [True, False, False, False]
    assert res.clearance_mm == pytest.approx(0.4, abs=0.02) and np.isinf(res.clearances_mm[1:]).all()


def _pusher(start, target, speed, duration, velocity=None):
    velocity = None if velocity is None else np.asarray(velocity, float)
    segment = Segment(duration, np.asarray(target, float), speed, velocity)
    return Scenario("push", np.asarray(start, float), np.zeros(3), [segment])


def single_ball_set(tmp_path, role="keep_out", margin=1.25, burr=0.5, extra="", radius=10.0):
    ball = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    text = (
        f'structures = "structures"\n[tool]\nburr_radius_mm = {burr}\n[[fixture]]\nstructure = "ball"\n'
        f'role = "{role}"\nmargin_mm = {margin}\n{extra}'
    )
    return load_fixture_set(write_set(tmp_path, text, {"ball": ball})), ball


def test_a_margin_is_exact_while_sliding_along_a_sphere(tmp_path):
    fs, ball = single_ball_set(tmp_path, margin=1.25, burr=0.5)
    R, offset = 10.0, 1.75
    # Start above the ball, pull below its top while the target slides sideways at 10 mm/s.
    res = simulate_set(
        fs,
        SimConfig(duration_s=2.0),
        scenario=_pusher([0.0, 0.0, R + offset + 2.0], [0.0, 0.0, R - 4.0], 15.0, 2.0, velocity=[10.0, 0.0, 0.0]),
    )
    d_mesh = open3d_signed_distance(ball.vertices, ball.faces, res.tip_mm)
    d_sphere = np.linalg.norm(res.tip_mm, axis=1)
    touching = np.flatnonzero(d_mesh - offset < 1e-3)
    contact = np.arange(touching[0], touching[-1] + 1)  # from first touch until it slides off the side
    assert len(contact) > 500
    slide = np.linalg.norm(np.diff(res.tip_mm[contact], axis=0), axis=1).sum()
    assert slide > 8.0  # it did slide
    np.testing.assert_allclose(d_mesh[contact], offset, atol=5e-3)  # r + m from the mesh, all along
    np.testing.assert_allclose(d_sphere[contact], R + offset, atol=0.01)  # and from the sphere it approximates


def test_keep_in_holds_the_whole_burr_inside_at_the_margin(tmp_path):
    half = np.array([10.0, 8.0, 6.0])
    box = {"room": trimesh.creation.box(extents=2 * half)}
    text = '[tool]\nburr_radius_mm = 1.5\n[[fixture]]\nstructure = "room"\nrole = "keep_in"\nmargin_mm = 0.5\n'
    fs = load_fixture_set(write_set(tmp_path, 'structures = "structures"\n' + text, box))
    inner = half - 2.0  # where the burr's centre may go
    for k, corner in enumerate(([1, 1, 1], [-1, 1, -1], [1, -1, 0], [0, 0, -1])):
        target = np.array(corner) * (half + 5.0)  # out through a wall, an edge or a corner
        res = simulate_set(fs, SimConfig(duration_s=1.0), scenario=_pusher([0.5, -0.5, 0.5], target, 40.0, 1.0))
        excess = np.abs(res.tip_mm) - inner  # > 0: the burr pokes past the margin
        assert excess.max() <= TOLERANCE_MM, (k, excess.max())
        assert excess.max() >= -1e-3  # it did reach the margin
        sd = open3d_signed_distance(box["room"].vertices, box["room"].faces, res.tip_mm)
        assert (-sd - 2.0).min() >= -TOLERANCE_MM
        # At the margin along the pushed walls: exact, not approximate.
        at_wall = np.abs(res.tip_mm[-1]) - inner
        pushed = np.array(corner) != 0
        np.testing.assert_allclose(at_wall[pushed], 0.0, atol=1e-3)


def test_slow_zone_caps_the_tip_speed(tmp_path):
    zone, slow = 3.0, 5.0
    extra = f"slow_zone_mm = {zone}\nslow_speed_mm_s = {slow}\n"
    fs, ball = single_ball_set(tmp_path, margin=1.0, burr=0.5, extra=extra, radius=5.0)
    offset = 1.5
    for target, velocity in (([0.0, 0.0, 0.0], None), ([0.0, 0.0, 0.0], [8.0, 0.0, 0.0])):
        start = [0.0, 0.0, 5.0 + offset + zone + 6.0]
        res = simulate_set(fs, SimConfig(duration_s=1.5), scenario=_pusher(start, target, 50.0, 1.5, velocity))
        tips = np.vstack([start, res.tip_mm])
        speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / DT
        before = open3d_signed_distance(ball.vertices, ball.faces, tips[:-1]) - offset  # clearance at each tick's start
        cap = slow + (V_MAX - slow) * np.clip(before, 0.0, None) / zone
        inside = before < zone
        assert inside.sum() > 300 and before.min() < 0.05  # it went in and reached the margin
        assert (speed[inside] / cap[inside]).max() <= 1.1
        assert speed[~inside].max() > 0.9 * V_MAX  # outside the zone the hand's speed is not capped
        assert (before >= -TOLERANCE_MM).all()
        # Near the margin it is slow; half way through the zone, at most half way up the ramp.
        assert speed[inside & (before < 0.1)].max() <= 1.1 * (slow + (V_MAX - slow) * 0.1 / zone)


def test_recovery_pushes_out_of_each_margin_no_faster_than_vmax(tmp_path):
    fs, ball = single_ball_set(tmp_path, margin=1.0, burr=0.5, radius=5.0)
    start = [0.0, 0.0, 5.0 + 1.5 - 1.0]  # 1 mm inside the margin, the way out is clear
    res = simulate_set(fs, SimConfig(duration_s=0.1), scenario=_pusher(start, start, 0.0, 0.1))
    tips = np.vstack([start, res.tip_mm])
    step = np.linalg.norm(np.diff(tips, axis=0), axis=1)
    assert step.max() <= V_MAX * DT * (1 + 1e-6)
    clearance = res.clearance_mm[:, 0]
    assert clearance[-1] >= -1e-9 and int(np.argmax(clearance >= -1e-9)) >= int(1.0 / (V_MAX * DT)) - 1
    # Keep-in: from just outside the room's margin, back in.
    fs, ball = single_ball_set(tmp_path, role="keep_in", margin=1.0, burr=0.5, radius=5.0)
    start = [0.0, 0.0, 5.0 - 1.5 + 0.5]
    res = simulate_set(fs, SimConfig(duration_s=0.1), scenario=_pusher(start, start, 0.0, 0.1))
    # On the faceted sphere the last push is below DAQP's primal tolerance (1e-6 mm).
    assert res.clearance_mm[0, 0] < 0 and res.clearance_mm[-1, 0] >= -1e-6
    assert np.linalg.norm(np.diff(res.tip_mm, axis=0), axis=1).max() <= V_MAX * DT * (1 + 1e-6)


def test_a_conflicting_tool_radius_is_refused(scene):
    fs, _ = scene
    with pytest.raises(ValueError, match="burr radius"):
        simulate_set(fs, SimConfig(duration_s=0.01), ControlConfig(tool_radius_mm=0.3))
