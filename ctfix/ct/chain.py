"""The CT chain as one stage: ingest, segment, surface, decimate and repair, QA.

This is what ``ctfix segment`` runs; each step is also callable on its own from the
modules it imports. Outputs are staged in a temporary folder and moved into place only
when everything succeeded.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ctfix.atomic import staged_dir
from ctfix.ct.ingest import read_volume
from ctfix.ct.qa import cut_slices, write_overlays
from ctfix.ct.repair import RepairParams, decimate_and_repair
from ctfix.ct.segment import SegmentParams, segment_bone
from ctfix.ct.surface import SurfaceParams, extract_surface
from ctfix.manifest import Manifest
from ctfix.mesh import Mesh, save_mesh
from ctfix.volume import PackedMask, write_image

Progress = Callable[[str], None]


@dataclass(frozen=True)
class IngestParams:
    """Attributes: ``series_uid`` (or ``"largest"``), ``strict``, ``max_bytes``."""

    series_uid: str | None = None
    strict: bool = False
    max_bytes: int | None = None


@dataclass(frozen=True)
class ChainConfig:
    """Typed configuration of the whole CT chain."""

    ingest: IngestParams = field(default_factory=IngestParams)
    segment: SegmentParams = field(default_factory=SegmentParams)
    surface: SurfaceParams = field(default_factory=SurfaceParams)
    repair: RepairParams = field(default_factory=RepairParams)


STEPS = ("ingest", "segment", "surface", "repair", "qa", "write")


def run_chain(
    input_path: str | os.PathLike,
    outdir: str | os.PathLike,
    config: ChainConfig = ChainConfig(),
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
    config : ChainConfig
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
    manifest = Manifest(stage="segment", parameters=asdict(config))
    notify("ingest")
    with manifest.timer("ingest"):
        volume = read_volume(input_path, config.ingest.series_uid, config.ingest.strict, config.ingest.max_bytes)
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
        mask, seg_stats = segment_bone(volume, config.segment)
    manifest.metrics["segment"] = seg_stats
    # From here on the mask is kept as bits (1/8 of its bytes): marching cubes unpacks a
    # slab at a time, and after it the CT goes too (the QA slices are cut first), so the
    # mesh stages run beside no volume-sized array.
    mask = PackedMask.pack(mask)
    notify("surface")
    with manifest.timer("surface"):
        raw, surf_stats = extract_surface(volume, mask, config.surface, hu_floor=config.segment.hu_min)
        qa = cut_slices(volume, raw)
    manifest.metrics["surface"] = surf_stats
    del volume
    notify("repair")
    with manifest.timer("repair"):
        mesh, report = decimate_and_repair(raw, config.repair, marching_cubes=True)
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
