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
0.45 voxel beyond their edge, so no two of them meet and the mesh stays a 2-manifold
with the mask's topology: thin bone that is dimmer than the iso-level is kept, not
perforated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from ctfix.errors import ProcessingError
from ctfix.mesh import Mesh
from ctfix.volume import Mask, Volume

PAD_VOXELS = 2
SLAB_PLANES = 24  # marching cubes runs on slabs this thick: a float copy of a slab, not the volume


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
        Taubin iterations.
    """

    iso_hu: float | str = "half_max"
    smoothing: str = "taubin"
    smoothing_iterations: int = 10


MAX_SHIFT_VOXELS = 0.45


def _iso_crossing(h0: np.ndarray, h1: np.ndarray, iso: float) -> np.ndarray:
    """Fraction of the way from h0 to h1 where the linear profile crosses ``iso``."""
    den = h0 - h1
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(den) > 1e-6, (h0 - iso) / den, 0.5)


def refine_vertices(verts_zyx: np.ndarray, hu: np.ndarray, mask: np.ndarray, iso: float | None,
                    floor_hu: float = -np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Move binary marching-cubes vertices to the HU iso-crossing along their grid edge.

    Parameters
    ----------
    verts_zyx : numpy.ndarray
        (N, 3) vertices of marching cubes on ``mask`` at level 0.5: each lies halfway
        along a grid edge between an inside voxel ``a`` and an outside voxel ``b``.
    hu : numpy.ndarray
        HU on the same grid as ``mask``.
    mask : numpy.ndarray
        bool grid with at least one False voxel of padding around the bone.
    iso : float or None
        Iso-level in HU; ``None`` for the local half maximum: halfway between the
        brighter of the two bone-side samples and the darker of the two tissue-side
        samples of each vertex's edge line.
    floor_hu : float
        Lowest level the local half maximum may take (the segmentation threshold).

    Returns
    -------
    vertices : numpy.ndarray
        (N, 3) refined vertices ``a + t (b - a)`` with ``t`` in [-0.45, 1.45]: the crossing
        on segment a-b, else on (a - d)-a if ``a`` is dimmer than ``iso``, else on
        b-(b + d) if ``b`` is brighter, else the nearest bound.
    levels : numpy.ndarray
        (N,) iso-level used at each vertex.
    """
    n = len(verts_zyx)
    rows = np.arange(n)
    axis = np.argmax(np.abs(verts_zyx - np.rint(verts_zyx)) > 0.25, axis=1)
    low = np.rint(verts_zyx).astype(np.int64)
    low[rows, axis] = np.floor(verts_zyx[rows, axis]).astype(np.int64)
    step = np.zeros((n, 3), np.int64)
    step[rows, axis] = 1
    high = low + step
    low_inside = mask[tuple(low.T)]
    a = np.where(low_inside[:, None], low, high)
    d = np.where(low_inside[:, None], step, -step)
    b = a + d
    shape = np.array(hu.shape) - 1
    h = lambda idx: hu[tuple(np.clip(idx, 0, shape).T)].astype(np.float64)
    ha, hb, h_in, h_out = h(a), h(b), h(a - d), h(b + d)
    if iso is None:
        bone = np.maximum(np.maximum(ha, h_in), h(a - 2 * d))
        iso = np.maximum(0.5 * (bone + np.minimum(hb, h_out)), floor_hu)
    else:
        iso = np.full(n, float(iso))
    t = np.where(ha < iso, -MAX_SHIFT_VOXELS, 1.0 + MAX_SHIFT_VOXELS)
    on_edge = (ha >= iso) & (hb < iso)
    t[on_edge] = _iso_crossing(ha[on_edge], hb[on_edge], iso[on_edge])
    inward = (ha < iso) & (h_in >= iso)
    t[inward] = -1.0 + _iso_crossing(h_in[inward], ha[inward], iso[inward])
    outward = (ha >= iso) & (hb >= iso) & (h_out < iso)
    t[outward] = 1.0 + _iso_crossing(hb[outward], h_out[outward], iso[outward])
    t = np.clip(t, -MAX_SHIFT_VOXELS, 1.0 + MAX_SHIFT_VOXELS)
    return a + t[:, None] * d, iso


def marching_cubes_binary(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a bool ``[z, y, x]`` array at 0.5, slab by slab.

    Consecutive slabs share one plane; the vertices on it lie on grid-edge midpoints, so
    both slabs produce them at identical coordinates and they are merged exactly. Only a
    slab at a time is converted to float32.

    Returns
    -------
    vertices : numpy.ndarray
        (N, 3) in voxel ``(z, y, x)`` coordinates.
    faces : numpy.ndarray
        (M, 3), oriented with the mask's inside on the back side.
    """
    nz, ny, nx = mask.shape
    verts, faces, offset = [], [], 0
    for z0 in range(0, nz - 1, SLAB_PLANES):
        slab = mask[z0:min(z0 + SLAB_PLANES, nz - 1) + 1]
        if not slab.any() or slab.all():
            continue
        v, f, _, _ = marching_cubes(slab.astype(np.float32), level=0.5, allow_degenerate=False)
        v[:, 0] += z0
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, faces = np.vstack(verts).astype(np.float64), np.vstack(faces).astype(np.int64)
    # Vertices sit at half-voxel multiples: an exact integer key per position.
    twice = np.rint(2.0 * verts).astype(np.int64)
    key = (twice[:, 0] * (2 * ny + 1) + twice[:, 1]) * (2 * nx + 1) + twice[:, 2]
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return verts[first], inverse.ravel()[faces]


def extract_surface(volume: Volume, mask: Mask, params: SurfaceParams = SurfaceParams(),
                    hu_floor: float = 226.0) -> tuple[Mesh, dict]:
    """Marching cubes over the mask's padded bounding box, vertices in LPS mm.

    Parameters
    ----------
    volume : Volume
        The CT the mask came from (same grid).
    mask : Mask
        Bone mask.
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
    if mask.data.shape != volume.hu.shape or not np.allclose(mask.affine, volume.affine, atol=1e-6):
        raise ProcessingError(volume.meta.get("source"), "mask grid differs from the volume grid")
    if not mask.data.any():
        raise ProcessingError(volume.meta.get("source"), "mask is empty")
    idx = [np.flatnonzero(mask.data.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    box = tuple(slice(int(i[0]), int(i[-1]) + 1) for i in idx)
    sub_mask = np.pad(mask.data[box], PAD_VOXELS, constant_values=False)
    # Padding with the volume's minimum keeps the surface closed where bone meets the grid edge.
    sub_hu = np.pad(volume.hu[box], PAD_VOXELS, mode="constant", constant_values=int(volume.hu.min()))
    stats: dict = {}
    verts_zyx, faces = marching_cubes_binary(sub_mask)
    iso = None
    if params.iso_hu != "mask":
        fixed = None if params.iso_hu == "half_max" else float(params.iso_hu)
        verts_zyx, levels = refine_vertices(verts_zyx, sub_hu, sub_mask, fixed, hu_floor)
        iso = float(np.median(levels))
    offset_ijk = np.array([box[2].start, box[1].start, box[0].start]) - PAD_VOXELS
    verts_lps = volume.index_to_lps(verts_zyx[:, ::-1] + offset_ijk)
    # No vertex merging: marching cubes already shares vertices, and refined ones never meet.
    tm = trimesh.Trimesh(verts_lps, faces, process=False)
    if tm.volume < 0:
        tm.invert()
    if params.smoothing == "taubin":
        trimesh.smoothing.filter_taubin(tm, lamb=0.5, nu=-0.53, iterations=params.smoothing_iterations)
    elif params.smoothing != "none":
        raise ValueError(f"smoothing must be 'none' or 'taubin', not {params.smoothing!r}")
    stats.update(iso_hu=None if iso is None else float(iso), faces=int(len(tm.faces)), vertices=int(len(tm.vertices)),
                 box_ijk=[[s.start for s in box[::-1]], [s.stop for s in box[::-1]]])
    return Mesh(tm.vertices, tm.faces), stats
