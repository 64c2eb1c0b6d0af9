"""The registration stage: files in, transform and report out (what ``ctfix register`` runs)."""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ctfix.atomic import check_output_folder, staged_dir, staging_folder
from ctfix.config import Config, option
from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError, ProcessingError
from ctfix.manifest import Manifest
from ctfix.mesh import apply_transform, load_mesh
from ctfix.mesh.topology import half_edges_paired, signed_volume
from ctfix.register.io import read_fiducials, read_points, write_ply
from ctfix.register.markups import write_markups
from ctfix.register.paired import check_fiducials
from ctfix.register.register import METHODS, Registration, check_points, register
from ctfix.register.register import STEPS as REGISTER_STEPS
from ctfix.register.scan import ScanConfig, outer_surface, scan_from_config, write_scan
from ctfix.register.transform import save_itk_tfm, save_json
from ctfix.register.uncertainty import tre_quantiles_mm
from ctfix.stage import Stage
from ctfix.structures.index import STRUCTURES_INDEX, read_structures_index, structure_mesh_file

# Registration time grows with the points while 200 already meet the TRE target. On the
# phantom's bone 20,000 took 7.7 s to register (and a minute more to plot), 5,000 took
# 1.3 s, or 10 s when the local answer failed and the full global search ran.
MAX_POINTS = 5_000
# The TRE quantiles recorded and printed (from the registration's covariance).
TRE_PROBABILITIES = (0.95, 0.99)
# Named steps reported to the ``progress`` callback, for a progress display.
STEPS = ("read", "outer surface", "tree", *REGISTER_STEPS, "write")


def subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of at most ``max_points`` of ``points``: all of them, or a seeded
    random subsample, so that a run repeats exactly.

    Parameters
    ----------
    points : numpy.ndarray
        (N, 3).
    max_points : int
    seed : int
    """
    if len(points) <= max_points:
        return np.arange(len(points))
    return np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))


class RegistrationFailed(ProcessingError):
    """A registration that failed its verdict (exit status 4 on the command line)."""

    exit_code = 4


@dataclass(frozen=True)
class RegisterConfig(Config):
    """``ctfix register`` options and the ``[register]`` table.

    The ``scan_*`` keys are for pipelines run without digitizer points: the register
    stage then registers a simulated scan of the bone mesh, so the whole chain runs.
    """

    method: str = option("auto", "auto, fiducials, icp or kiss-icp.", choices=METHODS)
    fiducials_mesh: str | None = option(None, "Fiducials in the mesh frame (CSV, .fcsv or .mrk.json).", path=True)
    fiducials_points: str | None = option(None, "The same fiducials in the points frame.", path=True)
    targets: str | None = option(None, "Targets in the mesh frame, for the predicted TRE.", path=True)
    structures: str | None = option(
        None, "A ctfix structures folder: also the largest 95/99 % TRE on each structure's surface.", path=True
    )
    whole_mesh: bool = option(False, "Also match cavity surfaces (default: the outer surface a probe reaches).")
    allow_poor: bool = option(False, "Write the transform even if the verdict fails.")
    max_points: int = option(
        MAX_POINTS,
        "Most points registered: a larger cloud is cut to a seeded random subsample of this many (a warning).",
        ge=3,
        le=1_000_000,
    )
    scan_points: int = option(200, "Simulated scan: points.", ge=3, le=1_000_000, cli=False)
    scan_noise_mm: float = option(0.25, "Simulated scan: 3D RMS noise, mm.", ge=0.0, le=10.0, cli=False)
    scan_outliers: float = option(0.05, "Simulated scan: fraction of outliers.", ge=0.0, le=0.9, cli=False)
    scan_rotation_deg: float = option(30.0, "Simulated scan: pose angle, degrees.", ge=0.0, le=180.0, cli=False)
    scan_seed: int = option(0, "Simulated scan: random seed.", cli=False)

    def scan(self) -> ScanConfig:
        """The simulated scan's settings (cranial cap)."""
        return ScanConfig(
            points=self.scan_points,
            noise_mm=self.scan_noise_mm,
            region="cap",
            outliers=self.scan_outliers,
            rotation_deg=self.scan_rotation_deg,
            seed=self.scan_seed,
        )


def read_structure_meshes(folder: str | os.PathLike) -> dict:
    """The meshes of a ``ctfix structures`` folder by name, from its ``structures.json``:
    each the file its record names, checked as a fixture set checks it
    (:func:`~ctfix.structures.index.structure_mesh_file`).

    Raises
    ------
    InputError
        No folder, no or unreadable ``structures.json``, or a mesh it names that is
        missing, outside the folder, not the one it records (SHA-256) or unreadable.
    """
    folder = Path(folder)
    index = read_structures_index(folder, folder)
    return {
        name: load_mesh(structure_mesh_file(folder / STRUCTURES_INDEX, f"structure {name}", folder, index, name))
        for name in index
    }


def tre_quantiles(reg: Registration, targets_mesh: np.ndarray | None, structures: dict | None) -> dict | None:
    """The 95 and 99 % TRE from the registration's covariance at each target and the largest
    over each structure's vertices (manifest ``tre_quantiles_mm``), or None without a covariance."""
    if reg.covariance is None or (targets_mesh is None and not structures):
        return None
    key = {p: f"p{round(100 * p)}" for p in TRE_PROBABILITIES}
    out: dict = {"probabilities": list(TRE_PROBABILITIES), "method": reg.covariance_method}
    if targets_mesh is not None:
        q = tre_quantiles_mm(reg.covariance, reg.about_mm, targets_mesh, TRE_PROBABILITIES)
        out["targets"] = [{key[p]: float(q[p][i]) for p in TRE_PROBABILITIES} for i in range(len(targets_mesh))]
    if structures:
        out["structures"] = {}
        for name, mesh in structures.items():
            q = tre_quantiles_mm(reg.covariance, reg.about_mm, mesh.vertices, TRE_PROBABILITIES, tabulated=True)
            out["structures"][name] = {
                **{f"{key[p]}_max": float(q[p].max()) for p in TRE_PROBABILITIES},
                "at_mm": mesh.vertices[int(np.argmax(q[TRE_PROBABILITIES[-1]]))].tolist(),
            }
    return out


def write_residual_plot(reg: Registration, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ctfix.atomic import atomic_file

    r = reg.residuals_mm
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.2))
    # One line collection, not a patch per point (a bar chart of 20,000 points took a minute).
    a.vlines(np.arange(len(r)), 0.0, r, colors=np.where(reg.inlier, "steelblue", "crimson"), lw=1.0)
    a.set_xlabel("point")
    a.set_ylabel("signed residual (mm)")
    a.set_title(f"{reg.method}: RMS {reg.rms_mm:.3f} mm, {100 * reg.inlier_fraction:.0f}% inliers")
    b.hist(r, bins=40, color="steelblue")
    b.set_xlabel("signed residual (mm)")
    b.set_title("PASS" if reg.passed else "FAIL: " + "; ".join(reg.reasons)[:60], fontsize=9)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


def run_register(
    mesh_path: str | os.PathLike,
    points_path: str | os.PathLike,
    outdir: str | os.PathLike,
    method: str = "auto",
    fiducials_mesh: str | os.PathLike | None = None,
    fiducials_points: str | os.PathLike | None = None,
    targets: str | os.PathLike | None = None,
    whole_mesh: bool = False,
    allow_poor: bool = False,
    scan_dir: str | os.PathLike | None = None,
    max_points: int = MAX_POINTS,
    progress: Callable[[str], None] | None = None,
    structures: str | os.PathLike | None = None,
) -> tuple[Registration, Manifest]:
    """Register a point file to a mesh file and write every output into ``outdir``.

    Writes ``T_mesh_from_points.json``, ``T_mesh_from_points.tfm`` (ITK, for 3D Slicer),
    ``registered_points.ply``, ``residuals.png`` and ``manifest.json``, and 3D Slicer
    markups: ``registered_points.mrk.json``, ``digitizer_points.mrk.json`` and, with
    fiducials, ``fiducials_mesh.mrk.json`` and ``fiducials_points.mrk.json``. A failed
    registration writes nothing, unless ``allow_poor``: its transform must not reach the
    runtime, and a folder without one must not pass for a registration.

    Parameters
    ----------
    whole_mesh : bool
        Register against every shell, cavities included (default: the outer surface,
        which is all a probe or scanner can touch).
    scan_dir : path, optional
        A folder (a simulated scan and its truth) copied into ``outdir/scan`` with the
        rest, so the whole output folder is swapped in at once.
    max_points : int
        A cloud with more points is registered on a seeded random subsample of this many
        (:func:`subsample`), said in a warning; the residuals, markups and registered
        points are those of the subsample.
    progress : callable, optional
        Called with each of :data:`STEPS` as it begins.
    structures : path, optional
        A ``ctfix structures`` folder: the manifest's ``tre_quantiles_mm`` then also holds
        the largest 95 and 99 % TRE over each structure's vertices.

    Returns
    -------
    reg : Registration
    manifest : Manifest
        What was written to ``manifest.json``.

    Raises
    ------
    RegistrationFailed
        The verdict failed and ``allow_poor`` is off; nothing is written.
    InputError
        Unreadable or unusable mesh, points or fiducials; points not in the mesh's units.
    """
    notify = progress or (lambda step: None)
    notify("read")
    check_output_folder(outdir, [mesh_path, points_path, fiducials_mesh, fiducials_points, targets, structures])
    manifest = Manifest(stage="register")
    manifest.add_input("mesh", mesh_path)
    manifest.add_input("points", points_path)
    if scan_dir is not None:  # recorded where it will be, not where it was written
        manifest.inputs["points"]["path"] = str(Path(outdir) / "scan" / Path(points_path).name)
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path)
    cloud = read_points(points_path)
    check_points(cloud.points, mesh.vertices, points_path)
    used = subsample(cloud.points, max_points)
    if len(used) < len(cloud.points):
        manifest.warnings.append(
            f"{len(cloud.points):,} points: registered on a seeded random subsample of {max_points:,} "
            "(--max-points); the residuals and outputs are theirs"
        )
    points = cloud.points[used]
    fm = fp = tg = None
    if (fiducials_mesh is None) != (fiducials_points is None):
        raise InputError(fiducials_mesh or fiducials_points, "fiducials are needed in both frames (mesh and points)")
    if fiducials_mesh is not None:
        fm, fp = read_fiducials(fiducials_mesh), read_fiducials(fiducials_points)
        check_fiducials(np.array(list(fm.values())), fiducials_mesh)
        check_fiducials(np.array(list(fp.values())), fiducials_points)
        manifest.add_input("fiducials_mesh", fiducials_mesh)
        manifest.add_input("fiducials_points", fiducials_points)
    if targets is not None:
        tg = np.array(list(read_fiducials(targets).values()))
        manifest.add_input("targets", targets)
    structure_meshes = None
    if structures is not None:
        structure_meshes = read_structure_meshes(structures)
        manifest.add_input("structures", Path(structures) / "structures.json")
    # A closed mesh wound inward turns every residual's sign: ICP then converges, with a
    # good-looking fit, onto the wrong side of the surface.
    volume_mm3 = signed_volume(mesh.vertices, mesh.faces)
    if volume_mm3 < 0 and half_edges_paired(mesh.faces, len(mesh.vertices)):
        raise InputError(
            mesh_path,
            f"mesh is inside out (faces wind inward, enclosed volume {volume_mm3:.4g} mm^3); "
            "reverse each face's vertex order",
        )
    notify("outer surface")
    surface = mesh if whole_mesh else outer_surface(mesh)
    notify("tree")
    tree = CovarianceTree.build(surface, source=mesh_path)
    manifest.timings_s["load_and_build"] = time.perf_counter() - t0
    reg = register(
        tree, points, method=method, fiducials_mesh=fm, fiducials_points=fp, targets_mesh=tg, progress=notify
    )
    manifest.timings_s.update(reg.timings_s)
    manifest.parameters = {
        "method": method,
        "whole_mesh": whole_mesh,
        "allow_poor": allow_poor,
        "max_points": max_points,
    }
    manifest.metrics = {
        **reg.summary(),
        "n_points": int(len(cloud.points)),
        "n_points_registered": int(len(points)),
        "registered_faces": surface.n_faces,
        "tre_quantiles_mm": tre_quantiles(reg, tg, structure_meshes),
    }
    manifest.warnings.extend([] if reg.passed else [f"registration failed: {r}" for r in reg.reasons])
    if not reg.passed and not allow_poor:
        raise RegistrationFailed(manifest.inputs["points"]["path"], f"registration failed: {'; '.join(reg.reasons)}")
    notify("write")
    with staged_dir(outdir) as tmp:
        if scan_dir is not None:
            shutil.copytree(scan_dir, tmp / "scan")
        write_residual_plot(reg, tmp / "residuals.png")
        # The same points and fiducials as 3D Slicer markups (LPS), to drag into Slicer.
        markups = {"digitizer_points": "digitizer_points.mrk.json"}
        write_markups(points, tmp / markups["digitizer_points"], name="digitizer")
        if fm is not None:
            markups["fiducials_mesh"] = "fiducials_mesh.mrk.json"
            markups["fiducials_points"] = "fiducials_points.mrk.json"
            write_markups(fm, tmp / markups["fiducials_mesh"], name="fiducials_mesh")
            write_markups(fp, tmp / markups["fiducials_points"], name="fiducials_points")
        if reg.passed or allow_poor:
            extra = {"passed": reg.passed, "method": reg.method, "residual_rms_mm": reg.rms_mm}
            # What it is a registration of: a fixture set's [registration] compares these.
            extra["mesh_sha256"] = mesh.sha256()
            if "structures" in manifest.inputs:
                extra["structures_json_sha256"] = manifest.inputs["structures"]["sha256"]
            if reg.covariance is not None:
                extra["covariance"] = reg.covariance_record()
            save_json(reg.T_mesh_from_points, tmp / "T_mesh_from_points.json", extra=extra)
            save_itk_tfm(reg.T_mesh_from_points, tmp / "T_mesh_from_points.tfm")
            registered = apply_transform(reg.T_mesh_from_points, points)
            write_ply(registered, tmp / "registered_points.ply")
            markups["registered_points"] = "registered_points.mrk.json"
            # The signed residual per point, shown in Slicer's point table (and the report's 3D view).
            residuals = [f"residual {r:+.4f} mm" for r in np.asarray(reg.residuals_mm, float)]
            write_markups(registered, tmp / markups["registered_points"], name="registered", descriptions=residuals)
            manifest.outputs = {
                "transform": "T_mesh_from_points.json",
                "itk": "T_mesh_from_points.tfm",
                "points": "registered_points.ply",
                "residuals": "residuals.png",
            }
        manifest.outputs["markups"] = markups
        manifest.write(tmp / "manifest.json")
    return reg, manifest


def run_stage(config: RegisterConfig, inputs: dict, folder, progress=None) -> Manifest:
    """The registered stage: register ``points`` (or a simulated scan of the mesh, kept in
    ``scan/``) to ``mesh``.

    Raises
    ------
    RegistrationFailed
        The registration failed its verdict and ``allow_poor`` is off (nothing written).
    """
    folder = Path(folder)
    points, scan_dir = inputs.get("points"), None
    with contextlib.ExitStack() as stack:
        if points is None:
            # Written beside the output folder, then copied into it with the rest.
            check_output_folder(folder, [inputs["mesh"]])
            scan_dir = stack.enter_context(staging_folder(folder))
            write_scan(scan_from_config(load_mesh(inputs["mesh"]), config.scan()), scan_dir / "points.ply")
        _, manifest = run_register(
            inputs["mesh"],
            points if scan_dir is None else scan_dir / "points.ply",
            folder,
            config.method,
            config.fiducials_mesh,
            config.fiducials_points,
            config.targets,
            config.whole_mesh,
            config.allow_poor,
            scan_dir,
            config.max_points,
            progress,
            config.structures,
        )
    return manifest


STAGE = Stage(
    name="register",
    command="register",
    title="Registration",
    config=RegisterConfig,
    run=run_stage,
    inputs=("mesh",),
    optional=("points",),
    outputs={"registration": "T_mesh_from_points.json"},
    extras={"scan_truth": "scan/points.truth.json"},
    figures=("residuals.png",),
    summary={"registration_rms_mm": "residual_rms_mm"},
    steps=STEPS,
)
