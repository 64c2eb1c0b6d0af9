"""Covariance tree against float64 brute force, winding numbers and Open3D."""

import numpy as np
import pytest
import trimesh
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracle import closest_per_triangle, edge_index_of, feature_key, winding_number

from ctfix.covtree import FEATURE_EDGE, FEATURE_FACE, FEATURE_VERTEX, CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh

TOL = 1e-9


def cube_mesh():
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    return Mesh(box.vertices, box.faces)


def notch_mesh():
    """An L-shaped prism: concave edge and concave corners."""
    import manifold3d

    body = manifold3d.Manifold.cube([30.0, 30.0, 10.0]) - manifold3d.Manifold.cube([15.0, 15.0, 10.0]).translate(
        [15.0, 15.0, 0.0]
    )
    m = body.to_mesh()
    return Mesh(np.asarray(m.vert_properties[:, :3], float), np.asarray(m.tri_verts))


def check_closest(tree, mesh, p):
    res = tree.closest_point(p, warm_start=False)
    _, d, _, _ = closest_per_triangle(p, mesh.vertices, mesh.faces)
    assert abs(res.distance - d.min()) <= TOL, (res.distance, d.min())
    assert abs(np.linalg.norm(res.point - p) - res.distance) <= TOL
    # The reported feature really holds the reported point.
    if res.kind == FEATURE_VERTEX:
        np.testing.assert_allclose(res.point, mesh.vertices[res.feature_id], atol=TOL)
    elif res.kind == FEATURE_EDGE:
        a, b = mesh.vertices[tree.topology.edges[res.feature_id]]
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
        np.testing.assert_allclose(res.point, a + t * (b - a), atol=1e-7)
    else:
        assert res.feature_id == res.face
        n = tree.topology.face_normals[res.face]
        a = mesh.vertices[mesh.faces[res.face, 0]]
        assert abs(np.dot(res.point - a, n)) <= 1e-7
    return res


def check_features(tree, mesh, p, radius):
    found = tree.features_within(p, radius)
    points, d, kind, local = closest_per_triangle(p, mesh.vertices, mesh.faces)
    eidx = edge_index_of(tree.topology.edges)
    ours = {(int(k), int(i)): j for j, (k, i) in enumerate(zip(found.kind, found.feature_id))}
    assert len(ours) == len(found), "a feature was reported twice"
    assert found.distance.max(initial=0) <= radius + TOL
    np.testing.assert_allclose(np.linalg.norm(found.point - p, axis=1), found.distance, atol=TOL)
    for f in np.flatnonzero(d <= radius - TOL):
        key = feature_key(mesh.faces, eidx, f, kind[f], local[f])
        if key in ours:
            assert abs(found.distance[ours[key]] - d[f]) <= TOL
        else:
            # The point lies on a region boundary (e.g. an edge's end): the tree may name
            # the neighbouring feature, but it must report that same closest point.
            assert np.any(np.linalg.norm(found.point - points[f], axis=1) <= 1e-7), (key, d[f])
    for j in range(len(found)):
        n = found.normal[j]
        if found.kind[j] != FEATURE_FACE and found.distance[j] > 1e-12:
            np.testing.assert_allclose(n, (p - found.point[j]) / found.distance[j], atol=1e-9)
        else:
            # Face normal or pseudonormal: unit, or zero only on geometry with no area at all.
            assert abs(np.linalg.norm(n) - 1) < 1e-9 or np.linalg.norm(n) == 0
    return found


coord = st.floats(-10, 10, allow_nan=False, width=64)
point3 = st.tuples(coord, coord, coord).map(np.array)


@st.composite
def soups(draw):
    n = draw(st.integers(1, 30))
    verts = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=3 * n, max_size=3 * n)))
    faces = np.arange(3 * n).reshape(n, 3)
    kind = draw(st.sampled_from(["random", "sliver", "degenerate", "shared"]))
    if kind == "sliver" and n:
        offset = draw(st.sampled_from([1e-6, 1e-4, 1e-2]))
        verts[2] = verts[0] + draw(st.floats(0.01, 0.99)) * (verts[1] - verts[0]) + offset
    elif kind == "degenerate":
        verts[2] = verts[0] + 0.5 * (verts[1] - verts[0])  # collinear
        if n > 1:
            verts[5] = verts[4] = verts[3]  # a point triangle
    elif kind == "shared" and n > 1:
        faces = np.vstack([faces, faces[:1, ::-1]])  # a duplicate, reversed
    return Mesh(verts, faces)


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mesh=soups(), p=point3, leaf=st.integers(1, 6))
def test_closest_point_matches_brute_force_on_soups(mesh, p, leaf):
    tree = CovarianceTree.build(mesh, leaf_size=leaf)
    check_closest(tree, mesh, p)


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mesh=soups(), p=point3, radius=st.floats(0.0, 15.0))
def test_features_within_match_brute_force_on_soups(mesh, p, radius):
    tree = CovarianceTree.build(mesh, leaf_size=2)
    check_features(tree, mesh, p, radius)


@settings(max_examples=examples(80), deadline=None)
@given(mesh=soups(), p=point3, start=st.integers(0, 7))
def test_simd_triangle_test_matches_oracle(mesh, p, start):
    # The branch-free run test against the oracle, triangle by triangle, from an
    # unaligned start; zero-area triangles and slivers are marked -1 (the scalar test
    # takes them).
    from ctfix.covtree.geometry import RUN, RUN_ROWS, closest_on_triangle, closest_on_triangles

    tri = np.ascontiguousarray(mesh.vertices[mesh.faces].reshape(-1, 9).T)
    start = min(start, tri.shape[1] - 1)
    out = np.empty(RUN_ROWS * RUN)
    closest_on_triangles(*p, tri, start, tri.shape[1], out)
    points, d, kind, local = closest_per_triangle(p, mesh.vertices, mesh.faces)
    for k, s in enumerate(range(start, tri.shape[1])):
        region = int(out[4 * RUN + k])
        ab, ac = tri[3:6, s] - tri[:3, s], tri[6:, s] - tri[:3, s]
        area2 = np.linalg.norm(np.cross(ab, ac)) ** 2
        if area2 <= 1e-24:
            assert region < 0  # every triangle the scalar test calls zero-area
        if region < 0:  # left to the scalar test: zero-area or a sliver
            assert area2 <= 1e-11 * np.dot(ab, ab) * np.dot(ac, ac) + 1e-24
            continue
        c = out[[k, RUN + k, 2 * RUN + k]]
        assert abs(out[3 * RUN + k] - d[s]) <= TOL
        assert abs(np.linalg.norm(p - c) - out[3 * RUN + k]) <= TOL
        # Same region as the scalar test, or a neighbour holding the same point.
        *c_ref, region_ref = closest_on_triangle(*p, tri, s)
        assert region == region_ref or np.linalg.norm(c - c_ref) <= 1e-7


def test_features_overflowing_the_buffers_are_all_returned():
    # A result larger than the output buffers is queried again with room for it; the
    # per-feature flags are then all clear, so later queries are not affected.
    s = trimesh.creation.icosphere(subdivisions=4, radius=30)
    mesh = Mesh(s.vertices, s.faces)
    tree, fresh = CovarianceTree.build(mesh), CovarianceTree.build(mesh)
    rng = np.random.default_rng(11)
    for _ in range(5):
        tree._feature_capacity = 1
        p, r = rng.uniform(-35, 35, 3), rng.uniform(10.0, 40.0)
        got, want = tree.features_within(p, r), fresh.features_within(p, r)
        assert len(got) > 1
        assert sorted(zip(got.kind, got.feature_id)) == sorted(zip(want.kind, want.feature_id))
        assert not tree._seen.any()
        q = rng.uniform(-35, 35, 3)
        check_features(tree, mesh, q, 8.0)


def test_a_result_is_not_overwritten_by_later_queries():
    # Results are the kernel's own output buffers, not copies of shared ones.
    s = trimesh.creation.icosphere(subdivisions=4, radius=30)
    tree = CovarianceTree.build(Mesh(s.vertices, s.faces))
    first = tree.features_within(np.array([0.0, 0.0, 31.0]), 6.0)
    kept = [a.copy() for a in (first.kind, first.feature_id, first.face, first.point, first.distance, first.normal)]
    for p in np.random.default_rng(3).uniform(-35, 35, (20, 3)):
        tree.features_within(p, 6.0)
        tree.features_in_box(p, 4.0)
    for a, b in zip(kept, (first.kind, first.feature_id, first.face, first.point, first.distance, first.normal)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("make", [cube_mesh, notch_mesh])
@settings(max_examples=examples(40), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    p=st.tuples(st.floats(-25, 40), st.floats(-25, 40), st.floats(-25, 30)).map(np.array), radius=st.floats(0.5, 12.0)
)
def test_closed_meshes_closest_features_and_sign(make, p, radius):
    mesh = make()
    tree = CovarianceTree.build(mesh, leaf_size=1)
    assert tree.watertight
    res = check_closest(tree, mesh, p)
    check_features(tree, mesh, p, radius)
    if res.distance > 1e-6:
        inside = winding_number(p, mesh.vertices, mesh.faces)[0] > 0.5
        assert (res.signed_distance < 0) == inside


def test_cube_corner_features():
    mesh = cube_mesh()
    tree = CovarianceTree.build(mesh)
    p = np.array([11.0, 12.0, 13.0])  # outside the (10, 10, 10) corner
    res = tree.closest_point(p)
    assert res.kind == FEATURE_VERTEX
    np.testing.assert_allclose(res.point, [10, 10, 10])
    assert res.signed_distance == pytest.approx(np.sqrt(1 + 4 + 9))
    found = tree.features_within(p, 4.0)
    assert (found.kind == FEATURE_VERTEX).sum() == 1
    np.testing.assert_allclose(found.normal[found.kind == FEATURE_VERTEX][0], [1, 2, 3] / np.sqrt(14))
    # On the surface at the corner, the constraint normal falls back to the pseudonormal.
    on = tree.features_within(np.array([10.0, 10.0, 10.0]), 0.1)
    vertex_row = on.normal[on.kind == FEATURE_VERTEX][0]
    np.testing.assert_allclose(vertex_row, np.ones(3) / np.sqrt(3), atol=1e-12)


def test_box_query_is_linf_selection():
    mesh = notch_mesh()
    tree = CovarianceTree.build(mesh)
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.uniform(-5, 35, 3)
        h = rng.uniform(0.5, 6.0, 3)
        found = tree.features_in_box(p, h)
        assert np.all(np.abs(found.point - p) <= h + 1e-12)
        points, d, kind, local = closest_per_triangle(p, mesh.vertices, mesh.faces)
        inside = np.all(np.abs(points - p) <= h - 1e-9, axis=1)
        eidx = edge_index_of(tree.topology.edges)
        want = {feature_key(mesh.faces, eidx, f, kind[f], local[f]) for f in np.flatnonzero(inside)}
        got = set(zip(found.kind.tolist(), found.feature_id.tolist()))
        assert want <= got


@pytest.mark.parametrize("query", ["ball", "box"])
def test_large_queries_scan_whole_subtrees_exactly(query):
    # Balls and boxes much larger than the leaves: whole subtrees lie inside and are
    # scanned without descending. The result must still be the brute-force set, each
    # feature once, with the face that found it holding it.
    s = trimesh.creation.icosphere(subdivisions=4, radius=30)
    mesh = Mesh(s.vertices, s.faces)
    tree = CovarianceTree.build(mesh)
    eidx = edge_index_of(tree.topology.edges)
    rng = np.random.default_rng(7)
    for _ in range(20):
        p = rng.uniform(-35, 35, 3)
        points, d, kind, local = closest_per_triangle(p, mesh.vertices, mesh.faces)
        if query == "ball":
            r = rng.uniform(5.0, 40.0)
            found = tree.features_within(p, r)
            near, clear = d <= r + 1e-9, d <= r - 1e-9
        else:
            h = rng.uniform(5.0, 40.0, 3)
            found = tree.features_in_box(p, h)
            near = np.all(np.abs(points - p) <= h + 1e-9, axis=1)
            clear = np.all(np.abs(points - p) <= h - 1e-9, axis=1)
        got = list(zip(found.kind.tolist(), found.feature_id.tolist()))
        assert len(got) == len(set(got))
        want_all = {feature_key(mesh.faces, eidx, f, kind[f], local[f]) for f in np.flatnonzero(near)}
        want = {feature_key(mesh.faces, eidx, f, kind[f], local[f]) for f in np.flatnonzero(clear)}
        assert want <= set(got) <= want_all
        for k, fid, face in zip(found.kind, found.feature_id, found.face):
            key = feature_key(mesh.faces, eidx, face, kind[face], local[face])
            assert key == (k, fid)


def test_warm_start_never_changes_the_answer():
    s = trimesh.creation.icosphere(subdivisions=4, radius=30)
    mesh = Mesh(s.vertices, s.faces)
    tree = CovarianceTree.build(mesh)
    t = np.linspace(0, 1, 300)
    path = np.stack([35 * np.cos(6 * t), 35 * np.sin(6 * t), 10 * np.sin(17 * t)], axis=1)
    warm = [tree.closest_point(p).distance for p in path]
    cold = [tree.closest_point(p, warm_start=False).distance for p in path]
    np.testing.assert_allclose(warm, cold, atol=0)
    batch = tree.closest_points(path)
    np.testing.assert_allclose(batch["distance"], cold, atol=0)


def test_phantom_skull_against_brute_force_and_winding(segmented_phantom):
    from ctfix.mesh import load_mesh

    out, _ = segmented_phantom
    mesh = load_mesh(out / "bone.ply")
    tree = CovarianceTree.build(mesh)
    assert tree.watertight
    rng = np.random.default_rng(0)
    center = mesh.vertices.mean(axis=0)
    pts = center + rng.normal(0, 40, (40, 3))
    signs = winding_number(pts, mesh.vertices, mesh.faces) > 0.5
    for p, inside in zip(pts, signs):
        res = check_closest(tree, mesh, p)
        assert (res.signed_distance < 0) == inside
        check_features(tree, mesh, p, 5.0)


def test_open3d_agrees_on_a_large_mesh():
    o3d = pytest.importorskip("open3d")
    s = trimesh.creation.icosphere(subdivisions=6, radius=80)
    rng = np.random.default_rng(1)
    verts = s.vertices * (1 + 0.05 * np.sin(3 * s.vertices[:, :1] / 80) * np.cos(5 * s.vertices[:, 1:2] / 80))
    mesh = Mesh(verts, s.faces)  # 81,920 triangles
    tree = CovarianceTree.build(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(s.faces.astype(np.uint32)))
    pts = rng.uniform(-100, 100, (2000, 3))
    ours = tree.closest_points(pts)
    theirs = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
    d_ref = np.linalg.norm(theirs["points"].numpy() - pts, axis=1)
    np.testing.assert_allclose(ours["distance"], d_ref, atol=2e-4)  # float32 at 100 mm
    sd = scene.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32)), nsamples=5).numpy()
    clear = np.abs(sd) > 1e-3
    assert np.all(np.sign(ours["signed_distance"][clear]) == np.sign(sd[clear]))


def test_save_load_round_trip_and_hash_mismatch(tmp_path):
    mesh = notch_mesh()
    tree = CovarianceTree.build(mesh, leaf_size=3)
    path = tree.save(tmp_path / "tree.npz")
    loaded = CovarianceTree.load(path, mesh)
    assert loaded.params.leaf_size == 3 and loaded.depth == tree.depth
    p = np.array([20.0, 20.0, 5.0])
    assert loaded.closest_point(p).distance == tree.closest_point(p).distance
    other = Mesh(mesh.vertices + 1e-6, mesh.faces)
    with pytest.raises(InputError, match="built for mesh"):
        CovarianceTree.load(path, other)
    (tmp_path / "junk.npz").write_bytes(b"not a tree")
    with pytest.raises(InputError, match="not a ctfix tree"):
        CovarianceTree.load(tmp_path / "junk.npz", mesh)


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "no triangles"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.inf, 1, 0]]), np.array([[0, 1, 2]]), "non-finite"),
        (np.eye(3), np.array([[0, 1, 3]]), "outside the 3 vertices"),
        (np.eye(3), np.array([[0, -1, 2]]), "outside"),
    ],
)
def test_bad_meshes_are_refused(vertices, faces, message):
    with pytest.raises(InputError, match=message):
        CovarianceTree.build(Mesh(vertices, faces))


def test_open_mesh_flags_sign_but_stays_exact():
    mesh = cube_mesh()
    open_mesh = Mesh(mesh.vertices, mesh.faces[2:])  # one side removed
    tree = CovarianceTree.build(open_mesh)
    assert not tree.watertight
    p = np.array([3.0, -2.0, 1.0])
    res = check_closest(tree, open_mesh, p)
    assert np.isnan(res.signed_distance)
    assert np.isnan(tree.closest_points(p[None])["signed_distance"]).all()


def test_enclosed_volume_and_inside_out():
    from ctfix.runtime.virtual_fixtures.mesh import MeshFixture

    s = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    far = s.vertices + [4e4, -3e4, 2e4]  # far from the origin: digits must not cancel
    inner = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
    # A shell: the outer sphere wound outward, a cavity wound inward (outward from the solid).
    shell = Mesh(
        np.vstack([far, inner.vertices + [4e4, -3e4, 2e4]]), np.vstack([s.faces, inner.faces[:, ::-1] + len(far)])
    )
    for mesh, volume in ((Mesh(far, s.faces), s.volume), (shell, s.volume - inner.volume)):
        tree = CovarianceTree.build(mesh)
        assert tree.topology.signed_volume_mm3 == pytest.approx(volume, rel=1e-9)
        assert tree.watertight and not tree.inside_out
        flipped = CovarianceTree.build(Mesh(mesh.vertices, mesh.faces[:, ::-1]))
        assert flipped.topology.signed_volume_mm3 == pytest.approx(-volume, rel=1e-9)
        assert flipped.watertight and flipped.inside_out
        with pytest.raises(ValueError, match="inside out"):
            MeshFixture(flipped, np.eye(4))


def test_degenerate_and_duplicate_faces_are_reported_once():
    mesh = cube_mesh()
    faces = np.vstack([mesh.faces, mesh.faces[:1], [[0, 0, 1]]])  # duplicate and zero-area
    tree = CovarianceTree.build(Mesh(mesh.vertices, faces))
    assert len(tree.topology.duplicate_faces) == 1 and len(tree.topology.degenerate_faces) == 1
    found = tree.features_within(mesh.vertices[0] + 0.1, 1.0)
    keys = list(zip(found.kind.tolist(), found.feature_id.tolist()))
    assert len(keys) == len(set(keys))
