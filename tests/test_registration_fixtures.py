"""Fixture sets that carry the registration's uncertainty: margins inflated feature by
feature (ctfix.runtime.virtual_fixtures.inflation), the [registration] table's refusals,
and the runtime against the inflated margin, each against an independent oracle (dense
sampling, closed forms on a sphere)."""

import json

import numpy as np
import pytest
import trimesh
from scipy.stats import chi2

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh, save_mesh
from ctfix.register.transform import covariance_record, save_json
from ctfix.register.uncertainty import displacement_covariance, normal_sigma_mm
from ctfix.runtime.virtual_fixtures.inflation import SIMULTANEOUS, coverage_factor, error_rank, feature_inflations_mm
from ctfix.runtime.virtual_fixtures.set import load_fixture_set

RNG_COVARIANCE = np.random.default_rng(23)
# The chi-square bound, asked for by name (the default is per point).
SIMULTANEOUS_TABLE = '[registration]\nfile = "reg.json"\nstatistic = "simultaneous"\n'


def random_covariance(rng, rotation_rad=2e-3, translation_mm=0.3) -> np.ndarray:
    M = rng.normal(size=(6, 6)) * np.r_[[rotation_rad] * 3, [translation_mm] * 3][:, None]
    return M @ M.T


def sphere_tree(radius=10.0, subdivisions=2, centre=(0.0, 0.0, 0.0)) -> CovarianceTree:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return CovarianceTree.build(Mesh(np.asarray(s.vertices) + centre, np.asarray(s.faces)))


def test_feature_inflation_bounds_sigma_over_every_feature():
    """Dense barycentric samples of each face: sigma_n along the face normal never exceeds the
    face's inflation / k; samples along each edge and at each vertex, in random directions,
    never exceed the edge's or vertex's."""
    rng = np.random.default_rng(1)
    tree = sphere_tree(subdivisions=2, centre=(30.0, -20.0, 15.0))
    S, about = random_covariance(rng), np.array([-40.0, 10.0, 5.0])
    k = 2.7
    inflation = feature_inflations_mm(tree, S, about, k)
    topo, x, faces = tree.topology, tree.mesh.vertices, tree.mesh.faces
    assert inflation.shape == (topo.n_faces + topo.n_edges + topo.n_vertices,)
    w = rng.dirichlet(np.ones(3), 200)  # (200, 3) barycentric
    points = np.einsum("sj,fjk->fsk", w, x[faces])  # (F, 200, 3)
    normals = np.repeat(topo.face_normals[:, None, :], 200, axis=1)
    sigma = normal_sigma_mm(S, about, points.reshape(-1, 3), normals.reshape(-1, 3)).reshape(-1, 200)
    face = inflation[: topo.n_faces]
    assert (sigma.max(axis=1) <= face / k + 1e-12).all()
    assert (sigma.max(axis=1) >= 0.98 * face / k).all()  # and tight: attained at a vertex
    t = rng.uniform(0, 1, (50, 1))
    edge = inflation[topo.n_faces : topo.n_faces + topo.n_edges]
    for e, (a, b) in enumerate(topo.edges[:200]):
        p = x[a] + t * (x[b] - x[a])
        u = rng.normal(size=(50, 3))
        assert normal_sigma_mm(S, about, p, u).max() <= edge[e] / k + 1e-12
    vertex = inflation[topo.n_faces + topo.n_edges :]
    u = rng.normal(size=(len(x), 3))
    assert (normal_sigma_mm(S, about, x, u) <= vertex / k + 1e-12).all()
    # sqrt(lambda_max) is attained in its own direction.
    C = displacement_covariance(S, about, x)
    top = np.linalg.eigh(C)[1][:, :, -1]
    np.testing.assert_allclose(normal_sigma_mm(S, about, x, top), vertex / k, rtol=1e-9)


def test_coverage_factor_is_a_simultaneous_chi_square_bound():
    """k^2 = chi-square quantile at the covariance's rank; sampled errors inside the ellipsoid
    move every point by at most k sigma along every direction at once."""
    assert coverage_factor(0.99, 6, SIMULTANEOUS) == pytest.approx(np.sqrt(chi2.ppf(0.99, 6)))
    assert coverage_factor(0.99, 3, SIMULTANEOUS) == pytest.approx(np.sqrt(chi2.ppf(0.99, 3)))
    assert coverage_factor(0.99, 6, "per_point") == pytest.approx(2.326, abs=1e-3)
    rng = np.random.default_rng(2)
    S, about = random_covariance(rng), np.zeros(3)
    assert error_rank(S) == 6
    translation = np.zeros((6, 6))
    translation[3:, 3:] = np.eye(3)
    assert error_rank(translation) == 3
    tree = sphere_tree(subdivisions=1, centre=(50.0, 0.0, 0.0))
    k = coverage_factor(0.99, 6, SIMULTANEOUS)
    inflation = feature_inflations_mm(tree, S, about, k)[tree.topology.n_faces + tree.topology.n_edges :]
    theta = rng.multivariate_normal(np.zeros(6), S, 20_000)
    x = tree.mesh.vertices
    d = np.cross(theta[:, None, :3], x - about) + theta[:, None, 3:]  # (samples, V, 3)
    worst = (np.linalg.norm(d, axis=2) / inflation).max(axis=1)
    assert np.mean(worst <= 1.0) >= 0.99  # simultaneous over every vertex and direction


# --- the [registration] table -------------------------------------------------------------


def write_set(folder, registration: str, role="keep_out", radius=10.0, margin=0.5, burr=0.5):
    save_mesh(sphere_tree(radius=radius, subdivisions=3).mesh, folder / "ball.stl")
    (folder / "set.toml").write_text(
        f'[tool]\nburr_radius_mm = {burr}\n[[fixture]]\nmesh = "ball.stl"\nrole = "{role}"\nmargin_mm = {margin}\n'
        + registration
    )
    return folder / "set.toml"


def write_registration(path, S=None, about=(0.0, 0.0, 0.0), **extra):
    record = dict(extra)
    if S is not None:
        record["covariance"] = covariance_record(S, np.asarray(about, float), "test")
    save_json(np.eye(4), path, extra=record)


def translation_covariance(sigma_mm: float) -> np.ndarray:
    S = np.zeros((6, 6))
    S[3:, 3:] = np.eye(3) * sigma_mm**2
    return S


def test_registration_inflates_each_margin(tmp_path):
    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    fs = load_fixture_set(write_set(tmp_path, SIMULTANEOUS_TABLE + "confidence = 0.99\n"))
    k = np.sqrt(chi2.ppf(0.99, 3))  # a translation-only covariance has rank 3
    assert fs.registration.k == pytest.approx(k)
    assert not fs.registration.fallback_used
    np.testing.assert_allclose(fs.inflations_mm[0], 0.1 * k, rtol=1e-12)  # isotropic: the same everywhere
    summary = fs.registration_summary()["structures"][0]
    assert summary["least_mm"] == pytest.approx(0.1 * k) and summary["largest_mm"] == pytest.approx(0.1 * k)
    # Clearance is reported beyond the inflated margin: at 13 mm from the centre of a
    # 10 mm sphere (faceted: the mesh's distance), 13 - d_mesh... beyond 0.5 + 0.5 + k 0.1.
    p = np.array([13.0, 0.0, 0.0])
    sd = fs.trees[0].closest_point(p).signed_distance
    assert fs.clearances_mm(p)[0] == pytest.approx(sd - 1.0 - 0.1 * k)


def test_fallback_tre_when_the_registration_has_no_covariance(tmp_path):
    write_registration(tmp_path / "reg.json")
    table = SIMULTANEOUS_TABLE + "confidence = 0.95\nfallback_tre_mm = 0.6\n"
    fs = load_fixture_set(write_set(tmp_path, table))
    k = np.sqrt(chi2.ppf(0.95, 3))
    assert fs.registration.fallback_used and fs.registration.method == "fallback_tre_mm"
    np.testing.assert_allclose(fs.inflations_mm[0], k * 0.6 / np.sqrt(3), rtol=1e-12)
    assert fs.registration_summary()["fallback_used"] is True


@pytest.mark.parametrize(
    "table, reg, message",
    [
        ('file = "reg.json"\nconfidence = 0.5\n', {}, "confidence"),
        ('file = "reg.json"\nconfidence = 0.999999\n', {}, "confidence"),
        ('file = "reg.json"\n', {}, "carries no covariance; give fallback_tre_mm"),
        ('file = "nope.json"\n', {}, "no such registration file"),
        ("confidence = 0.9\n", {}, "needs a file"),
        ('file = "reg.json"\nmesh = "ball.stl"\n', {"mesh_sha256": "0" * 64}, "a registration of another mesh"),
        ('file = "reg.json"\nmesh = "ball.stl"\n', {}, "records no mesh SHA-256"),
        ('file = "reg.json"\nwhat = 1\n', {}, "what"),
    ],
)
def test_registration_refusals(tmp_path, table, reg, message):
    S = None if "no covariance" in message else translation_covariance(0.1)
    write_registration(tmp_path / "reg.json", S, **reg)
    with pytest.raises(InputError, match=message) as err:
        load_fixture_set(write_set(tmp_path, "[registration]\n" + table))
    assert "\n" not in str(err.value)


def test_registration_of_the_same_mesh_loads(tmp_path):
    path = write_set(tmp_path, SIMULTANEOUS_TABLE + 'mesh = "ball.stl"\n')
    from ctfix.mesh import load_mesh

    write_registration(
        tmp_path / "reg.json", translation_covariance(0.1), mesh_sha256=load_mesh(tmp_path / "ball.stl").sha256()
    )
    assert load_fixture_set(path).registration is not None


def test_covariance_not_positive_semidefinite_is_refused(tmp_path):
    S = translation_covariance(0.1)
    S[3, 3] = -0.01
    record = {"covariance": covariance_record(S, np.zeros(3), "test")}
    save_json(np.eye(4), tmp_path / "reg.json", extra=record)
    with pytest.raises(InputError, match="reg.json.*not positive semidefinite"):
        load_fixture_set(write_set(tmp_path, SIMULTANEOUS_TABLE))


def test_keep_in_region_the_inflation_leaves_no_room(tmp_path):
    """A 2 mm ball holds a 0.5 mm burr with 1 mm of margin (1.5 < 2), not once a 0.3 mm
    translation error at 99 % (k 0.3 = 1.03 mm) is added."""
    write_registration(tmp_path / "reg.json", translation_covariance(0.3))
    table = SIMULTANEOUS_TABLE
    load_fixture_set(write_set(tmp_path, "", role="keep_in", radius=2.0, margin=1.0))
    with pytest.raises(InputError, match="fixture ball: .*registration inflation up to 1.0.*too thin for the tool"):
        load_fixture_set(write_set(tmp_path, table, role="keep_in", radius=2.0, margin=1.0))


def test_a_fallback_registration_that_leaves_no_keep_in_room_is_refused(tmp_path):
    """serve, after a registration from Slicer (no covariance): the set is inflated for
    fallback_tre_mm instead, and a keep-in region with room under the file's small
    covariance but none under the fallback's larger inflation is refused, naming it."""
    write_registration(tmp_path / "reg.json", translation_covariance(0.05))
    fs = load_fixture_set(
        write_set(tmp_path, SIMULTANEOUS_TABLE + "fallback_tre_mm = 0.9\n", role="keep_in", radius=2.0, margin=1.0)
    )
    assert fs.deepest_mm[0] is not None and not fs.registration.fallback_used
    with pytest.raises(InputError, match="fixture ball: .*registration inflation up to .*too thin for the tool"):
        fs.with_fallback_registration()
    roomy = load_fixture_set(write_set(tmp_path, SIMULTANEOUS_TABLE + "fallback_tre_mm = 0.1\n", role="keep_in"))
    fallback = roomy.with_fallback_registration()
    assert fallback.registration.fallback_used and fallback.deepest_mm[0] is not None
    assert fallback.deepest_mm[0][1] >= 1.0 + float(fallback.inflations_mm[0].max())  # room for the inflated tool


# --- the runtime against the inflated margin, and the true clearance -------------------------


def ball_set(folder, S, about=(0.0, 0.0, 0.0), margin=0.5, burr=0.5):
    write_registration(folder / "reg.json", S, about)
    return load_fixture_set(write_set(folder, SIMULTANEOUS_TABLE, margin=margin, burr=burr))


def open3d_distance(mesh: Mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance and closest triangle of each point, by Open3D (float32)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    q = o3d.core.Tensor(points.astype(np.float32))
    found = scene.compute_closest_points(q)
    d = np.linalg.norm(found["points"].numpy() - points, axis=1)
    return d, found["primitive_ids"].numpy().astype(int)


def test_runtime_keeps_the_inflated_margin(tmp_path):
    """Random pushes at a 10 mm ball with an anisotropic error (rotation about a point 60 mm
    off and a translation): at every tick, by Open3D, the tip keeps burr + margin + the
    inflation of the closest triangle's features (the least of face, edges and vertices,
    what any row there enforces) to within 0.05 mm; with an isotropic error (one inflation
    everywhere, k sigma in closed form) the full inflated margin."""
    from ctfix.sim.run import SimConfig
    from ctfix.sim.set_run import simulate_set

    rng = np.random.default_rng(7)
    cases = {"anisotropic": (random_covariance(rng, 3e-3, 0.15), (60.0, 0.0, 0.0)), "isotropic": None}
    S_iso = translation_covariance(0.12)
    cases["isotropic"] = (S_iso, (0.0, 0.0, 0.0))
    for name, (S, about) in cases.items():
        folder = tmp_path / name
        folder.mkdir()
        fs = ball_set(folder, S, about)
        result = simulate_set(fs, SimConfig(duration_s=1.5, seed=3))
        tree, inflation = fs.trees[0], fs.inflations_mm[0]
        d, tri = open3d_distance(tree.mesh, result.tip_mm)
        topo = tree.topology
        faces, edges = tree.mesh.faces[tri], topo.face_edges[tri]
        least = np.minimum.reduce(
            [inflation[tri], *(inflation[topo.n_faces + edges[:, j]] for j in range(3)),
             *(inflation[topo.n_faces + topo.n_edges + faces[:, j]] for j in range(3))]
        )  # fmt: skip
        clearance = d - 1.0 - least
        assert clearance.min() >= -0.05, (name, clearance.min())
        assert (d - 1.0).min() < 1.0 + inflation.max()  # the pushes did reach the margin
        if name == "isotropic":
            k = np.sqrt(chi2.ppf(0.99, 3))
            np.testing.assert_allclose(inflation, k * 0.12, rtol=1e-12)
            assert (d - 1.0 - k * 0.12).min() >= -0.05
            assert (d - 1.0 - k * 0.12).min() <= 0.05  # and it was reached, not avoided


def test_registration_error_file_shifts_the_true_clearance(tmp_path):
    """``simulate --fixtures --registration-error FILE``: the true ball is 0.4 mm along +x
    of the registered one, so the true clearance at each tick is the analytic distance of
    the tip from the shifted ball beyond burr + margin (the faceted mesh within 0.03 mm),
    against the plain margin; metrics and trajectory.npz carry it."""
    from ctfix.sim.stage import EvaluateConfig, run_stage

    fs_path = write_set(tmp_path, SIMULTANEOUS_TABLE)
    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    shift = np.eye(4)
    shift[:3, 3] = [0.4, 0.0, 0.0]
    save_json(shift, tmp_path / "error.json", name="T_registered_from_true")
    config = EvaluateConfig(
        fixtures=str(fs_path), registration_error=str(tmp_path / "error.json"), duration_s=1.0, seed=2
    )
    manifest = run_stage(config, {}, tmp_path / "out")
    npz = np.load(tmp_path / "out" / "trajectory.npz")
    tip, true, clearance = npz["tip_mm"], npz["clearance_true_mm"], npz["clearance_mm"]
    assert true.shape == clearance.shape == (len(tip), 1)
    # The mesh lies inside the sphere through its vertices, at most its sagitta (0.06 mm) in.
    gap = true[:, 0] - (np.linalg.norm(tip - [0.4, 0.0, 0.0], axis=1) - 10.0 - 1.0)
    assert gap.min() >= -1e-9 and gap.max() <= 0.06
    mesh = load_fixture_set(fs_path).trees[0].mesh
    np.testing.assert_allclose(true[:, 0], open3d_distance(mesh, tip - [0.4, 0.0, 0.0])[0] - 1.0, atol=1e-4)
    # The registered clearance: the same path against the unshifted ball, beyond the inflated margin.
    k = np.sqrt(chi2.ppf(0.99, 3))
    np.testing.assert_allclose(clearance[:, 0], open3d_distance(mesh, tip)[0] - 1.0 - 0.1 * k, atol=1e-4)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["fixtures"][0]["min_clearance_true_mm"] == pytest.approx(true.min())
    assert m["registration_error"]["trials"] == 1 and m["registration"]["structures"][0]["name"] == "ball"
    assert manifest.metrics["registration"]["k"] == pytest.approx(k)


def test_registration_error_refusals(tmp_path):
    from ctfix.sim.stage import EvaluateConfig, run_stage

    fs_path = write_set(tmp_path, SIMULTANEOUS_TABLE)
    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    save_json(np.eye(4), tmp_path / "error.json")
    several = EvaluateConfig(fixtures=str(fs_path), registration_error=str(tmp_path / "error.json"), trials=3)
    with pytest.raises(InputError, match="one trial, not 3"):
        run_stage(several, {}, tmp_path / "a")
    sample = EvaluateConfig(fixtures=str(fs_path), registration_error="sample")
    with pytest.raises(InputError, match=r"give it as \[registration\] mesh"):
        run_stage(sample, {}, tmp_path / "b")


def test_per_point_statistic(tmp_path):
    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    fs = load_fixture_set(write_set(tmp_path, '[registration]\nfile = "reg.json"\nstatistic = "per_point"\n'))
    assert fs.registration.k == pytest.approx(2.3263, abs=1e-4)
    np.testing.assert_allclose(fs.inflations_mm[0], 0.1 * fs.registration.k, rtol=1e-12)


def test_simulate_prints_the_registration_and_the_true_clearance(tmp_path):
    """``ctfix simulate --fixtures`` reports, per structure, margin + inflation (least /
    largest / mean) and, with ``--registration-error``, each fixture's least true clearance,
    the figures of metrics.json."""
    from conftest import run_cli

    fs_path = write_set(tmp_path, SIMULTANEOUS_TABLE + "fallback_tre_mm = 0.2\n")
    write_registration(tmp_path / "reg.json")  # no covariance: the fallback stands in
    shift = np.eye(4)
    shift[:3, 3] = [0.3, 0.0, 0.0]
    save_json(shift, tmp_path / "error.json", name="T_registered_from_true")
    out = tmp_path / "out"
    args = ["simulate", "--fixtures", fs_path, "--registration-error", tmp_path / "error.json", "-o", out]
    lines = run_cli(*args, "--duration", "0.3", check=True).stdout.splitlines()
    m = json.loads((out / "metrics.json").read_text())
    reg, s = m["registration"], m["registration"]["structures"][0]
    head = next(i for i, line in enumerate(lines) if line.startswith("registration "))
    assert "(no covariance: fallback_tre_mm)" in lines[head] and f"k {reg['k']:.3f}" in lines[head]
    assert lines[head + 1].split() == [
        "ball:", f"{s['margin_mm']:.3f}", "+", f"{s['least_mm']:.3f}", "/", f"{s['largest_mm']:.3f}", "/",
        f"{s['mean_mm']:.3f}", "mm",
    ]  # fmt: skip
    assert "1 trial)" in lines[head + 2] and "error.json" in lines[head + 2]
    assert lines[head + 3].strip() == f"ball: {m['fixtures'][0]['min_clearance_true_mm']:.3f} mm"


def test_serve_takes_the_fallback_for_a_registration_from_slicer(tmp_path):
    """A set's margins carry its registration's covariance; a registration sent over
    OpenIGTLink carries none, so the set's fallback_tre_mm stands in and FixtureStatus says
    which; a set without a fallback refuses such a registration and goes on serving."""
    from ctfix.runtime.robot import MarkI
    from ctfix.service.server import TickService
    from ctfix.service.source import controller_from_source

    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    table = SIMULTANEOUS_TABLE + "confidence = 0.99\nfallback_tre_mm = 0.9\n"
    path = write_set(tmp_path, table)
    robot = MarkI()
    T = np.eye(4)
    T[:3, 3] = -robot.tip(robot.home()) + np.array([0.0, 0.0, 30.0])  # the tip 30 mm above the ball's centre
    controller, _, trees = controller_from_source(path, T, 0.0)
    service = TickService(
        controller, T, lambda T2: controller_from_source(path, T2, 0.0, trees=trees, without_covariance=True)[0]
    )
    assert service.registration_uncertainty.startswith("covariance (test), confidence 0.99")
    before = service.controller.fixtures[0].arrays.inflation.copy()
    np.testing.assert_allclose(before, 0.1 * np.sqrt(chi2.ppf(0.99, 3)), rtol=1e-12)
    T2 = T.copy()
    T2[0, 3] += 0.5
    taken, why = service.replace_registration(T2)
    assert taken, why
    assert service.registration_uncertainty.startswith("fallback_tre_mm 0.9 mm, confidence 0.99")
    after = service.controller.fixtures[0].arrays.inflation
    np.testing.assert_allclose(after, np.sqrt(chi2.ppf(0.99, 3)) * 0.9 / np.sqrt(3), rtol=1e-12)

    no_fallback = tmp_path / "strict"
    no_fallback.mkdir()
    write_registration(no_fallback / "reg.json", translation_covariance(0.1))
    strict = write_set(no_fallback, SIMULTANEOUS_TABLE)
    controller, _, trees = controller_from_source(strict, T, 0.0)
    service = TickService(
        controller, T, lambda T2: controller_from_source(strict, T2, 0.0, trees=trees, without_covariance=True)[0]
    )
    taken, why = service.replace_registration(T2)
    assert not taken and "gives no fallback_tre_mm" in why
    assert service.registration_uncertainty.startswith("covariance (test)")


def test_the_default_statistic_is_per_point(tmp_path):
    """Per point (k = Phi^-1(confidence)) by default: measured on 200 trials it kept the
    nerve clear in 99.5 % at 0.99 with the inflation 0.92x the oracle's
    (docs/method.md section 9); simultaneous is asked for by name."""
    from scipy.stats import norm

    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    fs = load_fixture_set(write_set(tmp_path, '[registration]\nfile = "reg.json"\nconfidence = 0.99\n'))
    assert fs.registration.statistic == "per_point"
    assert fs.registration.k == pytest.approx(norm.ppf(0.99))
    np.testing.assert_allclose(fs.inflations_mm[0], 0.1 * norm.ppf(0.99), rtol=1e-12)


def test_serve_takes_the_covariance_of_the_registration_it_uses(tmp_path):
    """``serve --registration FILE``: the margins carry FILE's covariance, not the set's own file's."""
    from ctfix.service.source import controller_from_source

    write_registration(tmp_path / "reg.json", translation_covariance(0.1))
    write_registration(tmp_path / "robot.json", translation_covariance(0.3))
    path = write_set(tmp_path, SIMULTANEOUS_TABLE)
    k = np.sqrt(chi2.ppf(0.99, 3))
    own = controller_from_source(path, np.eye(4), 0.0)[0].fixtures[0].arrays.inflation
    used = controller_from_source(path, np.eye(4), 0.0, registration_file=tmp_path / "robot.json")[0]
    np.testing.assert_allclose(own, 0.1 * k, rtol=1e-12)
    np.testing.assert_allclose(used.fixtures[0].arrays.inflation, 0.3 * k, rtol=1e-12)
