"""Bone segmentation: HU threshold, ROI, morphological closing, small holes, islands."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ctfix.ct.runs import label_runs, paint_components
from ctfix.errors import ProcessingError
from ctfix.volume import Mask, Volume

PRESETS: dict[str, tuple[float, float]] = {
    "bone": (226.0, 3071.0),
    "cortical": (662.0, 1988.0),
}
ISLANDS = ("largest", "min_volume")


@dataclass(frozen=True)
class SegmentParams:
    """Segmentation parameters.

    Attributes
    ----------
    hu_min, hu_max : float
        Inclusive HU window (preset ``bone``: 226..3071, ``cortical``: 662..1988).
    closing_mm : float
        Radius of the morphological closing ball; 0 disables it.
    max_hole_mm3 : float
        Enclosed background pockets smaller than this are filled (pores, noise). Large
        cavities such as the cranial vault are kept, so the inner table stays a surface.
    islands : str
        ``"largest"`` keeps the largest component; ``"min_volume"`` keeps every
        component of at least ``min_island_mm3``.
    min_island_mm3 : float
        See ``islands``.
    roi_lps_mm : tuple, optional
        ``((x0, y0, z0), (x1, y1, z1))``: only voxels whose centres lie in this LPS box.
    """

    hu_min: float = 226.0
    hu_max: float = 3071.0
    closing_mm: float = 0.0
    max_hole_mm3: float = 50.0
    islands: str = "min_volume"
    min_island_mm3: float = 500.0
    roi_lps_mm: tuple | None = None

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "SegmentParams":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
        lo, hi = PRESETS[name]
        return cls(hu_min=lo, hu_max=hi, **overrides)


def _ball(radius_mm: float, spacing_zyx: np.ndarray) -> np.ndarray:
    r = np.maximum(np.floor(radius_mm / spacing_zyx).astype(int), 0)
    grids = np.ogrid[tuple(slice(-n, n + 1) for n in r)]
    dist2 = sum((g * s) ** 2 for g, s in zip(grids, spacing_zyx))
    return dist2 <= radius_mm**2 + 1e-9


def roi_mask(volume: Volume, roi_lps_mm) -> np.ndarray:
    """Voxels whose centres fall inside an LPS box, as a bool ``[z, y, x]`` array."""
    lo, hi = np.minimum(*np.asarray(roi_lps_mm, float)), np.maximum(*np.asarray(roi_lps_mm, float))
    nk, nj, ni = volume.hu.shape
    inside = np.zeros(volume.hu.shape, dtype=bool)
    jj, ii = np.meshgrid(np.arange(nj), np.arange(ni), indexing="ij")
    for k in range(nk):
        p = volume.index_to_lps(np.stack([ii, jj, np.full_like(ii, k)], axis=-1))
        inside[k] = np.all((p >= lo) & (p <= hi), axis=-1)
    return inside


def _threshold(hu: np.ndarray, lo: float, hi: float, planes: int = 16) -> np.ndarray:
    """``lo <= hu <= hi`` as bool, a few planes at a time so no temporary is volume-sized."""
    out = np.empty(hu.shape, dtype=bool)
    for z in range(0, hu.shape[0], planes):
        np.greater_equal(hu[z : z + planes], lo, out=out[z : z + planes])
        out[z : z + planes] &= hu[z : z + planes] <= hi
    return out


def _bbox_slices(mask: np.ndarray, pad: int) -> tuple[slice, ...]:
    idx = [np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    return tuple(slice(max(int(i[0]) - pad, 0), min(int(i[-1]) + pad + 1, n)) for i, n in zip(idx, mask.shape))


def segment_bone(volume: Volume, params: SegmentParams = SegmentParams()) -> tuple[Mask, dict]:
    """Segment bone by HU window and clean the mask.

    Parameters
    ----------
    volume : Volume
        CT in HU.
    params : SegmentParams
        Window, morphology and island settings.

    Returns
    -------
    mask : Mask
        bool mask on the volume's grid.
    stats : dict
        ``voxels``, ``volume_mm3``, ``components_kept``, ``components_removed``,
        ``holes_filled``.

    Raises
    ------
    ProcessingError
        The window selects no voxel, or nothing survives island removal.
    """
    source = volume.meta.get("source")
    if params.hu_min > params.hu_max:
        raise ProcessingError(source, f"empty HU window {params.hu_min:g}..{params.hu_max:g}")
    mask = _threshold(volume.hu, params.hu_min, params.hu_max)
    if params.roi_lps_mm is not None:
        mask &= roi_mask(volume, params.roi_lps_mm)
    if not mask.any():
        raise ProcessingError(
            source,
            f"HU window {params.hu_min:g}..{params.hu_max:g} selects no voxel "
            f"(volume spans {int(volume.hu.min())}..{int(volume.hu.max())} HU)",
        )
    spacing_zyx = volume.spacing_mm[::-1]
    voxel_mm3 = float(np.prod(spacing_zyx))
    # Morphology on the padded bounding box only: the rest of the volume is empty. The
    # box is a view, cleaned in place; components are labelled on runs (see ctfix.ct.runs).
    pad = 2 + int(np.ceil(params.closing_mm / spacing_zyx.min()))
    box = _bbox_slices(mask, pad)
    sub = mask[box]
    if params.closing_mm > 0:
        sub[...] = ndimage.binary_closing(np.pad(sub, pad), structure=_ball(params.closing_mm, spacing_zyx))[
            pad:-pad, pad:-pad, pad:-pad
        ]
    # Small enclosed pockets of background: fill. A pocket touching the box border is outside.
    background = label_runs(sub, False)
    small = (background.sizes * voxel_mm3 < params.max_hole_mm3) & ~background.touches_border
    holes_filled = int(small.sum())
    paint_components(sub, background, small, True)
    del background
    islands = label_runs(sub, True)
    sizes = islands.sizes
    if params.islands == "largest":
        keep = np.zeros(islands.n, dtype=bool)
        keep[np.argmax(sizes)] = True
    elif params.islands == "min_volume":
        keep = sizes * voxel_mm3 >= params.min_island_mm3
    else:
        raise ValueError(f"islands must be 'largest' or 'min_volume', not {params.islands!r}")
    if not keep.any():
        raise ProcessingError(
            source,
            f"no bone component of at least {params.min_island_mm3:g} mm^3 "
            f"(largest is {sizes.max() * voxel_mm3:.1f} mm^3)",
        )
    paint_components(sub, islands, ~keep, False)
    voxels = int(np.count_nonzero(mask))
    stats = {
        "voxels": voxels,
        "volume_mm3": voxels * voxel_mm3,
        "components_kept": int(keep.sum()),
        "components_removed": int((~keep).sum()),
        "holes_filled": holes_filled,
    }
    return Mask(mask, volume.affine.copy()), stats
