"""Stage folders are swapped in whole: the old result stays until the new one is complete."""

import pytest

from ctfix.atomic import staged_dir
from ctfix.errors import InputError
from ctfix.manifest import Manifest, read_manifest


def _manifest(folder, run: str) -> None:
    Manifest(stage="test", metrics={"run": run}).write(folder / "manifest.json")


def test_a_stage_folder_is_replaced_whole_and_kept_on_failure(tmp_path):
    out = tmp_path / "stage"
    with staged_dir(out) as tmp:
        _manifest(tmp, "first")
        (tmp / "old_only.txt").write_text("from the first run")
    with pytest.raises(RuntimeError):
        with staged_dir(out) as tmp:
            _manifest(tmp, "second")
            raise RuntimeError("the stage failed part-way")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "old_only.txt"]
    assert read_manifest(out)["metrics"]["run"] == "first"  # the previous result, untouched
    with staged_dir(out) as tmp:
        _manifest(tmp, "third")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]  # no old file beside the new
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_a_folder_that_is_not_a_ctfix_output_is_not_replaced(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("a user's file")
    with pytest.raises(InputError, match="not a ctfix output"):
        with staged_dir(out):
            pass
    assert (out / "notes.txt").read_text() == "a user's file"


# -- nothing the user owns is lost -----------------------------------------------------


def _ctfix_output(folder):
    folder.mkdir()
    _manifest(folder, "earlier")
    return folder


@pytest.mark.parametrize("kind", ["file", "symlink", "foreign manifest"])
def test_an_output_that_ctfix_did_not_write_is_refused_untouched(tmp_path, kind):
    out = tmp_path / "out"
    if kind == "file":
        out.write_text("a user's file")
    elif kind == "symlink":
        _ctfix_output(tmp_path / "elsewhere")
        out.symlink_to(tmp_path / "elsewhere")
    else:
        out.mkdir()
        (out / "manifest.json").write_text('{"name": "a web app", "icons": []}')
    before = sorted(p.name for p in tmp_path.rglob("*"))
    with pytest.raises(InputError, match=str(out)):
        with staged_dir(out) as tmp:
            (tmp / "manifest.json").write_text("{}")
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing renamed, added or deleted
    if kind == "file":
        assert out.read_text() == "a user's file"


def test_stale_staging_is_removed_and_a_live_one_kept(tmp_path):
    from ctfix.atomic import staging_folder

    out = _ctfix_output(tmp_path / "out")
    stale = tmp_path / ".out.k1ll3d_0.tmp"
    stale.mkdir()
    (stale / "half.npz").write_bytes(b"half written")
    mine = tmp_path / ".outer.abcdefgh.tmp"  # another folder's name: not ours to judge
    mine.mkdir()
    with staging_folder(out) as live:  # held by a run still in progress
        with staged_dir(out) as tmp:
            _manifest(tmp, "new")
        assert live.is_dir()
    assert not stale.exists() and mine.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".outer.abcdefgh.tmp", "out"]


def test_a_run_killed_mid_swap_gets_its_previous_result_back(tmp_path):
    # Killed between the two renames: no out/, the previous result aside as .out.*.old.tmp.
    aside = _ctfix_output(tmp_path / ".out.x7y8z9ab.old.tmp")
    (aside / "bone.stl").write_text("the previous result")
    with pytest.raises(RuntimeError):
        with staged_dir(tmp_path / "out"):
            raise RuntimeError("this run fails too")
    assert (tmp_path / "out" / "bone.stl").read_text() == "the previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_staging_left_by_a_sigkilled_process_is_removed_by_the_next_run(tmp_path):
    import subprocess
    import sys

    code = (
        "import os, signal, sys\n"
        "from ctfix.atomic import staged_dir\n"
        "with staged_dir(sys.argv[1]) as tmp:\n"
        "    (tmp / 'part.bin').write_bytes(b'x' * 1000)\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], capture_output=True)
    assert proc.returncode == -9
    (left,) = tmp_path.iterdir()
    assert left.name.startswith(".out.") and left.name.endswith(".tmp") and (left / "part.bin").is_file()
    with staged_dir(tmp_path / "out") as tmp:
        _manifest(tmp, "next")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_cli_refuses_an_output_it_would_destroy(tmp_path, capsys):
    import trimesh
    from test_hostile import assert_one_line_refusal, cli

    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(tmp_path / "m.ply")
    (tmp_path / "notes.txt").write_text("a user's file")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for args, needle in [
        (["simulate", "m.ply", "-o", "notes.txt"], "notes.txt: exists and is not a folder"),
        (["simulate", "m.ply", "-o", "."], "is or holds the input"),
        (["build", "m.ply", "-o", "m.ply"], "m.ply: a tree file is written as .npz"),
        (["build", "m.ply", "-o", "notes.txt"], "notes.txt: a tree file is written as .npz"),
        (["phantom-scan", "m.ply", "-o", "m.ply"], "is or holds the input"),
        (["phantom-scan", "m.ply", "-o", "p.stl"], "p.stl: a scan is written as .ply, .csv or .xyz"),
    ]:
        code, _, err = cli(capsys, *[tmp_path / a if a.endswith((".ply", ".txt", ".stl", ".")) else a for a in args])
        assert_one_line_refusal(code, err, needle)
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before, args


def test_cli_removes_what_a_killed_run_left(tmp_path, capsys):
    import trimesh
    from test_hostile import cli

    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(tmp_path / "m.ply")
    stale = tmp_path / ".sim.zzzzzzzz.tmp"
    stale.mkdir()
    (stale / "trajectory.npz").write_bytes(b"half")
    code, _, err = cli(capsys, "simulate", tmp_path / "m.ply", "-o", tmp_path / "sim", "--duration", "0.01", "-q")
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply", "sim"]
