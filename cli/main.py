"""ctfix command line."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ctfix_cli.report import out_console, print_json, quiet_libraries, step_progress, user_errors

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="CT scans to virtual fixtures for a cooperative surgical robot.")


@app.callback()
def _setup() -> None:
    quiet_libraries()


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
            series_list = [{"uid": s.uid, "slices": s.n_slices, "description": s.description,
                            "size": f"{s.columns}x{s.rows}"} for s in found]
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
    max_memory_gb: Optional[float] = typer.Option(None, "--max-memory-gb", min=0.0,
                                                  help="Refuse volumes needing more (default: available RAM)."),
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
        seg = SegmentParams.from_preset(preset, islands=islands, min_island_mm3=min_island_mm3,
                                        closing_mm=closing_mm)
        if hu_min is not None:
            seg = replace(seg, hu_min=hu_min)
        if hu_max is not None:
            seg = replace(seg, hu_max=hu_max)
        config = ChainConfig(ingest=IngestParams(
            series_uid=series, strict=strict,
            max_bytes=None if max_memory_gb is None else int(max_memory_gb * 2**30)), segment=seg,
                             surface=SurfaceParams(smoothing=smoothing),
                             repair=RepairParams(target_faces=target_faces, max_error_mm=max_error_mm))
        with step_progress(STEPS, quiet or as_json) as on_step:
            manifest = run_chain(input, outdir, config, progress=on_step)
    record = manifest.to_dict()
    if as_json:
        print_json(record)
        return
    if quiet:
        return
    mesh = record["metrics"]["mesh"]
    out_console.print(f"[green]ok[/] {outdir}/bone.stl: {mesh['faces']:,} faces "
                      f"({100 * mesh['reduction']:.1f}% fewer than {mesh['faces_raw']:,}), "
                      f"Hausdorff {mesh['hausdorff_mm']:.3f} mm, watertight 2-manifold, "
                      f"{mesh['components']} component(s), volume {mesh['volume_mm3'] / 1000:.1f} cm^3, "
                      f"{sum(record['timings_s'].values()):.1f} s")
    for w in record["warnings"]:
        out_console.print(f"[yellow]warning:[/] {w}")
    out_console.print(f"outputs in {outdir} (LPS mm; see manifest.json)")


if __name__ == "__main__":
    app()
