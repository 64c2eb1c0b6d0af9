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
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ctfix.atomic import atomic_file, staged_dir
from ctfix.errors import ProcessingError
from ctfix.manifest import Manifest, read_manifest, sha256_path
from ctfix.pipeline.schema import Pipeline

OUTPUTS = {
    "segment": ("bone.ply", "bone.stl", "mask.nii.gz", "manifest.json"),
    "build": ("tree.npz", "manifest.json"),
    "register": ("T_mesh_from_points.json", "manifest.json"),
    "evaluate": ("metrics.json", "trajectory.npz", "manifest.json"),
}


def remove_stale_staging(outdir: Path) -> None:
    """Delete staging files and folders a killed run left behind (``.<name>.*.tmp*``).

    A run stopped by Ctrl-C removes its own; SIGKILL gives it no chance to."""
    import shutil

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


def _is_done(folder: Path, stage: str, key: str) -> bool:
    recorded = read_manifest(folder).get("stage_key")
    return recorded == key and all((folder / name).exists() for name in OUTPUTS[stage])


def _record_key(folder: Path, key: str) -> None:
    path = folder / "manifest.json"
    record = json.loads(path.read_text())
    record["stage_key"] = key
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(record, indent=2) + "\n")


def _segment(p: Pipeline, input_path: Path, folder: Path) -> None:
    from ctfix.ct.chain import ChainConfig, IngestParams, run_chain
    from ctfix.ct.repair import RepairParams
    from ctfix.ct.segment import SegmentParams
    from ctfix.ct.surface import SurfaceParams

    s = p.segment
    seg = SegmentParams.from_preset(
        s.preset, islands=s.islands, min_island_mm3=s.min_island_mm3, closing_mm=s.closing_mm
    )
    if s.hu_min is not None:
        seg = replace(seg, hu_min=s.hu_min)
    if s.hu_max is not None:
        seg = replace(seg, hu_max=s.hu_max)
    run_chain(
        input_path,
        folder,
        ChainConfig(
            ingest=IngestParams(series_uid=s.series, strict=s.strict),
            segment=seg,
            surface=SurfaceParams(smoothing=s.smoothing, smoothing_iterations=s.smoothing_iterations),
            repair=RepairParams(target_faces=s.target_faces, max_error_mm=s.max_error_mm),
        ),
    )


def _build(p: Pipeline, mesh_path: Path, folder: Path) -> None:
    from ctfix.covtree.timing import build_and_time
    from ctfix.mesh import load_mesh

    manifest = Manifest(stage="build", parameters=asdict(p.build))
    manifest.add_input("mesh", mesh_path)
    tree, report = build_and_time(load_mesh(mesh_path), leaf_size=p.build.leaf_size, source=mesh_path)
    manifest.metrics = report
    manifest.timings_s["build"] = report["build_s"]
    with staged_dir(folder) as tmp:
        tree.save(tmp / "tree.npz")
        manifest.outputs = {"tree": "tree.npz", "mesh_sha256": tree.mesh_sha256}
        manifest.write(tmp / "manifest.json")


def _register(p: Pipeline, mesh_path: Path, points: Path | None, folder: Path) -> None:
    from ctfix.mesh import load_mesh
    from ctfix.register.io import write_ply
    from ctfix.register.scan import simulate_scan
    from ctfix.register.stage import run_register
    from ctfix.register.transform import save_json

    r = p.register
    if points is None:
        # No digitizer points: register a simulated scan, so the whole chain is exercised.
        scan = simulate_scan(
            load_mesh(mesh_path),
            r.scan_points,
            r.scan_noise_mm,
            "cap",
            r.scan_outliers,
            r.scan_rotation_deg,
            seed=r.scan_seed,
        )
        with staged_dir(folder / "scan") as tmp:
            write_ply(scan.points, tmp / "points.ply")
            save_json(np.linalg.inv(scan.T_points_from_mesh), tmp / "points.truth.json")
        points = folder / "scan" / "points.ply"
    reg, _ = run_register(mesh_path, points, folder, method=r.method)
    if not reg.passed:
        raise ProcessingError(points, f"registration failed: {'; '.join(reg.reasons)}")


def _registration_error(register_folder: Path) -> np.ndarray | None:
    """True-from-registered mesh pose, when the register stage used a simulated scan."""
    from ctfix.register.transform import load_json

    truth, estimate = register_folder / "scan" / "points.truth.json", register_folder / "T_mesh_from_points.json"
    if not (truth.exists() and estimate.exists()):
        return None
    return load_json(truth) @ np.linalg.inv(load_json(estimate))


def _evaluate(p: Pipeline, tree_path: Path, register_folder: Path, folder: Path) -> None:
    from ctfix.control import ControlConfig
    from ctfix.covtree import CovarianceTree
    from ctfix.sim.run import SimConfig, simulate, write_outputs

    e = p.evaluate
    tree = CovarianceTree.load(tree_path)
    result = simulate(
        tree,
        SimConfig(scenario=e.scenario, duration_s=e.duration_s, seed=e.seed),
        ControlConfig(rate_hz=e.rate_hz, tool_radius_mm=e.tool_radius_mm, solver=e.solver),
        T_true_from_registered=_registration_error(register_folder),
    )
    write_outputs(result, tree.mesh, folder)
    manifest = Manifest(stage="evaluate", parameters=asdict(e), metrics=result.metrics)
    manifest.add_input("tree", tree_path)
    manifest.outputs = {
        "metrics": "metrics.json",
        "trajectory": "trajectory.npz",
        "plots": ["distance.png", "ticks.png", "path.png"],
    }
    with staged_dir(folder) as tmp:
        manifest.write(tmp / "manifest.json")


def run_pipeline(
    pipeline: Pipeline,
    input_path: str | os.PathLike,
    outdir: str | os.PathLike,
    points: str | os.PathLike | None = None,
    force: bool = False,
    progress: Callable[[str, str], None] | None = None,
) -> dict[str, dict]:
    """Run the pipeline's stages on one scan.

    Parameters
    ----------
    points : path, optional
        Digitizer points for the register stage (default: a simulated scan).
    force : bool
        Rerun every stage even when its manifest says it is up to date.
    progress : callable, optional
        Called with ``(stage, "run" | "skip")``.

    Returns
    -------
    dict
        Per stage: ``status`` (``ran`` or ``skipped``), ``seconds``, ``folder``; the
        run's ``report.html`` is rewritten at the end.

    Raises
    ------
    ctfix.CtfixError
        The failing stage's error; earlier stages' outputs stay (they are complete).
    """
    outdir, input_path = Path(outdir), Path(input_path)
    points = None if points is None else Path(points)
    notify = progress or (lambda stage, what: None)
    outdir.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(outdir)
    report: dict[str, dict] = {}
    mesh_path = outdir / "segment" / "bone.ply"
    tree_path = outdir / "build" / "tree.npz"
    for stage in pipeline.stages:
        folder = outdir / stage
        if stage == "segment":
            inputs = {"ct": sha256_path(input_path)}
        elif stage == "build":
            inputs = {"mesh": sha256_path(mesh_path)}
        elif stage == "register":
            inputs = {"mesh": sha256_path(mesh_path), "points": sha256_path(points) if points else "simulated"}
        else:
            registered = outdir / "register" / "T_mesh_from_points.json"
            inputs = {
                "tree": sha256_path(tree_path),
                "registration": sha256_path(registered) if registered.exists() else "none",
            }
        key = stage_key(stage, getattr(pipeline, stage), inputs)
        t0 = time.perf_counter()
        if not force and _is_done(folder, stage, key):
            notify(stage, "skip")
            report[stage] = {"status": "skipped", "seconds": 0.0, "folder": str(folder)}
            continue
        notify(stage, "run")
        if stage == "segment":
            _segment(pipeline, input_path, folder)
        elif stage == "build":
            _build(pipeline, mesh_path, folder)
        elif stage == "register":
            _register(pipeline, mesh_path, points, folder)
        else:
            _evaluate(pipeline, tree_path, outdir / "register", folder)
        _record_key(folder, key)
        report[stage] = {"status": "ran", "seconds": time.perf_counter() - t0, "folder": str(folder)}
    from ctfix.pipeline.report import write_report

    write_report(outdir, f"ctfix {pipeline.name}: {input_path.name}")
    return report
