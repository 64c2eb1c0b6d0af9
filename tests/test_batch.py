"""ctfix batch: a local process per scan and a real Dask scheduler with workers on
127.0.0.1; faults (a worker killed, a scan past its deadline, the batch itself killed, a
second batch on one folder, no scans, no scheduler) end as records or one-line errors.

A test that must act while a scan runs holds that scan at a named step with the hook of
:mod:`ctfix.pipeline.hold` (``CTFIX_HOLD``, a ``<folder name>.hold`` file per scan), so it
neither races a fast machine nor waits on a loaded one."""

import json
import math
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import psutil
import pytest
from conftest import ROOT, built_once, run_cli

from ctfix.ct.phantom import PhantomParams, synthesize
from ctfix.errors import InputError
from ctfix.pipeline.batch import LOCK_NAME, Inherited, batch_lock, run_batch, scan_folder_names
from ctfix.volume import write_image

CTFIX = Path(sys.executable).with_name("ctfix")
# Segment only, to a fixed face count in one step, with no smoothing: seconds per scan.
TINY_PIPELINE = 'name = "tiny"\nstages = ["segment"]\n\n[segment]\ntarget_faces = 2000\nsmoothing = "none"\n'


@pytest.fixture(scope="module")
def scans(tmp_path_factory, phantom_path):
    """Good, corrupt and empty scans, one folder for the session (the local and Dask
    summaries name the same files)."""

    def build(root):
        (root / "site2").mkdir(parents=True)
        (root / "empty_dicom").mkdir()
        shutil.copy(phantom_path, root / "good1.nii.gz")
        shutil.copy(phantom_path, root / "site2" / "good2.nii.gz")
        (root / "corrupt.nii.gz").write_bytes(phantom_path.read_bytes()[:5000])

    return built_once(tmp_path_factory, "batch_scans", build)


def _statuses(summary_path: Path) -> dict:
    return {Path(r["scan"]).name: (r["status"], r["error"]) for r in json.loads(summary_path.read_text())}


ARGS = ["--set", "evaluate.duration_s=0.2", "--json"]


@pytest.fixture(scope="module")
def local_batch(tmp_path_factory, scans):
    """The default pipeline over ``scans`` on the local pool, once per session: the Dask
    test compares its summary with this one. ``(output folder, exit code)``."""

    def build(folder):
        args = ["batch", ROOT / "pipelines" / "default.toml", scans, "-o", folder / "batch", "--workers", "2", *ARGS]
        proc = run_cli(*args)
        (folder / "returncode").write_text(str(proc.returncode))

    folder = built_once(tmp_path_factory, "local_batch", build)
    return folder / "batch", int((folder / "returncode").read_text())


def test_local_pool_reports_failures_and_reruns_skip(scans, local_batch, tmp_path):
    out, returncode = local_batch
    assert returncode == 1  # some scans failed; the summary still lists all of them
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
    rerun = tmp_path / "batch"  # a copy: the session's batch is shared
    shutil.copytree(out, rerun)
    again = json.loads(run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", rerun, *ARGS).stdout)
    assert {Path(r["scan"]).name: r.get("stages_run") for r in again if r["status"] == "ok"} == {
        "good1.nii.gz": 0,
        "good2.nii.gz": 0,
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny pipeline and a function that writes the coarse phantom (30 x 36 x 17
    voxels of 4 x 4 x 6 mm) under each of the given names below a folder."""
    folder = tmp_path_factory.mktemp("tiny")
    pipeline = folder / "tiny.toml"
    pipeline.write_text(TINY_PIPELINE)
    volume = synthesize(replace(PhantomParams(), shape_ijk=(30, 36, 17), spacing_mm=(4.0, 4.0, 6.0)))

    def make(root: Path, *names: str) -> Path:
        for name in names:
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            write_image(volume.hu, volume.affine, root / name)
        return root

    return pipeline, make


@pytest.fixture()
def background():
    """Start ``ctfix batch`` in the background (``hold``: a ``CTFIX_HOLD`` value); whatever
    is still running at the end is killed."""
    started = []

    def start(*args, hold: str | None = None) -> subprocess.Popen:
        cmd = [str(CTFIX), "batch", *map(str, args)]
        env = {**os.environ, "CTFIX_HOLD": hold} if hold else None
        started.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env))
        return started[-1]

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def _wait_for(what, timeout=120.0, every=0.05):
    """Poll ``what()`` until it returns something true; return that."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = what()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"gave up after {timeout} s waiting for {what}")


def _held(gates: Path, name: str) -> psutil.Process:
    """The process of the scan whose folder is ``name``, once it is held (see the module notes)."""
    held = gates / f"{name}.held"
    _wait_for(held.exists)
    return psutil.Process(int(held.read_text()))


def _records(out: Path) -> list:
    try:
        return json.loads((out / "summary.json").read_text())
    except FileNotFoundError:
        return []


def test_a_worker_killed_mid_scan_fails_that_scan_alone(tmp_path, tiny, background):
    pipeline, make = tiny
    scans, out, gates = make(tmp_path / "scans", "a_victim.nii.gz", "b.nii.gz"), tmp_path / "out", tmp_path / "gates"
    gates.mkdir()
    (gates / "a_victim.hold").touch()  # held while it writes its segment stage
    batch = background(pipeline, scans, "-o", out, "--workers", "1", "--json", hold=f"segment.qa:{gates}")
    _held(gates, "a_victim").send_signal(signal.SIGKILL)  # as the kernel's OOM killer does
    stdout, stderr = batch.communicate(timeout=300)
    assert batch.returncode == 1, stderr.decode()
    assert _statuses(out / "summary.json") == {
        "a_victim.nii.gz": ("failed", "worker died (signal 9)"),
        "b.nii.gz": ("ok", ""),
    }
    assert json.loads(stdout) == json.loads((out / "summary.json").read_text())
    assert (out / "b" / "segment" / "bone.stl").is_file()
    assert "a_victim.nii.gz" in (out / "index.html").read_text()


def test_a_scan_whose_process_cannot_start_fails_alone(tmp_path, tiny):
    pipeline, make = tiny
    scans = make(tmp_path / "scans", "a.nii.gz", "b.nii.gz")
    script = (
        "import json, os\n"
        "from ctfix.pipeline.batch import run_batch\n"
        "if __name__ == '__main__':\n"
        "    os.environ['PYTHONHOME'] = '/nonexistent'  # no fork server's interpreter can start\n"
        f"    print(json.dumps(run_batch({str(pipeline)!r}, {str(scans)!r}, {str(tmp_path / 'out')!r})))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    records = json.loads(proc.stdout.splitlines()[-1])
    assert [r["status"] for r in records] == ["failed", "failed"]
    assert all(r["error"].startswith("worker not started: ") for r in records), records


def test_a_scan_imports_nothing_from_the_batchs_working_folder(tmp_path, tiny):
    # The fork server starts as `python -c`, which would put the working folder first on
    # sys.path: the csv.py here would then be the csv module of every scan.
    pipeline, make = tiny
    scans, out = make(tmp_path / "scans", "a.nii.gz"), tmp_path / "out"
    (tmp_path / "cwd").mkdir()
    (tmp_path / "cwd" / "csv.py").write_text('raise RuntimeError("the csv.py of the working folder")\n')
    proc = subprocess.run(
        [str(CTFIX), "batch", pipeline, scans, "-o", out, "-q"], cwd=tmp_path / "cwd", capture_output=True
    )
    assert proc.returncode == 0 and proc.stderr == b"", proc.stderr.decode()
    assert _statuses(out / "summary.json") == {"a.nii.gz": ("ok", "")}


def _normal(filters: list) -> list:
    """Filters as (action, message, category, module, lineno), patterns as their text."""
    return [(a, getattr(m, "pattern", m) or "", c, getattr(w, "pattern", w) or "", n) for a, m, c, w, n in filters]


def test_the_batchs_warning_filters_reach_its_scans_by_name():
    class Local(UserWarning):  # a function's category: a scan's process cannot import it
        pass

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Local)
        warnings.filterwarnings("error", "a message", RuntimeWarning, "some\\.module", 7)
        inherited = Inherited.from_this_process()
        expected = _normal([f for f in warnings.filters if f[2] is not Local])
    inherited = pickle.loads(pickle.dumps(inherited))  # as it crosses to the scan's process
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        inherited.apply()
        assert _normal(warnings.filters) == expected
        assert expected[0] == ("error", "a message", RuntimeWarning, "some\\.module", 7)


def test_a_dead_fork_server_fails_its_running_scan_alone(tmp_path, tiny, background):
    pipeline, make = tiny
    scans, out, gates = make(tmp_path / "scans", "a.nii.gz", "b.nii.gz"), tmp_path / "out", tmp_path / "gates"
    gates.mkdir()
    (gates / "a.hold").touch()
    batch = background(pipeline, scans, "-o", out, "--workers", "1", "--json", hold=f"segment.qa:{gates}")
    scan = _held(gates, "a")
    server = scan.parent()  # the fork server each scan's process is forked from
    assert "forkserver" in " ".join(server.cmdline())
    server.kill()
    scan.wait(timeout=30)  # the held scan ends too, rather than write on unsupervised
    stdout, stderr = batch.communicate(timeout=300)
    assert batch.returncode == 1, stderr.decode()
    assert _statuses(out / "summary.json") == {
        "a.nii.gz": ("failed", "worker lost: its fork server died (or it exited with code 255)"),
        "b.nii.gz": ("ok", ""),  # forked from a new server
    }


def test_a_scan_past_its_deadline_is_stopped_and_failed(tmp_path, tiny, monkeypatch):
    pipeline, make = tiny
    scans, out, gates = make(tmp_path / "scans", "slow.nii.gz"), tmp_path / "out", tmp_path / "gates"
    gates.mkdir()
    (gates / "slow.hold").touch()  # never released: the scan outlasts any deadline
    monkeypatch.setenv("CTFIX_HOLD", f"segment.ingest:{gates}")
    t0 = time.monotonic()
    proc = run_cli("batch", pipeline, scans, "-o", out, "--scan-timeout", "0.5", "--json")
    assert proc.returncode == 1, proc.stderr
    (record,) = json.loads(proc.stdout)
    assert record["status"] == "failed" and record["error"] == "timed out after 0.5 s"
    assert 0.5 <= record["seconds"] < time.monotonic() - t0
    assert _statuses(out / "summary.json") == {"slow.nii.gz": ("failed", "timed out after 0.5 s")}
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="scan timeout must be a finite number of seconds > 0"):
            run_batch(pipeline, scans, tmp_path / "never", scan_timeout=bad)
    for bad in ("nan", "1e7"):
        proc = run_cli("batch", pipeline, scans, "-o", tmp_path / "never", "--scan-timeout", bad)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
        assert (
            f"--scan-timeout must be a finite number of seconds > 0, at most 1e+06, not {float(bad):g}" in proc.stderr
        )
    assert not (tmp_path / "never").exists()


def test_a_scans_process_silences_library_warnings_as_the_batch_does(tmp_path, tiny):
    # A folder of other files is a DICOM series to the batch, and pydicom warns as it reads
    # a web page as one: the command line silences libraries, in its scans' processes too
    # (forked from the fork server, a fresh interpreter that never ran the command line).
    pipeline, _ = tiny
    (tmp_path / "scans" / "pages").mkdir(parents=True)
    (tmp_path / "scans" / "pages" / "index.html").write_text("<!DOCTYPE html>")
    proc = run_cli("batch", pipeline, tmp_path / "scans", "-o", tmp_path / "out", "-q", isolated=True)
    assert proc.returncode == 1 and proc.stderr == ""
    assert _statuses(tmp_path / "out" / "summary.json") == {
        "pages": ("failed", f"{tmp_path / 'scans' / 'pages'}: no DICOM image series found")
    }


def test_a_killed_batch_keeps_what_finished_and_a_rerun_completes_it(tmp_path, tiny, background):
    pipeline, make = tiny
    # Two scans whose plain folder names clash: each must keep its own folder.
    scans, out, gates = make(tmp_path / "scans", "scan.nii", "scan.nii.gz"), tmp_path / "out", tmp_path / "gates"
    gates.mkdir()
    (gates / "scan-df4a4214.hold").touch()  # scan.nii.gz, second of the one worker's two
    batch = background(pipeline, scans, "-o", out, "--workers", "1", "-q", hold=f"segment.qa:{gates}")
    orphan = _held(gates, "scan-df4a4214")  # scan.nii.gz is writing its segment stage
    _wait_for(lambda: _records(out))  # scan.nii is done
    batch.send_signal(signal.SIGKILL)
    batch.wait(timeout=30)
    orphan.wait(timeout=30)  # its process ends with the batch, rather than write on unsupervised
    assert _statuses(out / "summary.json") == {"scan.nii": ("ok", "")}
    assert (out / "summary.csv").read_text().count("\n") == 2 and "scan.nii," in (out / "summary.csv").read_text()
    # The dead batch's lock file is still there, naming it; it must not block the rerun.
    assert (out / LOCK_NAME).read_text().strip() == str(batch.pid)
    again = json.loads(run_cli("batch", pipeline, scans, "-o", out, "--json", check=True).stdout)
    assert {Path(r["scan"]).name: (r["status"], r["stages_run"], Path(r["outdir"]).name) for r in again} == {
        "scan.nii": ("ok", 0, "scan-513f71a6"),  # finished before the kill: skipped
        "scan.nii.gz": ("ok", 1, "scan-df4a4214"),
    }
    for r in again:  # each folder holds its own scan's result
        manifest = json.loads((Path(r["outdir"]) / "segment" / "manifest.json").read_text())
        assert manifest["inputs"]["ct"]["path"] == r["scan"]
    assert json.loads((out / "summary.json").read_text()) == again
    assert not list(out.rglob(".*.tmp*"))  # the killed batch's staging and record files are gone


def test_a_second_batch_on_a_locked_folder_is_refused_naming_the_holder(tmp_path, tiny):
    pipeline, make = tiny
    scans, out = make(tmp_path / "scans", "a.nii.gz"), tmp_path / "out"
    out.mkdir()
    with batch_lock(out):
        proc = run_cli("batch", pipeline, scans, "-o", out)
        with pytest.raises(InputError, match=f"another ctfix batch \\(pid {os.getpid()}\\) is writing"):
            run_batch(pipeline, scans, out)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert f"another ctfix batch (pid {os.getpid()}) is writing to this folder" in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # no scan ran, no summary


def test_scans_whose_names_clash_get_their_own_folders():
    # End to end (scan.nii beside scan.nii.gz) in the killed-batch test above.
    root = Path("/data")
    scans = ("A.nrrd", "a.mha", "a__b.nii", "a/b.nii", "c/d.nii.gz", "summary.json.nii", "e.nii", ".nii.gz")
    names = scan_folder_names(root, [root / n for n in scans])
    assert len({n.casefold() for n in names}) == len(scans)  # unique, even on a case-insensitive disk
    # No clash: the plain name, as before. A clash with the batch's own summary.json, or
    # an empty name, is resolved too. The hash is of the relative path: the same on every run.
    assert names[4:] == ["c__d", "summary.json-7ecf17ed", "e", ".nii.gz"]
    assert [n.rsplit("-", 1)[0] for n in names[:4]] == ["A", "a", "a__b", "a__b"]


def test_a_folder_with_no_scans_is_an_error_and_writes_nothing(tmp_path, tiny):
    pipeline, make = tiny
    (tmp_path / "scans").mkdir()
    proc = run_cli("batch", pipeline, tmp_path / "scans", "-o", tmp_path / "out")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert f"{tmp_path / 'scans'}: no scans found" in proc.stderr
    assert not (tmp_path / "out").exists()
    # An earlier batch's output inside the tree holds images, but they are not scans.
    make(tmp_path / "scans", "out/a/segment/mask.nii.gz")
    (tmp_path / "scans" / "out" / LOCK_NAME).touch()
    with pytest.raises(InputError, match="no scans found"):
        run_batch(pipeline, tmp_path / "scans", tmp_path / "scans" / "out")
    assert sorted(p.name for p in (tmp_path / "scans" / "out").iterdir()) == [LOCK_NAME, "a"]


def test_a_scan_whose_links_loop_fails_alone(tmp_path, tiny):
    pipeline, make = tiny
    scans, out = make(tmp_path / "scans", "a.nii.gz"), tmp_path / "out"
    (scans / "loop.nii.gz").symlink_to("loop.nii.gz")
    proc = run_cli("batch", pipeline, scans, "-o", out, "--json")
    assert proc.returncode == 1, proc.stderr
    assert _statuses(out / "summary.json") == {
        "a.nii.gz": ("ok", ""),
        "loop.nii.gz": ("failed", f"{scans / 'loop.nii.gz'}: no such file or folder"),
    }


def test_an_output_folder_that_is_not_a_batchs_is_one_line_and_untouched(tmp_path, tiny):
    pipeline, make = tiny
    scans = make(tmp_path / "scans", "a.nii.gz")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "summary.json").write_text("mine\n")
    (tmp_path / "loop").symlink_to("loop")
    for out, needle in (
        (scans, "is the scans folder"),
        (mine, f"holds files that are not a ctfix batch output (no {LOCK_NAME})"),
        (tmp_path / "loop", "is a loop of symbolic links"),
        (mine / "summary.json", "exists and is not a folder"),
    ):
        proc = run_cli("batch", pipeline, scans, "-o", out)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and needle in proc.stderr, proc.stderr
    assert sorted(p.name for p in scans.iterdir()) == ["a.nii.gz"]
    assert (mine / "summary.json").read_text() == "mine\n" and len(list(mine.iterdir())) == 1


def test_an_unreachable_scheduler_is_one_line_and_no_folder(tmp_path, tiny):
    pytest.importorskip("distributed")
    pipeline, make = tiny
    scans = make(tmp_path / "scans", "a.nii.gz")
    with socket.socket() as sock:  # a free loopback port; nothing listens once it is closed
        sock.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        proc = run_cli("batch", pipeline, scans, "-o", tmp_path / "out", "--scheduler", address)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "cannot reach the Dask scheduler" in proc.stderr and address in proc.stderr
    proc = run_cli("batch", pipeline, scans, "-o", tmp_path / "out", "--scheduler", "inproc://x")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "'inproc://x' is not a Dask scheduler address, e.g. tcp://host:8786" in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """A Dask scheduler on 127.0.0.1 and two one-thread workers under nannies; a task
    whose worker dies twice is a KilledWorker (allowed-failures 1, to keep it short).
    ``(address, client, gates)``: a scan whose folder name has a ``.hold`` file in
    ``gates`` is held at the start of its segment stage."""
    pytest.importorskip("distributed")
    from distributed import Client

    sched_file = tmp_path_factory.mktemp("dask") / "scheduler.json"
    gates = tmp_path_factory.mktemp("dask_gates")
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
        env={**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"},
    )
    worker = None
    try:
        _wait_for(lambda: sched_file.exists() and sched_file.stat().st_size, timeout=30, every=0.1)
        address = json.loads(sched_file.read_text())["address"]
        worker = subprocess.Popen(
            [str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, "CTFIX_HOLD": f"segment.ingest:{gates}"},
        )
        with Client(address, timeout="30s") as client:
            yield address, client, gates
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                proc.terminate()
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()


def test_dask_cluster_gives_the_same_summary(tmp_path, scans, local_batch, dask_cluster):
    address, client, _ = dask_cluster
    client.wait_for_workers(2, timeout=60)
    local, remote = local_batch[0], tmp_path / "dask"
    proc = run_cli("batch", ROOT / "pipelines" / "default.toml", scans, "-o", remote, "--scheduler", address, *ARGS)
    assert proc.returncode == 1
    a, b = _statuses(local / "summary.json"), _statuses(remote / "summary.json")
    assert {k: v[0] for k, v in a.items()} == {k: v[0] for k, v in b.items()}
    assert {k: v[1].replace(str(local), "").replace(str(remote), "") for k, v in a.items()} == {
        k: v[1].replace(str(local), "").replace(str(remote), "") for k, v in b.items()
    }


def test_dask_a_scan_that_kills_every_worker_fails_alone(tmp_path, tiny, dask_cluster, background):
    address, client, gates = dask_cluster
    client.wait_for_workers(2, timeout=60)
    pipeline, make = tiny
    scans, out = make(tmp_path / "scans", "good.nii.gz", "victim.nii.gz"), tmp_path / "out"

    def victims_worker():
        for worker, keys in client.processing().items():
            if any("victim" in str(key) for key in keys):
                return worker

    (gates / "victim.hold").touch()  # the victim never finishes: only its workers' deaths end it
    batch = background(pipeline, scans, "-o", out, "--scheduler", address, "--json")
    try:
        killed = []
        while batch.poll() is None:  # kill whichever worker runs the victim, every time
            worker = victims_worker()
            if worker is None:
                time.sleep(0.05)
                continue
            os.kill(client.run(os.getpid, workers=[worker])[worker], signal.SIGKILL)
            killed.append(worker)
            _wait_for(lambda gone=worker: gone not in client.scheduler_info()["workers"], timeout=60)
    finally:
        (gates / "victim.hold").unlink()
    stdout, stderr = batch.communicate()
    assert batch.returncode == 1, stderr.decode()
    assert len(killed) == 2  # allowed-failures 1: a second death ends the task
    assert _statuses(out / "summary.json") == {
        "good.nii.gz": ("ok", ""),
        "victim.nii.gz": ("failed", "KilledWorker after 2 attempts"),
    }


def test_dask_a_scan_past_its_deadline_is_failed(tmp_path, tiny, dask_cluster):
    address, client, gates = dask_cluster
    client.wait_for_workers(2, timeout=60)
    pipeline, make = tiny
    scans, out = make(tmp_path / "scans", "slow.nii.gz"), tmp_path / "out"
    (gates / "slow.hold").touch()
    try:
        proc = run_cli("batch", pipeline, scans, "-o", out, "--scheduler", address, "--scan-timeout", "0.5", "--json")
    finally:
        (gates / "slow.hold").unlink()  # a cancelled task's thread runs on: let it end
    assert proc.returncode == 1, proc.stderr
    assert _statuses(out / "summary.json") == {"slow.nii.gz": ("failed", "timed out after 0.5 s")}


def test_segmentations_beside_scans_are_not_scans(tmp_path):
    from ctfix.pipeline.batch import find_scans

    (tmp_path / "a").mkdir()
    for name in ("ct.nii.gz", "ct_structures.nii.gz", "ct_structures.ctbl", "ct_structures.json", "x.seg.nrrd"):
        (tmp_path / "a" / name).write_bytes(b"")
    (tmp_path / "b").mkdir()
    for name in ("labels.nii.gz", "labels.ctbl", "seg.seg.nrrd"):
        (tmp_path / "b" / name).write_bytes(b"")
    assert find_scans(tmp_path) == [tmp_path / "a" / "ct.nii.gz"]
