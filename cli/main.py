"""ctfix command line."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from ctfix_cli.report import err_console, fail, out_console, print_json, quiet_libraries, step_progress, user_errors
from ctfix_cli.serve import serve

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="CT scans to virtual fixtures for a cooperative surgical robot.",
)


@app.callback()
def _setup() -> None:
    from ctfix.process import retain_freed_memory

    quiet_libraries()
    retain_freed_memory()


@app.command()
def phantom(
    output: Path = typer.Option(..., "-o", "--output", help="Output image (.nii.gz, .nrrd, .mha)."),
    truth: Optional[Path] = typer.Option(None, help="Also write the true outer bone surface mesh here."),
    seed: int = typer.Option(7, help="Noise seed."),
):
    """Generate the deterministic synthetic head CT (the bundled data/phantom_head.nii.gz)."""
    from dataclasses import replace

    from ctfix.ct.phantom import PhantomParams, synthesize, true_surface_mesh, write_params
    from ctfix.mesh import save_mesh
    from ctfix.volume import write_image

    with user_errors():
        params = replace(PhantomParams(), seed=seed)
        volume = synthesize(params)
        output.parent.mkdir(parents=True, exist_ok=True)
        write_image(volume.hu, volume.affine, output)
        write_params(params, output.with_name(output.name.split(".")[0] + ".params.json"))
        if truth is not None:
            save_mesh(true_surface_mesh(params)[0], truth)
    out_console.print(f"wrote {output} ({'x'.join(map(str, volume.shape_ijk))} voxels)")


@app.command()
def info(
    input: Path = typer.Argument(..., help="DICOM folder or NIfTI/NRRD/MHA file."),
    series: Optional[str] = typer.Option(None, "--series", help="SeriesInstanceUID, or 'largest'."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Print the series, geometry, tilt, spacing and HU range of a CT."""
    from ctfix.ct.ingest import describe, read_volume, scan_dicom_folder

    with user_errors():
        series_list = []
        if input.is_dir():
            found, _ = scan_dicom_folder(input)
            series_list = [
                {"uid": s.uid, "slices": s.n_slices, "description": s.description, "size": f"{s.columns}x{s.rows}"}
                for s in found
            ]
            if len(found) > 1 and series is None:
                series = "largest"
        summary = describe(read_volume(input, series_uid=series))
        summary["series_in_folder"] = series_list
    if as_json:
        print_json(summary)
        return
    table = Table(title=str(input), show_header=False)
    for key, value in summary.items():
        if key in ("series_in_folder", "warnings"):
            continue
        table.add_row(key, str(value))
    out_console.print(table)
    for s in series_list:
        out_console.print(f"series {s['uid']}: {s['slices']} slices {s['size']} {s['description']}")
    for w in summary["warnings"]:
        out_console.print(f"[yellow]warning:[/] {w}")


@app.command()
def segment(
    input: Path = typer.Argument(..., help="DICOM folder or NIfTI/NRRD/MHA file."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    preset: str = typer.Option("bone", help="Threshold preset: bone (226..3071 HU) or cortical (662..1988 HU)."),
    hu_min: Optional[float] = typer.Option(None, "--hu-min", help="Lower HU threshold (overrides the preset)."),
    hu_max: Optional[float] = typer.Option(None, "--hu-max", help="Upper HU threshold (overrides the preset)."),
    target_faces: Optional[int] = typer.Option(None, "--target-faces", min=4, help="Decimate to this many faces."),
    max_error_mm: float = typer.Option(0.2, "--max-error-mm", min=0.0, help="Hausdorff bound to the raw surface."),
    series: Optional[str] = typer.Option(None, "--series", help="SeriesInstanceUID, or 'largest'."),
    strict: bool = typer.Option(False, "--strict", help="Refuse missing slices, uneven gaps and tilt."),
    max_memory_gb: Optional[float] = typer.Option(
        None, "--max-memory-gb", min=0.0, help="Refuse volumes needing more (default: available RAM)."
    ),
    islands: str = typer.Option("min_volume", help="'largest' or 'min_volume'."),
    min_island_mm3: float = typer.Option(500.0, help="Smallest component kept with --islands min_volume."),
    closing_mm: float = typer.Option(0.0, help="Morphological closing radius in mm."),
    smoothing: str = typer.Option("taubin", help="'taubin' or 'none'."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress display."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON on stdout."),
):
    """CT to a watertight bone mesh: bone.stl, bone.ply, mask.nii.gz, qa/*.png, manifest.json."""
    from dataclasses import replace

    from ctfix.ct.chain import STEPS, ChainConfig, IngestParams, run_chain
    from ctfix.ct.repair import RepairParams
    from ctfix.ct.segment import SegmentParams
    from ctfix.ct.surface import SurfaceParams

    with user_errors():
        seg = SegmentParams.from_preset(preset, islands=islands, min_island_mm3=min_island_mm3, closing_mm=closing_mm)
        if hu_min is not None:
            seg = replace(seg, hu_min=hu_min)
        if hu_max is not None:
            seg = replace(seg, hu_max=hu_max)
        config = ChainConfig(
            ingest=IngestParams(
                series_uid=series,
                strict=strict,
                max_bytes=None if max_memory_gb is None else int(max_memory_gb * 2**30),
            ),
            segment=seg,
            surface=SurfaceParams(smoothing=smoothing),
            repair=RepairParams(target_faces=target_faces, max_error_mm=max_error_mm),
        )
        with step_progress(STEPS, quiet or as_json) as on_step:
            manifest = run_chain(input, outdir, config, progress=on_step)
    record = manifest.to_dict()
    if as_json:
        print_json(record)
        return
    if quiet:
        return
    mesh = record["metrics"]["mesh"]
    out_console.print(
        f"[green]ok[/] {outdir}/bone.stl: {mesh['faces']:,} faces "
        f"({100 * mesh['reduction']:.1f}% fewer than {mesh['faces_raw']:,}), "
        f"Hausdorff {mesh['hausdorff_mm']:.3f} mm, watertight 2-manifold, "
        f"{mesh['components']} component(s), volume {mesh['volume_mm3'] / 1000:.1f} cm^3, "
        f"{sum(record['timings_s'].values()):.1f} s"
    )
    for w in record["warnings"]:
        out_console.print(f"[yellow]warning:[/] {w}")
    out_console.print(f"outputs in {outdir} (LPS mm; see manifest.json)")


@app.command()
def build(
    mesh: Path = typer.Argument(..., help="Mesh file (.stl, .ply, .obj, .off)."),
    output: Path = typer.Option(..., "-o", "--output", help="Tree file (.npz)."),
    leaf_size: int = typer.Option(4, "--leaf-size", min=1, help="Most triangles per leaf."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Build the covariance tree of a mesh; print build time, nodes, depth, query timings."""
    from ctfix.covtree.timing import build_and_time
    from ctfix.intersect import self_intersecting_pairs
    from ctfix.mesh import load_mesh

    with user_errors():
        tree, report = build_and_time(load_mesh(mesh), leaf_size=leaf_size, source=mesh)
        report["self_intersecting_pairs"] = len(self_intersecting_pairs(tree.mesh.vertices, tree.mesh.faces))
        tree.save(output)
    report["output"] = str(output)
    if as_json:
        print_json(report)
        return
    out_console.print(
        f"[green]ok[/] {output}: {report['faces']:,} faces, {report['nodes']:,} nodes, depth "
        f"{report['depth']}, built in {report['build_s']:.3f} s; "
        f"{_closure(report)}"
    )
    out_console.print(
        f"closest point: median {report['closest_us']['median']:.1f} us, p99 "
        f"{report['closest_us']['p99']:.1f} us; features within 5 mm: median "
        f"{report['features_us']['median']:.1f} us ({report['features_median_count']:.0f} features)"
    )


def _closure(report: dict) -> str:
    if not report["watertight"]:
        return "NOT watertight (signed distance off)"
    if report["inside_out"]:
        return "watertight but INSIDE OUT (faces wind inward: signed distances are negated; no fixture)"
    if report["self_intersecting_pairs"]:
        return (
            f"watertight, but {report['self_intersecting_pairs']:,} pairs of faces cross (signed distances "
            f"near them may be wrong)"
        )
    return "watertight, no crossing faces"


@app.command()
def query(
    tree_path: Path = typer.Argument(..., metavar="TREE", help="Tree file from ctfix build."),
    mesh: Path = typer.Argument(..., help="The mesh the tree was built on."),
    x: float = typer.Argument(...),
    y: float = typer.Argument(...),
    z: float = typer.Argument(...),
    radius: float = typer.Option(5.0, min=0.0, help="Radius for the features listing, mm."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Closest point and the features within a radius of (X, Y, Z) mm, for debugging."""
    from ctfix.covtree import CovarianceTree
    from ctfix.covtree.topology import FEATURE_NAMES
    from ctfix.mesh import load_mesh

    with user_errors():
        tree = CovarianceTree.load(tree_path, load_mesh(mesh))
        p = (x, y, z)
        res = tree.closest_point(p)
        feats = tree.features_within(p, radius)
    record = {
        "query_mm": list(p),
        "closest": {
            "point_mm": res.point.tolist(),
            "distance_mm": res.distance,
            "signed_distance_mm": None if res.signed_distance != res.signed_distance else res.signed_distance,
            "face": res.face,
            "feature": FEATURE_NAMES[res.kind],
            "feature_id": res.feature_id,
        },
        "features_within": [
            {
                "feature": FEATURE_NAMES[int(k)],
                "id": int(i),
                "face": int(f),
                "point_mm": c.tolist(),
                "distance_mm": float(d),
                "normal": n.tolist(),
            }
            for k, i, f, c, d, n in zip(
                feats.kind, feats.feature_id, feats.face, feats.point, feats.distance, feats.normal
            )
        ],
        "radius_mm": radius,
    }
    if as_json:
        print_json(record)
        return
    c = record["closest"]
    out_console.print(
        f"closest {c['feature']} {c['feature_id']} on face {c['face']}: "
        f"({', '.join(f'{v:.4f}' for v in c['point_mm'])}) mm, distance {c['distance_mm']:.4f} mm, "
        f"signed {c['signed_distance_mm'] if c['signed_distance_mm'] is None else round(c['signed_distance_mm'], 4)}"
    )
    table = Table(title=f"{len(feats)} features within {radius:g} mm")
    for col in ("feature", "id", "distance mm", "closest point mm", "normal"):
        table.add_column(col)
    for r in record["features_within"]:
        table.add_row(
            r["feature"],
            str(r["id"]),
            f"{r['distance_mm']:.4f}",
            " ".join(f"{v:.3f}" for v in r["point_mm"]),
            " ".join(f"{v:.3f}" for v in r["normal"]),
        )
    out_console.print(table)


@app.command()
def simulate(
    mesh_or_tree: Path = typer.Argument(
        ..., metavar="MESH_OR_TREE", help="Mesh file, or a tree .npz from ctfix build (it embeds its mesh)."
    ),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    scenario: str = typer.Option("random", help="approach, slide, corner, insertion, plane or random."),
    rate: float = typer.Option(1000.0, "--rate", min=1.0, help="Control rate, Hz."),
    duration: float = typer.Option(5.0, "--duration", min=0.001, help="Simulated time, s."),
    seed: int = typer.Option(0, "--seed"),
    tool_radius: float = typer.Option(0.0, "--tool-radius", min=0.0, help="Burr radius, mm."),
    solver: str = typer.Option("daqp", "--solver", help="daqp (active set) or osqp."),
    calibration_error: float = typer.Option(
        0.0, "--calibration-error-mm", min=0.0, help="Length errors of the simulated robot against its model."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print metrics as JSON."),
):
    """Drive the simulated Mark I against a mesh fixture; write trajectory, metrics, plots."""
    from ctfix.control import ControlConfig
    from ctfix.covtree import CovarianceTree
    from ctfix.fixtures.mesh import fixture_refusal
    from ctfix.mesh import load_mesh
    from ctfix.sim.run import SimConfig, write_outputs
    from ctfix.sim.run import simulate as run_sim
    from ctfix.sim.scenarios import SCENARIOS
    from ctfix.solver import SOLVERS

    with user_errors():
        if scenario not in SCENARIOS:
            raise ValueError(f"--scenario must be one of {', '.join(SCENARIOS)}, not {scenario!r}")
        if solver not in SOLVERS:
            raise ValueError(f"--solver must be one of {', '.join(SOLVERS)}, not {solver!r}")
        if mesh_or_tree.suffix.lower() == ".npz":
            tree = CovarianceTree.load(mesh_or_tree)
        else:
            tree = CovarianceTree.build(load_mesh(mesh_or_tree), source=mesh_or_tree)
        refusal = fixture_refusal(tree)
        if refusal:
            raise ValueError(f"{mesh_or_tree}: {refusal}")
        result = run_sim(
            tree,
            SimConfig(scenario=scenario, duration_s=duration, seed=seed, calibration_error_mm=calibration_error),
            ControlConfig(rate_hz=rate, tool_radius_mm=tool_radius, solver=solver),
        )
        write_outputs(result, tree.mesh, outdir)
    m = result.metrics
    if as_json:
        print_json(m)
        return
    if not quiet:
        out_console.print(
            f"[green]ok[/] {scenario}: {m['ticks']} ticks at {rate:g} Hz, tick median "
            f"{m['tick_us']['median']:.0f} us / p99 {m['tick_us']['p99']:.0f} us, "
            f"{m['deadline_misses']} deadline misses, max penetration "
            f"{m['penetration_mm']['max']:.4f} mm, {m['fail_safe_stops']} fail-safe stops, "
            f"{m['mode_switches']} mode switches"
        )
        out_console.print(f"outputs in {outdir}: trajectory.npz, metrics.json, distance.png, ticks.png, path.png")


@app.command("phantom-scan")
def phantom_scan(
    mesh: Path = typer.Argument(..., help="Mesh to scan (.stl, .ply, .obj, .off)."),
    output: Path = typer.Option(..., "-o", "--output", help="Point cloud to write (.ply, .xyz, .csv)."),
    points: int = typer.Option(200, "--points", min=3),
    noise_mm: float = typer.Option(0.25, "--noise-mm", min=0.0, help="3D RMS localisation noise."),
    region: str = typer.Option("cap", "--region", help="cap (cranial cap) or all."),
    outliers: float = typer.Option(0.0, "--outliers", min=0.0, max=0.9, help="Fraction of outliers."),
    rotation_deg: Optional[float] = typer.Option(None, "--rotation-deg", help="Pose angle (default: any)."),
    offset_mm: float = typer.Option(10.0, "--offset-mm", min=0.0),
    seed: int = typer.Option(0, "--seed"),
):
    """Simulate a digitizer scan of a mesh in a random pose; write points and the truth beside them."""
    from ctfix.mesh import load_mesh
    from ctfix.register.io import write_fiducials_csv, write_ply
    from ctfix.register.scan import simulate_scan
    from ctfix.register.transform import save_json

    with user_errors():
        if region not in ("cap", "all"):
            raise ValueError(f"--region must be cap or all, not {region!r}")
        scan = simulate_scan(load_mesh(mesh), points, noise_mm, region, outliers, rotation_deg, offset_mm, seed=seed)
        output.parent.mkdir(parents=True, exist_ok=True)
        stem = output.with_suffix("")
        if output.suffix.lower() == ".ply":
            write_ply(scan.points, output)
        else:
            from ctfix.atomic import atomic_file

            with atomic_file(output) as tmp:
                np.savetxt(tmp, scan.points, fmt="%.6f", delimiter=",", header="x,y,z", comments="")
        save_json(
            np.linalg.inv(scan.T_points_from_mesh),
            f"{stem}.truth.json",
            name="T_mesh_from_points",
            extra={
                "T_points_from_mesh": scan.T_points_from_mesh.tolist(),
                "outliers": np.flatnonzero(scan.is_outlier).tolist(),
            },
        )
        write_fiducials_csv(scan.fiducials_mesh, f"{stem}.fiducials_mesh.csv")
        write_fiducials_csv(scan.fiducials_points, f"{stem}.fiducials_points.csv")
        write_fiducials_csv({f"T{i + 1}": t for i, t in enumerate(scan.targets_mesh)}, f"{stem}.targets.csv")
    out_console.print(f"wrote {output} ({points} points) with {stem}.truth.json, fiducials and targets")


@app.command()
def register(
    mesh: Path = typer.Argument(..., help="Mesh (.stl, .ply, .obj, .off), e.g. bone.ply from ctfix segment."),
    points: Path = typer.Argument(..., help="Points (.ply, .pcd, .xyz, .csv), mm."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    fiducials_mesh: Optional[Path] = typer.Option(None, "--fiducials-mesh", help="Fiducials in the mesh frame."),
    fiducials_points: Optional[Path] = typer.Option(None, "--fiducials-points", help="Fiducials in the points frame."),
    method: str = typer.Option("auto", "--method", help="auto, fiducials, icp or kiss-icp."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="Targets (mesh frame) for predicted TRE."),
    whole_mesh: bool = typer.Option(False, "--whole-mesh", help="Also match cavity surfaces."),
    allow_poor: bool = typer.Option(False, "--allow-poor", help="Write the transform even if the verdict fails."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
):
    """Register a point cloud to a mesh: T_mesh_from_points.json/.tfm, registered_points.ply, residuals.png."""
    from ctfix.register.stage import run_register

    with user_errors():
        reg, manifest = run_register(
            mesh, points, outdir, method, fiducials_mesh, fiducials_points, targets, whole_mesh, allow_poor
        )
    if as_json:
        print_json(manifest.to_dict()["metrics"])
    elif reg.passed:
        out_console.print(
            f"[green]PASS[/] {reg.method}: residual RMS {reg.rms_mm:.3f} mm, "
            f"{100 * reg.inlier_fraction:.0f}% inliers, {reg.iterations} ICP iterations"
            + (f", FRE {reg.fre_mm:.3f} mm" if reg.fre_mm is not None else "")
            + f"; outputs in {outdir}"
        )
    if not reg.passed:
        message = f"registration failed: {'; '.join(reg.reasons)}"
        if allow_poor:
            err_console.print(f"ctfix: warning: {message} (kept: --allow-poor)", markup=False)
        else:
            fail(f"{points}: {message}", code=4)


@app.command()
def run(
    pipeline: Path = typer.Argument(..., help="Pipeline file, e.g. pipelines/default.toml."),
    input: Path = typer.Argument(..., help="DICOM folder or NIfTI/NRRD/MHA file."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder (one subfolder per stage)."),
    points: Optional[Path] = typer.Option(None, "--points", help="Digitizer points (default: a simulated scan)."),
    set_: list[str] = typer.Option([], "--set", help="Override a parameter: stage.key=value (repeatable)."),
    force: bool = typer.Option(False, "--force", help="Rerun stages that are up to date."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print the per-stage report as JSON."),
):
    """Run every stage of a pipeline on one scan; unchanged stages are skipped."""
    from ctfix.pipeline.run import run_pipeline
    from ctfix.pipeline.schema import load_pipeline

    with user_errors():
        config = load_pipeline(pipeline, set_)

        def show(stage: str, what: str) -> None:
            if not (quiet or as_json):
                out_console.print(f"{'skip' if what == 'skip' else 'run '} {stage}")

        report = run_pipeline(config, input, outdir, points=points, force=force, progress=show)
    if as_json:
        print_json(report)
    elif not quiet:
        out_console.print(
            f"[green]ok[/] {config.name}: "
            + ", ".join(
                f"{k} {v['status']}" + (f" {v['seconds']:.1f} s" if v["status"] == "ran" else "")
                for k, v in report.items()
            )
            + f"; outputs in {outdir}"
        )


@app.command()
def batch(
    pipeline: Path = typer.Argument(..., help="Pipeline file, e.g. pipelines/default.toml."),
    scans: Path = typer.Argument(..., help="Folder tree of scans (DICOM series folders, NIfTI/NRRD/MHA files)."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder: one subfolder per scan."),
    workers: int = typer.Option(2, "--workers", min=1, help="Local processes."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler, e.g. tcp://host:8786."),
    set_: list[str] = typer.Option([], "--set", help="Override a parameter: stage.key=value (repeatable)."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print the summary records as JSON."),
):
    """Run a pipeline over every scan in a folder tree; summary.csv and summary.json list every scan."""
    from rich.progress import Progress

    from ctfix.pipeline.batch import run_batch

    with user_errors():
        if not scans.is_dir():
            raise ValueError(f"{scans}: not a folder of scans")
        with Progress(console=err_console, transient=True, disable=quiet or as_json) as bar:
            task = bar.add_task("scans", total=None)

            def show(record: dict, done: int, total: int) -> None:
                bar.update(task, completed=done, total=total, description=f"{Path(record['scan']).name}")

            records = run_batch(pipeline, scans, outdir, workers, scheduler, set_, progress=show)
    failed = [r for r in records if r["status"] != "ok"]
    if as_json:
        print_json(records)
    elif not quiet:
        table = Table(title=f"{len(records) - len(failed)} ok, {len(failed)} failed")
        for col in ("scan", "status", "seconds", "faces", "penetration mm", "error"):
            table.add_column(col)
        for r in records:
            table.add_row(
                Path(r["scan"]).name,
                r["status"],
                f"{r['seconds']:.1f}",
                str(r.get("faces") or ""),
                "" if r.get("penetration_max_mm") is None else f"{r['penetration_max_mm']:.4f}",
                r["error"],
            )
        out_console.print(table)
        out_console.print(f"summary: {outdir}/summary.csv, {outdir}/summary.json")
    if failed:
        raise typer.Exit(1)


app.command()(serve)


if __name__ == "__main__":
    app()
