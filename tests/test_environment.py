"""What the install promises: commands start without importing what they do not use, and a
method whose optional package is missing says which extra to install."""

import subprocess
import sys

import numpy as np
import trimesh
from conftest import ROOT, run_cli

# Imported by the stages, never needed to list the commands or to describe a CT file.
HEAVY = ("numba", "trimesh", "open3d", "matplotlib", "ctfix.mesh", "ctfix.covtree", "ctfix.pipeline")


def _modules_after(*argv: str) -> set[str]:
    """The modules ``ctfix ARGV`` imported, in a fresh interpreter."""
    code = (
        "import sys\n"
        f"sys.argv = ['ctfix', *{list(argv)!r}]\n"
        "from ctfix_cli.main import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print(' '.join(sys.modules), file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    return set(proc.stderr.split())


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))


def test_help_and_info_import_no_stage():
    listed = _modules_after("--help")
    assert "ctfix_cli.main" in listed and not _heavy(listed)
    described = _modules_after("info", str(ROOT / "data" / "phantom_head.nii.gz"))
    assert "ctfix.ct.ingest" in described and not _heavy(described)


def test_register_with_kiss_icp_missing_names_the_extra(tmp_path, monkeypatch):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    sphere.export(str(tmp_path / "sphere.ply"))
    points = sphere.sample(200, seed=1) + [1.0, 2.0, 3.0]
    np.savetxt(tmp_path / "points.csv", points, delimiter=",", header="x,y,z", comments="")
    for name in ("kiss_icp", "kiss_icp.mapping", "kiss_icp.registration"):
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed
    out = tmp_path / "reg"
    proc = run_cli("register", tmp_path / "sphere.ply", tmp_path / "points.csv", "-o", out, "--method", "kiss-icp")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "kiss-icp" in proc.stderr and "bench extra" in proc.stderr
    assert not out.exists()
