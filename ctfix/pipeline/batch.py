"""Batch runs: find the scans in a folder tree, run the pipeline on each, summarise.

Each scan runs in its own process: a local process pool by default, or the workers of an
existing Dask distributed cluster (the same function submitted through a
``dask.distributed.Client``). A failing scan becomes a ``failed`` record with its
one-line error; the others go on. Stage keys make a rerun skip what is finished.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

from ctfix.atomic import atomic_file
from ctfix.ct.image_file import is_image_file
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


def find_scans(root: str | os.PathLike) -> list[Path]:
    """Scans below ``root``: every NIfTI/NRRD/MHA file, and every folder that holds
    files but no image file (a DICOM series), or nothing at all (an empty series folder,
    reported as a failure rather than passed over)."""
    root = Path(root)
    if root.is_file():
        return [root]
    scans = []
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        here = Path(folder)
        images = [f for f in sorted(files) if is_image_file(Path(f))]
        scans.extend(here / f for f in images)
        others = [f for f in files if not is_image_file(Path(f))]
        if here != root and ((others and not images) or (not files and not dirs)):
            scans.append(here)
            dirs[:] = []  # a series folder is one scan
    return sorted(scans)


def _scan_outdir(root: Path, scan: Path, outdir: Path) -> Path:
    rel = scan.relative_to(root) if scan != root else Path(scan.name)
    name = "__".join(rel.parts)
    for suffix in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    return outdir / name


def run_one(pipeline_path: str, overrides: list[str], scan: str, outdir: str) -> dict:
    """Run one scan; never raises: errors become a ``failed`` record."""
    from ctfix.pipeline.run import run_pipeline
    from ctfix.pipeline.schema import load_pipeline

    t0 = time.perf_counter()
    record = {"scan": scan, "status": "ok", "error": "", "outdir": outdir}
    try:
        report = run_pipeline(load_pipeline(pipeline_path, overrides), scan, outdir)
        record["stages_run"] = sum(v["status"] == "ran" for v in report.values())
        record.update(_figures(Path(outdir)))
    except Exception as exc:  # a bad scan must not stop the batch; its error is the record
        record.update(status="failed", error=str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    record["seconds"] = round(time.perf_counter() - t0, 3)
    return record


def _figures(outdir: Path) -> dict:
    """Each stage's summary figures, read from its manifest (None where it did not run)."""
    return {
        column: metric(read_manifest(outdir / name).get("metrics", {}), path)
        for name, stage in STAGES.items()
        for column, path in stage.summary.items()
    }


def run_batch(
    pipeline_path: str | os.PathLike,
    scans_root: str | os.PathLike,
    outdir: str | os.PathLike,
    workers: int = 2,
    scheduler: str | None = None,
    overrides: list[str] = (),
    progress: Callable[[dict, int, int], None] | None = None,
) -> list[dict]:
    """Run a pipeline over every scan below ``scans_root``; write ``summary.json`` and
    ``summary.csv`` into ``outdir`` and return the records (one per scan, sorted).

    Parameters
    ----------
    workers : int
        Local processes (ignored with ``scheduler``).
    scheduler : str, optional
        Address of a running Dask scheduler, e.g. ``tcp://127.0.0.1:8786``.
    progress : callable, optional
        Called with each finished record, the number done and the total.
    """
    from ctfix.pipeline.schema import load_pipeline

    load_pipeline(pipeline_path, list(overrides))  # a bad pipeline fails once, before any scan
    root, outdir = Path(scans_root), Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    scans = find_scans(root)
    jobs = [
        (
            str(Path(pipeline_path).resolve()),
            list(overrides),
            str(s.resolve()),
            str(_scan_outdir(root, s, outdir).resolve()),
        )
        for s in scans
    ]
    notify = progress or (lambda record, done, total: None)
    records = []
    if scheduler:
        from distributed import Client
        from distributed import as_completed as dask_completed

        with Client(scheduler, timeout="30s") as client:
            futures = [client.submit(run_one, *job, pure=False) for job in jobs]
            for future in dask_completed(futures):
                records.append(future.result())
                notify(records[-1], len(records), len(jobs))
    else:
        # One process per scan (a fresh interpreter each): a crash or leak stays with its scan.
        with ProcessPoolExecutor(
            max_workers=max(1, workers), mp_context=get_context("spawn"), max_tasks_per_child=1
        ) as pool:
            futures = [pool.submit(run_one, *job) for job in jobs]
            for future in as_completed(futures):
                records.append(future.result())
                notify(records[-1], len(records), len(jobs))
    records.sort(key=lambda r: r["scan"])
    write_summary(records, outdir)
    from ctfix.pipeline.report import write_index

    write_index(outdir, records)
    return records


def write_summary(records: list[dict], outdir: Path) -> None:
    with atomic_file(outdir / "summary.json") as tmp:
        tmp.write_text(json.dumps(records, indent=2, default=str) + "\n")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(records)
    with atomic_file(outdir / "summary.csv") as tmp:
        tmp.write_text(buf.getvalue())
