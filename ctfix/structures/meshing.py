"""One closed, outward-facing mesh per structure, faithful to thin and large structures alike.

1. Marching cubes on the binary mask, just below the half level: every vertex lies on a
   grid edge between an inside and an outside voxel centre. (At exactly 0.5 binary data
   make ties in Lewiner's ambiguity tests; skimage then puts vertices inside cubes and the
   surface can come out open. Just below 0.5 it is always a closed 2-manifold whose
   inside is 18-connected: voxels sharing an edge stay joined, voxels sharing only a
   corner are apart.)
2. Constrained Taubin smoothing: each lambda/mu step moves a vertex only along its own grid
   edge, kept within ``edge_margin`` of the two voxel centres. The surface always
   separates the inside voxel centres from the outside ones, so it keeps the mask's
   topology: a nerve two voxels across cannot vanish or break into pieces, and no vertex
   moves more than half an edge from the raw (midpoint) surface.
3. Volume matching: smoothing a tube a few voxels across still shrinks it (its
   cross-section is high-frequency on the mesh), and the midpoint surface already cuts
   its corners. Each vertex moves back out along its edge in proportion to the local
   shrinkage (smoothing's displacement averaged over a few rings), one factor for the
   whole structure, until the enclosed volume is the mask's voxel volume: an unbiased
   estimate of the true volume.
4. Faces that the moves made degenerate or crossing get their vertices back at the edge
   midpoints (marching cubes' own surface, which crosses nowhere) until none are left.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage
from skimage.measure import marching_cubes

from ctfix.ct.deviation import surface_deviation
from ctfix.errors import ProcessingError
from ctfix.mesh import Mesh
from ctfix.mesh.intersect import self_intersecting_pairs
from ctfix.mesh.topology import face_components, is_closed_manifold, nondegenerate_faces, signed_volume
from ctfix.structures.model import Structure

LEVEL = 0.5 - 1e-3
SLAB_PLANES = 32  # marching cubes runs on float32 slabs this thick, not on the whole crop
PAD_VOXELS = 1
SHRINK_RINGS = 10
MAX_RESTORE_SCALE = 8.0
CONNECTIVITY_18 = ndimage.generate_binary_structure(3, 2)


@dataclass(frozen=True)
class MeshParams:
    """Structure meshing parameters.

    Attributes
    ----------
    smoothing_iterations : int
        Constrained lambda/mu pairs (0: the raw midpoint surface, still volume matched).
    lamb, mu : float
        Taubin's step factors, ``0 < lamb < -mu``.
    edge_margin : float
        Vertices stay within ``[edge_margin, 1 - edge_margin]`` of the way from their
        inside voxel centre to the outside one (keeps them distinct).
    match_volume : bool
        Shift the smoothed surface along the grid edges until it encloses the mask's volume.
    max_error_mm : float or None
        Decimate (:func:`ctfix.ct.repair.decimate_and_repair`) within this Hausdorff
        distance of the smoothed surface; ``None`` (default) keeps every face.
    n_samples : int
        Surface samples per side for the distance to the raw surface.
    """

    smoothing_iterations: int = 20
    lamb: float = 0.5
    mu: float = -0.53
    edge_margin: float = 0.05
    match_volume: bool = True
    max_error_mm: float | None = None
    n_samples: int = 20_000


@njit(cache=True)
def _edge_keys(verts, z_offset, ny, nx):
    """Grid edge of each marching-cubes vertex: its lower end (z, y, x), axis, and a key."""
    n = verts.shape[0]
    lower = np.empty((n, 3), np.int64)
    axis = np.empty(n, np.int64)
    keys = np.empty(n, np.int64)
    for v in range(n):
        best, ax = 1.0, 0
        for c in range(3):
            frac = abs(verts[v, c] - np.floor(verts[v, c]) - 0.5)
            if frac < best:
                best, ax = frac, c
        for c in range(3):
            lower[v, c] = np.int64(np.floor(verts[v, c])) if c == ax else np.int64(np.rint(verts[v, c]))
        lower[v, 0] += z_offset
        axis[v] = ax
        keys[v] = ((lower[v, 0] * ny + lower[v, 1]) * nx + lower[v, 2]) * 3 + ax
    return lower, axis, keys


def grid_edge_surface(mask_zyx: np.ndarray, pad: int = PAD_VOXELS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marching cubes of a bool mask as grid edges: inside and outside voxel of each vertex.

    Parameters
    ----------
    mask_zyx : numpy.ndarray
        bool ``[z, y, x]``.
    pad : int
        Background planes added on every side (the surface closes at the border).

    Returns
    -------
    inside_zyx, outside_zyx : numpy.ndarray
        (N, 3) int64 voxel indices of ``mask_zyx`` (off-grid ones included) between which
        each vertex lies.
    faces : numpy.ndarray
        (M, 3) int64, oriented with the inside on the back side in (z, y, x) index space.
    """
    nz, ny, nx = (n + 2 * pad for n in mask_zyx.shape)
    lowers, axes, keys, faces, offset = [], [], [], [], 0
    for z0 in range(0, nz - 1, SLAB_PLANES):
        z1 = min(z0 + SLAB_PLANES, nz - 1) + 1  # consecutive slabs share a plane
        lo, hi = max(z0 - pad, 0), min(max(z1 - pad, 0), mask_zyx.shape[0])
        if hi <= lo or not mask_zyx[lo:hi].any():
            continue
        slab = np.zeros((z1 - z0, ny, nx), np.float32)
        dst = lo + pad - z0
        slab[dst : dst + hi - lo, pad : ny - pad, pad : nx - pad] = mask_zyx[lo:hi]
        v, f, _, _ = marching_cubes(slab, level=LEVEL, allow_degenerate=False)
        lower, axis, key = _edge_keys(v.astype(np.float64), z0, ny, nx)
        lowers.append(lower)
        axes.append(axis)
        keys.append(key)
        faces.append(f.astype(np.int64) + offset)
        offset += len(v)
    if not keys:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    # A vertex on a plane two slabs share is found twice, on the same edge: merge by edge.
    _, first, inverse = np.unique(np.concatenate(keys), return_index=True, return_inverse=True)
    lower = np.concatenate(lowers)[first] - pad
    axis = np.concatenate(axes)[first]
    faces = inverse.ravel()[np.concatenate(faces)]
    upper = lower.copy()
    upper[np.arange(len(upper)), axis] += 1
    in_grid = np.all((lower >= 0) & (lower < mask_zyx.shape), axis=1)
    lower_inside = np.zeros(len(lower), bool)
    lower_inside[in_grid] = mask_zyx[tuple(lower[in_grid].T)]
    inside = np.where(lower_inside[:, None], lower, upper)
    outside = np.where(lower_inside[:, None], upper, lower)
    return inside, outside, np.ascontiguousarray(faces)


@njit(cache=True)
def _constrained_taubin(t, a, e, faces, iterations, lamb, mu, t_min, t_max):
    """Taubin lambda/mu smoothing of ``p = a + t e``, each step projected back onto the
    vertex's edge line and clamped to ``[t_min, t_max]`` (``t`` is updated in place)."""
    n = t.shape[0]
    valence = np.zeros(n)
    for f in range(faces.shape[0]):
        for k in range(3):
            valence[faces[f, k]] += 1.0
    ee = np.empty(n)
    for i in range(n):
        ee[i] = e[i, 0] * e[i, 0] + e[i, 1] * e[i, 1] + e[i, 2] * e[i, 2]
    pos = np.empty((n, 3))
    acc = np.empty((n, 3))
    for _ in range(iterations):
        for step in range(2):
            factor = lamb if step == 0 else mu
            for i in range(n):
                for c in range(3):
                    pos[i, c] = a[i, c] + t[i] * e[i, c]
            acc[:] = 0.0
            # On a closed mesh each neighbour of i follows it in exactly one face.
            for f in range(faces.shape[0]):
                for k in range(3):
                    i, j = faces[f, k], faces[f, (k + 1) % 3]
                    for c in range(3):
                        acc[i, c] += pos[j, c]
            for i in range(n):
                if valence[i] == 0.0:
                    continue
                along = 0.0
                for c in range(3):
                    target = pos[i, c] + factor * (acc[i, c] / valence[i] - pos[i, c])
                    along += (target - a[i, c]) * e[i, c]
                t[i] = min(max(along / ee[i], t_min), t_max)


def _positions(a: np.ndarray, e: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + t[:, None] * e


@njit(cache=True)
def _ring_average(values, faces, iterations):
    """``values`` per vertex averaged over the mesh: each pass takes half a vertex's own
    value and half its neighbours' mean, so ``iterations`` passes reach that many rings."""
    n = values.shape[0]
    out = values.copy()
    valence = np.zeros(n)
    for f in range(faces.shape[0]):
        for k in range(3):
            valence[faces[f, k]] += 1.0
    acc = np.empty(n)
    for _ in range(iterations):
        acc[:] = 0.0
        for f in range(faces.shape[0]):
            for k in range(3):
                acc[faces[f, k]] += out[faces[f, (k + 1) % 3]]
        for i in range(n):
            if valence[i] > 0.0:
                out[i] = 0.5 * out[i] + 0.5 * acc[i] / valence[i]
    return out


def _match_volume(t, a, e, faces, target_mm3, t_min, t_max, weights, bound, steps: int = 60):
    """``t + s * weights`` (clamped) with the ``s`` in ``[-bound, bound]`` whose surface
    encloses ``target_mm3`` (or the bound nearest to it).

    With ``weights >= 0`` each vertex moves only from its inside voxel towards its outside
    one as ``s`` grows, which never decreases the enclosed volume: the volume is monotone
    in ``s`` and bisection finds it.
    """
    lo, hi = -bound, bound
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if signed_volume(_positions(a, e, np.clip(t + mid * weights, t_min, t_max)), faces) < target_mm3:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-9 * bound:
            break
    s = 0.5 * (lo + hi)
    return np.clip(t + s * weights, t_min, t_max), s


def _restore_invalid(t: np.ndarray, a, e, faces, passes: int = 20) -> tuple[int, int]:
    """Send vertices of degenerate or crossing faces back to their edge midpoints (in place),
    until none are left; returns ``(vertices restored, crossing pairs left)``.

    After the first pass only faces next to the vertices just moved are checked: a new
    crossing needs a face that moved.
    """
    restored = np.zeros(len(t), bool)
    among = None
    for _ in range(passes):
        vertices = _positions(a, e, t)
        bad = ~nondegenerate_faces(vertices, faces)
        pairs = self_intersecting_pairs(vertices, faces, among)
        moved = np.zeros(len(t), bool)
        moved[faces[bad].ravel()] = True
        moved[faces[pairs.ravel()].ravel()] = True
        moved &= t != 0.5
        if not moved.any():
            return int(restored.sum()), 0
        t[moved] = 0.5
        restored |= moved
        among = moved[faces].any(axis=1)
    vertices = _positions(a, e, t)
    return int(restored.sum()), len(self_intersecting_pairs(vertices, faces))


def structure_mesh(structure: Structure, params: MeshParams = MeshParams()) -> tuple[Mesh, dict]:
    """Mesh one structure: a closed 2-manifold with outward normals, vertices in LPS mm.

    Parameters
    ----------
    structure : Structure
        Its (cropped) mask and affine.
    params : MeshParams

    Returns
    -------
    mesh : Mesh
    stats : dict
        ``name``, ``label``, ``voxels``, ``mask_volume_mm3``, ``mesh_volume_mm3``,
        ``volume_ratio`` (mesh / mask), ``faces``, ``vertices``, ``components`` (of the
        mesh: ``mask_components``, the mask's 18-connected pieces, plus ``mask_cavities``,
        its enclosed 6-connected background pockets), ``hausdorff_to_raw_mm`` and
        ``mean_to_raw_mm`` (sampled, to the unsmoothed marching-cubes surface),
        ``max_vertex_shift_mm`` (exact, the same bound per vertex), ``volume_restore_scale``
        (the factor on the local shrinkage that restored the volume), ``volume_shift_edges``
        (a uniform remainder, as a fraction of an edge), ``restored_vertices``,
        ``self_intersecting_pairs``, ``watertight``, ``decimation`` (or None), ``seconds``.

    Raises
    ------
    ProcessingError
        An empty mask, or a result that is not a closed 2-manifold.
    """
    t0 = time.perf_counter()
    if not structure.mask.any():
        raise ProcessingError(structure.source, f"structure {structure.name!r} is empty")
    inside, outside, faces = grid_edge_surface(structure.mask)
    affine = structure.affine
    # Vertex n lies at inside_lps_mm[n] + t[n] * edge_lps_mm[n], t in (0, 1): 0.5 is marching cubes' midpoint.
    inside_lps_mm = inside[:, ::-1].astype(np.float64) @ affine[:3, :3].T + affine[:3, 3]
    edge_lps_mm = (outside - inside)[:, ::-1].astype(np.float64) @ affine[:3, :3].T
    t = np.full(len(inside_lps_mm), 0.5)
    raw_vertices = _positions(inside_lps_mm, edge_lps_mm, t)
    if signed_volume(raw_vertices, faces) < 0:  # a mirroring affine turns the index-space winding over
        faces = np.ascontiguousarray(faces[:, ::-1])
    raw = Mesh(raw_vertices, faces)
    t_min, t_max = params.edge_margin, 1.0 - params.edge_margin
    if params.smoothing_iterations > 0:
        _constrained_taubin(
            t, inside_lps_mm, edge_lps_mm, faces, int(params.smoothing_iterations), params.lamb, params.mu, t_min, t_max
        )
    scale = shift = 0.0
    if params.match_volume:
        target = structure.mask_volume_mm3
        # Put back what smoothing took where it took it: a thin branch shrinks, the large
        # body it hangs on does not, so one uniform shift would swell the body and leave the
        # branch thin. The local shrinkage (averaged over a few rings, so the staircase's
        # own ins and outs cancel) is scaled by one factor until the volume is the mask's.
        shrink = np.maximum(-_ring_average(t - 0.5, faces, SHRINK_RINGS), 0.0)
        if shrink.max() > 1e-6:
            t, scale = _match_volume(
                t, inside_lps_mm, edge_lps_mm, faces, target, t_min, t_max, shrink, MAX_RESTORE_SCALE
            )
        # Whatever that could not reach (no smoothing, or a clamped edge), uniformly.
        t, shift = _match_volume(t, inside_lps_mm, edge_lps_mm, faces, target, t_min, t_max, np.ones_like(t), 1.0)
    restored, crossing = _restore_invalid(t, inside_lps_mm, edge_lps_mm, faces)
    mesh = Mesh(_positions(inside_lps_mm, edge_lps_mm, t), faces)
    decimation = None
    if params.max_error_mm is not None:
        from ctfix.ct.repair import RepairParams, decimate_and_repair

        # No debris removal: a one-voxel piece of a nerve is still nerve.
        repair = RepairParams(
            max_error_mm=params.max_error_mm, min_component_faces=0, min_component_mm3=0.0, n_samples=params.n_samples
        )
        mesh, report = decimate_and_repair(mesh, repair)
        crossing = report["self_intersecting_pairs"]
        decimation = {k: report[k] for k in ("method", "faces_raw", "faces", "reduction", "hausdorff_mm", "warnings")}
    watertight = is_closed_manifold(mesh)
    if not watertight:
        raise ProcessingError(structure.source, f"structure {structure.name!r}: the mesh is not a closed 2-manifold")
    deviation = surface_deviation(mesh, raw, params.n_samples)
    n_components = face_components(mesh.faces, len(mesh.vertices))[0]
    mask_components = ndimage.label(structure.mask, CONNECTIVITY_18)[1]
    # Enclosed pockets of background (6-connected, the complement of 18) have their own surface.
    mask_cavities = ndimage.label(np.pad(~structure.mask, 1, constant_values=True))[1] - 1
    stats = {
        "name": structure.name,
        "label": structure.label,
        "voxels": structure.voxels,
        "spacing_mm": structure.spacing_mm.tolist(),
        "mask_volume_mm3": structure.mask_volume_mm3,
        "mesh_volume_mm3": signed_volume(mesh.vertices, mesh.faces),
        "faces": mesh.n_faces,
        "vertices": len(mesh.vertices),
        "components": int(n_components),
        "mask_components": int(mask_components),
        "mask_cavities": int(mask_cavities),
        "hausdorff_to_raw_mm": deviation["hausdorff_mm"],
        "mean_to_raw_mm": deviation["mean_mm"],
        "max_vertex_shift_mm": float(np.max(np.abs(t - 0.5) * np.linalg.norm(edge_lps_mm, axis=1)))
        if decimation is None
        else None,
        "volume_restore_scale": float(scale),
        "volume_shift_edges": float(shift),
        "restored_vertices": restored,
        "self_intersecting_pairs": int(crossing),
        "watertight": bool(watertight),
        "decimation": decimation,
    }
    stats["volume_ratio"] = stats["mesh_volume_mm3"] / stats["mask_volume_mm3"]
    stats["seconds"] = time.perf_counter() - t0
    return mesh, stats
