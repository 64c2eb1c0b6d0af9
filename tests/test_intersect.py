"""Self-crossing face pairs against an exact all-pairs oracle and Open3D."""

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracle import crossing_pairs

from ctfix.mesh.intersect import self_intersecting_pairs


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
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
