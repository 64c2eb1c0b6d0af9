"""Batch runs: find the scans in a folder tree, run the pipeline on each, summarise.

Each scan runs in its own process: one forked for it on this machine (at most
``workers`` at once), or a task on the workers of an existing Dask distributed cluster.
Any failure of a scan (an error in the pipeline, its process killed, as the kernel's OOM
killer does, or past its deadline) is that scan's ``failed`` record with a one-line
reason, and the others go on. The summary is rewritten after every finished scan, so a
batch that is itself killed loses nothing finished, and stage keys make a rerun skip
what is finished. A lock keeps two batches out of one output folder.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import importlib
import io
import json
import logging
import math
import multiprocessing
import os
import shutil
import signal
import tempfile
import threading
import time
import uuid
import warnings
from collections import Counter, deque
from itertools import count
from multiprocessing.connection import wait as wait_ready
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

from ctfix.atomic import atomic_file, resolved
from ctfix.ct.image_file import is_image_file
from ctfix.errors import InputError
from ctfix.manifest import read_manifest
from ctfix.pipeline.stages import STAGES
from ctfix.stage import metric

SUMMARY_FIELDS = (
    "scan",
    "status",
    "error",
    "seconds",
    "stages_run",
    *(column for stage in STAGES.values() for column in stage.summary),
    "outdir",
)
LOCK_NAME = ".ctfix-batch.lock"
IMAGE_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")
TERMINATE_GRACE_S = 5.0  # after SIGTERM, before SIGKILL
MAX_SCAN_TIMEOUT_S = 1e6  # 11.6 days: no scan takes that long


class Job(NamedTuple):
    """One scan of a batch, as its worker receives it (all paths absolute)."""

    pipeline: str
    overrides: list[str]
    scan: str
    outdir: str


def is_segmentation(path: Path) -> bool:
    """A segmentation, not a scan: a 3D Slicer ``.seg.nrrd``, or a label map with a Slicer
    colour table beside it (``<stem>.ctbl``, as ``ctfix phantom`` writes its structures)."""
    name = path.name.lower()
    if name.endswith(".seg.nrrd"):
        return True
    stem = path.name.split(".")[0]
    return (path.parent / f"{stem}.ctbl").is_file()


def find_scans(root: str | os.PathLike) -> list[Path]:
    """Scans below ``root``: every NIfTI/NRRD/MHA file that is not a segmentation
    (:func:`is_segmentation`), and every folder that holds files but no image file (a
    DICOM series), or nothing at all (an empty series folder, reported as a failure
    rather than passed over)."""
    root = Path(root)
    if root.is_file():
        return [root]
    scans = []
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        here = Path(folder)
        images = [f for f in sorted(files) if is_image_file(Path(f)) and not is_segmentation(here / f)]
        scans.extend(here / f for f in images)
        # Label tables and sidecars beside images do not make a folder a DICOM series.
        others = [f for f in files if not is_image_file(Path(f)) and not f.lower().endswith((".json", ".ctbl"))]
        if here != root and ((others and not images) or (not files and not dirs)):
            scans.append(here)
            dirs[:] = []  # a series folder is one scan
    return sorted(scans)


def _absolute(scan: Path) -> Path:
    """``scan`` with its links followed, or only made absolute where they loop (that scan
    then fails alone, as missing)."""
    try:
        return resolved(scan)
    except InputError:
        return Path(os.path.abspath(scan))


def scan_folder_names(root: str | os.PathLike, scans: list[Path]) -> list[str]:
    """The output subfolder name of each scan, unique within the batch and the same on
    every run.

    A name is the scan's path relative to ``root`` with its parts joined by ``__`` and
    the image suffix dropped. Scans whose names would clash (``scan.nii`` and
    ``scan.nii.gz``, ``a/b.nii`` and ``a__b.nii``, or names that differ only in case,
    which a case-insensitive file system merges) each get ``-`` and 8 hex digits of a
    hash of their relative path appended, as does a name that is one of the batch's own
    files (``summary.json``, ``summary.csv``, ``index.html``).
    """
    root = Path(root)
    rels = [(s.relative_to(root) if s != root else Path(s.name)).as_posix() for s in scans]
    names = []
    for rel in rels:
        name = rel.replace("/", "__")
        suffix = next((x for x in IMAGE_SUFFIXES if name.lower().endswith(x)), "")
        names.append(name[: len(name) - len(suffix)] or name)
    reserved = {name.casefold() for name in ("summary.json", "summary.csv", "index.html", LOCK_NAME)}
    attempt = 0
    while True:
        seen = Counter(name.casefold() for name in names)
        clashing = [i for i, name in enumerate(names) if seen[name.casefold()] > 1 or name.casefold() in reserved]
        if not clashing:
            return names
        for i in clashing:
            # The attempt number in the hash makes every round change the names, so
            # even a clash of two hashes' first digits ends.
            names[i] += "-" + hashlib.sha256(f"{attempt}:{rels[i]}".encode()).hexdigest()[:8]
        attempt += 1


def run_one(pipeline_path: str, overrides: list[str], scan: str, outdir: str) -> dict:
    """Run one scan in this process; never raises: errors become a ``failed`` record."""
    from ctfix.pipeline.run import run_pipeline
    from ctfix.pipeline.schema import load_pipeline

    t0 = time.perf_counter()
    record = {"scan": scan, "status": "ok", "error": "", "outdir": outdir}
    try:
        report = run_pipeline(load_pipeline(pipeline_path, overrides), scan, outdir)
        record["stages_run"] = sum(v["status"] == "ran" for v in report.values())
        record.update(_figures(Path(outdir)))
    except Exception as exc:  # a bad scan must not stop the batch; its error is the record
        return _failed(Job(pipeline_path, overrides, scan, outdir), _first_line(exc), time.perf_counter() - t0)
    record["seconds"] = round(time.perf_counter() - t0, 3)
    return record


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _failed(job: Job, reason: str, seconds: float) -> dict:
    return {
        "scan": job.scan,
        "status": "failed",
        "error": reason,
        "outdir": job.outdir,
        "seconds": round(seconds, 3),
    }


def _figures(outdir: Path) -> dict:
    """Each stage's summary figures, read from its manifest (None where it did not run)."""
    return {
        column: metric(read_manifest(outdir / name).get("metrics", {}), path)
        for name, stage in STAGES.items()
        for column, path in stage.summary.items()
    }


@contextlib.contextmanager
def batch_lock(outdir: str | os.PathLike) -> Iterator[None]:
    """Hold the output folder's batch lock for the block.

    The lock is an ``fcntl.flock`` on ``outdir/.ctfix-batch.lock``, a file that names the
    holder's pid. The kernel releases it when the holder exits, however it exits, so a
    lock file left by a dead process blocks no one.

    Raises
    ------
    ctfix.errors.InputError
        Another process holds the lock; the message names its pid.
    """
    outdir = Path(outdir)
    fd = os.open(outdir / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise InputError(outdir, f"another ctfix batch (pid {holder}) is writing to this folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def _category_name(category: type) -> str | None:
    """``module:qualname`` of a warning category a scan's process can import, or None."""
    if category.__module__ == "__main__" or "<locals>" in category.__qualname__:
        return None  # the batch's own script or a function's: not importable by name
    return f"{category.__module__}:{category.__qualname__}"


def _category(name: str) -> type | None:
    module, _, qualname = name.partition(":")
    try:
        found = importlib.import_module(module)
        for part in qualname.split("."):
            found = getattr(found, part)
    except Exception:  # whatever importing it raises: that filter cannot be set here
        return None
    return found if isinstance(found, type) and issubclass(found, Warning) else None


class Inherited(NamedTuple):
    """What a scan's process takes over from the batch: its environment, and what it
    reports of libraries' warnings and log records (the command line silences them).
    Warning categories travel by name; a filter on one the scan's process cannot import
    (defined in the batch's script or in a function) is left out."""

    environ: dict
    warning_filters: list  # (action, message, category name, module, lineno), newest first
    logger_levels: dict

    @classmethod
    def from_this_process(cls) -> "Inherited":
        filters = []
        for action, message, category, module, lineno in warnings.filters:
            name = _category_name(category)
            if name is not None:
                # A filter holds a compiled pattern, None (any), or (set by hand) a string.
                text, where = (getattr(x, "pattern", x or "") for x in (message, module))
                filters.append((action, text, name, where, lineno))
        loggers = logging.root.manager.loggerDict.items()
        levels = {name: lg.level for name, lg in loggers if isinstance(lg, logging.Logger) and lg.level}
        return cls(dict(os.environ), filters, levels)

    def apply(self) -> None:
        os.environ.clear()
        os.environ.update(self.environ)
        warnings.resetwarnings()
        for action, text, name, where, lineno in reversed(self.warning_filters):
            category = _category(name)
            if category is not None:
                warnings.filterwarnings(action, text, category, where, lineno)
        for name, level in self.logger_levels.items():
            logging.getLogger(name).setLevel(level)


def _scan_process(job: Job, record_path: str, inherited: Inherited) -> None:
    """Body of a scan's process: run the scan, leave its record in ``record_path``.

    The fork server forked it in the state the server started in: ``inherited`` is the
    batch's, as a spawned process would have inherited its environment, and as the
    batch itself would report warnings."""
    # Ctrl-C reaches the whole process group; the batch stops its scans itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    inherited.apply()
    _exit_with_parent()
    record = run_one(*job)
    with atomic_file(record_path) as tmp:
        tmp.write_text(json.dumps(record, default=str))


def _exit_with_parent() -> None:
    """End this process when the batch that spawned it dies.

    A killed batch's lock dies with it; a scan left running would then write into the
    folder of the next run that took the lock."""
    parent = multiprocessing.parent_process()

    def watch() -> None:
        wait_ready([parent.sentinel])  # ready when the parent's end of the pipe closes
        os._exit(1)

    threading.Thread(target=watch, name="ctfix-exit-with-parent", daemon=True).start()


# What a scan's process imports, once, in the fork server: each scan's process is forked
# from it with these loaded (seconds per scan when each was a fresh interpreter).
PRELOAD = ["ctfix.pipeline.run", "ctfix.pipeline.schema"]
# The exit code multiprocessing gives a process whose fork server died before it reported
# the process's own (a next scan starts a new server).
FORK_SERVER_LOST = 255
START_TRIES, START_RETRY_S = 3, 0.1


class ScanNotStarted(Exception):
    """A scan's process could not be started; that scan fails, the batch goes on."""


@contextlib.contextmanager
def _safe_path() -> Iterator[None]:
    """A fork server started in the block imports nothing from the working directory
    (``python -c`` would put it first on ``sys.path``: a ``csv.py`` there, or another
    checkout of ctfix, would be what every scan ran)."""
    saved = os.environ.get("PYTHONSAFEPATH")
    os.environ["PYTHONSAFEPATH"] = "1"
    try:
        yield
    finally:
        if saved is None:
            del os.environ["PYTHONSAFEPATH"]
        else:
            os.environ["PYTHONSAFEPATH"] = saved


class _LocalScans:
    """One process per scan, forked from multiprocessing's fork server (its own address
    space: a crash or leak stays with its scan; the server, a process that imports
    :data:`PRELOAD` and runs nothing, saves each scan the imports; its only other threads
    are OpenBLAS's, which it stops before a fork and starts again when needed), which
    writes its record as JSON to a file the batch reads once it exits.

    The server lives as long as this process: a scan's standard streams, and what the
    preloaded modules read from the environment as they were imported, are the server's,
    from when this process started its first scan (or a new server after one died)."""

    def __init__(self, workers: int, records: Path):
        self.workers = workers
        self.records = records
        self.context = multiprocessing.get_context("forkserver")
        self.context.set_forkserver_preload(PRELOAD)
        self.numbers = count()
        self.files: dict = {}

    def capacity(self) -> int:
        return self.workers

    def start(self, job: Job):
        path = self.records / f"{next(self.numbers)}.json"
        args = (job, str(path), Inherited.from_this_process())
        for _ in range(START_TRIES):
            proc = self.context.Process(target=_scan_process, args=args, name=Path(job.outdir).name)
            try:
                with _safe_path():
                    proc.start()
                break
            except (OSError, EOFError) as exc:
                # The fork server died since it was last seen alive (its exit not yet
                # reaped): a next try finds it dead and starts a new one.
                error = exc
                time.sleep(START_RETRY_S)
        else:
            raise ScanNotStarted(f"worker not started: {type(error).__name__}: {_first_line(error)}")
        self.files[proc] = path
        return proc

    def wait(self, procs: list, timeout: float) -> list:
        ready = set(wait_ready([p.sentinel for p in procs], timeout))
        return [p for p in procs if p.sentinel in ready]

    def result(self, proc, job: Job, seconds: float) -> dict:
        proc.join()
        path, code = self.files.pop(proc), proc.exitcode
        if code == FORK_SERVER_LOST and not path.exists():
            # It may still run, orphaned (in a compiled kernel its exit-with-parent thread
            # waits for the GIL): it must not write on unsupervised.
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
        proc.close()
        if path.exists():  # the scan finished, even if its process was killed on its way out
            return json.loads(path.read_text())
        if code < 0:
            return _failed(job, f"worker died (signal {-code})", seconds)
        if code == FORK_SERVER_LOST:
            return _failed(job, "worker lost: its fork server died (or it exited with code 255)", seconds)
        return _failed(job, f"worker exited with code {code} before reporting", seconds)

    def stop(self, proc) -> None:
        # The fork server reaps the process, not this one: its exit code, read first, keeps
        # a signal from reaching a process that took its pid since.
        if proc.exitcode is None:
            proc.terminate()
            proc.join(TERMINATE_GRACE_S)
        if proc.exitcode is None:
            proc.kill()
            proc.join()
        self.files.pop(proc)
        proc.close()


class _DaskScans:
    """One task per scan on a Dask cluster, at most as many at once as it has threads."""

    def __init__(self, client):
        self.client = client

    def capacity(self) -> int:
        # Re-read at every start: workers come and go.
        return max(1, sum(self.client.nthreads().values()))

    def start(self, job: Job):
        # The scan's folder in the key shows in the dashboard which scan a task is.
        key = f"ctfix-batch-{Path(job.outdir).name}-{uuid.uuid4().hex[:8]}"
        return self.client.submit(run_one, *job, key=key)

    def wait(self, futures: list, timeout: float) -> list:
        from distributed import CancelledError, wait

        # A timeout is the caller's deadline; a cancelled future is done and reported by result().
        with contextlib.suppress(TimeoutError, CancelledError):
            wait(futures, timeout=timeout, return_when="FIRST_COMPLETED")
        return [f for f in futures if f.done()]

    def result(self, future, job: Job, seconds: float) -> dict:
        from distributed import KilledWorker

        try:
            return future.result()
        except KilledWorker as exc:
            attempts = exc.allowed_failures + 1
            return _failed(job, f"KilledWorker after {attempts} attempt{'s' * (attempts != 1)}", seconds)
        except Exception as exc:  # lost or cancelled by the cluster: this scan's failure, not the batch's
            return _failed(job, f"{type(exc).__name__}: {_first_line(exc)}", seconds)

    def stop(self, future) -> None:
        future.cancel()


def _run_all(runner, jobs: list[Job], timeout: float, finished: Callable[[dict], None]) -> None:
    """Run the jobs, at most ``runner.capacity()`` at once; hand each record to
    ``finished``; stop a job ``timeout`` seconds after its start."""
    pending, running = deque(jobs), {}  # running: handle -> (job, start)
    try:
        while pending or running:
            while pending and len(running) < runner.capacity():
                job = pending.popleft()
                try:
                    running[runner.start(job)] = (job, time.monotonic())
                except ScanNotStarted as exc:
                    finished(_failed(job, str(exc), 0.0))
            if not running:
                continue
            deadline = min(t0 for _, t0 in running.values()) + timeout
            for handle in runner.wait(list(running), max(0.0, deadline - time.monotonic())):
                job, t0 = running.pop(handle)
                finished(runner.result(handle, job, time.monotonic() - t0))
            now = time.monotonic()
            for handle, (job, t0) in list(running.items()):
                if now - t0 >= timeout:
                    del running[handle]
                    runner.stop(handle)
                    finished(_failed(job, f"timed out after {timeout:g} s", now - t0))
    finally:
        for handle in running:  # interrupted: no scan outlives the batch
            runner.stop(handle)


@contextlib.contextmanager
def _dask_scans(scheduler: str) -> Iterator[_DaskScans]:
    from distributed import Client

    try:
        client = Client(scheduler)
    except OSError as exc:  # refused, unreachable or timed out
        raise InputError(None, f"cannot reach the Dask scheduler ({_first_line(exc)})") from None
    except ValueError as exc:  # distributed's parse of an address it cannot use
        raise InputError(
            None,
            f"{scheduler!r} is not a Dask scheduler address, e.g. tcp://host:8786 ({_first_line(exc)})",
        ) from None
    with client:
        yield _DaskScans(client)


def scan_timeout_refusal(seconds: float) -> str | None:
    """Why ``seconds`` cannot be a scan's deadline, or None."""
    # Far beyond MAX_SCAN_TIMEOUT_S a deadline overflows the waits (1e300 s did, mid-batch).
    if math.isfinite(seconds) and 0 < seconds <= MAX_SCAN_TIMEOUT_S:
        return None
    return f"must be a finite number of seconds > 0, at most {MAX_SCAN_TIMEOUT_S:g}, not {seconds:g}"


def run_batch(
    pipeline_path: str | os.PathLike,
    scans_root: str | os.PathLike,
    outdir: str | os.PathLike,
    workers: int = 2,
    scheduler: str | None = None,
    overrides: list[str] = (),
    progress: Callable[[dict, int, int], None] | None = None,
    scan_timeout: float = 3600.0,
) -> list[dict]:
    """Run a pipeline over every scan below ``scans_root``; return the records (one per
    scan, sorted by scan).

    ``outdir`` gets one subfolder per scan (see :func:`scan_folder_names`), and
    ``summary.json``, ``summary.csv`` and ``index.html``, rewritten atomically after
    every finished scan. A scan that fails in any way is a ``failed`` record whose
    ``error`` says why: its pipeline's error, ``worker died (signal 9)``, ``timed out
    after 600 s``, ``KilledWorker after 4 attempts`` (Dask). The batch holds
    :func:`batch_lock` on ``outdir`` throughout; a local scan's process ends when the
    batch's does. Images inside ``outdir``, when it lies below ``scans_root``, are not scans.

    Parameters
    ----------
    workers : int
        Local processes (ignored with ``scheduler``).
    scheduler : str, optional
        Address of a running Dask scheduler, e.g. ``tcp://127.0.0.1:8786``. The
        connection is made before any folder is created, and waits at most Dask's
        ``distributed.comm.timeouts.connect`` (30 s unless configured). Dask reruns a
        scan whose worker died on another worker, up to the scheduler's
        ``distributed.scheduler.allowed-failures`` times. The lock is this machine's:
        the tasks of a batch killed mid-run are not stopped on the cluster.
    progress : callable, optional
        Called with each finished record, the number done and the total.
    scan_timeout : float
        Seconds a scan may take. Locally, its process is then terminated (killed
        :data:`TERMINATE_GRACE_S` later if still alive). With Dask, where at most as many
        scans are submitted as the cluster has threads, the clock starts at submission;
        the scan is then failed and its task cancelled, but a task already running
        cannot be stopped, so its worker thread stays busy until the scan ends.

    Returns
    -------
    list of dict
        ``scan``, ``status`` (``ok`` or ``failed``), ``error``, ``outdir``, ``seconds``
        and, for a finished scan, ``stages_run`` and the stages' summary figures.

    Raises
    ------
    ctfix.errors.InputError
        A bad pipeline, no scans below ``scans_root``, an unreachable scheduler, or
        another batch writing to ``outdir``; nothing is written in the first three cases.
    ValueError
        ``scan_timeout`` is not a number in (0, :data:`MAX_SCAN_TIMEOUT_S`].
    """
    from ctfix.pipeline.report import write_index
    from ctfix.pipeline.run import remove_stale_staging
    from ctfix.pipeline.schema import load_pipeline

    refusal = scan_timeout_refusal(scan_timeout)
    if refusal:
        raise ValueError(f"scan timeout {refusal}")
    load_pipeline(pipeline_path, list(overrides))  # a bad pipeline fails once, before any scan
    root, outdir = Path(scans_root), Path(outdir)
    root_abs, out_abs = resolved(root), resolved(outdir)
    if out_abs == root_abs:
        raise InputError(outdir, "is the scans folder: its scans' outputs would be scans of the next run")
    if outdir.exists() and not outdir.is_dir():
        raise InputError(outdir, "exists and is not a folder: give a new folder name")
    if outdir.is_dir() and any(outdir.iterdir()) and not (outdir / LOCK_NAME).exists():
        raise InputError(
            outdir, f"holds files that are not a ctfix batch output (no {LOCK_NAME}): give a new or empty folder"
        )
    scans = find_scans(root)
    scans_abs = [_absolute(scan) for scan in scans]
    if out_abs.is_relative_to(root_abs):
        # An output folder inside the scans' tree: its masks are not scans of the next run.
        kept = [i for i, s in enumerate(scans_abs) if not s.is_relative_to(out_abs)]
        scans, scans_abs = [scans[i] for i in kept], [scans_abs[i] for i in kept]
    if not scans:
        raise InputError(root, "no scans found (NIfTI/NRRD/MHA files or DICOM series folders)")
    pipeline_path = str(resolved(pipeline_path))
    jobs = [
        Job(pipeline_path, list(overrides), str(scan), str(out_abs / name))
        for scan, name in zip(scans_abs, scan_folder_names(root, scans))
    ]
    notify = progress or (lambda record, done, total: None)
    records: list[dict] = []

    def finished(record: dict) -> None:
        records.append(record)
        records.sort(key=lambda r: r["scan"])
        write_summary(records, outdir)
        write_index(outdir, records)
        notify(record, len(records), len(jobs))

    with contextlib.ExitStack() as stack:
        runner = stack.enter_context(_dask_scans(scheduler)) if scheduler else None
        outdir.mkdir(parents=True, exist_ok=True)
        stack.enter_context(batch_lock(outdir))
        remove_stale_staging(outdir)  # what a killed batch left: no one else writes here now
        if runner is None:
            records_dir = Path(tempfile.mkdtemp(prefix=".batch-records.", suffix=".tmp", dir=outdir))
            stack.callback(shutil.rmtree, records_dir, ignore_errors=True)
            runner = _LocalScans(max(1, workers), records_dir)
        _run_all(runner, jobs, scan_timeout, finished)
    return records


def write_summary(records: list[dict], outdir: Path) -> None:
    """Write ``summary.json`` and ``summary.csv`` (columns :data:`SUMMARY_FIELDS`), each atomically."""
    with atomic_file(outdir / "summary.json") as tmp:
        tmp.write_text(json.dumps(records, indent=2, default=str) + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(records)
    with atomic_file(outdir / "summary.csv") as tmp:
        tmp.write_text(buf.getvalue())
