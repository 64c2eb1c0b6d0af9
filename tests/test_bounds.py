"""Work bounded and said: absurd magnitudes are one-line refusals naming the file before
any work, and large inputs are cut to a stated maximum with a warning.

Every case goes through the command line in this process (``ctfix_cli.main.main``) and
checks the exit code, the one line and that nothing was written.
"""

import numpy as np
import pytest
import trimesh
from test_hostile import assert_one_line_refusal, cli

from ctfix.sim.plots import PLOTTED_FIXTURES, nearest_fixtures


def _listing(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def _spheres_set(folder, n, radius_mm=2.0, spacing_mm=10.0):
    """A fixture set of ``n`` keep-out spheres on a line (one shared mesh file each)."""
    lines = ["[tool]", "burr_radius_mm = 0.5", ""]
    for i in range(n):
        name = f"s{i}.stl"
        sphere = trimesh.creation.icosphere(subdivisions=1, radius=radius_mm)
        sphere.apply_translation([spacing_mm * i, 0.0, 0.0]).export(folder / name)
        lines += ["[[fixture]]", f'mesh = "{name}"', 'role = "keep_out"', "margin_mm = 0.5", ""]
    (folder / "set.toml").write_text("\n".join(lines))
    return folder / "set.toml"


def test_a_fixture_set_beyond_the_maximum_is_refused_before_any_tree(tmp_path, capsys):
    tables = "".join(f'[[fixture]]\nmesh = "m{i}.stl"\nrole = "keep_out"\nmargin_mm = 0.5\n' for i in range(101))
    (tmp_path / "big.toml").write_text(tables)  # no mesh exists: refused before any is read
    code, _, err = cli(capsys, "simulate", "--fixtures", tmp_path / "big.toml", "-o", tmp_path / "sim")
    assert_one_line_refusal(code, err, "big.toml", "101 [[fixture]] tables", "at most 100")
    assert _listing(tmp_path) == ["big.toml"]


def test_nearest_fixtures_are_the_smallest_clearances_in_order():
    clearance = np.array([[5.0, 0.3, 9.0, 0.3, 2.0], [4.0, 0.2, 8.0, 0.4, 3.0]])
    assert nearest_fixtures(clearance, 3).tolist() == [1, 3, 4]  # 0.2, 0.3, 2.0
    assert nearest_fixtures(clearance).tolist() == [1, 3, 4, 0, 2]


def test_simulate_reports_the_nearest_fixtures_of_a_large_set(tmp_path, capsys):
    path = _spheres_set(tmp_path, PLOTTED_FIXTURES + 3)
    code, out, err = cli(capsys, "simulate", "--fixtures", path, "-o", tmp_path / "sim", "--duration", "0.02")
    assert code == 0, err
    fixture_lines = [ln for ln in out.splitlines() if "(keep_out): min clearance" in ln]
    assert len(fixture_lines) == PLOTTED_FIXTURES
    assert "... and 3 farther fixtures (all in metrics.json)" in out
    assert {"distance.png", "path.png", "metrics.json"} <= set(_listing(tmp_path / "sim"))
