"""Pipeline files and ctfix run: validation, end to end on the phantom, resume."""

import json
import os
import shutil
from pathlib import Path

import pytest
from conftest import DEFAULT_RUN_ARGS, ROOT, run_cli

from ctfix.errors import InputError
from ctfix.pipeline.schema import load_pipeline


@pytest.mark.parametrize(
    "text, message",
    [
        ("[segment]\nmax_eror_mm = 0.2\n", "unknown key segment.max_eror_mm"),
        ("[segmnt]\n", "unknown key segmnt"),
        ('[segment]\nmax_error_mm = "fine"\n', "segment.max_error_mm must be float"),
        ("[build]\nleaf_size = 0\n", "build.leaf_size = 0 is outside 1..1024"),
        ('[evaluate]\nscenario = "dance"\n', "evaluate.scenario must be one of"),
        ('stages = ["build"]\n', "stage build needs stage segment"),
        ("[segment\n", "not valid TOML"),
    ],
)
def test_bad_pipeline_files_name_the_key_and_file(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as err:
        load_pipeline(path)
    assert "bad.toml" in str(err.value)


def test_bundled_pipelines_are_valid():
    for path in sorted((ROOT / "pipelines").glob("*.toml")):
        p = load_pipeline(path)
        assert p.stages and p.name == path.stem
    p = load_pipeline(ROOT / "pipelines" / "default.toml", ["segment.max_error_mm=0.5", "evaluate.scenario=slide"])
    assert p.segment.max_error_mm == 0.5 and p.evaluate.scenario == "slide"
    with pytest.raises(InputError, match="segment.preset must be one of"):
        load_pipeline(ROOT / "pipelines" / "default.toml", ["segment.preset=marrow"])


def _copy_run(default_run: Path, tmp_path: Path) -> Path:
    """The session's default run, copied: a test that reruns it changes it."""
    out = tmp_path / "run"
    shutil.copytree(default_run, out, symlinks=True)
    return out


def test_run_end_to_end_and_resume(tmp_path, default_run):
    for rel in (
        "segment/bone.stl",
        "segment/qa/axial.png",
        "segment/manifest.json",
        "build/tree.npz",
        "register/T_mesh_from_points.json",
        "register/T_mesh_from_points.tfm",
        "register/residuals.png",
        "evaluate/metrics.json",
        "evaluate/trajectory.npz",
        "evaluate/distance.png",
    ):
        assert (default_run / rel).is_file(), rel
    for stage in ("segment", "build", "register", "evaluate"):
        assert len(json.loads((default_run / stage / "manifest.json").read_text())["stage_key"]) == 64
    metrics = json.loads((default_run / "evaluate" / "metrics.json").read_text())
    assert metrics["penetration_mm"]["max"] <= 0.05
    # The fixture guards the registered mesh; the truth of the simulated scan measures what it protects.
    assert "max" in metrics["penetration_true_mm"] and metrics["registration_error_mm_at_tip"] < 0.5
    # Resumed in a copy: stage keys hash contents, not paths, so a moved run is up to date.
    out = _copy_run(default_run, tmp_path)
    base = ["run", ROOT / "pipelines" / "default.toml", ROOT / "data" / "phantom_head.nii.gz", "-o", out, "--json"]
    second = json.loads(run_cli(*base, *DEFAULT_RUN_ARGS, check=True).stdout)
    assert [v["status"] for v in second.values()] == ["skipped"] * 4
    changed = json.loads(run_cli(*base, "--set", "evaluate.duration_s=0.4", check=True).stdout)
    assert [changed[s]["status"] for s in ("segment", "build", "register", "evaluate")] == [
        "skipped",
        "skipped",
        "skipped",
        "ran",
    ]
    forced = json.loads(run_cli(*base, *DEFAULT_RUN_ARGS, "--force", check=True).stdout)
    assert [v["status"] for v in forced.values()] == ["ran"] * 4


def test_a_killed_run_leaves_no_output_and_resumes(tmp_path, phantom_path, monkeypatch):
    import signal
    import subprocess
    import sys

    out, gates = tmp_path / "run", tmp_path / "gates"
    gates.mkdir()
    # Held (ctfix.pipeline.hold) in the middle of the segment stage, its staging folder
    # written: the kill lands there however fast or loaded the machine is.
    (gates / "run.hold").touch()
    exe = Path(sys.executable).with_name("ctfix")
    proc = subprocess.Popen(
        [
            str(exe),
            "run",
            str(ROOT / "pipelines" / "default.toml"),
            str(phantom_path),
            "-o",
            str(out),
            "--set",
            "evaluate.duration_s=0.2",
            "-q",
        ],
        env={**os.environ, "CTFIX_HOLD": f"segment.qa:{gates}"},
    )
    try:
        _wait_for(lambda: (gates / "run.held").exists() or proc.poll() is not None)
        assert proc.poll() is None, "the run ended before it reached the hold"
        assert [p for p in out.glob(".segment.*.tmp")], "the segment stage is not writing its staging folder"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    from ctfix.pipeline.stages import STAGES

    assert not (out / "segment").exists()
    for name, stage in STAGES.items():  # whatever is visible is complete
        if (out / name / "manifest.json").exists():
            assert all((out / name / n).exists() for n in stage.outputs.values()), name
    done = json.loads(
        run_cli(
            "run",
            ROOT / "pipelines" / "default.toml",
            phantom_path,
            "-o",
            out,
            "--set",
            "evaluate.duration_s=0.2",
            "--json",
            check=True,
        ).stdout
    )
    assert [v["status"] for v in done.values()] == ["ran"] * 4
    assert (out / "evaluate" / "metrics.json").is_file() and (out / "report.html").is_file()
    assert not [p for p in out.rglob(".*.tmp*")]  # the killed run's staging is gone


def _wait_for(what, timeout_s=300.0):
    import time

    end = time.monotonic() + timeout_s
    while not what():
        assert time.monotonic() < end, f"gave up after {timeout_s} s"
        time.sleep(0.02)


def test_a_failing_stage_keeps_the_finished_ones_and_resumes(tmp_path, default_run):
    out = _copy_run(default_run, tmp_path)
    shutil.rmtree(out / "register")
    shutil.rmtree(out / "evaluate")
    far = tmp_path / "far.csv"
    far.write_text("x,y,z\n" + "\n".join(f"{500 + i},{i % 7},{i % 5}" for i in range(50)) + "\n")
    base = [
        "run",
        ROOT / "pipelines" / "default.toml",
        ROOT / "data" / "phantom_head.nii.gz",
        "-o",
        out,
        *DEFAULT_RUN_ARGS,
        "--set",
        'register.method="icp"',
    ]
    proc = run_cli(*base, "--points", far)
    assert proc.returncode != 0 and "registration failed" in proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert (out / "segment" / "bone.ply").is_file() and (out / "build" / "tree.npz").is_file()
    assert not (out / "register" / "T_mesh_from_points.json").exists()
    assert not (out / "evaluate").exists()
    resumed = json.loads(run_cli(*base, "--json", check=True).stdout)
    assert [resumed[s]["status"] for s in ("segment", "build", "register", "evaluate")] == [
        "skipped",
        "skipped",
        "ran",
        "ran",
    ]


def _chromium():
    import shutil

    return shutil.which("chromium") or shutil.which("chromium-browser")


def test_report_loads_in_headless_chromium_with_its_images(tmp_path, default_run):
    import re
    import subprocess

    page = (default_run / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 8 and "http://" not in page and "https://" not in page
    exe = _chromium()
    if exe is None:
        pytest.skip("Debian's chromium is not installed (scripts/bootstrap.sh installs it as root)")
    proc = subprocess.run(
        [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=5000",
            "--dump-dom",
            (default_run / "report.html").as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    ok = re.search(r'data-images-ok="(\d+)/(\d+)"', proc.stdout)
    assert ok and ok.group(1) == ok.group(2) and int(ok.group(2)) >= 8, proc.stdout[-500:]
    console_errors = [ln for ln in proc.stderr.splitlines() if "CONSOLE" in ln and ("Error" in ln or "Uncaught" in ln)]
    assert not console_errors, console_errors
