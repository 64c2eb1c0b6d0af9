"""Batch throughput: scans per minute for 1, 2 and N workers, local pool and Dask.

Scans: generated phantoms (``ctfix phantom`` with different noise seeds), the default
pipeline with a 1 s fixture simulation. The anchor is one worker in the same run; the
Dask rows use a scheduler and workers this script starts on 127.0.0.1 (one process per
worker, one thread each). Every configuration starts from an empty output folder.

    .venv/bin/python benchmarks/bench_batch.py [--scans 4] [--max-workers 4]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from ctfix.ct.phantom import PhantomParams, synthesize
from ctfix.pipeline.batch import run_batch
from ctfix.volume import write_image

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipelines" / "default.toml"
OVERRIDES = ["evaluate.duration_s=1.0"]


def start_dask(n_workers: int, folder: Path):
    dask = Path(sys.executable).with_name("dask")
    sched_file = folder / f"scheduler{n_workers}.json"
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
    while not (sched_file.exists() and sched_file.stat().st_size):
        time.sleep(0.1)
    address = json.loads(sched_file.read_text())["address"]
    worker = subprocess.Popen(
        [str(dask), "worker", address, "--nworkers", str(n_workers), "--nthreads", "1", "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    from distributed import Client

    with Client(address, timeout="30s") as client:
        client.wait_for_workers(n_workers, timeout=120)
    return address, (worker, scheduler)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=4)
    parser.add_argument("--max-workers", type=int, default=4)
    args = parser.parse_args()
    counts = sorted({1, 2, args.max_workers})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scans = tmp / "scans"
        scans.mkdir()
        for i in range(args.scans):
            v = synthesize(replace(PhantomParams(), seed=100 + i))
            write_image(v.hu, v.affine, scans / f"phantom{i}.nii.gz")
        rows = []
        for backend in ("local", "dask"):
            for n in counts:
                procs = ()
                address = None
                if backend == "dask":
                    address, procs = start_dask(n, tmp)
                try:
                    t0 = time.perf_counter()
                    records = run_batch(
                        PIPELINE, scans, tmp / f"out_{backend}_{n}", workers=n, scheduler=address, overrides=OVERRIDES
                    )
                    wall = time.perf_counter() - t0
                finally:
                    for p in procs:
                        p.terminate()
                        p.wait(timeout=30)
                ok = sum(r["status"] == "ok" for r in records)
                rows.append((backend, n, wall, ok, 60.0 * ok / wall))
    base = rows[0][4]
    print(f"{args.scans} phantom scans, default pipeline (1 s simulation), 2-core machine")
    print(f"{'backend':8s} {'workers':>7s} {'wall s':>8s} {'ok':>4s} {'scans/min':>10s} {'vs 1 local':>11s}")
    for backend, n, wall, ok, rate in rows:
        print(f"{backend:8s} {n:7d} {wall:8.1f} {ok:4d} {rate:10.2f} {rate / base:10.2f}x")


if __name__ == "__main__":
    main()
