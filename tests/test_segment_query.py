"""Features near a segment (the tool's shaft) against brute force over every triangle."""

import numpy as np
import pytest
import trimesh
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit
from oracle import closest_per_triangle, segment_triangle_distances

from ctfix.covtree import FEATURE_EDGE, FEATURE_FACE, FEATURE_VERTEX, CovarianceTree
from ctfix.covtree.geometry import REGION_E01
from ctfix.covtree.segment import (
    _within_span,
    closest_segment_triangle,
    segment_features_kernel,
    segment_outputs,
    segment_workspace,
)
from ctfix.mesh import Mesh

TOL = 1e-9


def triangle_features(tree, mesh, f):
    """(kind, id) of face f and of its edges and vertices."""
    edges = tree.topology.face_edges[f]
    return (
        {(FEATURE_FACE, int(f))}
        | {(FEATURE_EDGE, int(e)) for e in edges}
        | {(FEATURE_VERTEX, int(v)) for v in mesh.faces[f]}
    )


def point_to_segment(p, a, b):
    d = b - a
    den = d @ d
    t = 0.0 if den == 0 else np.clip((p - a) @ d / den, 0, 1)
    return np.linalg.norm(p - (a + t * d))


def check_segment_features(tree, mesh, a, b, radius):
    """The query against the oracle: every triangle within the radius is represented by
    one of its features at its distance; every row is exact and holds what it says."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    found = tree.features_near_segment(a, b, radius)
    _, _, d_tri = segment_triangle_distances(a, b, mesh.vertices, mesh.faces)
    keys = [(int(k), int(i)) for k, i in zip(found.kind, found.feature_id)]
    assert len(keys) == len(set(keys)), "a feature was reported twice"
    rows = dict(zip(keys, range(len(keys))))
    assert found.distance.max(initial=0) <= radius
    assert np.all((found.t >= 0) & (found.t <= 1))
    np.testing.assert_allclose(found.segment_point, a + found.t[:, None] * (b - a), atol=TOL)
    np.testing.assert_allclose(np.linalg.norm(found.segment_point - found.point, axis=1), found.distance, atol=1e-12)
    normals = tree.topology.feature_normals
    for j, (kind, fid) in enumerate(keys):
        face, c, d = int(found.face[j]), found.point[j], found.distance[j]
        # The triangle that found the feature holds it, and the feature holds a closest
        # point of that triangle: the row's distance is the triangle's.
        assert (kind, fid) in triangle_features(tree, mesh, face)
        assert abs(d - d_tri[face]) <= TOL, (kind, fid, d, d_tri[face])
        if kind == FEATURE_VERTEX:
            np.testing.assert_allclose(c, mesh.vertices[fid], atol=TOL)  # a zero-area triangle interpolates it
        elif kind == FEATURE_EDGE:
            assert point_to_segment(c, *mesh.vertices[tree.topology.edges[fid]]) <= TOL
        else:
            assert fid == face
            # In extended precision: on a sliver the float64 oracle is off by ~4e-10 mm.
            wide = mesh.vertices.astype(np.longdouble)
            _, off_face, _, _ = closest_per_triangle(c.astype(np.longdouble), wide, mesh.faces[fid : fid + 1])
            assert off_face[0] <= TOL
        gid = tree.topology.global_feature_id(kind, fid)
        if kind == FEATURE_FACE or d <= 1e-12:
            np.testing.assert_array_equal(found.normal[j], normals[gid])
        else:
            np.testing.assert_allclose(found.normal[j], (found.segment_point[j] - c) / d, atol=1e-12)
    for f in np.flatnonzero(d_tri <= radius - TOL):
        mine = [rows[k] for k in triangle_features(tree, mesh, f) if k in rows]
        assert any(found.distance[j] <= d_tri[f] + TOL for j in mine), (f, d_tri[f], mine)
    return found


# -- meshes -----------------------------------------------------------------------------
coord = st.floats(-10, 10, allow_nan=False, width=64)


@st.composite
def closed_meshes(draw):
    if draw(st.booleans()):
        s = trimesh.creation.icosphere(subdivisions=draw(st.integers(0, 2)), radius=draw(st.floats(3.0, 10.0)))
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        bump = draw(st.sampled_from([0.0, 0.05, 0.3]))
        verts = s.vertices * (1 + bump * rng.uniform(-1, 1, (len(s.vertices), 1)))
        return Mesh(verts, s.faces)
    extents = draw(st.tuples(*[st.floats(1.0, 15.0)] * 3))
    box = trimesh.creation.box(extents=extents)
    if draw(st.booleans()):
        box = box.subdivide()
    verts = box.vertices
    if draw(st.booleans()):  # rotated: edges no longer axis aligned, parallel only to rounding
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        verts = verts @ q.T
    return Mesh(verts, box.faces)


@st.composite
def soups(draw, slivers=True):
    n = draw(st.integers(1, 20))
    verts = np.array(draw(st.lists(st.tuples(coord, coord, coord), min_size=3 * n, max_size=3 * n)))
    faces = np.arange(3 * n).reshape(n, 3)
    kind = draw(st.sampled_from(["random", "sliver", "degenerate", "shared"] if slivers else ["random", "shared"]))
    if kind == "sliver":
        offset = draw(st.sampled_from([1e-6, 1e-4, 1e-2]))
        verts[2] = verts[0] + draw(st.floats(0.01, 0.99)) * (verts[1] - verts[0]) + offset
    elif kind == "degenerate":
        verts[2] = verts[0] + 0.5 * (verts[1] - verts[0])  # collinear
        if n > 1:
            verts[5] = verts[4] = verts[3]  # a point triangle
    elif kind == "shared" and n > 1:
        faces = np.vstack([faces, faces[:1, ::-1], [[0, 1, 4]]])  # a duplicate, reversed; a shared edge
    return Mesh(verts, faces)


# -- segments ---------------------------------------------------------------------------
unit = st.tuples(*[st.floats(-1, 1)] * 3).map(np.array).filter(lambda v: np.linalg.norm(v) > 1e-3)
SEGMENT_KINDS = [
    "random",
    "crossing_face",
    "parallel_edge",
    "on_edge",
    "near_parallel_edge",
    "through_vertex",
    "end_at_vertex",
    "parallel_face",
    "in_face_plane",
    "point",
    "point_at_vertex",
]


@st.composite
def segments(draw, mesh):
    """A segment placed against one of the mesh's triangles in a chosen way."""
    kind = draw(st.sampled_from(SEGMENT_KINDS))
    f = draw(st.integers(0, len(mesh.faces) - 1))
    tri = mesh.vertices[mesh.faces[f]]
    bary = np.array(draw(st.tuples(*[st.floats(0.01, 1.0)] * 3)))
    inside = bary / bary.sum() @ tri
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    n = n / np.linalg.norm(n) if np.linalg.norm(n) > 1e-12 else np.array([0.0, 0.0, 1.0])
    length = draw(st.floats(0.5, 30.0))
    k = draw(st.integers(0, 2))
    v, w = tri[k], tri[(k + 1) % 3]
    edge = w - v
    if kind == "random":
        a, b = np.array(draw(st.tuples(coord, coord, coord))), np.array(draw(st.tuples(coord, coord, coord)))
    elif kind == "crossing_face":
        u = draw(unit)
        s = draw(st.floats(0.0, 1.0))
        a, b = inside - s * length * u, inside + (1 - s) * length * u
    elif kind in ("parallel_edge", "on_edge", "near_parallel_edge"):
        size = draw(st.one_of(st.floats(0.0, 3.0), st.sampled_from([1e-8, 1e-6])))  # nearly touching too
        offset = np.zeros(3) if kind == "on_edge" else draw(unit) * size
        direction = edge
        if kind == "near_parallel_edge":
            direction = edge + draw(unit) * draw(st.sampled_from([1e-9, 1e-7, 1e-5])) * np.linalg.norm(edge)
        start, span = draw(st.floats(-1.5, 1.5)), draw(st.floats(-2.0, 2.0))
        a = v + offset + start * edge
        b = a + span * direction
    elif kind == "through_vertex":
        u = draw(unit)
        s = draw(st.floats(0.0, 1.0))
        a, b = v - s * length * u, v + (1 - s) * length * u
    elif kind == "end_at_vertex":
        a, b = v, v + length * draw(unit)
    elif kind in ("parallel_face", "in_face_plane"):
        h = 0.0 if kind == "in_face_plane" else draw(st.floats(-4.0, 4.0))
        other = np.array(draw(st.tuples(*[st.floats(-2.0, 3.0)] * 3)))
        other = other / other.sum() @ tri if abs(other.sum()) > 0.1 else inside + edge
        a, b = inside + h * n, other + h * n
    elif kind == "point":
        a = b = inside + draw(unit) * draw(st.floats(0.0, 4.0))
    else:
        a = b = v.copy()
    if draw(st.booleans()):
        a, b = b, a
    return np.asarray(a, float), np.asarray(b, float)


radii = st.floats(0.0, 8.0)


@settings(max_examples=examples(120), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), leaf=st.integers(1, 6))
def test_closed_meshes_against_brute_force(data, leaf):
    mesh = data.draw(closed_meshes())
    tree = CovarianceTree.build(mesh, leaf_size=leaf)
    a, b = data.draw(segments(mesh))
    check_segment_features(tree, mesh, a, b, data.draw(radii))


@settings(max_examples=examples(120), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), leaf=st.integers(1, 6))
def test_soups_against_brute_force(data, leaf):
    mesh = data.draw(soups())
    tree = CovarianceTree.build(mesh, leaf_size=leaf)
    a, b = data.draw(segments(mesh))
    check_segment_features(tree, mesh, a, b, data.draw(radii))


@settings(max_examples=examples(120), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), leaf=st.integers(1, 6))
def test_segments_spanning_the_mesh_against_brute_force(data, leaf):
    """A segment stretched past the mesh on both sides, so that every triangle projects
    inside its span: the query takes the interior search alone (segment._within_span)
    for every run, and still finds every triangle's closest pair (brute force)."""
    mesh = data.draw(st.one_of(closed_meshes(), soups()))
    tree = CovarianceTree.build(mesh, leaf_size=leaf)
    a, b = data.draw(segments(mesh))
    d = b - a
    if np.linalg.norm(d) < 1e-6:
        d = data.draw(unit)
    d = d / np.linalg.norm(d)
    u = (mesh.vertices - a) @ d
    a, b = a + (u.min() - data.draw(st.floats(0.01, 5.0))) * d, a + (u.max() + data.draw(st.floats(0.01, 5.0))) * d
    dx, dy, dz = b - a
    assert _within_span(*a, dx, dy, dz, tree.arrays.tri, 0, tree.arrays.tri.shape[1])
    check_segment_features(tree, mesh, a, b, data.draw(radii))


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_degenerate_segment_is_the_point_query(data):
    # Not on slivers: there the point query's face interiors are off by up to 9e-7 mm
    # (measured on a 1 mm by 1.4e-6 mm one; Ericson's barycentrics), where the segment
    # query projects onto the plane. The oracle holds both queries to 1e-9 elsewhere.
    mesh = data.draw(st.one_of(closed_meshes(), soups(slivers=False)))
    tree = CovarianceTree.build(mesh, leaf_size=2)
    p, _ = data.draw(segments(mesh))
    radius = data.draw(radii)
    seg = check_segment_features(tree, mesh, p, p, radius)
    ball = tree.features_within(p, radius)
    np.testing.assert_array_equal(seg.t, 0.0)
    np.testing.assert_array_equal(seg.segment_point, np.broadcast_to(p, seg.segment_point.shape))
    keys = [{(int(k), int(i)): j for j, (k, i) in enumerate(zip(r.kind, r.feature_id))} for r in (seg, ball)]
    for key in keys[0].keys() & keys[1].keys():
        j, k = keys[0][key], keys[1][key]
        assert abs(seg.distance[j] - ball.distance[k]) <= TOL
        np.testing.assert_allclose(seg.point[j], ball.point[k], atol=TOL)
        if seg.distance[j] > 1e-6:  # (p - c) / |p - c| is ill-conditioned nearer than that
            np.testing.assert_allclose(seg.normal[j], ball.normal[k], atol=1e-8)
    # The point query's branch-free triangle test may name the neighbouring feature of a
    # point on a region boundary (see closest_on_triangles), at the same closest point.
    for mine, theirs, res, other in ((keys[0], keys[1], seg, ball), (keys[1], keys[0], ball, seg)):
        for key in mine.keys() - theirs.keys():
            j = mine[key]
            if res.distance[j] < radius - TOL:  # on the radius either answer is right
                assert np.any(np.linalg.norm(other.point - res.point[j], axis=1) <= 1e-7), key


def test_segment_crossing_a_face_touches_it():
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    mesh = Mesh(box.vertices, box.faces)
    tree = CovarianceTree.build(mesh)
    a, b = np.array([2.0, 3.0, 5.0]), np.array([2.0, 3.0, 25.0])  # through the top face z = 10
    found = check_segment_features(tree, mesh, a, b, 0.5)
    touching = found.distance <= 1e-12
    assert touching.sum() == 1
    j = np.flatnonzero(touching)[0]
    assert found.kind[j] == FEATURE_FACE
    np.testing.assert_allclose(found.point[j], [2, 3, 10], atol=1e-12)
    assert found.t[j] == pytest.approx(0.25)
    np.testing.assert_array_equal(found.normal[j], [0, 0, 1])


def test_shaft_parallel_to_an_edge_reports_the_edge():
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    mesh = Mesh(box.vertices, box.faces)
    tree = CovarianceTree.build(mesh)
    # Beside the edge x = y = 10, 1 mm out along the diagonal, overlapping its middle.
    a, b = np.array([10.5, 10.5, -4.0]), np.array([10.5, 10.5, 6.0])
    found = check_segment_features(tree, mesh, a, b, 1.0)
    assert found.kind.tolist() == [FEATURE_EDGE]
    assert abs(found.distance[0] - np.sqrt(0.5)) <= 1e-12
    np.testing.assert_allclose(found.normal[0], [np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-12)


def test_slivers_stay_exact():
    # Segments from a point on a 1e-6 mm wide sliver: the distance is 0, also with a
    # radius far below the point tests' error there (found by the property tests).
    for tri, radius in (
        (np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1e-6, 1e-6, 0.750001]]), 1.0),
        (np.array([[0.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1e-6, 0.750001, 0.750001]]), 5.960464477539063e-08),
    ):
        tree = CovarianceTree.build(Mesh(tri, np.array([[0, 1, 2]])))
        p = tri.mean(axis=0)
        for b in (p, p + [0.0, 0.0, 1e-3], tri[2]):
            found = tree.features_near_segment(p, b, radius)
            assert found.kind.tolist() == [FEATURE_FACE] and found.distance[0] <= 1e-15


def test_nearly_parallel_lines_stay_exact():
    # A shaft nearly parallel to an edge, 1e-6 mm from it at x = 30: the closest pair is
    # interior to both, and the ends are farther by 4.5e-12 mm or more. Solving the
    # normal equations there loses ~1/sin^2 of the angle.
    tri = np.array([[0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, -1.0, -1.0]])
    t = np.ascontiguousarray(tri.reshape(1, 9).T)
    for angle in (1e-3, 1e-5, 1e-7, 1e-8, 1e-9, 1e-10):
        a = np.array([0.0, -30.0 * angle, 1e-6])
        b = np.array([60.0, 30.0 * angle, 1e-6])
        cx, cy, cz, sx, sy, sz, u, d2, region = closest_segment_triangle(*a, *b, t, 0)
        assert abs(np.sqrt(d2) - 1e-6) <= 1e-13, (angle, np.sqrt(d2) - 1e-6)
        assert region == REGION_E01 and abs(u - 0.5) <= 1e-3
        _, _, d_ref = segment_triangle_distances(a, b, tri, np.array([[0, 1, 2]]))
        assert abs(d_ref[0] - 1e-6) <= 1e-13, (angle, d_ref[0] - 1e-6)


def test_nearly_parallel_nearly_touching_picks_the_closer_end():
    # Found by the property tests: a shaft 1.3e-8 mm from an edge, parallel to it to
    # 1e-9, the distance rising 1e-9 mm along it. The slopes at the ends are within their
    # rounding, so they settle nothing; the closer end decides.
    tri = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 9.0], [0.0, 0.0, 0.0]])
    a, b = np.array([0.0, 0.0, 5.960464477539063e-08]), np.array([0.0, 1.0, 4.500000064214417])
    t = np.ascontiguousarray(tri.reshape(1, 9).T)
    *_, u, d2, _ = closest_segment_triangle(*a, *b, t, 0)
    want = 5.960464477539063e-08 * 2 / np.sqrt(85)  # a's distance to the edge's line
    assert u == 0.0 and abs(np.sqrt(d2) - want) <= 1e-15
    _, _, d_ref = segment_triangle_distances(a, b, tri, np.array([[0, 1, 2]]))
    assert abs(d_ref[0] - want) <= 1e-15


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=4, radius=30)
    verts = s.vertices * (1 + 0.05 * np.sin(3 * s.vertices[:, :1] / 30))
    mesh = Mesh(verts, s.faces)
    return mesh, CovarianceTree.build(mesh)


def test_shaft_segments_on_a_larger_mesh(sphere):
    mesh, tree = sphere
    rng = np.random.default_rng(5)
    for _ in range(25):
        # A 60 mm shaft from near the surface, pointing anywhere (in, out, along).
        p = mesh.vertices[rng.integers(len(mesh.vertices))] * rng.uniform(0.9, 1.1)
        u = rng.normal(size=3)
        check_segment_features(tree, mesh, p, p + 60 * u / np.linalg.norm(u), rng.uniform(0.0, 6.0))


def test_a_shaft_along_a_fine_sheet_finds_every_triangle_at_the_radius():
    """The ball test in front of the exact one (segment._near_slots): a 60 mm shaft lying
    along a wavy 0.25 mm sheet meets the boxes of thousands of triangles and the balls of
    few; at heights putting the sheet just inside and just beyond the radius, every
    triangle within it is still reported (brute force over all of them)."""
    x, y = np.meshgrid(np.linspace(-35.0, 35.0, 281), np.linspace(-4.0, 4.0, 33))
    z = 0.3 * np.sin(0.7 * x) * np.cos(1.3 * y)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(32)[:, None] * 281 + np.arange(280)[None, :]
    quads = np.stack([i, i + 1, i + 282, i + 281], axis=-1).reshape(-1, 4)
    mesh = Mesh(vertices, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))
    tree = CovarianceTree.build(mesh)
    radius = 1.3
    for lift in (radius - 0.31, radius - 0.3, radius + 0.29, radius + 0.3 - 1e-12):
        a, b = np.array([-30.0, 0.2, lift]), np.array([30.0, -0.1, lift])
        found = check_segment_features(tree, mesh, a, b, radius)
        _, _, d_tri = segment_triangle_distances(a, b, mesh.vertices, mesh.faces)
        assert (len(found) > 0) == bool((d_tri <= radius).any())


def test_overflowing_the_buffers_returns_everything(sphere):
    mesh, tree = sphere
    fresh = CovarianceTree.build(mesh)
    rng = np.random.default_rng(2)
    for _ in range(4):
        tree._segment_capacity = 1
        a, b = rng.uniform(-35, 35, 3), rng.uniform(-35, 35, 3)
        got, want = tree.features_near_segment(a, b, 8.0), fresh.features_near_segment(a, b, 8.0)
        assert len(got) > 1
        assert sorted(zip(got.kind, got.feature_id)) == sorted(zip(want.kind, want.feature_id))
        assert not tree._seen.any()
    kept = got.point.copy()
    tree.features_near_segment(-a, -b, 8.0)
    tree.features_within(a, 8.0)
    np.testing.assert_array_equal(got.point, kept)  # results are not shared buffers


@njit
def _compiled_caller(ends, radius, args, out_f, out_i):
    total = 0
    for k in range(ends.shape[0]):
        e = ends[k]
        total += segment_features_kernel(e[0], e[1], e[2], e[3], e[4], e[5], radius, *args, out_f, out_i)
    return total


def test_kernel_is_callable_from_numba(sphere):
    mesh, tree = sphere
    ends = np.random.default_rng(1).uniform(-35, 35, (10, 6))
    out_f, out_i = segment_outputs(4096)
    args = (tree.nodes_f, tree.nodes_i, tree._tri, tree._tri_feat, tree._feat_normals, tree._offsets, tree.perm)
    total = _compiled_caller(ends, 4.0, (*args, tree._stack, tree._seen, segment_workspace()), out_f, out_i)
    assert total == sum(len(tree.features_near_segment(e[:3], e[3:], 4.0)) for e in ends) > 0


@pytest.mark.parametrize(
    "a, b, radius, message",
    [
        ([0, 0, np.nan], [0, 0, 1], 1.0, "finite"),
        ([0, 0, 0], [0, np.inf, 1], 1.0, "finite"),
        ([0, 0], [0, 0, 1], 1.0, "3-vectors"),
        ([0, 0, 0], [0, 0, 1], -1.0, "radius"),
        ([0, 0, 0], [0, 0, 1], np.nan, "radius"),
    ],
)
def test_bad_queries_are_refused(sphere, a, b, radius, message):
    _, tree = sphere
    with pytest.raises(ValueError, match=message):
        tree.features_near_segment(a, b, radius)
