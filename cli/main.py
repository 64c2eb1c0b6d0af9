"""ctfix command line."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer
from rich.table import Table

from ctfix.errors import InputError
from ctfix_cli.options import DeferredCommands, deferred_command
from ctfix_cli.report import err_console, out_console, print_json, quiet_libraries, step_progress, user_errors, warn
from ctfix_cli.serve import serve

if TYPE_CHECKING:  # imported when the command runs: each stage module costs seconds of imports
    from ctfix.covtree.stage import BuildConfig
    from ctfix.ct.chain import SegmentConfig
    from ctfix.register.scan import ScanConfig
    from ctfix.register.stage import RegisterConfig
    from ctfix.sim.stage import EvaluateConfig
    from ctfix.structures.stage import StructuresConfig

app = typer.Typer(
    cls=DeferredCommands,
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
    kind: str = typer.Option("head", help="head (the bundled CT) or temporal-bone (the dense benchmark case)."),
    truth: Optional[Path] = typer.Option(None, help="Also write the true outer bone surface mesh here (head)."),
    seed: int = typer.Option(7, help="Seed: the noise (head); the anatomy, air cells and noise (temporal-bone)."),
    spacing_mm: Optional[float] = typer.Option(None, help="Voxel size of the temporal bone, mm (default 0.2)."),
):
    """Generate the deterministic synthetic head CT (the bundled data/phantom_head.nii.gz) and, beside it,
    its temporal-bone structures (<stem>_structures: label map with .json/.ctbl tables, .seg.nrrd, truth).
    With --kind temporal-bone: a temporal bone block with air cells, its five structures beside it in
    the same forms, and <stem>_fixtures.toml guarding nerve, carotid and sinus from a burr on a shaft."""
    from dataclasses import replace

    from ctfix.ct.phantom import PhantomParams, synthesize, true_surface_mesh, write_params
    from ctfix.mesh import save_mesh
    from ctfix.structures.phantom import write_phantom_structures
    from ctfix.structures.temporal_bone import TemporalBoneParams, structures_command, write_temporal_bone
    from ctfix.volume import write_image

    with user_errors():
        if kind not in ("head", "temporal-bone"):
            raise InputError(None, f"--kind {kind!r}: expected head or temporal-bone")
        if kind == "temporal-bone":
            if truth is not None:
                raise InputError(None, "--truth is the head's; the temporal bone writes <stem>_structures.truth.json")
            params = TemporalBoneParams(seed=seed)
            if spacing_mm is not None:
                if not (math.isfinite(spacing_mm) and 0.05 <= spacing_mm <= 2.0):
                    raise InputError(None, f"--spacing-mm {spacing_mm}: expected 0.05 to 2 mm")
                params = replace(params, spacing_mm=spacing_mm)
            try:
                written = write_temporal_bone(output, params)
            except ValueError as e:
                raise InputError(None, f"--seed {seed}: {e}") from None
            volume, meshes = written.pop("volume"), written.pop("meshes")
            out_console.print(
                f"wrote {output} ({'x'.join(map(str, volume.shape_ijk))} voxels) and "
                + ", ".join(p.name for p in written.values() if p != output)
                + f"; mesh it: {structures_command(written['seg_nrrd'], meshes, output)}"
            )
            return
        if spacing_mm is not None:
            raise InputError(None, "--spacing-mm is the temporal bone's; the head's grid is fixed")
        params = replace(PhantomParams(), seed=seed)
        volume = synthesize(params)
        output.parent.mkdir(parents=True, exist_ok=True)
        write_image(volume.hu, volume.affine, output)
        stem = output.name.split(".")[0]
        write_params(params, output.with_name(stem + ".params.json"))
        written = write_phantom_structures(output.with_name(stem + "_structures"), params)
        if truth is not None:
            save_mesh(true_surface_mesh(params)[0], truth)
    out_console.print(
        f"wrote {output} ({'x'.join(map(str, volume.shape_ijk))} voxels) and its structures: "
        + ", ".join(p.name for p in written.values())
    )


@app.command()
def info(
    input_path: Path = typer.Argument(..., metavar="INPUT", help="DICOM folder or NIfTI/NRRD/MHA file."),
    series: Optional[str] = typer.Option(None, "--series", help="SeriesInstanceUID, or 'largest'."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Print the series, geometry, tilt, spacing and HU range of a CT."""
    from ctfix.ct.ingest import describe, read_volume, scan_dicom_folder

    with user_errors():
        series_list = []
        if input_path.is_dir():
            found, _ = scan_dicom_folder(input_path)
            series_list = [
                {"uid": s.uid, "slices": s.n_slices, "description": s.description, "size": f"{s.columns}x{s.rows}"}
                for s in found
            ]
            if len(found) > 1 and series is None:
                series = "largest"
        summary = describe(read_volume(input_path, series_uid=series))
        summary["series_in_folder"] = series_list
    if as_json:
        print_json(summary)
        return
    table = Table(title=str(input_path), show_header=False)
    for key, value in summary.items():
        if key in ("series_in_folder", "warnings"):
            continue
        table.add_row(key, str(value))
    out_console.print(table)
    for s in series_list:
        out_console.print(f"series {s['uid']}: {s['slices']} slices {s['size']} {s['description']}")
    warn(summary["warnings"])


@deferred_command(app, config="ctfix.ct.chain:SegmentConfig")
def segment(
    input_path: Path = typer.Argument(..., metavar="INPUT", help="DICOM folder or NIfTI/NRRD/MHA file."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress display."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON on stdout."),
    config: SegmentConfig = None,
):
    """CT to a watertight bone mesh: bone.stl, bone.ply, mask.nii.gz, qa/*.png, manifest.json."""
    from ctfix.ct.chain import STAGE as stage

    with user_errors():
        with step_progress(stage.steps, quiet or as_json) as on_step:
            manifest = stage.run(config, {"ct": input_path}, outdir, on_step)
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
    warn(record["warnings"])
    out_console.print(f"outputs in {outdir} (LPS mm; see manifest.json)")


@deferred_command(app, config="ctfix.structures.stage:StructuresConfig")
def structures(
    segmentation: Path = typer.Argument(
        ...,
        metavar="SEG",
        help="3D Slicer .seg.nrrd, TotalSegmentator folder or --ml NIfTI, or a label map with a table.",
    ),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    ct: Optional[Path] = typer.Option(None, "--ct", help="The CT it was made on: its geometry is checked against it."),
    as_json: bool = typer.Option(False, "--json", help="Print the manifest as JSON on stdout."),
    config: StructuresConfig = None,
):
    """Critical structures to one closed mesh each: <name>.stl/.ply, qa/<name>.png, structures.json, manifest.json."""
    from ctfix.structures.stage import STAGE as stage

    with user_errors():
        manifest = stage.run(config, {"segmentation": segmentation, "ct": ct}, outdir, None)
    record = manifest.to_dict()
    if as_json:
        print_json(record)
        return
    for name, m in record["metrics"]["structures"].items():
        proxy = m.get("shaft_proxy") or {}
        proxy = f", shaft proxy {proxy['faces']:,} faces within {proxy['bound_mm']:.3f} mm" if proxy.get("ply") else ""
        out_console.print(
            f"[green]ok[/] {name}: {m['faces']:,} faces, {m['components']} component(s), mesh "
            f"{m['mesh_volume_mm3']:.1f} mm^3 (mask {m['mask_volume_mm3']:.1f}), "
            f"{'watertight' if m['watertight'] else 'NOT watertight'}{proxy}"
        )
    warn(record["warnings"])
    out_console.print(f"outputs in {outdir} (LPS mm; see structures.json)")


@deferred_command(app, config="ctfix.covtree.stage:BuildConfig")
def build(
    mesh: Path = typer.Argument(..., help="Mesh file (.stl, .ply, .obj, .off)."),
    output: Path = typer.Option(..., "-o", "--output", help="Tree file (.npz); its manifest goes beside it."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
    config: BuildConfig = None,
):
    """Build the covariance tree of a mesh; print build time, nodes, depth (and query timings on request)."""
    from ctfix.covtree.stage import build_tree, write_tree

    with user_errors():
        tree, manifest = build_tree(config, mesh)
        write_tree(tree, manifest, output)
    report = {**manifest.metrics, "output": str(output)}
    if as_json:
        print_json(report)
        return
    out_console.print(
        f"[green]ok[/] {output}: {report['faces']:,} faces, {report['nodes']:,} nodes, depth "
        f"{report['depth']}, built in {report['build_s']:.3f} s; "
        f"{_closure(report)}"
    )
    if config.time_queries:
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


# Coordinates may be negative: "-10" is a number here, not an option.
@app.command(context_settings={"ignore_unknown_options": True})
def query(
    tree_path: Path = typer.Argument(..., metavar="TREE", help="Tree file from ctfix build."),
    mesh: Path = typer.Argument(..., help="The mesh the tree was built on."),
    x: float = typer.Argument(...),
    y: float = typer.Argument(...),
    z: float = typer.Argument(...),
    radius: float = typer.Option(5.0, min=0.0, max=100.0, help="Radius for the features listing, mm."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON."),
):
    """Closest point and the features within a radius of (X, Y, Z) mm, for debugging."""
    from ctfix.bounds import coordinate_refusal
    from ctfix.covtree import CovarianceTree
    from ctfix.covtree.topology import FEATURE_NAMES
    from ctfix.mesh import load_mesh

    with user_errors():
        if not all(math.isfinite(v) for v in (x, y, z)):
            raise InputError(None, f"query point ({x}, {y}, {z}) is not finite")
        refusal = coordinate_refusal([x, y, z], "the query point's coordinates")
        if refusal:
            raise InputError(None, refusal)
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


@deferred_command(app, config="ctfix.sim.stage:EvaluateConfig")
def simulate(
    mesh_or_tree: Optional[Path] = typer.Argument(
        None,
        metavar="[MESH_OR_TREE]",
        help="Mesh file, or a tree .npz from ctfix build (it embeds its mesh); not with --fixtures.",
    ),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print metrics as JSON."),
    config: EvaluateConfig = None,
):
    """Drive the simulated Mark I against a mesh fixture; write trajectory, metrics, plots, manifest."""
    from ctfix.sim.stage import STAGE as stage

    with user_errors():
        if (mesh_or_tree is None) == (config.fixtures is None):
            raise InputError(None, "give a mesh or tree, or --fixtures SET.toml (one of them)")
        m = stage.run(config, {"tree": mesh_or_tree}, outdir, None).metrics
    if as_json:
        print_json(m)
        return
    if not quiet:
        out_console.print(
            f"[green]ok[/] {config.scenario}: {m['ticks']} ticks at {config.rate_hz:g} Hz, tick median "
            f"{m['tick_us']['median']:.0f} us / p99 {m['tick_us']['p99']:.0f} us, "
            f"{m['deadline_misses']} deadline misses, max penetration "
            f"{m['penetration_mm']['max']:.4f} mm, {m['fail_safe_stops']} fail-safe stops, "
            f"{m['mode_switches']} mode switches"
        )
        from ctfix.sim.plots import PLOTTED_FIXTURES

        fixtures = m.get("fixtures", [])
        nearest = sorted(fixtures, key=lambda f: f["min_clearance_mm"])[:PLOTTED_FIXTURES]
        for f in nearest:
            slow = f.get("slow_zone_max_speed_mm_s")
            out_console.print(
                f"  {f['name']} ({f['role']}): min clearance {f['min_clearance_mm']:.3f} mm, "
                f"{f['ticks_engaged']} ticks engaged, {f['ticks_near_margin']} within 1 mm of the margin"
                + ("" if slow is None else f", fastest {slow:.1f} mm/s in its slow zone"),
                markup=False,
            )
        if len(fixtures) > len(nearest):
            out_console.print(f"  ... and {len(fixtures) - len(nearest)} farther fixtures (all in metrics.json)")
        _print_registration(m)
        out_console.print(
            f"outputs in {outdir}: trajectory.npz, metrics.json, distance.png, ticks.png, path.png, manifest.json"
        )


def _print_registration(m: dict) -> None:
    """A fixture set's ``[registration]`` (margin + inflation per structure) and, with
    ``--registration-error``, each fixture's least clearance against the true pose."""
    reg = m.get("registration")
    if reg is not None:
        source = "no covariance: fallback_tre_mm" if reg["fallback_used"] else reg["method"]
        out_console.print(
            f"registration {reg['file']} ({source}): confidence {reg['confidence']:g}, k {reg['k']:.3f}; "
            "margin + inflation (least / largest / mean):",
            markup=False,
        )
        for s in reg["structures"]:
            out_console.print(
                f"  {s['name']}: {s['margin_mm']:.3f} + {s['least_mm']:.3f} / {s['largest_mm']:.3f} / "
                f"{s['mean_mm']:.3f} mm",
                markup=False,
            )
    error = m.get("registration_error")
    if error is None:
        return
    trials = error["trials"]
    out_console.print(
        f"against the true pose ({error['source']}, {trials} trial{'s' if trials > 1 else ''}), "
        "least clearance beyond the plain margin:",
        markup=False,
    )
    for f in m["fixtures"]:
        below = f.get("trials_below_zero")
        out_console.print(
            f"  {f['name']}: {f['min_clearance_true_mm']:.3f} mm"
            + ("" if below is None else f", {below} of {trials} trials below zero"),
            markup=False,
        )


@deferred_command(app, "phantom-scan", config="ctfix.register.scan:ScanConfig")
def phantom_scan(
    mesh: Path = typer.Argument(..., help="Mesh to scan (.stl, .ply, .obj, .off)."),
    output: Path = typer.Option(..., "-o", "--output", help="Point cloud to write (.ply, .xyz, .csv)."),
    config: ScanConfig = None,
):
    """Simulate a digitizer scan of a mesh in a random pose; write points and the truth beside them."""
    from ctfix.atomic import check_not_input
    from ctfix.mesh import load_mesh
    from ctfix.register.scan import scan_from_config, write_scan

    with user_errors():
        check_not_input(output, [mesh])
        written = write_scan(scan_from_config(load_mesh(mesh), config), output)
    out_console.print(f"wrote {output} ({config.points} points) with {', '.join(p.name for p in written[1:])}")


@deferred_command(app, config="ctfix.register.stage:RegisterConfig")
def register(
    mesh: Path = typer.Argument(..., help="Mesh (.stl, .ply, .obj, .off), e.g. bone.ply from ctfix segment."),
    points: Path = typer.Argument(..., help="Points (.ply, .pcd, .xyz, .csv), mm."),
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
    config: RegisterConfig = None,
):
    """Register a point cloud to a mesh: T_mesh_from_points.json/.tfm, registered_points.ply, residuals.png."""
    from ctfix.register.stage import STAGE as stage

    with user_errors():
        with step_progress(stage.steps, as_json) as on_step:
            manifest = stage.run(config, {"mesh": mesh, "points": points}, outdir, on_step)
    m = manifest.metrics
    if as_json:
        print_json(m)
    elif m["passed"]:
        out_console.print(
            f"[green]PASS[/] {m['method']}: residual RMS {m['residual_rms_mm']:.3f} mm, "
            f"{100 * m['inlier_fraction']:.0f}% inliers, {m['iterations']} ICP iterations"
            + (f", FRE {m['fre_mm']:.3f} mm" if m["fre_mm"] is not None else "")
            + f"; outputs in {outdir}"
        )
    quantiles = m.get("tre_quantiles_mm")
    if quantiles and not as_json:
        for i, q in enumerate(quantiles.get("targets", [])):
            out_console.print(f"  target {i + 1}: TRE 95 % {q['p95']:.3f} mm, 99 % {q['p99']:.3f} mm", markup=False)
        for name, q in quantiles.get("structures", {}).items():
            out_console.print(
                f"  {name}: largest TRE on its surface 95 % {q['p95_max']:.3f} mm, 99 % {q['p99_max']:.3f} mm",
                markup=False,
            )
        out_console.print(f"  (from the registration's covariance: {quantiles['method']})", markup=False)
    if not m["passed"]:
        err_console.print(
            f"ctfix: warning: registration failed: {'; '.join(m['reasons'])} (kept: --allow-poor)", markup=False
        )
    failed = {f"registration failed: {r}" for r in m["reasons"]}
    warn([w for w in manifest.warnings if w not in failed])


@app.command()
def run(
    pipeline: Path = typer.Argument(..., help="Pipeline file, e.g. pipelines/default.toml."),
    input_path: Path = typer.Argument(..., metavar="INPUT", help="DICOM folder or NIfTI/NRRD/MHA file."),
    outdir: Optional[Path] = typer.Option(None, "-o", "--outdir", help="Output folder (one subfolder per stage)."),
    points: Optional[Path] = typer.Option(None, "--points", help="Digitizer points (default: a simulated scan)."),
    segmentation: Optional[Path] = typer.Option(
        None, "--segmentation", help="Critical structures (.seg.nrrd, label map, TotalSegmentator output)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a parameter: stage.key=value (repeatable)."),
    force: bool = typer.Option(False, "--force", help="Rerun stages that are up to date."),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print the per-stage report as JSON."),
    print_config: bool = typer.Option(
        False, "--print-config", help="Print every stage's resolved configuration as TOML and exit."
    ),
):
    """Run every stage of a pipeline on one scan; unchanged stages are skipped."""
    from ctfix.pipeline.run import run_pipeline
    from ctfix.pipeline.schema import load_pipeline

    with user_errors():
        config = load_pipeline(pipeline, set_)
        if print_config:
            print(config.to_toml(), end="")
            return
        if outdir is None:
            raise InputError(None, "missing option -o / --outdir")

        def show(stage: str, what: str) -> None:
            if not (quiet or as_json):
                out_console.print(f"{'skip' if what == 'skip' else 'run '} {stage}")

        report = run_pipeline(
            config, input_path, outdir, points=points, segmentation=segmentation, force=force, progress=show
        )
    for stage_name, stage_report in report.items():
        warn([f"{stage_name}: {w}" for w in stage_report["warnings"]])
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
    scan_timeout: float = typer.Option(
        3600.0, "--scan-timeout", help="Seconds a scan may run; then its worker is stopped and the scan failed."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
    as_json: bool = typer.Option(False, "--json", help="Print the summary records as JSON."),
):
    """Run a pipeline over every scan in a folder tree; summary.csv and summary.json list every scan."""
    from rich.progress import Progress

    from ctfix.pipeline.batch import run_batch, scan_timeout_refusal

    with user_errors():
        refusal = scan_timeout_refusal(scan_timeout)
        if refusal:
            raise InputError(None, f"--scan-timeout {refusal}")
        if not scans.is_dir():
            raise ValueError(f"{scans}: not a folder of scans")
        # Off when stderr is not a terminal: a transient bar would leave a blank line there.
        with Progress(
            console=err_console, transient=True, disable=quiet or as_json or not err_console.is_terminal
        ) as bar:
            task = bar.add_task("scans", total=None)

            def show(record: dict, done: int, total: int) -> None:
                bar.update(task, completed=done, total=total, description=f"{Path(record['scan']).name}")

            records = run_batch(
                pipeline, scans, outdir, workers, scheduler, set_, progress=show, scan_timeout=scan_timeout
            )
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


deferred_command(app, config="ctfix.service.config:ServeConfig")(serve)


def main() -> None:
    """The ``ctfix`` entry point: a usage error (unknown option, unparseable value) is one
    ``ctfix: error:`` line too, not a boxed usage message."""
    import sys

    try:
        code = app(standalone_mode=False)
    except typer.Abort:
        code = 130
    except typer.TyperException as exc:  # typer's usage errors: no such option, bad value, missing argument
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        if message:  # empty when typer printed the help instead (no arguments at all)
            err_console.print(f"ctfix: error: {message}", markup=False, highlight=False, soft_wrap=True)
        code = getattr(exc, "exit_code", 2)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
