"""The CT chain as one stage: ingest, segment, surface, decimate and repair, QA.

This is what ``ctfix segment`` runs; each step is also callable on its own from the
modules it imports. Outputs are staged in a temporary folder and moved into place only
when everything succeeded.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np

from ctfix.atomic import check_output_folder, staged_dir
from ctfix.config import Config, option
from ctfix.ct.ingest import read_volume
from ctfix.ct.qa import cut_slices, write_overlays
from ctfix.ct.repair import RepairParams, decimate_and_repair
from ctfix.ct.segment import ISLANDS, PRESETS, SegmentParams, segment_bone
from ctfix.ct.surface import SMOOTHING, SurfaceParams, extract_surface
from ctfix.manifest import Manifest
from ctfix.mesh import Mesh, save_mesh
from ctfix.stage import Stage
from ctfix.volume import PackedMask, write_image

Progress = Callable[[str], None]


@dataclass(frozen=True)
class SegmentConfig(Config):
    """The CT chain's knobs: ``ctfix segment`` options and the ``[segment]`` table."""

    preset: str = option("bone", "Threshold preset: bone (226..3071 HU) or cortical (662..1988 HU).", choices=PRESETS)
    hu_min: float | None = option(None, "Lower HU threshold (overrides the preset).", ge=-32768, le=32767)
    hu_max: float | None = option(None, "Upper HU threshold (overrides the preset).", ge=-32768, le=32767)
    closing_mm: float = option(0.0, "Morphological closing radius in mm.", ge=0.0, le=20.0)
    islands: str = option("min_volume", "Components kept: 'largest' or 'min_volume'.", choices=ISLANDS)
    min_island_mm3: float = option(500.0, "Smallest component kept with islands = min_volume, mm^3.", ge=0.0)
    smoothing: str = option("taubin", "Surface smoothing: 'taubin' or 'none'.", choices=SMOOTHING)
    smoothing_iterations: int = option(10, "Taubin lambda/mu pairs.", ge=0, le=1000)
    max_error_mm: float = option(0.2, "Hausdorff bound of the decimated mesh to the raw surface, mm.", gt=0.0, le=100.0)
    target_faces: int | None = option(None, "Decimate to this many faces (the error is then measured).", ge=4)
    series: str | None = option(None, "DICOM SeriesInstanceUID, or 'largest'.")
    strict: bool = option(False, "Refuse missing slices, uneven gaps and gantry tilt instead of resampling.")
    skip_unreadable: bool = option(
        False, "Leave out DICOM files that cannot be read (named in the warnings) instead of refusing the series."
    )
    max_memory_gb: float | None = option(None, "Refuse volumes needing more memory (default: available RAM).", gt=0.0)

    def params(self) -> tuple[SegmentParams, SurfaceParams, RepairParams]:
        """The library parameters of the segment, surface and repair steps."""
        seg = SegmentParams.from_preset(
            self.preset, islands=self.islands, min_island_mm3=self.min_island_mm3, closing_mm=self.closing_mm
        )
        if self.hu_min is not None:
            seg = replace(seg, hu_min=self.hu_min)
        if self.hu_max is not None:
            seg = replace(seg, hu_max=self.hu_max)
        surface = SurfaceParams(smoothing=self.smoothing, smoothing_iterations=self.smoothing_iterations)
        return seg, surface, RepairParams(target_faces=self.target_faces, max_error_mm=self.max_error_mm)

    @property
    def max_bytes(self) -> int | None:
        return None if self.max_memory_gb is None else int(self.max_memory_gb * 2**30)


STEPS = ("ingest", "segment", "surface", "repair", "qa", "write")


def run_chain(
    input_path: str | os.PathLike,
    outdir: str | os.PathLike,
    config: SegmentConfig = SegmentConfig(),
    progress: Progress | None = None,
) -> Manifest:
    """Run CT to repaired bone mesh and write every output into ``outdir``.

    Writes ``bone.stl``, ``bone.ply``, ``mask.nii.gz``, ``qa/{axial,coronal,sagittal}.png``
    and ``manifest.json``.

    Parameters
    ----------
    input_path : str or os.PathLike
        DICOM folder or NIfTI/NRRD/MHA file.
    outdir : str or os.PathLike
        Output folder, created on success only.
    config : SegmentConfig
    progress : callable, optional
        Called with each step's name (see :data:`STEPS`) as it starts.

    Returns
    -------
    Manifest
        The record that was written to ``manifest.json``.

    Raises
    ------
    ctfix.CtfixError
        Any input or processing problem; nothing is left in ``outdir``.
    """
    notify = progress or (lambda step: None)
    check_output_folder(outdir, [input_path])
    manifest = Manifest(stage="segment", parameters=asdict(config))
    seg_params, surface_params, repair_params = config.params()
    notify("ingest")
    with manifest.timer("ingest"):
        volume = read_volume(input_path, config.series, config.strict, config.max_bytes, config.skip_unreadable)
    manifest.add_input("ct", input_path)
    manifest.warnings.extend(volume.warnings)
    manifest.metrics["volume"] = {
        "shape_ijk": list(volume.shape_ijk),
        "spacing_mm": volume.spacing_mm.tolist(),
        "affine_ijk_to_lps": volume.affine.tolist(),
        "gantry_tilt_deg": volume.meta.get("gantry_tilt_deg"),
        "resampled": volume.meta.get("resampled"),
        "series_uid": volume.meta.get("series_uid"),
        "hu_range": [int(volume.hu.min()), int(volume.hu.max())],
    }
    notify("segment")
    with manifest.timer("segment"):
        mask, seg_stats = segment_bone(volume, seg_params)
    manifest.metrics["segment"] = seg_stats
    # From here on the mask is kept as bits (1/8 of its bytes): marching cubes unpacks a
    # slab at a time, and after it the CT goes too (the QA slices are cut first), so the
    # mesh stages run beside no volume-sized array.
    mask = PackedMask.pack(mask)
    notify("surface")
    with manifest.timer("surface"):
        raw, surf_stats = extract_surface(volume, mask, surface_params, hu_floor=seg_params.hu_min)
        qa = cut_slices(volume, raw)
    manifest.metrics["surface"] = surf_stats
    del volume
    notify("repair")
    with manifest.timer("repair"):
        mesh, report = decimate_and_repair(raw, repair_params, marching_cubes=True)
    del raw
    # STL and PLY store float32: round once here so every written file, and the hash that
    # later stages check, hold the same coordinates (the rounding is ~1e-5 mm).
    mesh = Mesh(mesh.vertices.astype(np.float32).astype(np.float64), mesh.faces)
    manifest.warnings.extend(report.pop("warnings"))
    manifest.metrics["mesh"] = report
    with staged_dir(outdir) as tmp:
        notify("qa")
        with manifest.timer("qa"):
            write_overlays(qa, mesh, tmp / "qa")
        notify("write")
        with manifest.timer("write"):
            save_mesh(mesh, tmp / "bone.stl")
            save_mesh(mesh, tmp / "bone.ply")
            write_image(mask.unpack().data, mask.affine, tmp / "mask.nii.gz")
        manifest.outputs = {
            "mesh_stl": "bone.stl",
            "mesh_ply": "bone.ply",
            "mask": "mask.nii.gz",
            "qa": ["qa/axial.png", "qa/coronal.png", "qa/sagittal.png"],
            "mesh_sha256": mesh.sha256(),
        }
        manifest.write(tmp / "manifest.json")
    return manifest


def run_stage(config: SegmentConfig, inputs: dict, folder, progress: Progress | None = None) -> Manifest:
    """The registered stage: :func:`run_chain` on the ``ct`` input."""
    return run_chain(inputs["ct"], folder, config, progress)


STAGE = Stage(
    name="segment",
    command="segment",
    title="CT to bone mesh",
    config=SegmentConfig,
    run=run_stage,
    inputs=("ct",),
    outputs={"mesh": "bone.ply", "mesh_stl": "bone.stl", "mask": "mask.nii.gz"},
    figures=("qa/axial.png", "qa/coronal.png", "qa/sagittal.png"),
    summary={"faces": "mesh.faces", "hausdorff_mm": "mesh.hausdorff_mm"},
    steps=STEPS,
)
