"""Run a pipeline: one subfolder per stage, each skipped when its inputs and parameters
hash to what its manifest records.

Every stage writes atomically (staged folder, then rename), and its ``stage_key`` is
recorded only after its outputs are in place, so an interrupted run leaves no
half-written stage and resumes from the first stage that is not complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import asdict, fields
from pathlib import Path
from typing import Callable

from ctfix.atomic import atomic_file
from ctfix.config import spec_of
from ctfix.errors import InputError
from ctfix.manifest import read_manifest, sha256_path
from ctfix.pipeline.hold import hold_hook
from ctfix.pipeline.schema import Pipeline
from ctfix.pipeline.stages import EXTERNAL, STAGES
from ctfix.stage import Stage


def remove_stale_staging(outdir: Path) -> None:
    """Delete staging files and folders a killed run left behind (``.<name>.*.tmp*``).

    A run stopped by Ctrl-C removes its own; SIGKILL gives it no chance to."""
    for folder in [outdir, *[p for p in outdir.iterdir() if p.is_dir() and not p.name.startswith(".")]]:
        for stale in folder.glob(".*.tmp*"):
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
            else:
                stale.unlink(missing_ok=True)


def stage_key(stage: str, params, inputs: dict[str, str]) -> str:
    """Hash of a stage's parameters and its inputs' SHA-256."""
    blob = json.dumps(
        {"stage": stage, "params": asdict(params) if params is not None else None, "inputs": inputs},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _named_files(config) -> dict[str, str]:
    """SHA-256 of the files a config names (a fixture set, fiducials): editing one in place
    must rerun the stage, not only naming another."""
    named = {}
    for f in fields(config):
        value = getattr(config, f.name)
        if spec_of(f).path and value is not None and Path(value).is_file():
            named[f"file:{f.name}"] = sha256_path(value)
    return named


def _is_done(folder: Path, stage: Stage, key: str) -> bool:
    recorded = read_manifest(folder).get("stage_key")
    return recorded == key and all((folder / name).exists() for name in [*stage.outputs.values(), "manifest.json"])


def _record_key(folder: Path, key: str) -> None:
    path = folder / "manifest.json"
    record = json.loads(path.read_text())
    record["stage_key"] = key
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")


def run_pipeline(
    pipeline: Pipeline,
    input_path: str | os.PathLike,
    outdir: str | os.PathLike,
    points: str | os.PathLike | None = None,
    segmentation: str | os.PathLike | None = None,
    force: bool = False,
    progress: Callable[[str, str], None] | None = None,
) -> dict[str, dict]:
    """Run the pipeline's stages on one scan.

    Parameters
    ----------
    points : path, optional
        Digitizer points for the register stage (default: a simulated scan).
    segmentation : path, optional
        The critical structures' segmentation, for the structures stage.
    force : bool
        Rerun every stage even when its manifest says it is up to date.
    progress : callable, optional
        Called with ``(stage, "run" | "skip")``.

    Returns
    -------
    dict
        Per stage: ``status`` (``ran`` or ``skipped``), ``seconds``, ``folder``,
        ``warnings`` (its manifest's, when it ran); the run's ``report.html`` is rewritten
        at the end.

    Raises
    ------
    ctfix.CtfixError
        A missing input (the CT, ``points``, ``segmentation``) before anything is
        written; otherwise the failing stage's error, and earlier stages' outputs stay
        (they are complete).
    """
    outdir, input_path = Path(outdir), Path(input_path)
    notify = progress or (lambda stage, what: None)
    given = {"ct": input_path, "points": points, "segmentation": segmentation}
    artefacts: dict[str, Path | None] = {k: None if v is None else Path(v) for k, v in given.items()}
    for name in pipeline.stages:
        for artefact in STAGES[name].inputs:
            if artefact in EXTERNAL and artefacts[artefact] is None:
                raise InputError(None, f"stage {name} needs --{artefact}")
    for artefact, given_path in artefacts.items():
        if given_path is not None and not given_path.exists():  # refused before any stage writes
            raise InputError(given_path, "no such file or folder" + ("" if artefact == "ct" else f" (--{artefact})"))
    if artefacts["points"] is not None and "register" in pipeline.stages:
        from ctfix.register.io import read_points

        read_points(artefacts["points"])  # a bad points file is refused now, not after the CT chain
    outdir.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(outdir)
    report: dict[str, dict] = {}
    for name in pipeline.stages:
        stage, folder = STAGES[name], outdir / name
        inputs = {a: artefacts.get(a) for a in (*stage.inputs, *stage.optional)}
        hashes = {a: sha256_path(p) if p is not None else "none" for a, p in inputs.items()}
        hashes.update(_named_files(pipeline.configs[name]))
        key = stage_key(name, pipeline.configs[name], hashes)
        t0 = time.perf_counter()
        if not force and _is_done(folder, stage, key):
            notify(name, "skip")
            report[name] = {"status": "skipped", "seconds": 0.0, "folder": str(folder), "warnings": []}
        else:
            notify(name, "run")
            manifest = stage.run(pipeline.configs[name], inputs, folder, hold_hook(name, outdir))
            _record_key(folder, key)
            report[name] = {
                "status": "ran",
                "seconds": time.perf_counter() - t0,
                "folder": str(folder),
                "warnings": list(manifest.warnings),
            }
        for artefact, file in {**stage.outputs, **stage.extras}.items():
            artefacts[artefact] = folder / file if (folder / file).exists() else None
    from ctfix.pipeline.report import write_report

    write_report(outdir, f"ctfix {pipeline.name}: {input_path.name}")
    return report
