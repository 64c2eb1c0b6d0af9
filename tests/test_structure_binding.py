"""A fixture binds to exactly the structure it names (issue 25, section 2), and a fixture
set's sizes are bounded and said in one short line (section 4).

Every case drives the command line in this process, as a user would: ``ctfix
structures``, ``ctfix run`` and ``ctfix simulate --fixtures``. Expected figures come from
outside ctfix: hashlib for the files' SHA-256, ITK's NRRD reader for the header names,
SimpleITK's physical-to-index map for how much of a segmentation lies on the CT.
"""

import hashlib
import json
import shutil

import nrrd
import numpy as np
import pytest
import SimpleITK as sitk
import slicerio
import trimesh
from conftest import ROOT
from test_hostile import assert_one_line_refusal, cli

from ctfix.errors import InputError
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.structures import MeshParams, read_segmentation, run_structures
from ctfix.structures.slicer import write_seg_nrrd
from ctfix.volume import write_image

SEG = ROOT / "data" / "phantom_head_structures.seg.nrrd"
CT = ROOT / "data" / "phantom_head.nii.gz"
FAST = ("--smoothing-iterations", "2")


def edited_seg(tmp_path, name, edit):
    """The bundled phantom segmentation with its NRRD header edited by ``edit(header)``."""
    voxels, header = nrrd.read(str(SEG))
    edit(header)
    path = tmp_path / f"{name}.seg.nrrd"
    nrrd.write(str(path), voxels, header)
    return path


def fixture_set(folder, structures, *fixtures, tool=""):
    """A set file in ``folder`` guarding each ``(structure, role, margin)`` of ``fixtures``."""
    text = f'structures = "{structures}"\n{tool}'
    for structure, role, margin in fixtures:
        text += f'[[fixture]]\nstructure = "{structure}"\nrole = "{role}"\nmargin_mm = {margin}\n'
    path = folder / "set.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def structures_dir(tmp_path_factory):
    """The phantom's nerve and ear canal, as ``ctfix structures`` writes them."""
    out = tmp_path_factory.mktemp("binding") / "structures"
    run_structures(SEG, out, select=["facial_nerve", "ear_canal"], params=MeshParams(smoothing_iterations=2))
    return out


def copy_structures(src, dst):
    shutil.copytree(src, dst)
    return dst


# -- duplicate names, shared label values --------------------------------------------------


def test_duplicate_segment_names_are_refused_listing_them(tmp_path, capsys):
    path = edited_seg(tmp_path, "dup", lambda h: h.__setitem__("Segment1_Name", "facial_nerve"))
    code, _, err = cli(capsys, "structures", path, "-o", tmp_path / "out", *FAST)
    assert_one_line_refusal(code, err, path.name, "'facial_nerve': Segment0, Segment1")
    assert not (tmp_path / "out").exists()


def test_a_set_naming_a_structure_two_records_share_is_refused(structures_dir, tmp_path, capsys):
    folder = copy_structures(structures_dir, tmp_path / "structures")
    index = json.loads((folder / "structures.json").read_text())
    nerve = next(r for r in index["structures"] if r["name"] == "facial_nerve")
    canal = next(r for r in index["structures"] if r["name"] == "ear_canal")
    index["structures"].append({**canal, "name": "facial_nerve"})  # the canal's mesh, under the nerve's name
    (folder / "structures.json").write_text(json.dumps(index))
    path = fixture_set(tmp_path, "structures", ("facial_nerve", "keep_out", 0.5))
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture facial_nerve", "2 structures named 'facial_nerve'")
    assert nerve["ply"] in err and canal["ply"] in err
    # A set that names only the structure with one record is not affected.
    assert load_fixture_set(fixture_set(tmp_path, "structures", ("ear_canal", "keep_out", 0.5))).names == ["ear_canal"]


def test_two_segments_with_one_label_value_in_a_layer_are_refused(tmp_path, capsys):
    path = edited_seg(tmp_path, "shared", lambda h: h.__setitem__("Segment1_LabelValue", "1"))
    code, _, err = cli(capsys, "structures", path, "-o", tmp_path / "out", *FAST)
    assert_one_line_refusal(code, err, path.name, "Segment0 ('facial_nerve')", "Segment1 ('sigmoid_sinus')")
    assert "label value 1 in layer 0" in err and not (tmp_path / "out").exists()


# -- the mesh a fixture guards is the one ctfix structures wrote ----------------------------


def test_structures_json_records_each_files_sha256(structures_dir):
    records = json.loads((structures_dir / "structures.json").read_text())["structures"]
    assert [r["name"] for r in records] == ["facial_nerve", "ear_canal"]
    for r in records:
        for kind in ("stl", "ply"):
            assert r["sha256"][kind] == hashlib.sha256((structures_dir / r[kind]).read_bytes()).hexdigest()


def test_a_replaced_mesh_file_is_refused_naming_it(structures_dir, tmp_path, capsys):
    folder = copy_structures(structures_dir, tmp_path / "structures")
    path = fixture_set(tmp_path, "structures", ("facial_nerve", "keep_out", 0.5), ("ear_canal", "keep_out", 0.5))
    assert load_fixture_set(path).names == ["facial_nerve", "ear_canal"]  # as written: accepted
    shutil.copy(folder / "ear_canal.ply", folder / "facial_nerve.ply")
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture facial_nerve", str(folder / "facial_nerve.ply"), "SHA-256 differs")
    assert not (tmp_path / "sim").exists()


@pytest.mark.parametrize("named", ["../outside.ply", "/tmp/outside.ply", "sub/../../outside.ply"])
def test_a_mesh_path_outside_the_structures_folder_is_refused(structures_dir, tmp_path, capsys, named):
    folder = copy_structures(structures_dir, tmp_path / "structures")
    shutil.copy(folder / "facial_nerve.ply", tmp_path / "outside.ply")
    index = json.loads((folder / "structures.json").read_text())
    index["structures"][0]["ply"] = named
    (folder / "structures.json").write_text(json.dumps(index))
    path = fixture_set(tmp_path, "structures", ("facial_nerve", "keep_out", 0.5))
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture facial_nerve", f"names a mesh file outside {folder}")


def test_a_structure_name_cannot_reach_outside_its_folder(tmp_path):
    folder = tmp_path / "structures"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).export(tmp_path / "ball.ply")
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": "../ball"}]}))
    with pytest.raises(InputError, match="names a mesh file outside"):
        load_fixture_set(fixture_set(tmp_path, "structures", ("../ball", "keep_out", 0.5)))


# -- nothing dropped or chosen silently ----------------------------------------------------


def test_a_segment_missing_its_header_fields_keeps_its_voxels_with_a_warning(tmp_path, capsys):
    def drop(header):
        for key in [k for k in header if k.startswith("Segment1_")]:
            del header[key]

    path = edited_seg(tmp_path, "lost", drop)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "structures", path, "-o", out, "--select", "label_2", *FAST)
    assert code == 0, err
    warnings = [ln for ln in err.splitlines() if ln.startswith("ctfix: warning: ")]
    assert len(warnings) == 1 and "label values 2 in layer 0 belong to no segment" in warnings[0], err
    # The sinus's voxels (label 2 in the original file), under the name they can be given.
    voxels = slicerio.read_segmentation(str(SEG))["voxels"]
    record = json.loads((out / "structures.json").read_text())["structures"][0]
    assert record["name"] == "label_2" and record["voxels"] == int(np.count_nonzero(voxels == 2))


def _label_map(folder, names: dict) -> object:
    """Two balls (labels 1, 2) on a 1 mm grid, as ``map.nii.gz``."""
    zz, yy, xx = np.mgrid[:24, :24, :24]
    labels = np.zeros((24, 24, 24), np.uint8)
    labels[(xx - 7) ** 2 + (yy - 12) ** 2 + (zz - 12) ** 2 < 16] = 1
    labels[(xx - 17) ** 2 + (yy - 12) ** 2 + (zz - 12) ** 2 < 16] = 2
    path = folder / "map.nii.gz"
    write_image(labels, np.eye(4), path)
    (folder / "map.json").write_text(json.dumps(names, ensure_ascii=False), encoding="utf-8")
    return path


def test_label_tables_that_disagree_are_refused_naming_both(tmp_path, capsys):
    path = _label_map(tmp_path, {"1": "facial_nerve", "2": "sigmoid_sinus"})
    (tmp_path / "map.ctbl").write_text("1 facial_nerve 255 0 0 255\n2 sigmoid_sinus 0 0 255 255\n")
    assert read_segmentation(path).names == ["facial_nerve", "sigmoid_sinus"]  # they agree: read
    (tmp_path / "map.ctbl").write_text("1 sigmoid_sinus 0 0 255 255\n2 facial_nerve 255 0 0 255\n")
    code, _, err = cli(capsys, "structures", path, "-o", tmp_path / "out", *FAST)
    assert_one_line_refusal(code, err, "map.json", "map.ctbl", "label 1 is 'facial_nerve'", "disagree")
    (tmp_path / "map.ctbl").write_text("1 facial_nerve 255 0 0 255\n")  # one label fewer
    with pytest.raises(InputError, match="label 2 is 'sigmoid_sinus' in .*map.json and absent from .*map.ctbl"):
        read_segmentation(path)


# -- names are UTF-8 end to end ------------------------------------------------------------


def test_utf8_names_survive_structures_the_seg_nrrd_and_a_fixture_set(tmp_path, capsys):
    names = ["nerf_facial_é", "神経"]
    path = _label_map(tmp_path, {"1": names[0], "2": names[1]})
    out = tmp_path / "structures"
    code, _, err = cli(capsys, "structures", path, "-o", out, *FAST)
    assert code == 0, err
    assert [r["name"] for r in json.loads((out / "structures.json").read_text())["structures"]] == names
    # The .seg.nrrd ctfix wrote, as ITK (3D Slicer's reader) and ctfix read it back.
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(out / "structures.seg.nrrd"))
    reader.ReadImageInformation()
    assert [reader.GetMetaData(f"Segment{k}_Name") for k in (0, 1)] == names
    assert read_segmentation(out / "structures.seg.nrrd").names == names
    fs = load_fixture_set(fixture_set(tmp_path, "structures", (names[1], "keep_out", 0.5), (names[0], "keep_out", 0.5)))
    assert fs.names == [names[1], names[0]]


@pytest.mark.parametrize("name", ["nerve\nspace origin: (1,2,3)", "nerve\u2028", "nerve\x00", " "])
def test_a_name_that_is_not_one_line_of_text_is_refused(tmp_path, capsys, name):
    path = _label_map(tmp_path, {"1": name, "2": "sinus"})
    code, _, err = cli(capsys, "structures", path, "-o", tmp_path / "out", *FAST)
    assert_one_line_refusal(code, err, path.name, "the name of label 1")
    assert not (tmp_path / "out").exists()
    masks = [np.ones((4, 4, 4), bool)]
    with pytest.raises(InputError, match="the name of segment 1") as info:
        write_seg_nrrd(tmp_path / "w.seg.nrrd", masks, [name], np.eye(4))
    assert "\n" not in str(info.value) and not (tmp_path / "w.seg.nrrd").exists()


def test_a_fixture_name_that_is_not_one_line_is_refused(tmp_path, capsys):
    path = tmp_path / "set.toml"
    path.write_text('[[fixture]]\nmesh = "ball.ply"\nname = "ball\\nnerve"\nrole = "keep_out"\nmargin_mm = 1.0\n')
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture #1: its name holds a control character (U+000A)")


# -- the segmentation lies on the CT it is used with -----------------------------------------

STRUCTURES_ONLY = (
    'name = "structures only"\nstages = ["structures"]\n[structures]\nselect = [{}]\nsmoothing_iterations = 2\n'
)


def _shifted(tmp_path, dx_mm):
    return edited_seg(
        tmp_path, f"shift{dx_mm}", lambda h: h.__setitem__("space origin", h["space origin"] + [dx_mm, 0, 0])
    )


def _fraction_on_ct(seg_path, label):
    """Share of a label's voxel centres inside the CT's grid, by SimpleITK's index map."""
    seg = slicerio.read_segmentation(str(seg_path))
    ijk = np.argwhere(seg["voxels"] == label).astype(float)
    lps = ijk @ seg["ijkToLPS"][:3, :3].T + seg["ijkToLPS"][:3, 3]
    ct = sitk.ReadImage(str(CT))
    index = np.array([ct.TransformPhysicalPointToContinuousIndex(p.tolist()) for p in lps])
    return float(np.all((index >= -0.5) & (index <= np.array(ct.GetSize()) - 0.5), axis=1).mean())


def test_run_warns_on_stderr_when_the_segmentation_lies_partly_off_the_ct(tmp_path, capsys):
    seg = _shifted(tmp_path, 20.0)
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(STRUCTURES_ONLY.format('"ear_canal"'))
    code, _, err = cli(capsys, "run", pipeline, CT, "--segmentation", seg, "-o", tmp_path / "out", "-q")
    assert code == 0, err
    expected = _fraction_on_ct(seg, 3)  # the ear canal's label
    assert 0.05 < expected < 0.95  # measured 0.74: a partial overlap
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ctfix: warning: structures: "), err
    assert "lies only partly on the CT" in lines[0] and f"ear_canal {100 * expected:.0f} %" in lines[0]


def test_run_refuses_a_segmentation_off_the_ct(tmp_path, capsys):
    seg = _shifted(tmp_path, 40.0)  # the nerve, the canal and the cavity lie wholly beside the CT
    assert _fraction_on_ct(seg, 1) == 0.0
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(STRUCTURES_ONLY.format('"facial_nerve", "sigmoid_sinus"'))
    code, _, err = cli(capsys, "run", pipeline, CT, "--segmentation", seg, "-o", tmp_path / "out", "-q")
    assert_one_line_refusal(code, err, seg.name, "facial_nerve lies wholly off the CT")
    assert not (tmp_path / "out" / "structures").exists()


def test_run_refuses_a_missing_segmentation_before_any_stage(tmp_path, capsys):
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(STRUCTURES_ONLY.format('"facial_nerve"'))
    missing = tmp_path / "nowhere.seg.nrrd"
    code, _, err = cli(capsys, "run", pipeline, CT, "--segmentation", missing, "-o", tmp_path / "out")
    assert_one_line_refusal(code, err, missing, "no such file or folder (--segmentation)")
    assert not (tmp_path / "out").exists()


# -- a fixture set's sizes bounded, its refusals one short line ----------------------------


def _ball_folder(tmp_path, radius_mm):
    folder = tmp_path / "structures"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=3, radius=radius_mm).export(folder / "ball.ply")
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": "ball"}]}))
    return folder


def test_a_keep_in_too_thin_for_the_burr_is_refused_as_such(tmp_path, capsys):
    _ball_folder(tmp_path, 0.3)  # 0.6 mm across
    path = fixture_set(tmp_path, "structures", ("ball", "keep_in", 0.0), tool="[tool]\nburr_radius_mm = 0.5\n")
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture ball", "nowhere 1 mm thick", "too thin for the tool", "0.6 mm across")
    assert "metres" not in err


@pytest.mark.parametrize(
    "extra, needle",
    [
        ("margin_mm = 1e300\n", "margin_mm = 1e+300 is outside 0.0..50.0"),
        ("margin_mm = 0.5\nslow_zone_mm = 1e300\nslow_speed_mm_s = 5.0\n", "slow_zone_mm = 1e+300 is outside"),
        ("margin_mm = 0.5\nslow_zone_mm = 2.0\nslow_speed_mm_s = 1e300\n", "slow_speed_mm_s = 1e+300 is outside"),
    ],
)
def test_sizes_beyond_sane_bounds_are_one_short_line(tmp_path, capsys, extra, needle):
    _ball_folder(tmp_path, 5.0)
    path = tmp_path / "set.toml"
    path.write_text(f'structures = "structures"\n[[fixture]]\nstructure = "ball"\nrole = "keep_out"\n{extra}')
    code, _, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "fixture ball", needle)
    assert len(err.strip()) < 200, err
