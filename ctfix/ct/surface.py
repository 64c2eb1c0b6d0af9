"""Marching cubes on the mask's bounding box, in patient millimetres.

The mask decides what is bone and so the surface's topology: marching cubes runs on the
binary mask, which puts every vertex on a grid edge between a bone voxel and a
non-bone voxel. The HU values then decide where along that edge the surface lies:
each vertex slides to where the HU profile through the edge's two voxels and their
outer neighbours crosses the iso-level. With ``iso_hu="half_max"`` that level is the
local half maximum, halfway between the bone and the soft tissue on that line, where a
blurred edge crosses its true position (a dim trabecular edge gets a low level, a bright
cortex a high one, never below the threshold); a fixed 226 HU threshold sits on the tissue side of the edge and
inflates the bone by a large fraction of the point-spread width. Vertices move at most
0.45 voxel beyond their edge; where two of them would still meet (a voxel exactly at
the iso-level puts several crossings on its centre; vertices of two edges on one grid
line can reach each other across a one-voxel gap), the vertices of the collapsed faces
go back to their edge midpoints, so the mesh stays a 2-manifold with the mask's
topology: thin bone that is dimmer than the iso-level is kept, not perforated. Faces
that refinement or smoothing made cross other faces (a fold through the surface flips
the distance's sign) likewise get their vertices back at the edge midpoints, where
marching cubes' surface crosses nowhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from skimage.measure import marching_cubes

from ctfix.errors import ProcessingError
from ctfix.mesh import Mesh, face_normals
from ctfix.mesh.intersect import self_intersecting_pairs
from ctfix.mesh.smoothing import taubin_smooth
from ctfix.mesh.topology import nondegenerate_faces, signed_volume
from ctfix.volume import Mask, PackedMask, Volume

PAD_VOXELS = 2
SLAB_PLANES = 12  # marching cubes runs on slabs this thick: a float copy of a slab, not the volume


@dataclass(frozen=True)
class SurfaceParams:
    """Surface extraction parameters.

    Attributes
    ----------
    iso_hu : float or str
        ``"half_max"`` (default: the local half maximum of each edge's HU profile,
        never below the segmentation threshold), ``"mask"`` (vertices left at grid-edge
        midpoints, no HU refinement), or one iso-level in HU.
    smoothing : str
        ``"taubin"`` (default; volume-preserving lambda/mu smoothing, which removes the
        noise that would otherwise cap decimation) or ``"none"``.
    smoothing_iterations : int
        Taubin lambda/mu pairs.
    """

    iso_hu: float | str = "half_max"
    smoothing: str = "taubin"
    smoothing_iterations: int = 10


MAX_SHIFT_VOXELS = 0.45
SMOOTHING = ("taubin", "none")


@njit(cache=True)
def _hu_along(hu, z, y, x, axis, k, outside):
    """HU at the voxel ``k`` steps from (z, y, x) along ``axis``; ``outside`` off the grid."""
    if axis == 0:
        z += k
    elif axis == 1:
        y += k
    else:
        x += k
    if 0 <= z < hu.shape[0] and 0 <= y < hu.shape[1] and 0 <= x < hu.shape[2]:
        return float(hu[z, y, x])
    return outside


@njit(cache=True)
def _crossing(h0, h1, iso):
    """Fraction of the way from h0 to h1 where the linear profile crosses ``iso``."""
    den = h0 - h1
    return (h0 - iso) / den if abs(den) > 1e-6 else 0.5


@njit(cache=True, inline="always")
def _mask_bit(bits, nz, ny, nx, z, y, x):
    """Voxel (z, y, x) of a packbits-packed [z, y, x] mask; False off the grid."""
    if not (0 <= z < nz and 0 <= y < ny and 0 <= x < nx):
        return False
    k = (z * ny + y) * nx + x
    return (bits[k >> 3] >> (7 - (k & 7))) & 1 == 1


@njit(cache=True)
def _refine_kernel(verts_zyx, hu, bits, offset_zyx, fixed_iso, floor_hu, outside_hu, out, levels):
    nz, ny, nx = hu.shape
    for n in range(verts_zyx.shape[0]):
        axis = 0
        for c in range(3):
            if abs(verts_zyx[n, c] - np.rint(verts_zyx[n, c])) > 0.25:
                axis = c
        z = int(np.rint(verts_zyx[n, 0])) + offset_zyx[0]
        y = int(np.rint(verts_zyx[n, 1])) + offset_zyx[1]
        x = int(np.rint(verts_zyx[n, 2])) + offset_zyx[2]
        low = int(np.floor(verts_zyx[n, axis])) + offset_zyx[axis]
        if axis == 0:
            z = low
        elif axis == 1:
            y = low
        else:
            x = low
        # a is the edge's bone voxel, d the step from it to the tissue voxel b.
        inside = _mask_bit(bits, nz, ny, nx, z, y, x)
        d = 1
        if not inside:
            d = -1
            if axis == 0:
                z += 1
            elif axis == 1:
                y += 1
            else:
                x += 1
        h_in2 = _hu_along(hu, z, y, x, axis, -2 * d, outside_hu)
        h_in = _hu_along(hu, z, y, x, axis, -d, outside_hu)
        ha = _hu_along(hu, z, y, x, axis, 0, outside_hu)
        hb = _hu_along(hu, z, y, x, axis, d, outside_hu)
        h_out = _hu_along(hu, z, y, x, axis, 2 * d, outside_hu)
        if np.isnan(fixed_iso):
            iso = max(0.5 * (max(max(ha, h_in), h_in2) + min(hb, h_out)), floor_hu)
        else:
            iso = fixed_iso
        if ha >= iso and hb < iso:
            t = _crossing(ha, hb, iso)
        elif ha < iso and h_in >= iso:
            t = -1.0 + _crossing(h_in, ha, iso)
        elif ha >= iso and hb >= iso and h_out < iso:
            t = 1.0 + _crossing(hb, h_out, iso)
        elif ha < iso:
            t = -MAX_SHIFT_VOXELS
        else:
            t = 1.0 + MAX_SHIFT_VOXELS
        t = min(max(t, -MAX_SHIFT_VOXELS), 1.0 + MAX_SHIFT_VOXELS)
        out[n, 0] = z - offset_zyx[0]
        out[n, 1] = y - offset_zyx[1]
        out[n, 2] = x - offset_zyx[2]
        out[n, axis] += t * d
        levels[n] = iso


def refine_vertices(
    verts_zyx: np.ndarray,
    hu: np.ndarray,
    mask: np.ndarray | PackedMask,
    iso: float | None,
    floor_hu: float = -np.inf,
    offset_zyx=(0, 0, 0),
    outside_hu: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Move binary marching-cubes vertices to the HU iso-crossing along their grid edge.

    Parameters
    ----------
    verts_zyx : numpy.ndarray
        (N, 3) vertices of marching cubes on ``mask`` at level 0.5: each lies halfway
        along a grid edge between an inside voxel ``a`` and an outside voxel ``b``.
    hu : numpy.ndarray
        HU on the same grid as ``mask``.
    mask : numpy.ndarray or PackedMask
        bool grid (or its bits); voxels off the grid count as outside.
    iso : float or None
        Iso-level in HU; ``None`` for the local half maximum: halfway between the
        brighter of the two bone-side samples and the darker of the two tissue-side
        samples of each vertex's edge line.
    floor_hu : float
        Lowest level the local half maximum may take (the segmentation threshold).
    offset_zyx : sequence of int
        Grid index of the vertices' coordinate origin (a cropped, padded box's corner).
    outside_hu : float, optional
        HU read off the grid; default the grid's minimum.

    Returns
    -------
    vertices : numpy.ndarray
        (N, 3) refined vertices ``a + t (b - a)`` with ``t`` in [-0.45, 1.45]: the crossing
        on segment a-b, else on (a - d)-a if ``a`` is dimmer than ``iso``, else on
        b-(b + d) if ``b`` is brighter, else the nearest bound.
    levels : numpy.ndarray
        (N,) iso-level used at each vertex.
    """
    verts_zyx = np.ascontiguousarray(verts_zyx, dtype=np.float64)
    out = np.empty_like(verts_zyx)
    levels = np.empty(len(verts_zyx))
    outside = float(hu.min()) if outside_hu is None else float(outside_hu)
    bits = mask.bits if isinstance(mask, PackedMask) else np.packbits(mask)
    _refine_kernel(
        verts_zyx,
        hu,
        bits,
        np.asarray(offset_zyx, np.int64),
        np.nan if iso is None else float(iso),
        float(floor_hu),
        outside,
        out,
        levels,
    )
    return out, levels


def _uncollapse(
    refined: np.ndarray, midpoints: np.ndarray, faces: np.ndarray, turned_over: bool = False, passes: int = 3
) -> np.ndarray:
    """Send the vertices of faces that refinement collapsed to zero area (and, with
    ``turned_over``, of faces it turned over) back to their grid-edge midpoints, where
    marching cubes put them: distinct, a valid surface.

    Turned-over faces fold the surface through itself, and a fold flips the sign of the
    distance near it: unsmoothed, head_ct's cortical mesh had 15,453 crossing pairs (by
    Open3D's count) from 10,958 turned-over faces; :func:`uncross_faces` then sends back the
    vertices of the faces that still cross.
    """
    n_mid = face_normals(midpoints, faces) if turned_over else None
    for _ in range(passes):
        good = nondegenerate_faces(refined, faces)
        if turned_over:
            good &= np.einsum("ij,ij->i", face_normals(refined, faces), n_mid) > 0
        if good.all():
            break
        moved = np.unique(faces[~good])
        refined[moved] = midpoints[moved]
    return refined


def uncross_faces(vertices: np.ndarray, fallback: np.ndarray, faces: np.ndarray, passes: int = 10) -> int:
    """Send the vertices of faces that cross other faces back to ``fallback`` (in place)
    until no face crosses another; returns the crossing pairs left (0 unless ``passes``
    ran out).

    ``fallback`` must be crossing-free on the same faces (marching cubes' midpoints are):
    a pair all of whose vertices are back there cannot cross, so every pass sends back at
    least one more vertex. After the first pass only faces next to the vertices just
    moved are checked: a new crossing needs a face that moved.
    """
    among = None
    for _ in range(passes):
        pairs = self_intersecting_pairs(vertices, faces, among)
        if len(pairs) == 0:
            return 0
        moved = np.zeros(len(vertices), np.bool_)
        moved[faces[pairs.ravel()].ravel()] = True
        vertices[moved] = fallback[moved]
        among = moved[faces].any(axis=1)
    return len(self_intersecting_pairs(vertices, faces, among))


def _box_planes(mask: np.ndarray | PackedMask, box: tuple, z0: int, z1: int) -> np.ndarray:
    """bool planes ``z0 .. z1 - 1`` of the mask cropped to ``box``."""
    zs = slice(box[0].start + z0, box[0].start + min(z1, box[0].stop - box[0].start))
    if isinstance(mask, PackedMask):
        return mask.planes(zs.start, zs.stop)[:, box[1], box[2]]
    return mask[zs, box[1], box[2]]


def marching_cubes_binary(
    mask: np.ndarray | PackedMask, pad: int = 0, box: tuple | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a bool ``[z, y, x]`` array at 0.5, slab by slab.

    Consecutive slabs share one plane; the vertices on it lie on grid-edge midpoints, so
    both slabs produce them at identical coordinates and they are merged exactly. Only a
    slab at a time is converted to float32 (and padded), so no copy of the whole mask is made.

    Parameters
    ----------
    mask : numpy.ndarray or PackedMask
        bool ``[z, y, x]`` (or its bits: then only a slab at a time is unpacked).
    pad : int
        Planes of background added on every side, so the surface closes at the border.
    box : tuple of slice, optional
        Crop of ``mask`` to run on (default: all of it); coordinates are the crop's.

    Returns
    -------
    vertices : numpy.ndarray
        (N, 3) in voxel ``(z, y, x)`` coordinates of the padded array.
    faces : numpy.ndarray
        (M, 3) int32 (int64 past 2^31 vertices), oriented with the mask's inside on the
        back side.
    """
    shape = mask.shape
    box = box or tuple(slice(0, n) for n in shape)
    box_shape = [s.stop - s.start for s in box]
    nz, ny, nx = (n + 2 * pad for n in box_shape)
    verts, faces, offset = [], [], 0
    for z0 in range(0, nz - 1, SLAB_PLANES):
        z1 = min(z0 + SLAB_PLANES, nz - 1) + 1
        lo, hi = max(z0 - pad, 0), min(max(z1 - pad, 0), box_shape[0])
        if hi <= lo:
            continue
        src = _box_planes(mask, box, lo, hi)
        if not src.any():
            continue
        slab = np.zeros((z1 - z0, ny, nx), np.float32)
        dst0 = max(pad - z0, 0)
        slab[dst0 : dst0 + len(src), pad : pad + box_shape[1], pad : pad + box_shape[2]] = src
        if slab.all():
            continue
        v, f, _, _ = marching_cubes(slab, level=0.5, allow_degenerate=False)
        v[:, 0] += z0
        verts.append(v)
        faces.append((f + offset).astype(np.int32 if offset + len(v) < 2**31 else np.int64))
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    # One concatenation at a time, each list freed before the next: this is the stage's peak.
    verts = np.concatenate(verts)
    _, first, inverse = np.unique(_half_voxel_keys(verts, ny, nx), return_index=True, return_inverse=True)
    verts = verts[first].astype(np.float64)
    del first
    faces = np.concatenate(faces)
    return verts, np.take(inverse.ravel().astype(faces.dtype), faces)


@njit(cache=True)
def _half_voxel_keys(verts, ny, nx):
    # Vertices sit at half-voxel multiples: an exact integer key per position.
    keys = np.empty(verts.shape[0], np.int64)
    for n in range(verts.shape[0]):
        z = np.int64(np.rint(2.0 * verts[n, 0]))
        y = np.int64(np.rint(2.0 * verts[n, 1]))
        x = np.int64(np.rint(2.0 * verts[n, 2]))
        keys[n] = (z * (2 * ny + 1) + y) * (2 * nx + 1) + x
    return keys


def _bounding_box(mask: PackedMask, planes: int = 32) -> tuple[slice, ...] | None:
    """Tight [z, y, x] slices around the mask's True voxels, or None when it has none."""
    nz, ny, nx = mask.shape
    any_z, any_y, any_x = np.zeros(nz, bool), np.zeros(ny, bool), np.zeros(nx, bool)
    for z0 in range(0, nz, planes):
        block = mask.planes(z0, min(z0 + planes, nz))
        any_z[z0 : z0 + len(block)] = block.any(axis=(1, 2))
        any_y |= block.any(axis=(0, 2))
        any_x |= block.any(axis=(0, 1))
    if not any_z.any():
        return None
    return tuple(slice(int(i[0]), int(i[-1]) + 1) for i in map(np.flatnonzero, (any_z, any_y, any_x)))


def extract_surface(
    volume: Volume, mask: Mask | PackedMask, params: SurfaceParams = SurfaceParams(), hu_floor: float = 226.0
) -> tuple[Mesh, dict]:
    """Marching cubes over the mask's padded bounding box, vertices in LPS mm.

    Parameters
    ----------
    volume : Volume
        The CT the mask came from (same grid).
    mask : Mask or PackedMask
        Bone mask (packed, it is never unpacked whole).
    params : SurfaceParams
        Iso-level and smoothing.
    hu_floor : float
        Lowest level ``half_max`` may take (the segmentation's lower threshold).

    Returns
    -------
    mesh : Mesh
        Closed surface with outward normals.
    stats : dict
        ``iso_hu`` (median level over the vertices), ``faces``, ``vertices``, ``box_ijk``.

    Raises
    ------
    ProcessingError
        Empty mask, or a grid mismatch between volume and mask.
    """
    packed = mask if isinstance(mask, PackedMask) else PackedMask.pack(mask)
    if packed.shape != volume.hu.shape or not np.allclose(packed.affine, volume.affine, atol=1e-6):
        raise ProcessingError(volume.meta.get("source"), "mask grid differs from the volume grid")
    box = _bounding_box(packed)
    if box is None:
        raise ProcessingError(volume.meta.get("source"), "mask is empty")
    # Marching cubes on the box (padded slab by slab, so the surface closes where bone
    # meets the grid edge); refinement reads the whole grid, off-grid voxels at the minimum HU.
    verts_zyx, faces = marching_cubes_binary(packed, PAD_VOXELS, box)
    offset_zyx = np.array([s.start for s in box]) - PAD_VOXELS
    if params.smoothing not in SMOOTHING:
        raise ValueError(f"smoothing must be one of {', '.join(SMOOTHING)}, not {params.smoothing!r}")

    def to_lps(zyx):
        return volume.index_to_lps(zyx[:, ::-1] + offset_zyx[::-1])

    iso, crossing = None, 0
    midpoints = verts_zyx
    if params.iso_hu != "mask":
        fixed = None if params.iso_hu == "half_max" else float(params.iso_hu)
        refined, levels = refine_vertices(verts_zyx, volume.hu, packed, fixed, hu_floor, offset_zyx)
        iso = float(np.median(levels))
        del levels
        verts_zyx = _uncollapse(refined, midpoints, faces, turned_over=params.smoothing == "none")
        if params.smoothing == "none":
            crossing = uncross_faces(verts_zyx, midpoints, faces)
    # No vertex merging: marching cubes already shares vertices, and refinement keeps them apart.
    verts_lps = to_lps(verts_zyx)
    del verts_zyx
    if signed_volume(verts_lps, faces) < 0:
        faces = np.ascontiguousarray(faces[:, ::-1])
    if params.smoothing == "taubin":
        # Smoothing irons out most of refinement's folds (head_ct: 59,180 crossing pairs
        # before, 21 after); the rest go back to the midpoints, not to the folded mesh.
        verts_lps = taubin_smooth(verts_lps, faces, params.smoothing_iterations)
        crossing = uncross_faces(verts_lps, to_lps(midpoints), faces)
    del midpoints
    stats = {
        "iso_hu": iso,
        "faces": int(len(faces)),
        "vertices": int(len(verts_lps)),
        "crossing_pairs": crossing,
        "box_ijk": [[s.start for s in box[::-1]], [s.stop for s in box[::-1]]],
    }
    return Mesh(verts_lps, faces), stats
