"""The CT chain's memory-lean building blocks, each against an independent implementation.

Run-length components against scipy.ndimage.label, the half-edge closed-manifold test and
face components against trimesh and scipy's graph components, Taubin smoothing against
trimesh's filter, slab-wise decimation against the bound it must keep, and the decimation
that keeps the input around its defects against independent manifold and crossing checks.
"""

import numpy as np
import pytest
import trimesh
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage
from scipy.ndimage import gaussian_filter
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from ctfix.ct import repair
from ctfix.ct.deviation import surface_deviation
from ctfix.ct.repair import (
    RepairParams,
    SurfaceReference,
    accept_candidate,
    clean_mesh,
    decimate,
    decimate_and_repair,
    decimate_within,
    defect_vertices,
    tidy_decimated,
)
from ctfix.ct.runs import label_runs, paint_components
from ctfix.ct.surface import marching_cubes_binary, refine_vertices, uncross_faces
from ctfix.mesh import Mesh
from ctfix.mesh.intersect import self_intersecting_pairs
from ctfix.mesh.smoothing import taubin_smooth
from ctfix.mesh.topology import (
    drop_duplicate_faces,
    face_components,
    half_edges_paired,
    is_closed_manifold,
    signed_volume,
    unpaired_half_edges,
)

grids = st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)).flatmap(
    lambda shape: arrays(np.bool_, shape)
)


@settings(max_examples=examples(200), deadline=None)
@given(grid=grids, value=st.booleans(), step=st.integers(1, 2))
def test_run_components_equal_scipy_labels(grid, value, step):
    view = grid[:, ::step]  # strided views are labelled as they are
    runs = label_runs(view, value)
    labels, n = ndimage.label(view == value)
    assert runs.n == n
    # Same numbering (raster order of the first voxel), so sizes match one to one.
    np.testing.assert_array_equal(runs.sizes, np.bincount(labels.ravel(), minlength=n + 1)[1:])
    border = np.zeros(n + 1, bool)
    for axis in range(3):
        for end in (0, -1):
            border[np.take(labels, end, axis=axis).ravel()] = True
    np.testing.assert_array_equal(runs.touches_border, border[1:])
    selected = np.arange(n) % 2 == 0
    painted = view.copy()
    paint_components(painted, runs, selected, not value)
    expected = view.copy()
    expected[np.isin(labels, np.flatnonzero(selected) + 1)] = not value
    np.testing.assert_array_equal(painted, expected)


def _box_mesh(n=1):
    boxes = [trimesh.creation.box(extents=(1 + i, 2, 3)) for i in range(n)]
    for i, b in enumerate(boxes):
        b.apply_translation((10 * i, 0, 0))
    tm = trimesh.util.concatenate(boxes)
    return Mesh(tm.vertices, tm.faces)


@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_drop=st.integers(0, 3), n_flip=st.integers(0, 2))
def test_half_edge_test_matches_trimesh(seed, n_drop, n_flip):
    rng = np.random.default_rng(seed)
    tm = trimesh.creation.icosphere(subdivisions=1)
    faces = tm.faces.copy()
    faces = np.delete(faces, rng.choice(len(faces), n_drop, replace=False), axis=0)
    flip = rng.choice(len(faces), n_flip, replace=False)
    faces[flip] = faces[flip][:, ::-1]
    ref = trimesh.Trimesh(tm.vertices, faces, process=False)
    assert half_edges_paired(faces, len(tm.vertices)) == (ref.is_watertight and ref.is_winding_consistent)


@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_faces=st.integers(1, 60), n_vertices=st.integers(3, 40))
def test_face_components_match_scipy(seed, n_faces, n_vertices):
    faces = np.random.default_rng(seed).integers(0, n_vertices, size=(n_faces, 3))
    n, labels = face_components(faces, n_vertices)
    rows, cols = np.repeat(faces[:, 0], 2), faces[:, 1:].ravel()
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    ref = vertex_label[faces[:, 0]]
    assert n == len(np.unique(ref))
    # Same partition of the faces, whatever the numbering.
    pairs = np.unique(np.stack([labels, ref], axis=1), axis=0)
    assert len(pairs) == n


def test_duplicates_and_fins():
    faces = np.array([[0, 1, 2], [1, 2, 0], [0, 2, 3], [3, 2, 0], [1, 3, 2]])
    kept, dropped = drop_duplicate_faces(faces)
    # [0, 1, 2] twice (same winding): one kept; [0, 2, 3] and [3, 2, 0] form a fin: both go.
    np.testing.assert_array_equal(kept, [[0, 1, 2], [1, 3, 2]])
    assert dropped == 3


def test_taubin_matches_trimesh_and_keeps_volume():
    tm = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    rng = np.random.default_rng(0)
    noisy = tm.vertices + rng.normal(scale=0.2, size=tm.vertices.shape)
    ours = taubin_smooth(noisy, tm.faces, iterations=5, lamb=0.5, mu=-0.53)
    # trimesh's filter alternates v += lamb L and v -= nu L, one step per iteration.
    ref = trimesh.Trimesh(noisy.copy(), tm.faces, process=False)
    trimesh.smoothing.filter_taubin(ref, lamb=0.5, nu=0.53, iterations=10)
    np.testing.assert_allclose(ours, ref.vertices, atol=1e-9)
    before, after = signed_volume(noisy, tm.faces), signed_volume(ours, tm.faces)
    assert abs(after / before - 1) < 0.01
    radius = np.linalg.norm(ours, axis=1)
    assert radius.std() < 0.5 * np.linalg.norm(noisy, axis=1).std()


def test_signed_volume_matches_trimesh():
    tm = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    assert signed_volume(tm.vertices, tm.faces) == pytest.approx(tm.volume, rel=1e-12)
    assert signed_volume(tm.vertices, tm.faces[:, ::-1]) == pytest.approx(-tm.volume, rel=1e-12)


def test_refined_vertices_sit_on_the_iso_crossing():
    # A blurred step along x: bone (1000 HU) up to x = 9, 800 HU at x = 10, tissue (0 HU)
    # from x = 11. The fixed-level crossing of 500 HU lies at x = 10 + 300 / 800.
    hu = np.zeros((8, 8, 20), np.int16)
    x = np.arange(20)
    profile = np.clip(10.8 - x, 0.0, 1.0) * 1000
    hu[:] = np.rint(profile).astype(np.int16)
    mask = hu >= 500
    mask[[0, -1]] = mask[:, [0, -1]] = False
    verts, _ = marching_cubes_binary(mask, pad=1)
    on_x = (np.abs(verts[:, 2] - np.rint(verts[:, 2])) > 0.25) & (verts[:, 2] > 5)
    refined, levels = refine_vertices(verts, hu, mask, 500.0, offset_zyx=(-1, -1, -1))
    assert on_x.sum() > 10
    np.testing.assert_allclose(refined[on_x, 2] - 1, 10.375, atol=1e-9)
    assert np.all(levels == 500.0)
    # Padding off the grid reads as the lowest HU, and no vertex moves more than 0.45 voxel
    # beyond its grid edge.
    assert np.all(np.abs(refined - verts) <= 0.95 + 1e-12)


def test_slab_decimation_keeps_a_closed_manifold_within_bound():
    tm = trimesh.creation.icosphere(subdivisions=6, radius=30.0)  # 82k faces
    rng = np.random.default_rng(1)
    bumps = 1 + 0.05 * np.sin(3 * tm.vertices[:, 0] / 30) * np.cos(2 * tm.vertices[:, 1] / 30)
    raw = Mesh(tm.vertices * bumps[:, None] + rng.normal(scale=0.01, size=tm.vertices.shape), tm.faces)
    whole = tidy_decimated(decimate(raw, 0.9, block_faces=10**9))
    slabs = tidy_decimated(decimate(raw, 0.9, block_faces=15_000))
    assert is_closed_manifold(slabs)
    assert 0.09 * raw.n_faces <= slabs.n_faces <= 0.12 * raw.n_faces
    dev_whole = surface_deviation(whole, raw, 50_000)["hausdorff_mm"]
    dev_slabs = surface_deviation(slabs, raw, 50_000)["hausdorff_mm"]
    assert dev_slabs <= max(2.0 * dev_whole, 0.05), (dev_slabs, dev_whole)
    assert RepairParams().block_faces >= 100_000
    # At 98 % the strips left along the first cuts are many times the target: the second,
    # shifted pass must take the whole mesh to the target, not below it.
    deep = tidy_decimated(decimate(raw, 0.98, block_faces=15_000))
    assert is_closed_manifold(deep)
    assert 0.018 * raw.n_faces <= deep.n_faces <= 0.025 * raw.n_faces


@settings(max_examples=examples(100), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_extra=st.integers(0, 3),
    n_drop=st.integers(0, 2),
    n_flip=st.integers(0, 2),
    degenerate=st.booleans(),
)
def test_unpaired_half_edges_against_counting(seed, n_extra, n_drop, n_flip, degenerate):
    # A closed icosahedron, then faces dropped, flipped, extra faces on its edges (edges
    # of three and four faces) and degenerate ones, each half-edge judged by counting walks.
    rng = np.random.default_rng(seed)
    tm = trimesh.creation.icosphere(subdivisions=0)
    faces = np.delete(tm.faces, rng.choice(len(tm.faces), n_drop, replace=False), axis=0)
    flip = rng.choice(len(faces), n_flip, replace=False)
    faces[flip] = faces[flip][:, ::-1]
    n = len(tm.vertices)
    extra = [(*faces[rng.integers(len(faces))][[0, 1]], n + k) for k in range(n_extra)]
    faces = np.vstack([faces, np.asarray(extra, np.int64).reshape(-1, 3)])
    if degenerate:
        faces = np.vstack([faces, faces[rng.integers(len(faces))][[0, 0, 1]]])
    walks = {}
    for a, b in faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2):
        walks[a, b] = walks.get((a, b), 0) + 1
    half = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    expected = [a == b or walks[a, b] != 1 or walks.get((b, a), 0) != 1 for a, b in half]
    got = unpaired_half_edges(np.ascontiguousarray(faces), n + n_extra)
    np.testing.assert_array_equal(got, expected)
    assert half_edges_paired(faces, n + n_extra) == (not any(expected))


def test_frozen_faces_are_kept_and_met_vertex_for_vertex():
    tm = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    mesh = Mesh(tm.vertices, tm.faces)
    frozen = tm.triangles_center[:, 2] > 12.0  # a cap
    out = tidy_decimated(decimate(mesh, 0.8, 10**9, frozen))
    assert is_closed_manifold(out) and trimesh.Trimesh(out.vertices, out.faces, process=False).is_watertight
    assert out.n_faces < 0.4 * mesh.n_faces

    def keys(triangles):
        return {tuple(np.sort(t.round(9), axis=0).ravel()) for t in triangles}

    assert keys(mesh.vertices[mesh.faces[frozen]]) <= keys(out.vertices[out.faces])


def _ball_with_thin_sheets(seed):
    # A ball of bone with plates one voxel thick on one side, on a 0.5 mm grid: where
    # quadric edge collapse pinches the two sides of a plate together, tears a slit or
    # folds a face through another.
    z, y, x = np.mgrid[:40, :40, :40]
    sheets = np.abs(gaussian_filter(np.random.default_rng(seed).normal(size=(40, 40, 40)), 4.0)) < 0.004
    bone = ((z - 20) ** 2 + (y - 20) ** 2 + (x - 20) ** 2 < 14**2) | (sheets & (x < 12))
    padded = np.pad(bone[1:-1, 1:-1, 1:-1], 1).astype(np.float32)
    vertices, faces, _, _ = marching_cubes(padded, 0.5, spacing=(0.5, 0.5, 0.5))
    return clean_mesh(Mesh(vertices.astype(np.float64), faces), RepairParams(min_component_mm3=0.0), True)[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_decimation_keeps_the_input_around_its_defects(seed):
    raw = _ball_with_thin_sheets(seed)
    assert is_closed_manifold(raw)
    plain = tidy_decimated(decimate(raw, 0.7, 10**9))
    crossing = self_intersecting_pairs(plain.vertices, plain.faces)
    assert len(defect_vertices(plain)) > 0 and (not is_closed_manifold(plain) or len(crossing) > 0)
    reference = SurfaceReference(raw, 20_000)
    out, dev = decimate_within(raw, 0.7, reference, 10**9, None)
    assert is_closed_manifold(out) and len(self_intersecting_pairs(out.vertices, out.faces)) == 0
    assert len(defect_vertices(out)) == 0
    tm = trimesh.Trimesh(out.vertices, out.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert out.n_faces < 0.7 * raw.n_faces  # the plates keep many of theirs; the ball is decimated
    assert dev == reference.deviation(out)
    # With a bound, it holds on the samples, and on 50,000 others within a tenth.
    bounded, dev = decimate_within(raw, 0.7, reference, 10**9, 0.2)
    assert is_closed_manifold(bounded) and dev["hausdorff_mm"] <= 0.2
    assert surface_deviation(bounded, raw, 50_000, seed=7)["hausdorff_mm"] <= 0.22


def test_a_target_that_cannot_be_repaired_is_retried_with_more_faces(monkeypatch):
    # One round per level: the sheets' defects at 20 % of the faces are not all repaired,
    # and the surface was kept undecimated; at 30 % they are.
    monkeypatch.setattr(repair, "FREEZE_ROUNDS", 1)
    raw = _ball_with_thin_sheets(0)
    reference = SurfaceReference(raw, 20_000)
    target = int(0.2 * raw.n_faces)
    assert decimate_within(raw, 1.0 - target / raw.n_faces, reference, 10**9, None) == (None, None)
    out, report = decimate_and_repair(raw, RepairParams(target_faces=target, min_component_mm3=0.0))
    assert is_closed_manifold(out) and len(self_intersecting_pairs(out.vertices, out.faces)) == 0
    assert report["self_intersecting_pairs"] == 0 and report["method"] == "fast-simplification"
    assert repair.TARGET_GROWTH * target <= report["faces"] < 0.5 * raw.n_faces
    assert f"decimation to {target} faces could not be repaired" in " ".join(report["warnings"])


def test_a_level_whose_input_crosses_itself_fails():
    # Two closed spheres that cross: the crossing faces are the input's own, and no
    # freezing can take them away.
    a = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    b = a.copy().apply_translation([6.0, 0.0, 0.0])
    both = trimesh.util.concatenate([a, b])
    mesh = Mesh(both.vertices, both.faces)
    assert len(self_intersecting_pairs(mesh.vertices, mesh.faces)) > 0
    assert decimate_within(mesh, 0.5, SurfaceReference(mesh, 2000), 10**9, None) == (None, None)


def test_voxels_exactly_at_the_iso_level_give_no_zero_area_faces():
    # Bone at exactly the threshold puts each edge's crossing on the bone voxel's centre:
    # without care the vertices of several edges of one voxel coincide.
    from ctfix.ct.repair import decimate_and_repair
    from ctfix.ct.surface import SurfaceParams, extract_surface
    from ctfix.mesh.topology import nondegenerate_faces
    from ctfix.volume import Mask, Volume

    hu = np.full((20, 22, 24), -1000, np.int16)
    hu[4:15, 5:17, 6:19] = 226
    hu[8:11, 9:12, 10:13] = -1000  # an enclosed cavity too
    affine = np.diag([0.5, 0.6, 0.8, 1.0])
    volume = Volume(hu, affine)
    raw, _ = extract_surface(volume, Mask(hu >= 226, affine), SurfaceParams(smoothing="none"), hu_floor=226.0)
    assert nondegenerate_faces(raw.vertices, raw.faces).all()
    mesh, report = decimate_and_repair(raw, marching_cubes=True)
    assert is_closed_manifold(mesh) and report["repair"]["degenerate_faces_removed"] == 0


@settings(max_examples=examples(100), deadline=None)
@given(grid=grids, data=st.data())
def test_packed_mask_planes_round_trip(grid, data):
    from ctfix.volume import Mask, PackedMask

    packed = PackedMask.pack(Mask(grid, np.eye(4)))
    np.testing.assert_array_equal(packed.unpack().data, grid)
    z0 = data.draw(st.integers(0, grid.shape[0] - 1))
    z1 = data.draw(st.integers(z0 + 1, grid.shape[0]))
    np.testing.assert_array_equal(packed.planes(z0, z1), grid[z0:z1])


def test_surface_from_packed_mask_equals_surface_from_mask(phantom_path):
    from ctfix.ct.ingest import read_volume
    from ctfix.ct.segment import segment_bone
    from ctfix.ct.surface import extract_surface
    from ctfix.volume import PackedMask

    volume = read_volume(phantom_path)
    mask, _ = segment_bone(volume)
    a, stats_a = extract_surface(volume, mask)
    b, stats_b = extract_surface(volume, PackedMask.pack(mask))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert stats_a == stats_b


def test_candidates_with_crossing_faces_are_refused():
    a = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=15.0).apply_translation([25.0, 0.0, 0.0])
    apart = trimesh.util.concatenate([a, b.copy().apply_translation([40.0, 0.0, 0.0])])
    overlapping = trimesh.util.concatenate([a, b])  # each sphere closed, the two cross
    reference = SurfaceReference(Mesh(apart.vertices, apart.faces), 2000)
    assert accept_candidate(Mesh(apart.vertices, apart.faces), reference)[0] is not None
    assert accept_candidate(Mesh(overlapping.vertices, overlapping.faces), reference) == (None, None)


def test_surface_undoes_crossings_back_to_the_midpoints():
    s = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    folded = s.vertices + np.random.default_rng(5).normal(0, 1.5, s.vertices.shape)
    assert len(self_intersecting_pairs(folded, s.faces)) > 0
    left = uncross_faces(folded, s.vertices, s.faces)
    assert left == 0 and len(self_intersecting_pairs(folded, s.faces)) == 0
    kept = np.any(folded != s.vertices, axis=1)
    assert kept.any()  # only the crossing faces' vertices went back, not all
