"""Critical structures: every segmentation form read alike, meshes against exact surfaces,
the stage's outputs and refusals, and the real 3D Slicer segmentations in ../shared/data.

The phantom's structures have exact signed distances, so the meshes are scored against
the truth, not against another mesher.
"""

import itertools
import json
import shutil

import nibabel
import nrrd
import numpy as np
import pytest
import slicerio
from conftest import ROOT, examples
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage
from scipy.spatial import cKDTree

from ctfix.ct.deviation import DistanceField
from ctfix.ct.phantom import SCALP_MM, PhantomParams, outer_radius_mm, thickness_mm, true_surface_mesh
from ctfix.errors import InputError
from ctfix.mesh import face_normals, load_mesh
from ctfix.mesh.sampling import surface_samples
from ctfix.mesh.topology import face_components, is_closed_manifold, signed_volume
from ctfix.structures import (
    MeshParams,
    Structure,
    file_stems,
    phantom_structures,
    read_segmentation,
    run_structures,
    structure_mesh,
    write_phantom_structures,
)
from ctfix.structures.phantom import ArcTube, Capsule
from ctfix.structures.slicer import write_seg_nrrd
from ctfix.structures.stage import boxes_overlap
from ctfix.volume import write_image

SPACING_MM = 0.5  # the phantom structures' grid
NAMES = ["facial_nerve", "sigmoid_sinus", "ear_canal", "mastoid_cavity"]


def _surface_points(structure, n_line=160, n_sphere=160):
    """Points on an analytic tube's surface: sphere points around centerline samples that
    lie on the boundary (the sphere's centre is their closest axis point)."""
    k = np.arange(n_sphere) + 0.5
    phi, theta = np.arccos(1 - 2 * k / n_sphere), np.pi * (1 + 5**0.5) * k
    sphere = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    pts = (structure.shape.centerline(n_line)[:, None] + structure.shape.radius_mm * sphere).reshape(-1, 3)
    return pts[np.abs(structure.sdf(pts)) < 1e-6]


def _xml_label_extension(table: dict) -> nibabel.nifti1.Nifti1Extension:
    # The header extension TotalSegmentator's --ml output carries (ecode 0, Caret-style XML).
    body = "".join(
        f'<Label Key="{k}" Red="1.0" Green="0.0" Blue="0.0" Alpha="1"><![CDATA[{v}]]></Label>\n'
        for k, v in table.items()
    )
    xml = (
        '<?xml version="1.0" encoding="UTF-8"?> <CaretExtension>  <Date><![CDATA[2013-07-14T05:45:09]]></Date>'
        '   <VolumeInformation Index="0">   <LabelTable>\n' + body + "\n  </LabelTable>  <StudyMetaDataLinkSet>  "
        "</StudyMetaDataLinkSet>  <VolumeType><![CDATA[Label]]></VolumeType>   </VolumeInformation>"
        "</CaretExtension>\n              "
    )
    return nibabel.nifti1.Nifti1Extension(0, xml.encode("utf-8"))


@pytest.fixture(scope="module")
def truth():
    return {s.name: s for s in phantom_structures()}


@pytest.fixture(scope="module")
def forms(tmp_path_factory):
    """The phantom's structures in every supported form."""
    root = tmp_path_factory.mktemp("forms")
    paths = write_phantom_structures(root / "phantom")
    label_img = nibabel.load(str(paths["label_map"]))
    labels_xyz = np.asarray(label_img.dataobj)
    table = {int(k): v for k, v in json.loads(paths["json"].read_text()).items()}
    # Label map with only a colour table beside it, as .ctbl and as .txt.
    for suffix in ("ctbl", "txt"):
        shutil.copy(paths["label_map"], root / f"slicer_{suffix}.nii.gz")
        shutil.copy(paths["ctbl"], root / f"slicer_{suffix}.{suffix}")
    # The same label map as NRRD (with the colour table) and MHA (with the JSON table).
    seg = read_segmentation(paths["label_map"])
    labels_zyx = np.ascontiguousarray(labels_xyz.T)
    write_image(labels_zyx, seg.affine, root / "nrrdmap.nrrd")
    shutil.copy(paths["ctbl"], root / "nrrdmap.ctbl")
    write_image(labels_zyx, seg.affine, root / "mhamap.mha")
    shutil.copy(paths["json"], root / "mhamap.json")
    # TotalSegmentator --ml: the table in the NIfTI header; and its per-structure folder.
    ml = nibabel.Nifti1Image(labels_xyz, label_img.affine)
    ml.header.extensions.append(_xml_label_extension(table))
    nibabel.save(ml, str(root / "ml.nii.gz"))
    folder = root / "totalseg"
    folder.mkdir()
    for value, name in table.items():
        nibabel.save(
            nibabel.Nifti1Image((labels_xyz == value).astype(np.uint8), label_img.affine),
            str(folder / f"{name}.nii.gz"),
        )
    nibabel.save(nibabel.Nifti1Image(np.zeros_like(labels_xyz), label_img.affine), str(folder / "vertebrae_C1.nii.gz"))
    return {
        "seg_nrrd": paths["seg_nrrd"],
        "label_json": paths["label_map"],
        "label_ctbl": root / "slicer_ctbl.nii.gz",
        "label_txt": root / "slicer_txt.nii.gz",
        "label_nrrd": root / "nrrdmap.nrrd",
        "label_mha": root / "mhamap.mha",
        "ml_nifti": root / "ml.nii.gz",
        "totalseg": folder,
        "_paths": paths,
    }


@pytest.fixture(scope="module")
def meshes(forms):
    seg = read_segmentation(forms["label_json"])
    return {s.name: (s, *structure_mesh(s)) for s in seg.structures}


# --- the analytic phantom structures -----------------------------------------------------


def test_sdf_is_the_exact_signed_distance(truth):
    rng = np.random.default_rng(3)
    for s in truth.values():
        lo, hi = s.bounds_lps_mm()
        pts = rng.uniform(lo - 3, hi + 3, size=(3000, 3))
        dense = s.shape.centerline(10_000)  # samples at most 2.4e-3 mm apart: 1.2e-3 mm error at most
        axis_d = cKDTree(dense).query(pts)[0]
        np.testing.assert_allclose(s.sdf(pts), axis_d - s.shape.radius_mm, atol=2e-3)
        # The exact volume formula against Monte Carlo in the bounding box (1 % standard error or better).
        mc = rng.uniform(lo, hi, size=(200_000, 3))
        mc_volume = np.mean(s.sdf(mc) < 0) * np.prod(hi - lo)
        assert mc_volume == pytest.approx(s.volume_mm3, rel=0.03)


def test_arc_through_three_points_passes_through_them():
    a, b, c = np.array([1.0, 2.0, 3.0]), np.array([4.0, 6.0, 2.0]), np.array([9.0, 5.0, 1.0])
    arc = ArcTube.through(a, b, c, 0.5)
    assert np.abs(arc.axis_distance(np.stack([a, b, c]))).max() < 1e-9
    np.testing.assert_allclose(arc.centerline(3)[[0, 2]], [a, c], atol=1e-9)
    # A point off the arc's angular range is nearest to an end.
    beyond = a + 3.0 * (a - b)
    assert arc.axis_distance(beyond[None])[0] == pytest.approx(np.linalg.norm(beyond - a))


def test_phantom_structures_sit_in_the_temporal_bone(truth):
    params = PhantomParams()
    center = np.asarray(params.center_lps_mm)
    outer, inner = true_surface_mesh(params, subdivisions=5)
    to_outer, to_inner = DistanceField(outer), DistanceField(inner)

    def radial(points):  # (distance from the centre, inner table radius, outer table radius)
        rel = points - center
        rho = np.linalg.norm(rel, axis=1)
        u = rel / rho[:, None]
        r_out = outer_radius_mm(u, params.scale)
        return rho, r_out - thickness_mm(u, params.scale), r_out

    assert [truth[n].label for n in NAMES] == [1, 2, 3, 4]
    assert {n: truth[n].role for n in NAMES} == {
        "facial_nerve": "keep_out",
        "sigmoid_sinus": "keep_out",
        "ear_canal": "keep_out",
        "mastoid_cavity": "keep_in",
    }
    nerve = truth["facial_nerve"]
    assert 2 * nerve.shape.radius_mm == pytest.approx(1.5)
    line = nerve.shape.centerline(200)
    rho, r_in, r_out = radial(line)
    assert np.all((rho > r_in) & (rho < r_out))  # the axis runs through the bone
    clear = np.minimum(to_outer.distance(line), to_inner.distance(line)) - nerve.shape.radius_mm
    assert clear.min() >= 1.3  # measured 1.36 mm: the whole tube is in bone with room around it
    assert nerve.shape.arc_radius_mm * nerve.shape.angle_rad > 20.0  # a curved tube, 23.7 mm long

    sinus = truth["sigmoid_sinus"]
    assert 2 * sinus.shape.radius_mm == pytest.approx(8.0)
    line = sinus.shape.centerline(200)
    rho, r_in, _ = radial(line)
    assert np.all(rho < r_in)  # on the brain side
    gap = to_inner.distance(line) - sinus.shape.radius_mm
    assert -0.3 <= gap.min() and gap.max() <= 0.3  # against the inner table (measured -0.18 .. 0.11 mm)

    canal = truth["ear_canal"].shape
    rho, r_in, r_out = radial(np.stack([canal.p0_lps_mm, canal.p1_lps_mm]))
    assert rho[1] > r_out[1] + SCALP_MM * params.scale  # opens outside the scalp
    assert r_in[0] < rho[0] < r_out[0]  # ends in the bone ...
    assert to_inner.distance(canal.p0_lps_mm[None])[0] - canal.radius_mm > 0.3  # ... short of the inner table

    cavity = truth["mastoid_cavity"].shape
    rho, r_in, r_out = radial(np.stack([cavity.p0_lps_mm, cavity.p1_lps_mm]))
    assert rho[1] > r_out[1]  # open toward the outside
    assert to_inner.distance(cavity.p0_lps_mm[None])[0] - cavity.radius_mm > 1.0  # its floor stays in bone

    clearance = {}
    for a, b in itertools.combinations(NAMES, 2):
        clearance[a, b] = min(
            truth[b].sdf(_surface_points(truth[a])).min(), truth[a].sdf(_surface_points(truth[b])).min()
        )
    assert min(clearance.values()) > 1.0, clearance  # disjoint, so one label map holds them
    # The surgeon's margins: the planned cavity passes 1.5 mm from the nerve, 2 mm from the sinus.
    assert clearance["facial_nerve", "mastoid_cavity"] == pytest.approx(1.5, abs=0.2)
    assert clearance["sigmoid_sinus", "mastoid_cavity"] == pytest.approx(2.0, abs=0.3)


def test_phantom_files_are_fine_and_small(forms, truth):
    paths = forms["_paths"]
    assert sum(p.stat().st_size for p in paths.values()) < 200_000  # measured about 14 kB in all
    seg = read_segmentation(paths["label_map"])
    assert np.allclose(seg.structures[0].spacing_mm, SPACING_MM)
    assert 2 * truth["facial_nerve"].shape.radius_mm / SPACING_MM >= 3  # the nerve is 3 voxels across
    assert json.loads(paths["json"].read_text()) == {"1": NAMES[0], "2": NAMES[1], "3": NAMES[2], "4": NAMES[3]}
    recorded = json.loads(paths["truth"].read_text())["structures"]
    assert [r["name"] for r in recorded] == NAMES
    assert recorded[0]["volume_mm3"] == pytest.approx(truth["facial_nerve"].volume_mm3)


# --- readers ---------------------------------------------------------------------------


def test_every_form_gives_the_same_structures_and_meshes(forms):
    reference = read_segmentation(forms["seg_nrrd"])
    assert reference.names == NAMES and reference.format == "seg.nrrd"
    expected_formats = {
        "label_json": "label_map",
        "label_ctbl": "label_map",
        "label_txt": "label_map",
        "label_nrrd": "label_map",
        "label_mha": "label_map",
        "ml_nifti": "nifti_label_xml",
        "totalseg": "totalsegmentator_folder",
    }
    nerve_ref, _ = structure_mesh(reference.get("facial_nerve"))
    for form, fmt in expected_formats.items():
        seg = read_segmentation(forms[form])
        assert seg.format == fmt
        # A folder lists its files alphabetically; the tables keep their label order.
        assert seg.names == (sorted(NAMES) if form == "totalseg" else NAMES), form
        assert seg.shape_zyx == reference.shape_zyx
        np.testing.assert_allclose(seg.affine, reference.affine, atol=1e-4)  # NIfTI stores float32
        for name in NAMES:
            s, r = seg.get(name), reference.get(name)
            assert s.offset_ijk == r.offset_ijk and np.array_equal(s.mask, r.mask), (form, name)
            np.testing.assert_allclose(s.affine, r.affine, atol=1e-4)
        nerve, _ = structure_mesh(seg.get("facial_nerve"))
        assert np.array_equal(nerve.faces, nerve_ref.faces)
        np.testing.assert_allclose(nerve.vertices, nerve_ref.vertices, atol=1e-4)
    # Only the TotalSegmentator folder has an empty mask: skipped and said so, an error when asked for.
    folder = read_segmentation(forms["totalseg"])
    assert any("vertebrae_C1" in w for w in folder.warnings)
    with pytest.raises(InputError, match="vertebrae_C1.*empty"):
        read_segmentation(forms["totalseg"], select=["vertebrae_C1"])


def test_select_reads_the_named_structures_in_order(forms):
    for form in ("seg_nrrd", "label_json", "ml_nifti", "totalseg"):
        seg = read_segmentation(forms[form], select=["mastoid_cavity", "facial_nerve"])
        assert seg.names == ["mastoid_cavity", "facial_nerve"], form


@pytest.mark.parametrize("form", ["seg_nrrd", "label_json", "label_ctbl", "ml_nifti", "totalseg"])
def test_unknown_name_lists_the_names_there(forms, form):
    with pytest.raises(InputError) as err:
        read_segmentation(forms[form], select=["facial nerve"])
    message = str(err.value)
    assert str(forms[form]) in message and "'facial nerve'" in message
    assert all(repr(n) in message for n in NAMES)
    assert "\n" not in message


def test_ras_nrrd_is_read_in_lps(forms, tmp_path):
    voxels, header = nrrd.read(str(forms["seg_nrrd"]))
    flip = np.diag([-1.0, -1.0, 1.0])
    header["space"] = "right-anterior-superior"
    header["space directions"] = header["space directions"] @ flip  # rows are the i, j, k axes
    header["space origin"] = flip @ header["space origin"]
    ras = tmp_path / "ras.seg.nrrd"
    nrrd.write(str(ras), voxels, header)
    seg, reference = read_segmentation(ras), read_segmentation(forms["seg_nrrd"])
    np.testing.assert_allclose(seg.affine, reference.affine, atol=1e-9)
    assert all(np.array_equal(s.mask, r.mask) for s, r in zip(seg.structures, reference.structures))
    # A plain RAS NRRD label map (read by ITK) with a table: the same LPS geometry.
    labels = np.zeros(voxels.shape, np.uint8)
    for s in reference.structures:
        i, j, k = s.offset_ijk
        box = labels[i : i + s.mask.shape[2], j : j + s.mask.shape[1], k : k + s.mask.shape[0]]
        box[s.mask.T] = s.label
    plain = {k: header[k] for k in ("space", "space directions", "space origin")}
    nrrd.write(str(tmp_path / "ras_map.nrrd"), labels, {**plain, "kinds": ["domain"] * 3, "encoding": "gzip"})
    shutil.copy(forms["_paths"]["json"], tmp_path / "ras_map.json")
    plain_seg = read_segmentation(tmp_path / "ras_map.nrrd")
    assert plain_seg.format == "label_map"
    np.testing.assert_allclose(plain_seg.affine, reference.affine, atol=1e-6)
    assert all(np.array_equal(s.mask, r.mask) for s, r in zip(plain_seg.structures, reference.structures))


def test_overlapping_segments_are_read_from_their_layers(tmp_path):
    affine = np.diag([0.5, 0.5, 0.5, 1.0])
    zz, yy, xx = np.mgrid[:20, :20, :20]
    ball = (xx - 9.5) ** 2 + (yy - 9.5) ** 2 + (zz - 9.5) ** 2 < 36
    slab = (zz > 8) & (zz < 12)
    path = write_seg_nrrd(tmp_path / "overlap.seg.nrrd", [ball, slab], ["ball", "slab"], affine)
    assert slicerio.read_segmentation(str(path))["voxels"].ndim == 4  # two layers
    seg = read_segmentation(path)
    assert [s.layer for s in seg.structures] == [0, 1]
    for s, mask in zip(seg.structures, (ball, slab)):
        full = np.zeros_like(mask)
        i, j, k = s.offset_ijk
        full[k : k + s.mask.shape[0], j : j + s.mask.shape[1], i : i + s.mask.shape[2]] = s.mask
        assert np.array_equal(full, mask)


def test_bad_inputs_name_the_file(forms, tmp_path):
    def refuses(path, pattern, **kw):
        with pytest.raises(InputError, match=pattern) as err:
            read_segmentation(path, **kw)
        assert str(path) in str(err.value) and "\n" not in str(err.value)

    # A label map without a table.
    alone = tmp_path / "alone.nii.gz"
    shutil.copy(forms["label_json"], alone)
    refuses(alone, r"label table.*alone\.json")
    # Unreadable files.
    for name in ("broken.seg.nrrd", "broken.nii.gz"):
        (tmp_path / name).write_bytes(b"\x00not an image" * 10)
    (tmp_path / "broken.json").write_text('{"1": "x"}')
    refuses(tmp_path / "broken.seg.nrrd", "not a readable")
    refuses(tmp_path / "broken.nii.gz", "not a readable")
    refuses(tmp_path / "missing.seg.nrrd", "no such file")
    refuses(tmp_path / "notes.docx", "no such file")
    (tmp_path / "notes.docx").write_text("x")
    refuses(tmp_path / "notes.docx", "not a segmentation")
    # A malformed table is named itself.
    bad_table = tmp_path / "badtable.nii.gz"
    shutil.copy(forms["label_json"], bad_table)
    (tmp_path / "badtable.json").write_text("{1: nerve")
    with pytest.raises(InputError, match="badtable.json: not valid JSON"):
        read_segmentation(bad_table)
    # An empty segment, asked for by name; unasked, it is skipped with a warning.
    voxels, header = nrrd.read(str(forms["seg_nrrd"]))
    seg = slicerio.read_segmentation(str(forms["seg_nrrd"]))
    slicerio.add_segment(seg, np.zeros(seg["voxels"].shape, bool), {"id": "chorda_tympani", "name": "chorda_tympani"})
    empty = tmp_path / "empty.seg.nrrd"
    slicerio.write_segmentation(str(empty), seg)
    refuses(empty, "'chorda_tympani' is empty", select=["chorda_tympani"])
    assert any("chorda_tympani" in w for w in read_segmentation(empty).warnings)
    # Non-finite and degenerate geometry.
    for name, key, value, pattern in (
        ("nan.seg.nrrd", "space origin", np.array([np.nan, 0.0, 0.0]), "non-finite"),
        ("flat.seg.nrrd", "space directions", np.diag([0.5, 0.5, 0.0]), "degenerate"),
        ("coplanar.seg.nrrd", "space directions", np.array([[0.5, 0, 0], [0, 0.5, 0], [0.5, 0.5, 0]]), "coplanar"),
    ):
        changed = dict(header)
        changed[key] = value
        nrrd.write(str(tmp_path / name), voxels, changed)
        refuses(tmp_path / name, pattern)
    # A TotalSegmentator folder whose masks are on different grids.
    folder = tmp_path / "mixed"
    folder.mkdir()
    write_image(np.ones((4, 4, 4), bool), np.eye(4), folder / "a.nii.gz")
    write_image(np.ones((4, 4, 5), bool), np.eye(4), folder / "b.nii.gz")
    with pytest.raises(InputError, match=r"b\.nii\.gz: its grid differs"):
        read_segmentation(folder)
    # A mask stored as float is thresholded at 0.5; a fractional label map is refused.
    soft = tmp_path / "soft"
    soft.mkdir()
    write_image(np.full((4, 4, 4), 0.7, np.float32), np.eye(4), soft / "nerve.nii.gz")
    assert read_segmentation(soft).get("nerve").voxels == 64
    write_image(np.full((4, 4, 4), 0.7, np.float32), np.eye(4), tmp_path / "soft.nii.gz")
    (tmp_path / "soft.json").write_text('{"1": "nerve"}')
    refuses(tmp_path / "soft.nii.gz", "non-integer")
    (tmp_path / "nomasks").mkdir()
    refuses(tmp_path / "nomasks", "no <name>.nii.gz masks")


def test_colour_table_and_json_variants(tmp_path):
    from ctfix.structures.readers import read_label_table

    ctbl = tmp_path / "t.ctbl"
    ctbl.write_text("# Color table\n0 Background 0 0 0 0\n1 facial_nerve 255 0 0 255  # note\n7 sinus\n")
    table, colors = read_label_table(ctbl)
    assert table == {1: "facial_nerve", 7: "sinus"} and colors[1] == (1.0, 0.0, 0.0)
    js = tmp_path / "t.json"
    js.write_text('{"facial_nerve": 1, "sinus": 7}')
    assert read_label_table(js)[0] == {1: "facial_nerve", 7: "sinus"}
    js.write_text('{"0": "background"}')
    with pytest.raises(InputError, match="names no label"):
        read_label_table(js)


# --- meshing ---------------------------------------------------------------------------


def test_meshes_lie_on_the_analytic_surfaces(meshes, truth):
    for name, (_, mesh, stats) in meshes.items():
        exact = truth[name]
        d_vox = exact.sdf(surface_samples(mesh, 20_000)) / SPACING_MM
        assert np.abs(d_vox).mean() < 0.25, (name, np.abs(d_vox).mean())  # measured 0.09-0.11 voxel
        assert abs(d_vox.mean()) < 0.05, name  # no shrinking or swelling (measured |bias| <= 0.015 voxel)
        assert is_closed_manifold(mesh) and stats["watertight"] and stats["components"] == 1, name
        assert stats["self_intersecting_pairs"] == 0
        assert stats["mesh_volume_mm3"] == pytest.approx(exact.volume_mm3, rel=0.03), name  # measured <= 0.8 %
        # Outward: stepping off a face along its normal leaves the structure.
        n = face_normals(mesh.vertices, mesh.faces)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        c = mesh.vertices[mesh.faces].mean(axis=1)
        assert np.mean(exact.sdf(c + 0.1 * n) > exact.sdf(c - 0.1 * n)) > 0.99, name
        # Every vertex stays within half an edge of the raw midpoint surface.
        assert stats["max_vertex_shift_mm"] <= 0.45 * SPACING_MM + 1e-9
        assert stats["hausdorff_to_raw_mm"] <= 0.45 * SPACING_MM + 1e-6
        assert stats["volume_ratio"] == pytest.approx(1.0, abs=1e-3)


def _rotated_grid(spacing_mm, shape_zyx, origin_lps_mm):
    ax, ay, az = np.deg2rad([17.0, -23.0, 31.0])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rz @ ry @ rx * np.asarray(spacing_mm, np.float64)
    affine[:3, 3] = origin_lps_mm
    kk, jj, ii = np.meshgrid(*(np.arange(n) for n in shape_zyx), indexing="ij")
    centres = np.stack([ii, jj, kk], -1) @ affine[:3, :3].T + affine[:3, 3]
    return affine, centres


def test_a_nerve_two_voxels_across_stays_one_closed_tube():
    spacing = 0.5
    affine, centres = _rotated_grid(spacing, (56, 56, 56), np.zeros(3))
    middle = centres[28, 28, 28]
    nerve = ArcTube.through(middle + [-9.0, -4.0, -6.0], middle + [0.5, 2.0, 0.0], middle + [8.0, -3.0, 7.0], 0.5)
    mask = nerve.sdf(centres) < 0
    structure = Structure("nerve", 1, "synthetic", mask, affine)
    mesh, stats = structure_mesh(structure)
    assert stats["components"] == 1 and stats["watertight"] and is_closed_manifold(mesh)
    assert stats["mask_components"] == 1
    d_vox = nerve.sdf(surface_samples(mesh, 20_000)) / spacing
    assert np.abs(d_vox).mean() < 0.25  # measured 0.12 voxel
    assert stats["mesh_volume_mm3"] == pytest.approx(structure.mask_volume_mm3, rel=0.01)
    assert stats["mesh_volume_mm3"] == pytest.approx(nerve.volume_mm3, rel=0.1)
    # Smoothing alone (edge-constrained, no volume matching) keeps it one closed tube but
    # encloses only 55 % of the mask's volume (measured): the volume matching puts it back.
    thin, thin_stats = structure_mesh(structure, MeshParams(match_volume=False))
    assert thin_stats["components"] == 1 and thin_stats["watertight"]
    assert thin_stats["mesh_volume_mm3"] < 0.8 * stats["mesh_volume_mm3"]


def test_a_large_structure_keeps_its_volume_on_an_anisotropic_grid():
    spacing = (0.6, 0.8, 1.25)
    affine, centres = _rotated_grid(spacing, (24, 40, 46), np.zeros(3))
    ball = Capsule(centres[12, 20, 23] - [3.0, 0.0, 0.0], centres[12, 20, 23] + [3.0, 1.0, 0.0], 7.0)
    structure = Structure("ball", 1, "synthetic", ball.sdf(centres) < 0, affine)
    mesh, stats = structure_mesh(structure)
    assert stats["watertight"] and stats["components"] == 1
    assert stats["mesh_volume_mm3"] == pytest.approx(structure.mask_volume_mm3, rel=0.01)
    assert stats["mesh_volume_mm3"] == pytest.approx(ball.volume_mm3, rel=0.02)
    d_mm = ball.sdf(surface_samples(mesh, 20_000))
    assert np.abs(d_mm).mean() < 0.25 * np.mean(spacing)


def test_a_thin_branch_on_a_large_body_is_not_thinned():
    # One volume for the whole structure must not swell the body and leave the branch thin.
    spacing = 0.5
    affine, centres = _rotated_grid(spacing, (60, 60, 60), np.zeros(3))
    middle = centres[30, 30, 30]
    body = Capsule(middle - [6.0, 0.0, 0.0], middle - [5.0, 0.0, 0.0], 7.0)
    branch = Capsule(middle - [5.0, 0.0, 0.0], middle + [9.0, 5.0, 6.0], 0.6)

    def sdf(p):
        return np.minimum(body.sdf(p), branch.sdf(p))

    structure = Structure("sinus_with_vein", 1, "synthetic", sdf(centres) < 0, affine)
    mesh, stats = structure_mesh(structure)
    assert stats["components"] == 1 and stats["watertight"]
    samples = surface_samples(mesh, 50_000)
    d_vox = sdf(samples) / spacing
    on_branch = branch.sdf(samples) < body.sdf(samples)
    assert abs(d_vox[on_branch].mean()) < 0.05  # measured +0.017 voxel (one uniform shift left it at -0.136)
    assert abs(d_vox[~on_branch].mean()) < 0.05
    assert np.abs(d_vox).mean() < 0.25


@settings(max_examples=examples(40), deadline=None)
@given(mask=st.tuples(st.integers(1, 7), st.integers(1, 7), st.integers(1, 7)).flatmap(lambda s: arrays(np.bool_, s)))
def test_any_mask_gives_a_closed_mesh_separating_its_voxels(mask):
    if not mask.any():
        return
    affine = np.diag([0.5, -0.7, 1.1, 1.0])  # a mirroring affine must still give outward faces
    structure = Structure("random", 1, "synthetic", mask, affine)
    mesh, stats = structure_mesh(structure, MeshParams(n_samples=200))
    assert is_closed_manifold(mesh) and signed_volume(mesh.vertices, mesh.faces) > 0
    # One surface per 18-connected piece and per enclosed (6-connected) pocket.
    _, n_background = ndimage.label(np.pad(~mask, 1, constant_values=True))
    expected = ndimage.label(mask, ndimage.generate_binary_structure(3, 2))[1] + n_background - 1
    assert face_components(mesh.faces, len(mesh.vertices))[0] == expected == stats["components"]
    assert stats["components"] == stats["mask_components"] + stats["mask_cavities"]
    # Inside voxel centres lie inside the mesh, outside ones outside.
    kk, jj, ii = np.meshgrid(*(np.arange(-1, n + 1) for n in mask.shape), indexing="ij")
    centres = np.stack([ii, jj, kk], -1).reshape(-1, 3) @ affine[:3, :3].T + affine[:3, 3]
    inside = np.pad(mask, 1).ravel()
    assert np.array_equal(DistanceField(mesh).inside(centres), inside)


def test_decimation_keeps_the_mesh_closed_and_bounded(meshes):
    structure, _, full = meshes["sigmoid_sinus"]
    mesh, stats = structure_mesh(structure, MeshParams(max_error_mm=0.1))
    assert stats["watertight"] and stats["components"] == 1
    assert stats["faces"] < 0.5 * full["faces"]
    assert stats["decimation"]["hausdorff_mm"] <= 0.1 + 1e-9


# --- the stage -------------------------------------------------------------------------


def test_stage_writes_meshes_qa_and_records(forms, tmp_path):
    out = tmp_path / "out"
    result = run_structures(forms["seg_nrrd"], out, ct_path=ROOT / "data" / "phantom_head.nii.gz")
    records = json.loads((out / "structures.json").read_text())
    assert [r["name"] for r in records["structures"]] == NAMES
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "structures" and manifest["frame"] == {"coordinates": "LPS", "units": "mm"}
    assert set(manifest["inputs"]) == {"segmentation", "ct"}
    geometry = manifest["metrics"]["geometry"]
    assert geometry["grids_match"] is False and geometry["segmentation_inside_ct"] is True
    assert result["structures"] == records["structures"]
    for r in records["structures"]:
        for key in ("label", "source", "voxels", "mask_volume_mm3", "mesh_volume_mm3", "faces", "components"):
            assert r[key] is not None
        assert r["watertight"] and r["components"] == 1 and r["hausdorff_to_raw_mm"] < 0.25
        stl, ply = load_mesh(out / r["stl"]), load_mesh(out / r["ply"])
        assert is_closed_manifold(stl) and stl.n_faces == r["faces"]
        assert ply.sha256() == r["mesh_sha256"]  # the PLY keeps the vertex order and float32 coordinates
        assert (out / r["qa"]).stat().st_size > 5_000


def test_stage_records_matching_grids_and_refuses_another_scan(forms, tmp_path):
    seg = read_segmentation(forms["label_json"])
    same_grid = tmp_path / "ct_same.nii.gz"
    write_image(np.zeros(seg.shape_zyx, np.int16), seg.affine, same_grid)
    result = run_structures(forms["label_json"], tmp_path / "same", select=["facial_nerve"], ct_path=same_grid)
    assert result["geometry"]["grids_match"] is True
    assert set(result["manifest"]["inputs"]) == {"segmentation", "label_table", "ct"}
    far = seg.affine.copy()
    far[:3, 3] += [0.0, 0.0, 300.0]  # another patient position
    far_ct = tmp_path / "ct_far.nii.gz"
    write_image(np.zeros((8, 8, 8), np.int16), far, far_ct)
    with pytest.raises(InputError, match="does not overlap the CT"):
        run_structures(forms["label_json"], tmp_path / "far", ct_path=far_ct)
    assert not (tmp_path / "far").exists()


def test_stage_leaves_nothing_when_a_structure_fails(forms, tmp_path, monkeypatch):
    import ctfix.structures.stage as stage

    calls = []

    def failing_qa(structure, mesh, path):
        calls.append(structure.name)
        if len(calls) == 2:
            raise OSError("disk full")
        return path

    monkeypatch.setattr(stage, "write_structure_qa", failing_qa)
    with pytest.raises(OSError, match="disk full"):
        run_structures(forms["seg_nrrd"], tmp_path / "out", select=["facial_nerve", "ear_canal"])
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="no structure named"):
        run_structures(forms["seg_nrrd"], tmp_path / "out2", select=["stapes"])
    assert not (tmp_path / "out2").exists()


def test_names_become_safe_unique_file_names(tmp_path):
    assert file_stems(["left/right lung", "left right  lung", "Left Right Lung", "../x", ":", "a.b"]) == [
        "left_right_lung",
        "left_right_lung_2",
        "Left_Right_Lung_3",
        "x",
        "structure",
        "a.b",
    ]
    zz, yy, xx = np.mgrid[:12, :12, :12]
    masks = [(xx < 5) & (zz > 2), (xx > 6) & (yy > 3), (zz < 2) & (yy < 3)]
    names = ["left/right lung", "left right lung", "tumour: grade 2"]
    path = write_seg_nrrd(tmp_path / "names.seg.nrrd", masks, names, np.diag([1.0, 1.0, 2.0, 1.0]))
    result = run_structures(path, tmp_path / "out")
    assert [r["name"] for r in result["structures"]] == names
    for stem in ("left_right_lung", "left_right_lung_2", "tumour_grade_2"):
        assert (tmp_path / "out" / f"{stem}.stl").is_file() and (tmp_path / "out" / "qa" / f"{stem}.png").is_file()


def test_boxes_overlap_is_exact_for_rotated_grids():
    def box(corner, edges):
        edges = np.asarray(edges, np.float64)
        c = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
        return np.asarray(corner) + c @ edges, edges

    cube = box([0, 0, 0], np.eye(3))
    s = np.sqrt(0.5)
    # Rotated 45 degrees about S: its axis-aligned box overlaps the cube's, the boxes do not.
    rotated = box([1.6 - s, 1.6, 0.0], [[s, -s, 0], [s, s, 0], [0, 0, 1]])
    assert rotated[0].min(axis=0)[0] < 1.0 and rotated[0].min(axis=0)[1] < 1.0
    assert not boxes_overlap(*cube, *rotated)
    assert boxes_overlap(*cube, *box([0.5, 0.5, 0.5], np.eye(3)))
    assert not boxes_overlap(*cube, *box([1.0, 0.0, 0.0], np.eye(3)))  # touching is not overlapping


# --- real 3D Slicer segmentations ------------------------------------------------------


@pytest.fixture(scope="module")
def slicer_data(shared_data):
    folder = shared_data / "segmentations"
    if not (folder / "Segmentation.seg.nrrd").is_file():
        pytest.skip(f"3D Slicer segmentations not present in {folder}")
    return folder


def test_real_seg_nrrd_matches_slicerio_and_its_ct(slicer_data, tmp_path):
    path = slicer_data / "Segmentation.seg.nrrd"
    seg = read_segmentation(path)
    reference = slicerio.read_segmentation(str(path))
    assert seg.names == [s["name"] for s in reference["segments"]]
    for s, ref in zip(seg.structures, reference["segments"]):
        assert s.voxels == int(slicerio.segment_mask(reference, ref["id"]).sum()) and s.label == ref["labelValue"]
    np.testing.assert_allclose(seg.affine, reference["ijkToLPS"])
    result = run_structures(
        path, tmp_path / "out", select=["cervical vertebral column"], ct_path=slicer_data / "CTChest4.nrrd"
    )
    assert result["geometry"]["grids_match"] is True
    record = result["structures"][0]
    assert record["watertight"] and record["voxels"] == 1216
    assert record["mesh_volume_mm3"] == pytest.approx(record["mask_volume_mm3"], rel=0.01)


def test_real_overlapping_seg_nrrd_reads_layers(slicer_data):
    path = slicer_data / "SegmentationOverlapping.seg.nrrd"
    seg = read_segmentation(path)
    assert len(seg.names) == 8
    sphere = seg.get("overlapping sphere")
    assert sphere.layer == 1 and sphere.voxels == 19139
    full = np.zeros(seg.shape_zyx, bool)
    i, j, k = sphere.offset_ijk
    full[k : k + sphere.mask.shape[0], j : j + sphere.mask.shape[1], i : i + sphere.mask.shape[2]] = sphere.mask
    reference = slicerio.read_segmentation(str(path))
    tissue = slicerio.segment_mask(reference, "Segment_7").T
    assert np.any(full & tissue)  # it overlaps another segment: only layers can hold both
    mesh, stats = structure_mesh(sphere)
    assert stats["watertight"] and stats["components"] == stats["mask_components"]
    assert stats["mesh_volume_mm3"] == pytest.approx(stats["mask_volume_mm3"], rel=0.01)
