"""ctfix batch: a local process pool and a real Dask scheduler with workers on 127.0.0.1."""

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, run_cli


@pytest.fixture()
def scans(tmp_path, phantom_path):
    root = tmp_path / "scans"
    (root / "site2").mkdir(parents=True)
    (root / "empty_dicom").mkdir()
    shutil.copy(phantom_path, root / "good1.nii.gz")
    shutil.copy(phantom_path, root / "site2" / "good2.nii.gz")
    (root / "corrupt.nii.gz").write_bytes(phantom_path.read_bytes()[:5000])
    return root


def _statuses(summary_path: Path) -> dict:
    return {Path(r["scan"]).name: (r["status"], r["error"]) for r in json.loads(summary_path.read_text())}


ARGS = ["--set", "evaluate.duration_s=0.2", "--json"]


def test_local_pool_reports_failures_and_reruns_skip(tmp_path, scans):
    out = tmp_path / "batch"
    proc = run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", out, "--workers", "2", *ARGS)
    assert proc.returncode == 1  # some scans failed; the summary still lists all of them
    status = _statuses(out / "summary.json")
    assert {k: v[0] for k, v in status.items()} == {
        "good1.nii.gz": "ok",
        "good2.nii.gz": "ok",
        "corrupt.nii.gz": "failed",
        "empty_dicom": "failed",
    }
    assert "corrupt.nii.gz" in status["corrupt.nii.gz"][1] and "truncated" in status["corrupt.nii.gz"][1]
    assert "empty_dicom" in status["empty_dicom"][1] and "empty" in status["empty_dicom"][1]
    assert (out / "summary.csv").read_text().count("\n") == 5
    assert (out / "good1" / "evaluate" / "metrics.json").is_file()
    index = (out / "index.html").read_text()
    assert "good1/report.html" in index and "failed" in index
    assert (out / "site2__good2" / "segment" / "bone.stl").is_file()
    again = json.loads(run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", out, *ARGS).stdout)
    assert {Path(r["scan"]).name: r.get("stages_run") for r in again if r["status"] == "ok"} == {
        "good1.nii.gz": 0,
        "good2.nii.gz": 0,
    }


def test_dask_cluster_gives_the_same_summary(tmp_path, scans):
    pytest.importorskip("distributed")
    sched_file = tmp_path / "scheduler.json"
    dask = Path(sys.executable).with_name("dask")
    scheduler = subprocess.Popen(
        [
            str(dask),
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            "0",
            "--scheduler-file",
            str(sched_file),
            "--no-dashboard",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    worker = None
    try:
        for _ in range(300):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(
            [str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        local, remote = tmp_path / "local", tmp_path / "dask"
        run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", local, *ARGS)
        proc = run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", remote, "--scheduler", address, *ARGS)
        assert proc.returncode == 1
        a, b = _statuses(local / "summary.json"), _statuses(remote / "summary.json")
        assert {k: v[0] for k, v in a.items()} == {k: v[0] for k, v in b.items()}
        assert {k: v[1].replace(str(local), "").replace(str(remote), "") for k, v in a.items()} == {
            k: v[1].replace(str(local), "").replace(str(remote), "") for k, v in b.items()
        }
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
