"""The structures stage: a segmentation in, one closed mesh per structure out.

Writes ``<name>.stl``, ``<name>.ply``, ``qa/<name>.png``, ``structures.json`` and
``manifest.json`` into the output folder (and, for a label map or TotalSegmentator input,
``structures.seg.nrrd``, which 3D Slicer opens as a segmentation; with ``shaft_proxy_mm``,
``<name>.shaft_proxy.ply``, the structure's shaft proxy with its proven bound in its record,
which fixture sets asking for that tolerance load instead of building it), all staged and
moved into place only when every structure succeeded. With a CT, the segmentation's
patient geometry is checked against it first: disjoint extents, or a structure with no
voxel on the CT, are refused; a structure partly off the CT is a warning stating how much
of it is on it. The meshes are made on the segmentation's own grid either way, and the
manifest records whether the two grids are the same. ``structures.json`` records each
mesh file's SHA-256, which fixture sets check.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from ctfix.atomic import check_output_folder, staged_dir
from ctfix.config import Config, option
from ctfix.errors import InputError
from ctfix.manifest import Manifest, jsonable, sha256_path
from ctfix.mesh import Mesh, save_mesh
from ctfix.stage import Stage
from ctfix.structures.meshing import MeshParams, structure_mesh
from ctfix.structures.model import Segmentation, file_stems, grid_corners_lps_mm
from ctfix.structures.proxy import shaft_proxy
from ctfix.structures.qa import write_structure_qa
from ctfix.structures.readers import read_segmentation
from ctfix.structures.slicer import write_seg_nrrd


@dataclass(frozen=True)
class StructuresConfig(Config):
    """``ctfix structures`` options and the ``[structures]`` table."""

    select: list[str] | None = option(None, "Structure names to mesh (repeatable; default: every non-empty one).")
    smoothing_iterations: int = option(20, "Grid-edge-constrained Taubin lambda/mu pairs.", ge=0, le=1000)
    match_volume: bool = option(True, "Shift the smoothed surface along its grid edges to the mask's volume.")
    max_error_mm: float | None = option(
        None, "Decimate within this Hausdorff distance (default: keep every face).", gt=0.0
    )
    shaft_proxy_mm: float | None = option(
        None,
        "Also write each structure's shaft proxy within this tolerance, mm (a fixture's shaft_proxy_mm loads it).",
        gt=0.0,
        le=1.0,
    )
    shaft_proxy_select: list[str] | None = option(
        None, "Structures to write shaft proxies of (repeatable; default: every one meshed)."
    )

    def __post_init__(self):
        super().__post_init__()
        if self.shaft_proxy_select is not None and self.shaft_proxy_mm is None:
            raise ValueError("shaft_proxy_select needs shaft_proxy_mm (the proxies' tolerance)")

    def mesh_params(self) -> MeshParams:
        return MeshParams(
            smoothing_iterations=self.smoothing_iterations,
            match_volume=self.match_volume,
            max_error_mm=self.max_error_mm,
        )


GRID_MATCH_MM = 1e-3  # affines equal within this (mm per index step and origin): the same grid


def _grid_edges(affine: np.ndarray, shape_zyx) -> np.ndarray:
    """(3, 3) rows: the grid's full edge vectors along i, j, k in LPS mm."""
    return (np.asarray(affine)[:3, :3] * np.asarray(shape_zyx[::-1], np.float64)).T


def boxes_overlap(corners_a, edges_a, corners_b, edges_b, tol_mm: float = 1e-6) -> bool:
    """Whether two parallelepipeds share interior (separating-axis test, exact).

    Parameters
    ----------
    corners_a, corners_b : numpy.ndarray
        (8, 3) corners in LPS mm.
    edges_a, edges_b : numpy.ndarray
        (3, 3) edge vectors (rows) of each.
    tol_mm : float
        Intervals overlapping by less than this count as touching, not overlapping.
    """
    axes = [np.cross(e[i], e[j]) for e in (edges_a, edges_b) for i, j in ((0, 1), (1, 2), (2, 0))]
    axes += [np.cross(u, v) for u in edges_a for v in edges_b]
    for axis in axes:
        length = np.linalg.norm(axis)
        if length < 1e-12:
            continue  # parallel edges: the face normals already cover this direction
        pa, pb = corners_a @ (axis / length), corners_b @ (axis / length)
        if min(pa.max(), pb.max()) - max(pa.min(), pb.min()) <= tol_mm:
            return False
    return True


def compare_geometry(seg: Segmentation, ct_affine: np.ndarray, ct_shape_zyx, seg_path, ct_path) -> dict:
    """How a segmentation's grid lies against a CT's.

    Returns
    -------
    dict
        ``ct``, ``grids_match`` (same shape, affines within ``GRID_MATCH_MM``),
        ``segmentation_inside_ct``, ``segmentation_extent_lps_mm`` and ``ct_extent_lps_mm``
        (axis-aligned ``[min, max]`` of the voxel-face corners), ``structures_outside_ct``
        (names whose crop reaches beyond the CT) and ``fraction_on_ct`` (for those, the
        fraction of their voxels inside the CT).

    Raises
    ------
    InputError
        When the two extents do not overlap at all, or a structure has no voxel on the CT.
    """
    seg_corners = seg.corners_lps_mm()
    ct_corners = grid_corners_lps_mm(ct_affine, ct_shape_zyx)
    seg_box = [seg_corners.min(axis=0).tolist(), seg_corners.max(axis=0).tolist()]
    ct_box = [ct_corners.min(axis=0).tolist(), ct_corners.max(axis=0).tolist()]
    if not boxes_overlap(
        seg_corners, _grid_edges(seg.affine, seg.shape_zyx), ct_corners, _grid_edges(ct_affine, ct_shape_zyx)
    ):
        raise InputError(
            seg_path,
            f"the segmentation (LPS {np.round(seg_box, 1).tolist()} mm) does not overlap the CT {ct_path} "
            f"(LPS {np.round(ct_box, 1).tolist()} mm): it belongs to another scan or another frame",
        )
    inv = np.linalg.inv(ct_affine)
    n_ijk = np.asarray(ct_shape_zyx[::-1], np.float64)

    def inside_ct(corners):
        ijk = corners @ inv[:3, :3].T + inv[:3, 3]
        return bool(np.all((ijk >= -0.5 - 1e-6) & (ijk <= n_ijk - 0.5 + 1e-6)))

    # Per structure reaching beyond the CT: the fraction of its voxels whose centres are inside it.
    beyond = [s for s in seg.structures if not inside_ct(grid_corners_lps_mm(s.affine, s.mask.shape))]
    on_ct = {s.name: f for s in beyond if (f := voxels_inside_fraction(s, inv, n_ijk)) < 1.0}
    off = [name for name, f in on_ct.items() if f == 0.0]
    if off:
        raise InputError(
            seg_path,
            f"{', '.join(off)} {'lies' if len(off) == 1 else 'lie'} wholly off the CT {ct_path} (LPS "
            f"{np.round(ct_box, 1).tolist()} mm): the segmentation belongs to another scan or another frame "
            "(if it was made on a larger scan, select the structures on this one)",
        )
    return {
        "ct": str(ct_path),
        "grids_match": tuple(seg.shape_zyx) == tuple(ct_shape_zyx)
        and bool(np.allclose(seg.affine, ct_affine, rtol=0.0, atol=GRID_MATCH_MM)),
        "segmentation_inside_ct": inside_ct(seg_corners),
        "segmentation_extent_lps_mm": seg_box,
        "ct_extent_lps_mm": ct_box,
        "structures_outside_ct": list(on_ct),
        "fraction_on_ct": on_ct,
    }


def voxels_inside_fraction(structure, ct_from_lps: np.ndarray, ct_n_ijk: np.ndarray) -> float:
    """Fraction of a structure's voxels whose centres lie inside a CT grid (voxel faces).

    Parameters
    ----------
    structure : Structure
    ct_from_lps : numpy.ndarray
        4x4 LPS mm to the CT's (i, j, k) index.
    ct_n_ijk : numpy.ndarray
        (3,) the CT's voxel counts along i, j, k.
    """
    kji = np.argwhere(structure.mask)
    if not len(kji):
        return 0.0
    ijk = kji[:, ::-1].astype(np.float64) @ structure.affine[:3, :3].T + structure.affine[:3, 3]
    ct_ijk = ijk @ ct_from_lps[:3, :3].T + ct_from_lps[:3, 3]
    inside = np.all((ct_ijk >= -0.5) & (ct_ijk <= ct_n_ijk - 0.5), axis=1)
    return float(inside.mean())


class _FullGridMasks:
    """The structures' masks on the whole segmentation grid, made one at a time as read.

    A TotalSegmentator run has over a hundred structures: a full-grid mask each, all at
    once, would take gigabytes; :func:`write_seg_nrrd` needs only one at a time.
    """

    def __init__(self, seg: Segmentation):
        self.seg = seg

    def __len__(self) -> int:
        return len(self.seg.structures)

    def __getitem__(self, k: int) -> np.ndarray:
        s = self.seg.structures[k]  # IndexError past the end ends iteration
        full = np.zeros(self.seg.shape_zyx, bool)
        i, j, kk = s.offset_ijk
        nz, ny, nx = s.mask.shape
        full[kk : kk + nz, j : j + ny, i : i + nx] = s.mask
        return full


# Slicer's default segment colours, for structures whose source gives none.
_PALETTE = ((0.5, 0.68, 0.5), (0.94, 0.84, 0.57), (0.69, 0.48, 0.39), (0.44, 0.72, 0.8), (0.85, 0.4, 0.4))


def _colors(structures) -> list:
    return [s.color if s.color is not None else _PALETTE[k % len(_PALETTE)] for k, s in enumerate(structures)]


def _record(structure, stem: str, stats: dict, mesh: Mesh, files_sha256: dict) -> dict:
    return {
        "name": structure.name,
        "file_stem": stem,
        "label": structure.label,
        "layer": structure.layer,
        "source": structure.source,
        "voxels": stats["voxels"],
        "mask_volume_mm3": stats["mask_volume_mm3"],
        "mesh_volume_mm3": stats["mesh_volume_mm3"],
        "faces": stats["faces"],
        "components": stats["components"],
        "hausdorff_to_raw_mm": stats["hausdorff_to_raw_mm"],
        "watertight": stats["watertight"],
        "stl": f"{stem}.stl",
        "ply": f"{stem}.ply",
        "qa": f"qa/{stem}.png",
        "mesh_sha256": mesh.sha256(),
        "sha256": files_sha256,
    }


def _write_shaft_proxy(mesh: Mesh, tolerance_mm: float, folder, stem: str) -> dict:
    """The ``shaft_proxy`` entry of a structure's record, its file written into ``folder``
    (none when no decimation holds the tolerance: fixtures then hold the shaft off the mesh)."""
    proxy, bound_mm = shaft_proxy(mesh, tolerance_mm)
    if proxy is mesh:
        return {"tolerance_mm": tolerance_mm, "ply": None, "faces": None, "bound_mm": None, "sha256": None}
    name = f"{stem}.shaft_proxy.ply"
    save_mesh(proxy, folder / name)
    return {
        "tolerance_mm": tolerance_mm,
        "ply": name,
        "faces": proxy.n_faces,
        "bound_mm": bound_mm,
        "sha256": sha256_path(folder / name),
    }


def run_structures(
    seg_path: str | os.PathLike,
    outdir: str | os.PathLike,
    select=None,
    ct_path: str | os.PathLike | None = None,
    params: MeshParams = MeshParams(),
    progress: Callable[[str], None] | None = None,
    *,
    shaft_proxy_mm: float | None = None,
    shaft_proxy_select=None,
) -> dict:
    """Mesh every (or every selected) structure of a segmentation and write the results.

    Parameters
    ----------
    seg_path : str or os.PathLike
        Any input :func:`ctfix.structures.readers.read_segmentation` reads.
    outdir : str or os.PathLike
        Output folder, created (or filled) only on success.
    select : list of str, optional
        Structure names (default: every non-empty structure).
    ct_path : str or os.PathLike, optional
        The CT the segmentation belongs to, for the geometry check.
    params : MeshParams
    progress : callable, optional
        Called with each structure's name as its meshing starts.
    shaft_proxy_mm : float, optional
        Also write each structure's shaft proxy within this tolerance
        (:func:`~ctfix.structures.proxy.shaft_proxy`), recorded as its ``shaft_proxy``.
    shaft_proxy_select : list of str, optional
        The structures to write proxies of (default: every one meshed).

    Returns
    -------
    dict
        The content of ``structures.json`` (``frame``, ``segmentation``, ``geometry``,
        ``structures``: one record per structure) plus ``manifest``: the written manifest.

    Raises
    ------
    ctfix.errors.CtfixError
        Any input or meshing problem; nothing is written into ``outdir`` then.
    """
    notify = progress or (lambda name: None)
    check_output_folder(outdir, [seg_path, ct_path])
    parameters = {
        "select": None if select is None else list(select),
        "ct": None if ct_path is None else str(ct_path),
        "shaft_proxy_mm": shaft_proxy_mm,
        "shaft_proxy_select": None if shaft_proxy_select is None else list(shaft_proxy_select),
    }
    manifest = Manifest(stage="structures", parameters={**parameters, "meshing": asdict(params)})
    with manifest.timer("read"):
        seg = read_segmentation(seg_path, select)
    proxied = set(seg.names if shaft_proxy_select is None else shaft_proxy_select)
    unknown = sorted(proxied - set(seg.names))
    if shaft_proxy_mm is not None and unknown:
        raise InputError(
            seg_path,
            f"shaft proxies asked for {', '.join(unknown)}, which {'is' if len(unknown) == 1 else 'are'} not "
            f"among the structures meshed ({', '.join(seg.names)})",
        )
    manifest.add_input("segmentation", seg_path)
    if seg.table is not None:
        manifest.add_input("label_table", seg.table)
    manifest.warnings.extend(seg.warnings)
    geometry = {"ct": None, "grids_match": None}
    if ct_path is not None:
        from ctfix.ct.ingest import read_volume

        with manifest.timer("ct_geometry"):
            ct = read_volume(ct_path)
            geometry = compare_geometry(seg, ct.affine, ct.hu.shape, seg_path, ct_path)
            del ct
        manifest.add_input("ct", ct_path)
        if geometry["structures_outside_ct"]:
            parts = ", ".join(f"{name} {100 * f:.0f} %" for name, f in geometry["fraction_on_ct"].items())
            manifest.warnings.append(
                f"the segmentation lies only partly on the CT {ct_path}: structures reaching beyond it, with the "
                f"share of their voxels on it: {parts}"
            )
    stems = file_stems(seg.names)
    records, stats_by_name = [], {}
    with staged_dir(outdir) as tmp:
        (tmp / "qa").mkdir()
        for structure, stem in zip(seg.structures, stems):
            notify(structure.name)
            with manifest.timer("mesh"):
                mesh, stats = structure_mesh(structure, params)
            # STL and PLY store float32: round once so the files and the recorded hash agree.
            mesh = Mesh(mesh.vertices.astype(np.float32).astype(np.float64), mesh.faces)
            with manifest.timer("write"):
                save_mesh(mesh, tmp / f"{stem}.stl")
                save_mesh(mesh, tmp / f"{stem}.ply")
            with manifest.timer("qa"):
                write_structure_qa(structure, mesh, tmp / "qa" / f"{stem}.png")
            files_sha256 = {kind: sha256_path(tmp / f"{stem}.{kind}") for kind in ("stl", "ply")}
            records.append(_record(structure, stem, stats, mesh, files_sha256))
            if shaft_proxy_mm is not None and structure.name in proxied:
                with manifest.timer("shaft_proxy"):
                    records[-1]["shaft_proxy"] = stats["shaft_proxy"] = _write_shaft_proxy(
                        mesh, shaft_proxy_mm, tmp, stem
                    )
                if stats["shaft_proxy"]["ply"] is None:
                    manifest.warnings.append(
                        f"{structure.name}: no decimation holds the shaft proxy's {shaft_proxy_mm:g} mm: fixtures "
                        "hold the shaft off its mesh"
                    )
            stats_by_name[structure.name] = stats
            if stats["decimation"] is not None:
                manifest.warnings.extend(f"{structure.name}: {w}" for w in stats["decimation"]["warnings"])
        summary = {
            "frame": manifest.frame,
            "segmentation": {
                "path": str(seg_path),
                "format": seg.format,
                "table": seg.table,
                "shape_ijk": list(seg.shape_zyx[::-1]),
                "affine_ijk_to_lps": seg.affine.tolist(),
            },
            "geometry": geometry,
            "structures": records,
        }
        (tmp / "structures.json").write_text(json.dumps(jsonable(summary), indent=2, allow_nan=False) + "\n")
        seg_nrrd = None
        if seg.format != "seg.nrrd":  # a .seg.nrrd input is itself what Slicer opens
            seg_nrrd = "structures.seg.nrrd"
            with manifest.timer("write"):
                write_seg_nrrd(tmp / seg_nrrd, _FullGridMasks(seg), seg.names, seg.affine, _colors(seg.structures))
        manifest.metrics = {"segmentation": summary["segmentation"], "geometry": geometry, "structures": stats_by_name}
        manifest.outputs = {
            "structures_json": "structures.json",
            "meshes": {r["name"]: {"stl": r["stl"], "ply": r["ply"], "sha256": r["mesh_sha256"]} for r in records},
            "shaft_proxies": {r["name"]: r["shaft_proxy"]["ply"] for r in records if "shaft_proxy" in r},
            "qa": [r["qa"] for r in records],
        }
        if seg_nrrd is not None:
            manifest.outputs["seg_nrrd"] = seg_nrrd
        manifest.write(tmp / "manifest.json")
    return {**jsonable(summary), "manifest": manifest.to_dict()}


def run_stage(config: StructuresConfig, inputs: dict, folder, progress=None) -> Manifest:
    """The registered stage: :func:`run_structures` on the ``segmentation`` input, checked
    against the ``ct`` when there is one."""
    record = run_structures(
        inputs["segmentation"],
        folder,
        config.select,
        inputs.get("ct"),
        config.mesh_params(),
        progress,
        shaft_proxy_mm=config.shaft_proxy_mm,
        shaft_proxy_select=config.shaft_proxy_select,
    )
    return Manifest.from_dict(record["manifest"])


STAGE = Stage(
    name="structures",
    command="structures",
    title="Critical structures",
    config=StructuresConfig,
    run=run_stage,
    inputs=("segmentation",),
    optional=("ct",),
    outputs={"structures": "structures.json"},
    figures=("qa/*.png",),
)
