"""Stage folders are swapped in whole: the old result stays until the new one is complete."""

import pytest

from ctfix.atomic import staged_dir
from ctfix.errors import InputError


def test_a_stage_folder_is_replaced_whole_and_kept_on_failure(tmp_path):
    out = tmp_path / "stage"
    with staged_dir(out) as tmp:
        (tmp / "manifest.json").write_text("{}")
        (tmp / "old_only.txt").write_text("from the first run")
    with pytest.raises(RuntimeError):
        with staged_dir(out) as tmp:
            (tmp / "manifest.json").write_text('{"second": true}')
            raise RuntimeError("the stage failed part-way")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "old_only.txt"]
    assert (out / "manifest.json").read_text() == "{}"  # the previous result, untouched
    with staged_dir(out) as tmp:
        (tmp / "manifest.json").write_text('{"third": true}')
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
