"""Decimation under a measured error bound, and repair to a watertight 2-manifold.

Quadric decimation (fast-simplification) can leave non-manifold edges or holes, so every
decimated mesh is cleaned, re-oriented and re-verified with manifold3d; a result that is
not a closed 2-manifold is never accepted. When no decimation level both meets the bound
and stays manifold, manifold3d's own tolerance-bounded simplification is the fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import manifold3d
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ctfix.ct.deviation import DistanceField, reference_points, surface_deviation
from ctfix.errors import ProcessingError
from ctfix.mesh import Mesh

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
    max_hole_edges : int
        Boundary loops up to this many edges are filled.
    n_samples : int
        Surface samples per side when measuring the deviation.
    """

    target_faces: int | None = None
    max_error_mm: float = 0.2
    min_component_faces: int = 20
    min_component_mm3: float = 1.0
    max_hole_edges: int = 64
    n_samples: int = 100_000


def to_manifold(mesh: Mesh) -> manifold3d.Manifold:
    """manifold3d's view of the mesh; its status is NoError only for a closed 2-manifold."""
    return manifold3d.Manifold(manifold3d.Mesh(vert_properties=np.asarray(mesh.vertices, np.float32),
                                               tri_verts=np.asarray(mesh.faces, np.uint32)))


def is_closed_manifold(mesh: Mesh) -> bool:
    """Every edge in exactly two faces, winding consistent, and manifold3d accepts it.

    manifold3d alone is not enough: it merges coincident vertices before checking, so it
    passes a mesh whose index topology still has open edges.
    """
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, validate=False)
    return bool(tm.is_watertight and tm.is_winding_consistent
                and to_manifold(mesh).status() == manifold3d.Error.NoError)


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected components of a triangle mesh: ``(count, label per face)``."""
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    rows = np.repeat(faces[:, 0], 2)
    cols = faces[:, 1:].ravel()
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    n, vertex_label = connected_components(graph, directed=False)
    return n, vertex_label[faces[:, 0]]


def signed_volumes(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Enclosed volume of each of ``n`` labelled components (negative when inward-facing)."""
    tri = vertices[faces]
    six_v = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    return np.bincount(labels, weights=six_v, minlength=n) / 6.0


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
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    eps = 1e-3 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    order = np.argsort(labels, kind="stable")
    starts = np.searchsorted(labels[order], np.arange(n))
    ends = np.append(starts[1:], len(order))
    for c in range(n):
        members = order[starts[c]:ends[c]]
        members = members[lengths[members] > 0]
        pick = members[np.linspace(0, len(members) - 1, num=min(15, len(members))).astype(int)]
        probe = tri[pick].mean(axis=1) + eps * normals[pick] / lengths[pick, None]
        if np.mean(whole.inside(probe)) > 0.5:
            flip = order[starts[c]:ends[c]]
            faces[flip] = faces[flip][:, ::-1]
    return Mesh(mesh.vertices, faces)


def _drop_duplicate_faces(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """Keep one of each set of identical faces; remove both sides of a zero-volume fin.

    Two faces on the same three vertices with opposite winding are a sheet folded onto
    itself (edge collapse leaves them where a thin tube was): keeping one would leave an
    open flap, removing both closes the surface.
    """
    key = np.sort(faces, axis=1)
    # One int64 key per sorted triple (exact while vertex ids stay below 2^21), else rows.
    n = int(faces.max()) + 1 if len(faces) else 1
    if n < 2 ** 21:
        _, group, counts = np.unique((key[:, 0] * n + key[:, 1]) * n + key[:, 2], return_inverse=True,
                                     return_counts=True)
    else:
        _, group, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    # Winding: rotate each face to start at its smallest vertex; it is "even" when the
    # next vertex is the middle one of the sorted key.
    start = np.argmin(faces, axis=1)
    rows = np.arange(len(faces))
    parity = faces[rows, (start + 1) % 3] == key[:, 1]
    n_groups = len(counts)
    n_pos = np.bincount(group, weights=parity, minlength=n_groups)
    n_neg = counts - n_pos
    fin = (n_pos > 0) & (n_neg > 0)
    keep = np.zeros(len(faces), bool)
    order = np.argsort(group, kind="stable")
    starts = np.searchsorted(group[order], np.arange(n_groups))
    keep[order[starts]] = True
    keep &= ~fin[group]
    return faces[keep], int(len(faces) - keep.sum())


def _drop_degenerate_faces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    u, w = b - a, c - a
    area2 = np.sqrt((u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]) ** 2 + (u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]) ** 2
                    + (u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]) ** 2)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    good = ~repeated & (area2 > 1e-12)
    return faces[good], int((~good).sum())


def clean_mesh(mesh: Mesh, params: RepairParams = RepairParams(), oriented: bool = False) -> tuple[Mesh, dict]:
    """Remove degenerate and duplicate faces and debris, fill small holes, orient outward.

    Parameters
    ----------
    mesh : Mesh
    params : RepairParams
        Debris and hole limits.
    oriented : bool
        The mesh is known to face outward already (marching cubes from
        :func:`ctfix.ct.surface.extract_surface`); skip the per-component orientation
        test, unless hole filling changed the surface.

    Returns
    -------
    mesh : Mesh
    stats : dict
        Counts of what was removed or filled.
    """
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False, validate=False)
    tm.merge_vertices(merge_tex=True, merge_norm=True)
    faces, degenerate = _drop_degenerate_faces(tm.vertices, tm.faces)
    faces, duplicate = _drop_duplicate_faces(faces)
    n, labels = face_components(faces, len(tm.vertices))
    counts = np.bincount(labels, minlength=n)
    volumes = np.abs(signed_volumes(tm.vertices, faces, labels, n))
    keep = (counts >= params.min_component_faces) & (volumes >= params.min_component_mm3)
    if not keep.any():
        raise ProcessingError(None, "no mesh component survives debris removal")
    faces = faces[keep[labels]]
    tm = trimesh.Trimesh(tm.vertices, faces, process=False, validate=False)
    tm.remove_unreferenced_vertices()
    holes = 0
    if not tm.is_watertight:
        before = len(tm.faces)
        trimesh.repair.fill_holes(tm)
        holes = len(tm.faces) - before
    if oriented and holes == 0:
        out = Mesh(tm.vertices, tm.faces)
    else:
        if not tm.is_winding_consistent:
            trimesh.repair.fix_winding(tm)
        out = _orient_components_outward(Mesh(tm.vertices, tm.faces))
    return out, {"degenerate_faces_removed": degenerate, "duplicate_faces_removed": int(duplicate),
                 "components_removed": int((~keep).sum()), "hole_faces_added": int(holes)}


def _tidy_decimated(mesh: Mesh) -> Mesh:
    """Drop what edge collapse leaves behind (slivers, folded fins); nothing else.

    Components are never dropped here: a small bone that decimation shrank is still
    bone, and the Hausdorff check must see it. Collapses keep the orientation.
    """
    faces, _ = _drop_degenerate_faces(mesh.vertices, mesh.faces)
    faces, _ = _drop_duplicate_faces(faces)
    used, local = np.unique(faces, return_inverse=True)
    return Mesh(mesh.vertices[used], local.reshape(-1, 3))


def _decimate(mesh: Mesh, reduction: float) -> Mesh:
    """Quadric decimation of each component by ``reduction``; small ones are kept whole.

    Decimating the whole mesh at once would collapse small components (a styloid, a
    sesamoid) to nothing, which the Hausdorff bound then rejects at every level.
    """
    n, labels = face_components(mesh.faces, len(mesh.vertices))
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n + 1))
    pieces_v, pieces_f, offset = [], [], 0
    for c in range(n):
        faces = mesh.faces[order[bounds[c]:bounds[c + 1]]]
        used, local = np.unique(faces, return_inverse=True)
        verts, local = mesh.vertices[used], local.reshape(-1, 3)
        target = int(np.ceil(len(faces) * (1.0 - reduction)))
        if len(faces) >= MIN_DECIMATE_FACES and target < len(faces):
            verts, local = fast_simplification.simplify(verts, local, target_count=max(target, MIN_COMPONENT_FACES))
        pieces_v.append(verts)
        pieces_f.append(np.asarray(local) + offset)
        offset += len(verts)
    return Mesh(np.vstack(pieces_v), np.vstack(pieces_f))


def _manifold_simplify(mesh: Mesh, tolerance_mm: float) -> Mesh:
    simplified = to_manifold(mesh).simplify(tolerance_mm).to_mesh()
    return Mesh(np.asarray(simplified.vert_properties[:, :3], np.float64), np.asarray(simplified.tri_verts))


def _accept(candidate: Mesh, params: RepairParams, reference: tuple):
    cleaned = _tidy_decimated(candidate)
    if not is_closed_manifold(cleaned):
        return None, None
    return cleaned, _deviation(cleaned, params, reference)


def _deviation(mesh: Mesh, params: RepairParams, reference: tuple) -> dict:
    raw, field, samples = reference
    return surface_deviation(mesh, raw, params.n_samples, reference_field=field, reference_samples=samples)


def decimate_and_repair(raw: Mesh, params: RepairParams = RepairParams(), oriented: bool = False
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
    oriented : bool
        ``raw`` already faces outward (see :func:`clean_mesh`).

    Returns
    -------
    mesh : Mesh
        Watertight, 2-manifold, outward-facing.
    report : dict
        Faces before and after, reduction, deviation to the raw surface, components,
        genus, volume, repair counts, ``method`` and ``warnings``.

    Raises
    ------
    ProcessingError
        If no watertight 2-manifold can be produced.
    """
    raw_clean, repair_stats = clean_mesh(raw, params, oriented)
    # The raw side of every deviation is the same: build its field and points once.
    reference = (raw_clean, DistanceField(raw_clean), reference_points(raw_clean, params.n_samples))
    n_raw = raw_clean.n_faces
    warnings: list[str] = []
    best, best_dev, method = None, None, "fast-simplification"
    if params.target_faces is not None:
        reduction = max(0.0, 1.0 - params.target_faces / n_raw)
        best, best_dev = _accept(_decimate(raw_clean, reduction), params, reference)
        if best is not None and best_dev["hausdorff_mm"] > params.max_error_mm:
            warnings.append(f"decimation to {params.target_faces} faces deviates "
                            f"{best_dev['hausdorff_mm']:.3f} mm from the raw surface "
                            f"(bound {params.max_error_mm} mm)")
    else:
        within = lambda cand, dev: cand is not None and dev["hausdorff_mm"] <= params.max_error_mm
        cand, dev = _accept(_decimate(raw_clean, MIN_REDUCTION), params, reference)
        if within(cand, dev):
            best, best_dev = cand, dev
            # Keep reducing from the accepted mesh (cheap; the error is always measured
            # against raw): by 75 % while the error is under half the bound, else by 50 %,
            # and a failed 75 % step is retried at 50 % before stopping.
            while best.n_faces > 2 * MIN_DECIMATE_FACES:
                steps = (0.75, 0.5) if best_dev["hausdorff_mm"] < 0.5 * params.max_error_mm else (0.5,)
                for step in steps:
                    cand, dev = _accept(_decimate(best, step), params, reference)
                    if within(cand, dev) and cand.n_faces < best.n_faces:
                        break
                else:
                    break
                best, best_dev = cand, dev
        else:
            lo, hi = 0.0, MIN_REDUCTION
            for _ in range(4):
                mid = 0.5 * (lo + hi)
                cand, dev = _accept(_decimate(raw_clean, mid), params, reference)
                if within(cand, dev):
                    best, best_dev, lo = cand, dev, mid
                else:
                    hi = mid
            # manifold3d collapses only edges whose removal keeps the surface within its
            # tolerance: slower to reduce, but it may go further where quadrics stop.
            cand = _manifold_simplify(raw_clean, params.max_error_mm)
            dev = _deviation(cand, params, reference)
            if within(cand, dev) and (best is None or cand.n_faces < best.n_faces):
                best, best_dev, method = cand, dev, "manifold3d.simplify"
    if best is None:
        best = raw_clean
        best_dev = _deviation(best, params, reference)
        method = "none"
        warnings.append("no decimation stayed a closed 2-manifold; the undecimated surface is kept")
    if best_dev["hausdorff_mm"] > params.max_error_mm and params.target_faces is None:
        warnings.append(f"deviation {best_dev['hausdorff_mm']:.3f} mm exceeds the bound {params.max_error_mm} mm")
    reduction = 1.0 - best.n_faces / max(n_raw, 1)
    if params.target_faces is None and reduction < MIN_REDUCTION:
        warnings.append(f"only {100 * reduction:.1f}% reduction within {params.max_error_mm} mm")
    if not is_closed_manifold(best):
        raise ProcessingError(None, "repaired mesh is not a closed 2-manifold")
    man = to_manifold(best)
    tm = trimesh.Trimesh(best.vertices, best.faces, process=False)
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
        "components": int(face_components(best.faces, len(best.vertices))[0]),
        "genus": int(man.genus()),
        "euler_characteristic": int(tm.euler_number),
        "volume_mm3": float(tm.volume),
        "surface_area_mm2": float(tm.area),
        "repair": repair_stats,
        "warnings": warnings,
    }
    return best, report
