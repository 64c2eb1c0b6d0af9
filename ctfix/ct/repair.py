"""Decimation under a measured error bound, and repair to a watertight 2-manifold.

Quadric decimation (fast-simplification) can leave non-manifold edges, slits or crossing
faces, so the input's faces around each such defect are kept undecimated and the rest is
decimated again (:func:`decimate_within`), and every result is re-verified with manifold3d;
a result that is not a closed 2-manifold is never accepted. When no decimation level both
meets the bound and stays manifold, manifold3d's own tolerance-bounded simplification is
the fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ctfix.ct.deviation import Deviation, DistanceField, reference_points, sampled_distances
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
    unpaired_half_edges,
)

MIN_REDUCTION = 0.9
MIN_DECIMATE_FACES = 200  # smaller components are kept whole
MIN_COMPONENT_FACES = 20  # no component is decimated below this
FREEZE_ROUNDS = 5  # decimations per level at most, each keeping more faces around defects
FIRST_LEVELS = (MIN_REDUCTION, 0.75, 0.5, 0.25)  # reductions tried until one holds the bound
FREEZE_LIMIT = 0.5  # a level that would keep more of its input undecimated has failed
FREEZE_EDGES = 2.0  # faces are frozen this many median edge lengths around a defect
TARGET_TRIES, TARGET_GROWTH = 4, 1.5  # a target that fails is retried keeping 1.5x the faces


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


def _merge_coincident(pieces_v: list, pieces_f: list) -> Mesh:
    """Concatenate meshes and merge their vertices of equal coordinates: the pieces' frozen
    borders, which decimation left exactly where they were."""
    offsets = np.cumsum([0] + [len(v) for v in pieces_v[:-1]])
    vertices, inverse = np.unique(np.vstack(pieces_v), axis=0, return_inverse=True)
    faces = inverse.ravel()[np.vstack([np.asarray(f) + o for f, o in zip(pieces_f, offsets)])]
    return Mesh(vertices, faces)


def _simplify(vertices: np.ndarray, faces: np.ndarray, target: int, block_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation of one component to about ``target`` faces, its border kept.

    fast-simplification holds ~300 bytes per face, several times the mesh itself. A
    component above ``block_faces`` is decimated in slabs of at most that many faces
    along its longest axis, each with its cut border frozen so neighbouring slabs still
    meet vertex for vertex; a second pass over slabs shifted by half a slab decimates the
    strips left along the first cuts. A closed component has no border: freezing it
    changes nothing there (the same output, bit for bit).
    """
    if len(faces) <= block_faces:
        return fast_simplification.simplify(vertices, faces, target_count=target, preserve_border=True)
    for shift in (0.0, 0.5):
        axis = int(np.argmax(np.ptp(vertices, axis=0)))
        centre = vertices[faces, axis].mean(axis=1)
        n_blocks = int(np.ceil(len(faces) / block_faces))
        cuts = np.quantile(centre, (np.arange(1, n_blocks) - shift) / n_blocks) if n_blocks > 1 else []
        block = np.searchsorted(np.asarray(cuts), centre)
        del centre
        keep_ratio = min(1.0, target / len(faces))
        pieces_v, pieces_f = [], []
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
            pieces_f.append(sub_f)
        merged = _merge_coincident(pieces_v, pieces_f)
        vertices, faces = merged.vertices, merged.faces
        if len(faces) <= 1.02 * target:
            break  # the strips along the cuts are negligible already
    return vertices, faces


def decimate(mesh: Mesh, reduction: float, block_faces: int, frozen: np.ndarray | None = None) -> Mesh:
    """Quadric decimation of each component by ``reduction``; small ones are kept whole.

    Decimating the whole mesh at once would collapse small components (a styloid, a
    sesamoid) to nothing, which the Hausdorff bound then rejects at every level. Faces
    marked ``frozen`` ((M,) bool) are kept as they are; the rest is decimated with its
    border to them fixed, so the two meet vertex for vertex.
    """
    if frozen is not None and frozen.any():
        rest = decimate(drop_unreferenced(mesh.vertices, mesh.faces[~frozen]), reduction, block_faces)
        kept = drop_unreferenced(mesh.vertices, mesh.faces[frozen])
        return _merge_coincident([rest.vertices, kept.vertices], [rest.faces, kept.faces])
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


def defect_vertices(mesh: Mesh) -> np.ndarray:
    """Vertices of the defects that bar a mesh from being a closed 2-manifold without
    crossing faces: the ends of every half-edge that does not pair
    (:func:`~ctfix.mesh.topology.unpaired_half_edges`) and the corners of every face that
    crosses another (:func:`~ctfix.mesh.intersect.self_intersecting_pairs`).

    Returns
    -------
    numpy.ndarray
        Sorted unique vertex indices; empty when there is no such defect.
    """
    faces = np.ascontiguousarray(mesh.faces, np.int64)
    unpaired = unpaired_half_edges(faces, len(mesh.vertices)).reshape(-1, 3)
    ends = np.concatenate([faces[unpaired], faces[np.roll(unpaired, 1, axis=1)]])
    crossing = faces[self_intersecting_pairs(mesh.vertices, faces).ravel()].ravel()
    return np.unique(np.concatenate([ends, crossing]))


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

    def distances(self, candidate: Mesh) -> Deviation:
        if self.field is None:
            self.field = DistanceField(self.mesh)
            self.samples = reference_points(self.mesh, self.n_samples)
        return sampled_distances(
            candidate, self.mesh, self.n_samples, reference_field=self.field, reference_samples=self.samples
        )

    def deviation(self, candidate: Mesh) -> dict:
        return self.distances(candidate).summary()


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


def decimate_within(
    mesh: Mesh, reduction: float, reference: SurfaceReference, block_faces: int, max_error_mm: float | None
) -> tuple[Mesh | None, dict | None]:
    """:func:`decimate`, again and again with more of the input's faces kept, until the result
    has no defect (:func:`defect_vertices`) and no sample deviates from ``reference`` by more
    than ``max_error_mm`` (``None``: no bound).

    Edge collapse by quadrics does not check the link condition: where two sheets of thin
    bone come within an edge of each other it can pinch them into an edge of four faces,
    tear a slit or fold a face through another; and where it collapses a thin plate or a
    small tunnel it breaks the bound there, not everywhere. So the k-th round freezes the
    input's faces that touch a vertex within ``2 k`` median edge lengths
    (:data:`FREEZE_EDGES`) of a defect, or within that plus its distance of a sample beyond
    the bound (up to 8 times that radius, until some face is frozen anew; else the defect
    is the input's own): the surface there stays as it was and the rest is decimated again.
    Collapses beside a frozen patch can make a new defect, which the next round freezes in
    turn.

    Returns
    -------
    mesh : Mesh or None
        The decimated mesh, tidied, a closed 2-manifold without crossing faces; ``None``
        when :data:`FREEZE_ROUNDS` ran out, more than :data:`FREEZE_LIMIT` of the input
        would be frozen, a defect lies where the input is frozen (its own), or manifold3d
        refused a mesh with no defect found here.
    deviation : dict or None
        Its deviation to ``reference`` (:meth:`~ctfix.ct.deviation.Deviation.summary`).
    """
    frozen = np.zeros(mesh.n_faces, bool)
    edges = mesh.vertices[mesh.faces[:, [1, 2, 0]]] - mesh.vertices[mesh.faces]
    median_edge = float(np.median(np.linalg.norm(edges, axis=2)))
    del edges
    tree = None
    for round_ in range(1, FREEZE_ROUNDS + 1):
        candidate = tidy_decimated(decimate(mesh, reduction, block_faces, frozen))
        if candidate.n_faces == 0:
            return None, None
        bad = defect_vertices(candidate)
        far, depth = np.zeros((0, 3)), np.zeros(0)
        if len(bad) == 0 or max_error_mm is not None:  # without a bound, only an answer is measured
            distances = reference.distances(candidate)
            far, depth = distances.points_beyond(np.inf if max_error_mm is None else max_error_mm)
        if len(bad) == 0 and len(far) == 0:
            # No unpaired half-edge and no crossing: manifold3d's check is what remains.
            return (candidate, distances.summary()) if is_closed_manifold(candidate) else (None, None)
        points, depth = np.vstack([candidate.vertices[bad], far]), np.concatenate([np.zeros(len(bad)), depth])
        if tree is None:
            tree = cKDTree(mesh.vertices)
        scale = FREEZE_EDGES * round_
        # The faces at each point's nearest vertex are frozen below whatever else is: when
        # they alone pass the limit (a level off nearly everywhere), the ball queries,
        # seconds for the hundred thousand points of such a level, would change nothing.
        gap, nearest = tree.query(points, workers=-1)
        hit = np.zeros(len(mesh.vertices), bool)
        hit[nearest[gap <= scale * median_edge + depth]] = True
        if (frozen | hit[mesh.faces].any(axis=1)).sum() > FREEZE_LIMIT * mesh.n_faces:
            break
        for _ in range(4):
            near = np.zeros(len(mesh.vertices), bool)
            balls = tree.query_ball_point(points, scale * median_edge + depth, workers=-1)
            near[np.concatenate(balls).astype(np.int64)] = True
            grown = frozen | near[mesh.faces].any(axis=1)
            if grown.sum() > frozen.sum():
                break
            scale *= 2.0
        else:
            break  # nothing left to freeze near them: the input's own defects
        frozen = grown
        if frozen.sum() > FREEZE_LIMIT * mesh.n_faces:
            break
    return None, None


def decimate_and_repair(
    raw: Mesh, params: RepairParams = RepairParams(), marching_cubes: bool = False
) -> tuple[Mesh, dict]:
    """Decimate ``raw`` and return a verified closed 2-manifold with measured error.

    Without ``target_faces``, the mesh is decimated to 10 % of its faces, or where that
    cannot hold ``max_error_mm`` to the first of :data:`FIRST_LEVELS` that can, each level
    repaired where it broke (:func:`decimate_within`); then it is reduced further from
    there while the symmetric Hausdorff distance to ``raw`` stays within the bound. When
    no level holds, manifold3d's tolerance-bounded simplification is tried. A result
    short of 90 % fewer faces carries a warning with the reduction reached. With
    ``target_faces``, a decimation to that count that cannot be repaired is tried again
    keeping 1.5 times as many faces (:data:`TARGET_TRIES` tries in all), with a warning.
    Components too small to decimate are kept whole.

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
        # A target whose decimation the rounds cannot repair is retried keeping more
        # faces, as the bound's levels are, rather than left undecimated.
        keep = min(1.0, params.target_faces / n_raw)
        for tries in range(1, TARGET_TRIES + 1):
            best, best_dev = decimate_within(raw_clean, 1.0 - keep, reference, params.block_faces, None)
            if best is not None or tries == TARGET_TRIES or TARGET_GROWTH * keep >= 1.0:
                break
            keep *= TARGET_GROWTH
        if best is not None and keep > params.target_faces / n_raw:
            warnings.append(
                f"decimation to {params.target_faces} faces could not be repaired; "
                f"{best.n_faces} faces from one to {round(keep * n_raw)} instead"
            )
        if best is not None and best_dev["hausdorff_mm"] > params.max_error_mm:
            warnings.append(
                f"decimation to {params.target_faces} faces deviates "
                f"{best_dev['hausdorff_mm']:.3f} mm from the raw surface "
                f"(bound {params.max_error_mm} mm)"
            )
    else:

        def level(mesh, reduction):
            return decimate_within(mesh, reduction, reference, params.block_faces, params.max_error_mm)

        # The first level that holds the bound, from 90 % fewer faces down; then on from it
        # (cheap; the error is always measured against raw): by 75 % while the error is
        # under half the bound, else by 50 %, a 75 % step that fails or saves under a
        # tenth retried at 50 % first.
        for reduction in FIRST_LEVELS:
            best, best_dev = level(raw_clean, reduction)
            if best is not None:
                break
        while best is not None and best.n_faces > 2 * MIN_DECIMATE_FACES:
            steps = (0.75, 0.5) if best_dev["hausdorff_mm"] < 0.5 * params.max_error_mm else (0.5,)
            for step in steps:
                cand, dev = level(best, step)
                if cand is not None and cand.n_faces < 0.9 * best.n_faces:
                    break
            else:
                break
            best, best_dev = cand, dev
        if best is None:
            # manifold3d collapses only edges whose removal keeps the surface within its
            # tolerance: slower to reduce, and it keeps the topology.
            cand, dev = accept_candidate(_manifold_simplify(raw_clean, params.max_error_mm), reference)
            if cand is not None and dev["hausdorff_mm"] <= params.max_error_mm:
                best, best_dev, method = cand, dev, "manifold3d.simplify"
    n_crossing = 0  # every candidate was checked for crossings (decimate_within, accept_candidate)
    if best is None:
        best = raw_clean
        best_dev = reference.deviation(best)
        method = "none"
        within = f"within {params.max_error_mm} mm" if params.target_faces is None else "at any face count tried"
        warnings.append(
            f"no decimation stayed a closed 2-manifold without crossing faces {within}; the undecimated surface is kept"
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
