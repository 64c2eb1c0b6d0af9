"""The synthetic temporal bone (`ctfix phantom --kind temporal-bone`): deterministic, the
nerve in bone, structures apart, air cells as promised, masks that agree with the exact
distances (checked against dense samples, not the formulas), files ctfix reads back.

Everything runs on a 0.5 mm grid (the benchmark case is 0.2 mm; the layout and the air
cells do not depend on the grid).
"""

import json
import tomllib

import numpy as np
import pytest
from conftest import run_cli
from scipy import ndimage
from scipy.spatial import cKDTree

import ctfix.runtime.virtual_fixtures.set as fixture_set_module
from ctfix.ct.ingest import read_volume
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.scenarios import set_start
from ctfix.structures import read_segmentation, run_structures
from ctfix.structures.temporal_bone import (
    BONE_LABEL,
    CELL_BONE_MM,
    CELL_CORTEX_MM,
    NERVE_BONE_MM,
    SHAFT_PROXY_MM,
    STRUCTURE_GAP_MM,
    CapSheet,
    TemporalBoneParams,
    TubeChain,
    check_layout,
    structures_command,
    temporal_bone,
    temporal_bone_ct,
    temporal_bone_labels,
)

PARAMS = TemporalBoneParams(spacing_mm=0.5, seed=3)
NAMES = ["facial_nerve", "sigmoid_sinus", "carotid_artery", "dura", "temporal_bone"]
GUARDED = ["facial_nerve", "carotid_artery", "sigmoid_sinus"]


@pytest.fixture(scope="module")
def tb():
    return temporal_bone(PARAMS)


@pytest.fixture(scope="module")
def rasters(tb):
    return temporal_bone_labels(tb)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("tb") / "tb.nii.gz"
    run_cli("phantom", "--kind", "temporal-bone", "--spacing-mm", "0.5", "--seed", "3", "-o", out, check=True)
    return out


def _voxel_centres(tb) -> np.ndarray:
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in tb.shape_zyx), indexing="ij")
    ijk = np.stack([ii, jj, kk], axis=-1).astype(np.float64)
    return ijk @ tb.affine[:3, :3].T + tb.affine[:3, 3]


def _cap_samples(cap: CapSheet, n: int) -> np.ndarray:
    """Area-uniform points on the cap (a Fibonacci spiral in cos(beta)), independent of its code."""
    k = np.arange(n) + 0.5
    cos_b = 1.0 - (1.0 - np.cos(cap.half_angle_rad)) * k / n
    phi = np.pi * (1 + 5**0.5) * k
    e1 = np.cross(cap.axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(cap.axis, e1)
    sin_b = np.sqrt(1.0 - cos_b**2)[:, None]
    u = cos_b[:, None] * cap.axis + sin_b * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return cap.center_lps_mm + cap.sphere_radius_mm * u


def _core_oracle(shape) -> tuple[np.ndarray, float, float]:
    """Dense core samples of a structure, their radius and the sampling error bound, mm."""
    if isinstance(shape, TubeChain):
        line = shape.centerline(20_000)  # ~2 um apart
        return line, shape.radius_mm, 2e-3
    return _cap_samples(shape, 400_000), shape.half_thickness_mm, 0.03  # ~0.03 mm apart


def test_the_same_seed_gives_the_same_phantom(tb, rasters, written):
    again = temporal_bone(PARAMS)
    assert [s.to_dict() for s in again.structures] == [s.to_dict() for s in tb.structures]
    assert again.bone.to_dict() == tb.bone.to_dict()
    labels, air, margin = temporal_bone_labels(again)
    np.testing.assert_array_equal(labels, rasters[0])
    ct = temporal_bone_ct(again, labels, air, margin)
    np.testing.assert_array_equal(ct.hu, temporal_bone_ct(tb, *rasters).hu)
    # The command line, in another process, writes the same label map.
    seg = read_segmentation(written.with_name("tb_structures.nii.gz"))
    for s in seg.structures:
        i, j, k = s.offset_ijk
        nz, ny, nx = s.mask.shape
        np.testing.assert_array_equal(s.mask, rasters[0][k : k + nz, j : j + ny, i : i + nx] == s.label)
    other = temporal_bone(TemporalBoneParams(spacing_mm=0.5, seed=4))
    assert other.structure("facial_nerve").to_dict() != tb.structure("facial_nerve").to_dict()
    assert len(other.bone.cells) != len(tb.bone.cells) or not np.array_equal(
        other.bone.cells.seeds_lps_mm, tb.bone.cells.seeds_lps_mm
    )


def test_sizes_match_the_anatomy(tb):
    nerve, sinus, carotid = (tb.structure(n).shape for n in ("facial_nerve", "sigmoid_sinus", "carotid_artery"))
    assert 0.6 <= nerve.radius_mm <= 0.9 and 25.0 <= nerve.length_mm <= 45.0
    assert 4.0 <= sinus.radius_mm <= 5.0
    assert 2.2 <= carotid.radius_mm <= 2.8
    dura = tb.structure("dura").shape
    assert 2 * dura.half_thickness_mm == pytest.approx(1.0)
    # Tortuous: the nerve's arcs bend in many planes, not one.
    normals = np.array([np.cross(a.e1, a.e2) for a in nerve.parts])
    assert len(nerve.parts) >= 15 and np.linalg.svd(normals, compute_uv=False)[-1] > 0.3


def test_sdfs_are_exact_distances_and_volumes_exact(tb):
    rng = np.random.default_rng(5)
    for s in tb.structures:
        lo, hi = s.bounds_lps_mm()
        pts = rng.uniform(lo - 3, hi + 3, size=(3000, 3))
        core, radius, err = _core_oracle(s.shape)
        np.testing.assert_allclose(s.sdf(pts), cKDTree(core).query(pts)[0] - radius, atol=err, err_msg=s.name)
        mc = rng.uniform(lo, hi, size=(400_000, 3))
        assert np.mean(s.sdf(mc) < 0) * np.prod(hi - lo) == pytest.approx(s.volume_mm3, rel=0.03), s.name
        # The box holds the whole structure: no inside point on its faces.
        faces = rng.uniform(lo, hi, size=(20_000, 3))
        axis, rows = rng.integers(3, size=20_000), np.arange(20_000)
        faces[rows, axis] = np.where(rng.random(20_000) < 0.5, lo[axis], hi[axis])
        assert np.all(s.sdf(faces) > 0), s.name


def test_rasterized_masks_are_the_sdfs_at_voxel_centres(tb, rasters):
    labels, air, _ = rasters
    centres = _voxel_centres(tb)
    for s in tb.structures:
        np.testing.assert_array_equal(labels == s.label, s.sdf(centres) < 0, err_msg=s.name)
    # Air cells, from their definition against every other seed (not only the neighbours kept).
    cells = tb.bone.cells
    rng = np.random.default_rng(6)
    flat = centres.reshape(-1, 3)
    near = np.flatnonzero(cKDTree(cells.seeds_lps_mm).query(flat)[0] < cells.radii_mm.max())
    pick = rng.choice(near, size=min(4000, len(near)), replace=False)
    p = flat[pick]
    d2 = ((p[:, None, :] - cells.seeds_lps_mm[None]) ** 2).sum(-1)
    expect = np.zeros(len(p), bool)
    for k in range(len(cells)):
        own = d2[:, k] < cells.radii_mm[k] ** 2
        if not own.any():
            continue
        others = np.arange(len(cells)) != k
        gap = np.linalg.norm(cells.seeds_lps_mm[others] - cells.seeds_lps_mm[k], axis=1)
        # Distance to each bisector plane, positive on k's side.
        plane = (d2[own][:, others] - d2[own, k : k + 1]) / (2.0 * gap)
        expect[np.flatnonzero(own)] |= np.all(plane > cells.septum_mm / 2.0, axis=1)
    np.testing.assert_array_equal(air.reshape(-1)[pick], expect)
    assert not np.any(air & (labels != 0) & (labels != BONE_LABEL))


def test_the_nerve_lies_in_bone(tb, rasters):
    labels, air, margin = rasters
    nerve = labels == 1
    ring = ndimage.binary_dilation(nerve) & ~nerve
    assert ring.any() and np.all(labels[ring] == BONE_LABEL)
    assert np.all(margin[nerve] > NERVE_BONE_MM)
    # Against the cells' balls, by brute force over dense centreline points.
    shape = tb.structure("facial_nerve").shape
    line = shape.centerline(4000)
    cells = tb.bone.cells
    d = np.linalg.norm(line[:, None] - cells.seeds_lps_mm[None], axis=-1) - cells.radii_mm - shape.radius_mm
    assert d.min() >= NERVE_BONE_MM - 0.01
    report = check_layout(tb.structures, tb.bone.envelope, tb.affine, tb.shape_zyx)
    assert report["nerve_in_bone_mm"] >= NERVE_BONE_MM


def test_bone_margin_is_a_lower_bound_on_the_distance_out(tb):
    env = tb.bone.envelope
    rng = np.random.default_rng(7)
    lo, hi = env.center_lps_mm + env.box_lo_mm, env.center_lps_mm + env.box_hi_mm
    p = rng.uniform(lo, hi, size=(20_000, 3))
    m = env.margin_mm(p)
    p, m = p[m > 0.05][:300], m[m > 0.05][:300]
    # Every point within the margin of an inside point is inside (1000 directions each).
    dirs = rng.normal(size=(1000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    shell = p[:, None] + 0.999 * m[:, None, None] * dirs[None]
    assert np.all(env.margin_mm(shell) > 0)


def test_structures_are_apart(tb):
    cores = {s.name: _core_oracle(s.shape) for s in tb.structures}
    for i, a in enumerate(tb.structures):
        for b in tb.structures[i + 1 :]:
            (ca, ra, ea), (cb, rb, eb) = sorted((cores[a.name], cores[b.name]), key=lambda c: len(c[0]))
            reach = ra + rb + STRUCTURE_GAP_MM
            gap = cKDTree(cb).query(ca, distance_upper_bound=reach)[0].min() - ra - rb
            assert gap >= STRUCTURE_GAP_MM - ea - eb, (a.name, b.name, gap)


def test_air_cells_count_sizes_and_septa(tb):
    cells = tb.bone.cells
    assert 300 <= len(cells) <= 10_000
    lo, hi = PARAMS.cell_diameter_mm
    assert np.all((cells.radii_mm >= lo / 2) & (cells.radii_mm <= hi / 2))
    assert np.all(cells.inner_radii_mm() >= lo / 2 - 1e-9)  # every cell holds a 0.5 mm ball
    rng = np.random.default_rng(8)

    def samples(k, n=4000):
        u = rng.normal(size=(n, 3))
        u *= (rng.random(n) ** (1 / 3) / np.linalg.norm(u, axis=1))[:, None]
        p = cells.seeds_lps_mm[k] + cells.radii_mm[k] * u
        return p[cells.inside(k, p)]

    # No two sampled points of neighbouring cells closer than the septum.
    for k in rng.choice(len(cells), size=40, replace=False):
        pk = samples(k)
        assert len(pk) > 0
        for j in cells.neighbours[k][:6]:
            pj = samples(j)
            if len(pj):
                assert cKDTree(pk).query(pj)[0].min() >= cells.septum_mm - 1e-9
        # Bone all round: to the outside, to the structures, more to the nerve.
        assert tb.bone.envelope.margin_mm(pk).min() >= CELL_CORTEX_MM
        for s in tb.structures:
            assert s.sdf(pk).min() >= (NERVE_BONE_MM if s.name == "facial_nerve" else CELL_BONE_MM)


def test_ct_values(tb, rasters):
    labels, air, _ = rasters
    hu = temporal_bone_ct(tb, *rasters).hu
    assert hu.dtype == np.int16 and hu.shape == labels.shape
    deep_bone = ndimage.binary_erosion(labels == BONE_LABEL, iterations=2)
    assert 1000 < np.median(hu[deep_bone]) < 1800
    assert np.median(hu[air]) < -300  # small cells at 0.5 mm: partial volume
    assert abs(np.median(hu[labels == 0]) - 40) < 20


def test_written_files_read_back(tb, rasters, written):
    labels = rasters[0]
    stem = written.with_name("tb_structures")
    for path in (stem.with_name("tb_structures.seg.nrrd"), stem.with_name("tb_structures.nii.gz")):
        seg = read_segmentation(path)
        assert seg.names == NAMES
        np.testing.assert_allclose(seg.affine, tb.affine, atol=1e-9)
        for s in seg.structures:
            full = np.zeros(seg.shape_zyx, bool)
            i, j, k = s.offset_ijk
            nz, ny, nx = s.mask.shape
            full[k : k + nz, j : j + ny, i : i + nx] = s.mask
            np.testing.assert_array_equal(full, labels == NAMES.index(s.name) + 1, err_msg=f"{path.name} {s.name}")
    ct = read_volume(written)
    np.testing.assert_allclose(ct.affine, tb.affine, atol=1e-6)
    np.testing.assert_array_equal(ct.hu, temporal_bone_ct(tb, *rasters).hu)
    truth = json.loads(stem.with_name("tb_structures.truth.json").read_text())
    assert [s["name"] for s in truth["structures"]] == NAMES[:4]
    assert [s["shape"]["kind"] for s in truth["structures"]] == ["tube_chain"] * 3 + ["cap_sheet"]
    assert truth["bone"]["air_cells"]["count"] == len(tb.bone.cells)
    params = json.loads(written.with_name("tb.params.json").read_text())
    assert params["seed"] == 3 and params["spacing_mm"] == 0.5


def test_fixture_set_guards_the_structures(written, monkeypatch):
    text = written.with_name("tb_fixtures.toml").read_text()
    spec = tomllib.loads(text)
    assert spec["tool"] == {"burr_radius_mm": 0.5, "shaft_radius_mm": 0.6, "shaft_length_mm": 60.0}
    assert [f["structure"] for f in spec["fixture"]] == GUARDED
    assert all(f["margin_mm"] == 0.5 and f["slow_zone_mm"] == 2.0 for f in spec["fixture"])
    assert all(f["shaft_proxy_mm"] == SHAFT_PROXY_MM for f in spec["fixture"])
    assert structures_command("tb_structures.seg.nrrd", spec["structures"], "tb.nii.gz") in text
    # Mesh the guarded structures where the set looks for them, with the proxies the command
    # stores; the set loads them (it builds none) and has room.
    seg = written.with_name("tb_structures.seg.nrrd")
    run_structures(
        seg, written.with_name(spec["structures"]), shaft_proxy_mm=SHAFT_PROXY_MM, shaft_proxy_select=GUARDED
    )
    monkeypatch.setattr(fixture_set_module, "shaft_proxy", None)
    fs = load_fixture_set(written.with_name("tb_fixtures.toml"))
    assert all(p is not None and p[1] > 0 for p in fs.shaft_proxies)
    start = set_start(fs, np.random.default_rng(0), tool=fs.tool_model)
    assert fs.clearances_mm(start).min() >= 1.0


def test_cli_refuses_bad_options(tmp_path):
    out = tmp_path / "tb" / "tb.nii.gz"
    proc = run_cli("phantom", "--kind", "temporal-bone", "--spacing-mm", "0", "-o", out)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode != 0 and len(lines) == 1 and lines[0].startswith("ctfix: error: --spacing-mm")
    assert not out.parent.exists()
