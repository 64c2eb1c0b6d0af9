"""Self-crossing face pairs against an exact all-pairs oracle and Open3D."""

import itertools
from fractions import Fraction

import numpy as np
import pytest
import trimesh
from conftest import examples
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from oracle import box_overlapping_pairs, crossing_pairs
from scipy.spatial.transform import Rotation

from ctfix.mesh.intersect import self_intersecting_pairs


@settings(max_examples=examples(30), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31),
    n_faces=st.integers(2, 40),
    n_vertices=st.integers(3, 30),
    spread=st.sampled_from([1.0, 10.0, 1e3]),
    grid=st.booleans(),
)
def test_random_meshes_match_exact_oracle(seed, n_faces, n_vertices, spread, grid):
    rng = np.random.default_rng(seed)
    # Shared vertices (folds around them count, touching there does not); on a coarse
    # grid, many vertices lie exactly on other faces' planes and edges (touches).
    vertices = rng.uniform(0, spread, (n_vertices, 3))
    if grid:
        vertices = np.round(vertices / spread * 4) * spread / 4
    vertices += rng.uniform(-1e4, 1e4, 3)
    faces = np.stack([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)])
    np.testing.assert_array_equal(self_intersecting_pairs(vertices, faces), crossing_pairs(vertices, faces))


def test_generic_soups_match_open3d():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    for _ in range(5):  # no shared vertices, general position: every test agrees
        vertices = rng.uniform(0, 10, (120, 3))
        faces = np.arange(120).reshape(40, 3)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
        theirs = np.unique(np.sort(np.asarray(mesh.get_self_intersecting_triangles()), axis=1), axis=0)
        ours = self_intersecting_pairs(vertices, faces)
        assert len(ours) > 0
        np.testing.assert_array_equal(ours, theirs)


def test_folds_and_clean_meshes():
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=30.0)
    assert len(self_intersecting_pairs(sphere.vertices, sphere.faces)) == 0
    noisy = sphere.vertices + np.random.default_rng(3).normal(0, 6.0, sphere.vertices.shape)
    ours = self_intersecting_pairs(noisy, sphere.faces)
    assert len(ours) > 0
    np.testing.assert_array_equal(ours, crossing_pairs(noisy, sphere.faces))
    # A face folded through its neighbour around their shared vertex counts; faces that
    # only touch (a shared edge; an edge lying on the other face, from beneath) do not.
    v = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0.5, 0.5, -1], [0.5, 0.5, 1], [1, 1, 0]], float)
    assert self_intersecting_pairs(v, np.array([[0, 1, 2], [0, 3, 4]])).tolist() == [[0, 1]]
    assert len(self_intersecting_pairs(v, np.array([[0, 1, 2], [1, 5, 2], [0, 5, 3]]))) == 0
    assert self_intersecting_pairs(v, np.array([[0, 1, 2]])).shape == (0, 2)
    # A zero-area face (two vertices at one point) is a segment; through a face, it crosses.
    v = np.vstack([v, v[3]])
    assert self_intersecting_pairs(v, np.array([[0, 1, 2], [3, 4, 6]])).tolist() == [[0, 1]]


# --- degenerate crossings: through vertices, along edges, in symmetry planes ------------

ROTATION = Rotation.from_euler("xyz", [0.3, 0.7, 1.1]).as_matrix()  # generic: no symmetry left


def _sphere_pair(r_a, r_b, offset, subdivisions=3):
    a = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r_a)
    b = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r_b).apply_translation(offset)
    return trimesh.util.concatenate([a, b]), len(a.faces)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("r_b, distance", [(20.0, 20.0), (20.0, 10.0), (15.0, 25.0)])
def test_axis_aligned_sphere_pairs_cross_like_rotated_ones(axis, r_b, distance):
    # Moved along an axis, the two icospheres keep their symmetry planes in common: edges
    # of both lie in them and meet there. With equal radii the pair is mirror-symmetric,
    # every crossing face's chord coincides with its mirror image's and each edge meets
    # its mirror edge exactly in the mirror plane (the old test found no pair at all).
    offset = np.zeros(3)
    offset[axis] = distance
    m, n_a = _sphere_pair(20.0, r_b, offset)
    assert m.is_watertight
    for vertices in (m.vertices, m.vertices @ ROTATION.T):
        pairs = self_intersecting_pairs(vertices, m.faces)
        assert len(pairs) > 0
        assert np.all((pairs[:, 0] < n_a) & (pairs[:, 1] >= n_a))  # one face of each sphere


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_sphere_pairs_that_touch_or_stay_apart_do_not_cross(axis):
    # At 35 mm the spheres' extreme vertices, (20, 0, 0) and (-15, 0, 0) + 35, coincide:
    # the surfaces touch at one point. At 40 mm they are apart.
    for distance in (35.0, 40.0):
        offset = np.zeros(3)
        offset[axis] = distance
        m, _ = _sphere_pair(20.0, 15.0, offset)
        for vertices in (m.vertices, m.vertices @ ROTATION.T):
            assert len(self_intersecting_pairs(vertices, m.faces)) == 0


def test_spheres_crossing_through_a_shared_vertex_position():
    # b's leftmost vertex moved exactly onto a vertex of a inside b's reach: the
    # intersection curve passes through that point (two vertex ids, one position).
    a = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=15.0)
    q = b.vertices[np.argmin(b.vertices[:, 0])]
    for p in a.vertices[a.vertices[:, 0] > 10.0]:
        offset = p - q
        if np.array_equal(q + offset, p):
            break
    moved = b.vertices + offset
    assert np.any(np.all(moved == p, axis=1))
    m = trimesh.util.concatenate([a, trimesh.Trimesh(moved, b.faces, process=False)])
    ours = self_intersecting_pairs(m.vertices, m.faces)
    assert len(ours) > 0 and len(self_intersecting_pairs(m.vertices @ ROTATION.T, m.faces)) > 0
    np.testing.assert_array_equal(ours, crossing_pairs(m.vertices, m.faces, box_overlapping_pairs(m.vertices, m.faces)))


@pytest.mark.parametrize(
    "r_b, offset", [(20.0, (20.0, 0.0, 0.0)), (20.0, (0.0, 12.5, 0.0)), (20.0, (0.0, 0.0, 20.0)), (15.0, (25.0, 0, 0))]
)
def test_axis_aligned_sphere_pairs_match_exact_oracle(r_b, offset):
    m, _ = _sphere_pair(20.0, r_b, offset, subdivisions=2)
    for vertices in (m.vertices, m.vertices @ ROTATION.T):
        ours = self_intersecting_pairs(vertices, m.faces)
        assert len(ours) > 0
        np.testing.assert_array_equal(ours, crossing_pairs(vertices, m.faces, box_overlapping_pairs(vertices, m.faces)))


def test_crossing_along_an_edge_counts_touching_along_it_does_not():
    # Face B, and two faces sharing edge (3, 4), which lies inside B (in B's plane).
    v = np.array([[-4, -4, 0], [4, -4, 0], [0, 4, 0], [-1, 0, 0], [1, 0, 0], [0, 2, 1], [0, -2, -1], [0, -2, 1]], float)
    # The surface goes through B along the edge (one face above, one below): both count.
    through = np.array([[0, 1, 2], [3, 4, 5], [4, 3, 6]])
    assert self_intersecting_pairs(v, through).tolist() == [[0, 1], [0, 2]]
    # A tent standing on B along the edge (both faces above): a touch.
    tent = np.array([[0, 1, 2], [3, 4, 5], [4, 3, 7]])
    assert len(self_intersecting_pairs(v, tent)) == 0
    for faces in (through, tent):
        np.testing.assert_array_equal(self_intersecting_pairs(v, faces), crossing_pairs(v, faces))


def test_crossing_along_collinear_edges_needs_alternating_faces():
    # Two hinges (two faces on one edge each) on the x axis, their edges overlapping.
    # About the axis: hinge A at angles 0 and 180 (flat, in z = 0), hinge B at 90 and
    # 270 (flat, in y = 0): the surfaces alternate, they cross. With hinge B at 45 and
    # 135 (both on one side of A), they touch.
    v = np.array(
        [
            [0, 0, 0], [4, 0, 0], [2, 2, 0], [2, -2, 0],  # hinge A: edge 0-1
            [1, 0, 0], [5, 0, 0], [3, 0, 2], [3, 0, -2],  # hinge B: edge 4-5
            [3, 2, 2], [3, -2, 2],
        ],
        float,
    )  # fmt: skip
    cross = np.array([[0, 1, 2], [1, 0, 3], [4, 5, 6], [5, 4, 7]])
    assert self_intersecting_pairs(v, cross).tolist() == [[0, 2], [0, 3], [1, 2], [1, 3]]
    touch = np.array([[0, 1, 2], [1, 0, 3], [4, 5, 8], [5, 4, 9]])
    assert len(self_intersecting_pairs(v, touch)) == 0
    for faces in (cross, touch):
        np.testing.assert_array_equal(self_intersecting_pairs(v, faces), crossing_pairs(v, faces))


def _octahedron(center, radius, subdivisions):
    """The L1 ball |x - center|_1 <= radius as a closed mesh (outward faces), each face
    split into 4 ``subdivisions`` times (midpoints: exact halves)."""
    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    faces = []
    for sx, sy, sz in itertools.product((1, -1), repeat=3):
        tri = [0 if sx > 0 else 1, 2 if sy > 0 else 3, 4 if sz > 0 else 5]
        faces.append(tri if sx * sy * sz > 0 else tri[::-1])
    m = trimesh.Trimesh(v, np.array(faces), process=False)
    for _ in range(subdivisions):
        m = m.subdivide()
    return m.vertices * radius + center, m.faces


@settings(max_examples=examples(100), deadline=None)
@given(
    c1=st.tuples(*[st.integers(-3, 3)] * 3),
    c2=st.tuples(*[st.integers(-3, 3)] * 3),
    r1=st.integers(1, 4),
    r2=st.integers(1, 4),
    sub1=st.integers(0, 1),
    sub2=st.integers(0, 1),
)
def test_grid_octahedra_cross_exactly_when_they_interpenetrate(c1, c2, r1, r2, sub1, sub2):
    # Integer octahedra: vertices on the other's faces and edges, edges meeting edges and
    # lying in faces, touching at vertices and along edges, all in exact coordinates.
    # Faces in one plane are not looked for (the module notes): those cases are left out.
    c1, c2 = np.array(c1), np.array(c2)
    for s in itertools.product((1, -1), repeat=3):
        assume(np.dot(s, c1) + r1 != np.dot(s, c2) + r2 and np.dot(s, c1) + r1 != np.dot(s, c2) - r2)
    v1, f1 = _octahedron(c1, r1, sub1)
    v2, f2 = _octahedron(c2, r2, sub2)
    vertices, faces = np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])
    ours = self_intersecting_pairs(vertices, faces)
    np.testing.assert_array_equal(ours, crossing_pairs(vertices, faces))
    distance = np.abs(c1 - c2).sum()
    interpenetrate = abs(r1 - r2) < distance < r1 + r2  # else apart, nested or touching
    assert (len(ours) > 0) == interpenetrate
    if interpenetrate:  # rounding does not undo a crossing this deep
        assert len(self_intersecting_pairs(vertices @ ROTATION.T, faces)) > 0


@settings(max_examples=examples(150), deadline=None)
@given(
    seed=st.integers(0, 2**31),
    n_faces=st.integers(2, 24),
    n_vertices=st.integers(4, 14),
    size=st.integers(1, 3),
    scale=st.sampled_from([1.0, 0.1, 3.0, 1e-3]),
    shift=st.sampled_from([0.0, -7.3, 1e4]),
)
def test_grid_soups_match_exact_oracle(seed, n_faces, n_vertices, size, scale, shift):
    # Vertices on a grid of 2-4 points a side: coplanar edges, edges along edges, vertices
    # on faces and on each other, shared edges of several faces. Scaled and shifted, the
    # differences are no longer exact and the exact fallback decides the signs.
    rng = np.random.default_rng(seed)
    vertices = rng.integers(0, size + 1, (n_vertices, 3)) * scale + shift
    faces = np.stack([rng.choice(n_vertices, 3, replace=False) for _ in range(n_faces)])
    np.testing.assert_array_equal(self_intersecting_pairs(vertices, faces), crossing_pairs(vertices, faces))


@settings(max_examples=examples(300), deadline=None)
@given(
    seed=st.integers(0, 2**31),
    magnitude=st.integers(-3, 5),
    shift=st.sampled_from([0.0, 1.0, -7.3, 1e4]),
    kind=st.sampled_from(["in plane", "grid", "rotated grid"]),
)
def test_a_vertex_on_the_plane_of_a_face_crosses_it_by_the_exact_orientation_sign(seed, magnitude, shift, kind):
    # Face A, and face B whose vertex d lies on A's plane up to rounding (or exactly, or a
    # grid step off it) inside A, its other two vertices well to one side. B crosses A
    # exactly when d is strictly on the other side; touching A at d alone is no crossing.
    # So the two answers (B's far side below, then above) are the exact sign of the
    # orientation of (a0, a1, a2, d), computed here in rational arithmetic.
    rng = np.random.default_rng(seed)
    scale = 10.0**magnitude
    if kind == "in plane":  # d rounded onto the plane of a random triangle
        a = rng.uniform(-1, 1, (3, 3)) * scale + shift
        s, t = rng.uniform(0.2, 0.35, 2)
        d = a[0] + s * (a[1] - a[0]) + t * (a[2] - a[0])
    else:  # a tilted grid triangle and a grid point at, or a step from, its plane at (1, 1)
        h = rng.integers(-2, 3, 3)
        corner = rng.integers(-2, 3, 3)
        a = (corner + np.array([[0, 0, h[0]], [4, 0, h[1]], [0, 4, h[2]]])) * scale + shift
        k = round((2 * h[0] + h[1] + h[2]) / 4) + rng.integers(-1, 2)
        d = (corner + np.array([1, 1, k])) * scale + shift
        if kind == "rotated grid":  # coplanar up to (or exactly after) rounding
            a, d = a @ ROTATION.T, ROTATION @ d
    exact = [[Fraction(float(x)) for x in p] for p in (*a, d)]
    u, w, t = ([y - x for x, y in zip(exact[0], q)] for q in exact[1:])
    det = u[0] * (w[1] * t[2] - w[2] * t[1]) + u[1] * (w[2] * t[0] - w[0] * t[2]) + u[2] * (w[0] * t[1] - w[1] * t[0])
    normal = np.cross(a[1] - a[0], a[2] - a[0])  # det > 0: d on this side of A
    normal /= np.linalg.norm(normal)
    along = (a[1] - a[0]) / np.linalg.norm(a[1] - a[0])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    for far_side, crosses in ((-1.0, det > 0), (1.0, det < 0)):
        q, r = (d + scale * (3.0 * far_side * normal + side * 0.5 * along) for side in (1.0, -1.0))
        found = self_intersecting_pairs(np.vstack([a, d, q, r]), faces).tolist()
        assert found == ([[0, 1]] if crosses else []), (kind, float(det), far_side)


def test_small_faces_far_apart_keep_their_cells():
    # Two tiny crossing pairs 1e7 mm apart: grid cells of 4x the faces' size would number
    # over 2^63, and wrapped cell keys lost the far pair.
    v = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0], [2e-4, 2e-4, -1e-3], [2e-4, 2e-4, 1e-3], [3e-4, 3e-4, 1e-3]])
    vertices = np.vstack([v, v + 1e7])
    faces = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]])
    assert self_intersecting_pairs(vertices, faces).tolist() == [[0, 1], [2, 3]]


def test_restricted_search_finds_the_same_pairs():
    # ``among`` (the faces a repair moved) keeps exactly the crossings that involve them,
    # those decided by the faces across an edge included.
    m, _ = _sphere_pair(20.0, 20.0, (20.0, 0.0, 0.0))
    full = self_intersecting_pairs(m.vertices, m.faces)
    among = np.random.default_rng(1).random(len(m.faces)) < 0.3
    keep = among[full[:, 0]] | among[full[:, 1]]
    np.testing.assert_array_equal(self_intersecting_pairs(m.vertices, m.faces, among), full[keep])
    v = np.array([[-4, -4, 0], [4, -4, 0], [0, 4, 0], [-1, 0, 0], [1, 0, 0], [0, 2, 1], [0, -2, -1]], float)
    through = np.array([[0, 1, 2], [3, 4, 5], [4, 3, 6]])
    assert self_intersecting_pairs(v, through, np.array([False, False, True])).tolist() == [[0, 2]]
