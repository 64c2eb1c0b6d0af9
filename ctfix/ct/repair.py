"""Decimation under a measured error bound, and repair to a watertight 2-manifold.

Quadric decimation (fast-simplification) can leave non-manifold edges or holes, so every
decimated mesh is cleaned, re-oriented and re-verified with manifold3d; a result that is
not a closed 2-manifold is never accepted. When no decimation level both meets the bound
and stays manifold, manifold3d's own tolerance-bounded simplification is the fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np
import trimesh

from ctfix.ct.deviation import DistanceField, reference_points, surface_deviation
from ctfix.errors import ProcessingError
from ctfix.mesh import Mesh, triangle_normals
from ctfix.mesh.intersect import self_intersecting_pairs
from ctfix.mesh.topology import (
    drop_degenerate_faces,
    drop_duplicate_faces,
    drop_unreferenced,
    face_components,
    half_edges_paired,
    is_closed_manifold,
    signed_volumes,
    to_manifold,
)

MIN_REDUCTION = 0.9
MIN_DECIMATE_FACES = 200  # smaller components are kept whole
MIN_COMPONENT_FACES = 20  # no component is decimated below this


@dataclass(frozen=True)
class RepairParams:
    """Decimation and repair parameters.

    Attributes
    ----------
    target_faces : int, optional
        Decimate to this many faces (then the error is measured, not bounded).
    max_error_mm : float
        Symmetric Hausdorff bound to the raw surface when ``target_faces`` is not set.
    min_component_faces : int
        Connected components with fewer faces are removed as debris.
    min_component_mm3 : float
        Components enclosing less volume are removed as debris.
    n_samples : int
        Surface samples per side when measuring the deviation.
    block_faces : int
        Components above this many faces are decimated in slabs of this size, which
        bounds the decimator's working memory (see :func:`_simplify`).
    """

    target_faces: int | None = None
    max_error_mm: float = 0.2
    min_component_faces: int = 20
    min_component_mm3: float = 1.0
    n_samples: int = 100_000
    block_faces: int = 250_000


def _orient_components_outward(mesh: Mesh) -> Mesh:
    """Flip each closed component whose normals point into the solid.

    A cavity's surface (the inner table of a skull) must face the cavity, so per-body
    positive volume is wrong; instead a point just off each component along its
    normals must lie outside the whole solid.
    """
    n, labels = face_components(mesh.faces, len(mesh.vertices))
    faces = mesh.faces.copy()
    if n <= 1:
        if signed_volumes(mesh.vertices, faces, labels, 1)[0] < 0:
            faces = faces[:, ::-1]
        return Mesh(mesh.vertices, faces)
    whole = DistanceField(mesh)
    tri = mesh.vertices[faces]
    normals = triangle_normals(tri)
    lengths = np.linalg.norm(normals, axis=1)
    eps = 1e-3 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(n))
    ends = np.append(starts[1:], len(order))
    for c in range(n):
        members = order[starts[c] : ends[c]]
        members = members[lengths[members] > 0]
        pick = members[np.linspace(0, len(members) - 1, num=min(15, len(members))).astype(int)]
        probe = tri[pick].mean(axis=1) + eps * normals[pick] / lengths[pick, None]
        if np.mean(whole.inside(probe)) > 0.5:
            flip = order[starts[c] : ends[c]]
            faces[flip] = faces[flip][:, ::-1]
    return Mesh(mesh.vertices, faces)


def clean_mesh(mesh: Mesh, params: RepairParams = RepairParams(), marching_cubes: bool = False) -> tuple[Mesh, dict]:
    """Remove degenerate and duplicate faces and debris, fill small holes, orient outward.

    Parameters
    ----------
    mesh : Mesh
    params : RepairParams
        Debris and hole limits.
    marching_cubes : bool
        The mesh comes from :func:`ctfix.ct.surface.extract_surface`: its vertices are
        shared already and its faces point outward, so vertex merging and the
        per-component orientation test are skipped (unless hole filling changed the
        surface).

    Returns
    -------
    mesh : Mesh
    stats : dict
        Counts of what was removed or filled.
    """
    vertices, faces = mesh.vertices, mesh.faces
    if not marching_cubes:
        tm = trimesh.Trimesh(vertices, faces, process=False, validate=False)
        tm.merge_vertices(merge_tex=True, merge_norm=True)
        vertices, faces = tm.vertices.view(np.ndarray), tm.faces.view(np.ndarray)
    faces, degenerate = drop_degenerate_faces(vertices, faces)
    faces, duplicate = drop_duplicate_faces(faces)
    n, labels = face_components(faces, len(vertices))
    counts = np.bincount(labels, minlength=n)
    volumes = np.abs(signed_volumes(vertices, faces, labels, n))
    keep = (counts >= params.min_component_faces) & (volumes >= params.min_component_mm3)
    if not keep.any():
        raise ProcessingError(None, "no mesh component survives debris removal")
    if not keep.all():
        faces = faces[keep[labels]]
    del labels
    out = drop_unreferenced(vertices, faces)
    holes = 0
    if not half_edges_paired(out.faces, len(out.vertices)):
        tm = trimesh.Trimesh(out.vertices, out.faces, process=False, validate=False)
        before = len(tm.faces)
        trimesh.repair.fill_holes(tm)
        holes = len(tm.faces) - before
        out = Mesh(tm.vertices, tm.faces)
    if not marching_cubes or holes:
        tm = trimesh.Trimesh(out.vertices, out.faces, process=False, validate=False)
        if not tm.is_winding_consistent:
            trimesh.repair.fix_winding(tm)
        out = _orient_components_outward(Mesh(tm.vertices, tm.faces))
    return out, {
        "degenerate_faces_removed": degenerate,
        "duplicate_faces_removed": int(duplicate),
        "components_removed": int((~keep).sum()),
        "hole_faces_added": int(holes),
    }


def tidy_decimated(mesh: Mesh) -> Mesh:
    """Drop what edge collapse leaves behind (slivers, folded fins); nothing else.

    Components are never dropped here: a small bone that decimation shrank is still
    bone, and the Hausdorff check must see it. Collapses keep the orientation.
    """
    faces, _ = drop_degenerate_faces(mesh.vertices, mesh.faces)
    faces, _ = drop_duplicate_faces(faces)
    return drop_unreferenced(mesh.vertices, faces)


def _simplify(vertices: np.ndarray, faces: np.ndarray, target: int, block_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of one component to about ``target`` faces.

    fast-simplification holds ~300 bytes per face, several times the mesh itself. A
    component above ``block_faces`` is decimated in slabs of at most that many faces
    along its longest axis, each with its cut border frozen so neighbouring slabs still
    meet vertex for vertex; a second pass over slabs shifted by half a slab decimates the
    strips left along the first cuts.
    """
    if len(faces) <= block_faces:
        return fast_simplification.simplify(vertices, faces, target_count=target)
    for shift in (0.0, 0.5):
        axis = int(np.argmax(np.ptp(vertices, axis=0)))
        centre = vertices[faces, axis].mean(axis=1)
        n_blocks = int(np.ceil(len(faces) / block_faces))
        cuts = np.quantile(centre, (np.arange(1, n_blocks) - shift) / n_blocks) if n_blocks > 1 else []
        block = np.searchsorted(np.asarray(cuts), centre)
        del centre
        keep_ratio = min(1.0, target / len(faces))
        pieces_v, pieces_f, offset = [], [], 0
        for b in np.unique(block):
            sub = faces[block == b]
            used, local = np.unique(sub, return_inverse=True)
            sub_v, sub_f = vertices[used], local.reshape(-1, 3)
            count = int(np.ceil(len(sub_f) * keep_ratio))
            if count < len(sub_f) and len(sub_f) >= MIN_DECIMATE_FACES:
                sub_v, sub_f = fast_simplification.simplify(
                    sub_v, sub_f, target_count=max(count, MIN_COMPONENT_FACES), preserve_border=True
                )
            pieces_v.append(sub_v)
            pieces_f.append(np.asarray(sub_f) + offset)
            offset += len(sub_v)
        # Frozen border vertices keep their exact coordinates in every slab: merge them.
        vertices, inverse = np.unique(np.vstack(pieces_v), axis=0, return_inverse=True)
        faces = inverse.ravel()[np.vstack(pieces_f)]
        if len(faces) <= 1.02 * target:
            break  # the strips along the cuts are negligible already
    return vertices, faces


def decimate(mesh: Mesh, reduction: float, block_faces: int) -> Mesh:
    """Quadric decimation of each component by ``reduction``; small ones are kept whole.

    Decimating the whole mesh at once would collapse small components (a styloid, a
    sesamoid) to nothing, which the Hausdorff bound then rejects at every level.
    """
    n, labels = face_components(mesh.faces, len(mesh.vertices))
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    del labels
    pieces_v, pieces_f, offset = [], [], 0
    for c in range(n):
        faces = mesh.faces[order[bounds[c] : bounds[c + 1]]]
        used, local = np.unique(faces, return_inverse=True)
        verts, local = mesh.vertices[used], local.reshape(-1, 3)
        target = int(np.ceil(len(faces) * (1.0 - reduction)))
        if len(faces) >= MIN_DECIMATE_FACES and target < len(faces):
            verts, local = _simplify(verts, local, max(target, MIN_COMPONENT_FACES), block_faces)
        pieces_v.append(verts)
        pieces_f.append(np.asarray(local) + offset)
        offset += len(verts)
    return Mesh(np.vstack(pieces_v), np.vstack(pieces_f))


def _manifold_simplify(mesh: Mesh, tolerance_mm: float) -> Mesh:
    simplified = to_manifold(mesh).simplify(tolerance_mm).to_mesh()
    return Mesh(np.asarray(simplified.vert_properties[:, :3], np.float64), np.asarray(simplified.tri_verts))


class SurfaceReference:
    """The raw side of every deviation, built once on first use.

    Built lazily, after the first decimation has returned, so fast-simplification's
    working memory and the distance structure over the raw mesh are never held together.
    """

    def __init__(self, mesh: Mesh, n_samples: int):
        self.mesh, self.n_samples = mesh, n_samples
        self.field: DistanceField | None = None
        self.samples: np.ndarray | None = None

    def deviation(self, candidate: Mesh) -> dict:
        if self.field is None:
            self.field = DistanceField(self.mesh)
            self.samples = reference_points(self.mesh, self.n_samples)
        return surface_deviation(
            candidate, self.mesh, self.n_samples, reference_field=self.field, reference_samples=self.samples
        )


def accept_candidate(candidate: Mesh, reference: SurfaceReference):
    """The tidied candidate and its deviation, or ``(None, None)`` unless a closed 2-manifold
    none of whose faces cross (quadric decimation can fold a face through another).

    manifold3d returns an empty mesh when it refuses its input; that is refused here too.
    """
    cleaned = tidy_decimated(candidate)
    if (
        cleaned.n_faces == 0
        or not is_closed_manifold(cleaned)
        or len(self_intersecting_pairs(cleaned.vertices, cleaned.faces))
    ):
        return None, None
    return cleaned, reference.deviation(cleaned)


def decimate_and_repair(
    raw: Mesh, params: RepairParams = RepairParams(), marching_cubes: bool = False
) -> tuple[Mesh, dict]:
    """Decimate ``raw`` and return a verified closed 2-manifold with measured error.

    Without ``target_faces``, the mesh is decimated to 10 % of its faces, then halved
    again while the symmetric Hausdorff distance to ``raw`` stays within
    ``max_error_mm``; if even 10 % exceeds the bound, the reduction is backed off by
    bisection and manifold3d's tolerance-bounded simplification is tried as well, the
    smaller result within the bound winning (with a warning that less than 90 %
    reduction was reached). Components too small to decimate are kept whole.

    Parameters
    ----------
    raw : Mesh
        The surface straight from marching cubes (or any mesh).
    params : RepairParams
    marching_cubes : bool
        ``raw`` comes from :func:`ctfix.ct.surface.extract_surface` (see :func:`clean_mesh`).

    Returns
    -------
    mesh : Mesh
        Watertight, 2-manifold, outward-facing.
    report : dict
        Faces before and after, reduction, deviation to the raw surface, components,
        genus, volume, self-intersecting face pairs, repair counts, ``method`` and
        ``warnings``.

    Raises
    ------
    ProcessingError
        If no watertight 2-manifold can be produced.
    """
    raw_clean, repair_stats = clean_mesh(raw, params, marching_cubes)
    reference = SurfaceReference(raw_clean, params.n_samples)
    n_raw = raw_clean.n_faces
    warnings: list[str] = []
    best, best_dev, method = None, None, "fast-simplification"
    if params.target_faces is not None:
        reduction = max(0.0, 1.0 - params.target_faces / n_raw)
        best, best_dev = accept_candidate(decimate(raw_clean, reduction, params.block_faces), reference)
        if best is not None and best_dev["hausdorff_mm"] > params.max_error_mm:
            warnings.append(
                f"decimation to {params.target_faces} faces deviates "
                f"{best_dev['hausdorff_mm']:.3f} mm from the raw surface "
                f"(bound {params.max_error_mm} mm)"
            )
    else:

        def within(cand, dev):
            return cand is not None and dev["hausdorff_mm"] <= params.max_error_mm

        cand, dev = accept_candidate(decimate(raw_clean, MIN_REDUCTION, params.block_faces), reference)
        if within(cand, dev):
            best, best_dev = cand, dev
            # Keep reducing from the accepted mesh (cheap; the error is always measured
            # against raw): by 75 % while the error is under half the bound, else by 50 %,
            # and a failed 75 % step is retried at 50 % before stopping.
            while best.n_faces > 2 * MIN_DECIMATE_FACES:
                steps = (0.75, 0.5) if best_dev["hausdorff_mm"] < 0.5 * params.max_error_mm else (0.5,)
                for step in steps:
                    cand, dev = accept_candidate(decimate(best, step, params.block_faces), reference)
                    if within(cand, dev) and cand.n_faces < best.n_faces:
                        break
                else:
                    break
                best, best_dev = cand, dev
        else:
            lo, hi = 0.0, MIN_REDUCTION
            for _ in range(4):
                mid = 0.5 * (lo + hi)
                cand, dev = accept_candidate(decimate(raw_clean, mid, params.block_faces), reference)
                if within(cand, dev):
                    best, best_dev, lo = cand, dev, mid
                else:
                    hi = mid
            # manifold3d collapses only edges whose removal keeps the surface within its
            # tolerance: slower to reduce, but it may go further where quadrics stop.
            cand, dev = accept_candidate(_manifold_simplify(raw_clean, params.max_error_mm), reference)
            if within(cand, dev) and (best is None or cand.n_faces < best.n_faces):
                best, best_dev, method = cand, dev, "manifold3d.simplify"
    n_crossing = 0  # every candidate was checked by accept_candidate
    if best is None:
        best = raw_clean
        best_dev = reference.deviation(best)
        method = "none"
        warnings.append(
            "no decimation stayed a closed 2-manifold without crossing faces; the undecimated surface is kept"
        )
        n_crossing = len(self_intersecting_pairs(best.vertices, best.faces))
    if best_dev["hausdorff_mm"] > params.max_error_mm and params.target_faces is None:
        warnings.append(f"deviation {best_dev['hausdorff_mm']:.3f} mm exceeds the bound {params.max_error_mm} mm")
    reduction = 1.0 - best.n_faces / max(n_raw, 1)
    if params.target_faces is None and reduction < MIN_REDUCTION:
        warnings.append(f"only {100 * reduction:.1f}% reduction within {params.max_error_mm} mm")
    if not is_closed_manifold(best):
        raise ProcessingError(None, "repaired mesh is not a closed 2-manifold")
    man = to_manifold(best)
    tm = trimesh.Trimesh(best.vertices, best.faces, process=False)
    if n_crossing:
        warnings.append(
            f"{n_crossing} pairs of faces cross each other: signed distances near them may have the wrong sign"
        )
    report = {
        "method": method,
        "faces_raw": int(raw.n_faces),
        "faces": int(best.n_faces),
        "vertices": int(len(best.vertices)),
        "reduction": float(reduction),
        "deviation_to_raw": best_dev,
        "hausdorff_mm": best_dev["hausdorff_mm"],
        "mean_distance_mm": best_dev["mean_mm"],
        "watertight": bool(tm.is_watertight),
        "manifold": True,
        "winding_consistent": bool(tm.is_winding_consistent),
        "self_intersecting_pairs": n_crossing,
        "components": int(face_components(best.faces, len(best.vertices))[0]),
        "genus": int(man.genus()),
        "euler_characteristic": int(tm.euler_number),
        "volume_mm3": float(tm.volume),
        "surface_area_mm2": float(tm.area),
        "repair": repair_stats,
        "warnings": warnings,
    }
    return best, report
