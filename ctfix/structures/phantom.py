"""Temporal-bone-like critical structures with exact surfaces, placed in the phantom head.

The bundled head CT (:mod:`ctfix.ct.phantom`) is a skull shell between two star-shaped
surfaces about the head centre. In its thick posterolateral bone (5-6 mm at the default
parameters) on the left side sit, from front to back:

- ``ear_canal`` (keep out): a straight capsule 5 mm across from outside the scalp into
  the bone, its medial end in the bone 0.5 mm short of the inner table;
- ``facial_nerve`` (keep out): a tube 1.5 mm across along a circular arc, running
  downwards through the middle of the bone;
- ``mastoid_cavity`` (keep in): the planned drilling volume, a capsule 8 mm across from
  1.3 mm above the inner table out through the outer table (open toward the outside,
  itself a closed volume), passing 1.5 mm behind the nerve;
- ``sigmoid_sinus`` (keep out): a tube 8 mm across along an arc, lying against the inner
  table on the brain side (within 0.2 mm), 2 mm from the cavity.

Each has an exact signed distance (negative inside): to a segment or a circular arc, minus
the tube's radius. The four are disjoint, so they fit one label map.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.ct.phantom import PhantomParams, outer_radius_mm, phantom_affine, thickness_mm
from ctfix.volume import write_image

KEEP_OUT, KEEP_IN = "keep_out", "keep_in"


def tube_bounds_lps_mm(centerline_lps_mm: np.ndarray, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box around a tube: its centerline samples grown by the radius and 0.01 mm.

    Between 256 samples of an arc of angle theta < pi and length l the arc bulges by its
    sagitta, about ``l theta / 520000`` mm: the 0.01 mm cover any arc shorter than 1.6 m.
    """
    pad = radius_mm + 0.01
    return centerline_lps_mm.min(axis=0) - pad, centerline_lps_mm.max(axis=0) + pad


@dataclass(frozen=True, eq=False)
class Capsule:
    """Points within ``radius_mm`` of the segment ``p0_lps_mm``-``p1_lps_mm``."""

    p0_lps_mm: np.ndarray
    p1_lps_mm: np.ndarray
    radius_mm: float

    def axis_distance(self, points_lps_mm: np.ndarray) -> np.ndarray:
        p = np.asarray(points_lps_mm, np.float64)
        d = self.p1_lps_mm - self.p0_lps_mm
        s = np.clip((p - self.p0_lps_mm) @ d / (d @ d), 0.0, 1.0)
        return np.linalg.norm(p - (self.p0_lps_mm + s[..., None] * d), axis=-1)

    def sdf(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance in mm, negative inside, for (..., 3) LPS mm points."""
        return self.axis_distance(points_lps_mm) - self.radius_mm

    def centerline(self, n: int = 64) -> np.ndarray:
        s = np.linspace(0.0, 1.0, n)[:, None]
        return self.p0_lps_mm + s * (self.p1_lps_mm - self.p0_lps_mm)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.p1_lps_mm - self.p0_lps_mm))

    @property
    def volume_mm3(self) -> float:
        r = self.radius_mm
        return float(np.pi * r * r * self.length_mm + 4.0 / 3.0 * np.pi * r**3)

    def pieces(self) -> tuple:
        """The parts :func:`rasterize` fills one bounding box at a time: the capsule itself."""
        return (self,)

    def bounds_lps_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box around the capsule."""
        return tube_bounds_lps_mm(self.centerline(2), self.radius_mm)

    def to_dict(self) -> dict:
        return {
            "kind": "capsule",
            "p0_lps_mm": self.p0_lps_mm.tolist(),
            "p1_lps_mm": self.p1_lps_mm.tolist(),
            "radius_mm": self.radius_mm,
        }


@dataclass(frozen=True, eq=False)
class ArcTube:
    """Points within ``radius_mm`` of a circular arc (a torus section with spherical ends).

    The arc has centre ``center_lps_mm``, radius ``arc_radius_mm``, lies in the plane
    spanned by the unit vectors ``e1`` (towards its start) and ``e2``, and runs from angle
    0 to ``angle_rad`` (< pi) from ``e1`` towards ``e2``.
    """

    center_lps_mm: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    arc_radius_mm: float
    angle_rad: float
    radius_mm: float

    @classmethod
    def through(cls, a: np.ndarray, b: np.ndarray, c: np.ndarray, radius_mm: float) -> "ArcTube":
        """The arc from ``a`` through ``b`` to ``c`` (three non-collinear LPS mm points)."""
        a, b, c = (np.asarray(p, np.float64) for p in (a, b, c))
        u, v = b - a, c - a
        w = np.cross(u, v)
        # Circumcentre of the triangle abc.
        center = a + (np.cross(w, u) * (v @ v) + np.cross(v, w) * (u @ u)) / (2.0 * (w @ w))
        R = float(np.linalg.norm(a - center))
        e1 = (a - center) / R
        e2 = np.cross(w / np.linalg.norm(w), e1)
        angle = float(np.arctan2((c - center) @ e2, (c - center) @ e1) % (2 * np.pi))
        return cls(center, e1, e2, R, angle, float(radius_mm))

    def axis_distance(self, points_lps_mm: np.ndarray) -> np.ndarray:
        q = np.asarray(points_lps_mm, np.float64) - self.center_lps_mm
        normal = np.cross(self.e1, self.e2)
        x, y, h = q @ self.e1, q @ self.e2, q @ normal
        phi = np.arctan2(y, x) % (2 * np.pi)
        rho = np.hypot(x, y)
        on_arc = np.hypot(rho - self.arc_radius_mm, h)
        # Off the arc's angular range the nearest arc point is the nearer end (the distance
        # to a circle point grows with the angle between them).
        ends = self.centerline(2)
        d_ends = np.minimum(
            np.linalg.norm(q + self.center_lps_mm - ends[0], axis=-1),
            np.linalg.norm(q + self.center_lps_mm - ends[1], axis=-1),
        )
        return np.where(phi <= self.angle_rad, on_arc, d_ends)

    def sdf(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance in mm, negative inside, for (..., 3) LPS mm points."""
        return self.axis_distance(points_lps_mm) - self.radius_mm

    def centerline(self, n: int = 64) -> np.ndarray:
        phi = np.linspace(0.0, self.angle_rad, n)[:, None]
        return self.center_lps_mm + self.arc_radius_mm * (np.cos(phi) * self.e1 + np.sin(phi) * self.e2)

    @property
    def length_mm(self) -> float:
        return float(self.arc_radius_mm * self.angle_rad)

    @property
    def volume_mm3(self) -> float:
        # Pappus for the torus section (exact while radius < arc radius and angle <= pi:
        # the end balls' outer halves overlap nothing) plus the two half balls.
        r = self.radius_mm
        return float(np.pi * r * r * self.arc_radius_mm * self.angle_rad + 4.0 / 3.0 * np.pi * r**3)

    def pieces(self) -> tuple:
        """The parts :func:`rasterize` fills one bounding box at a time: the arc tube itself."""
        return (self,)

    def bounds_lps_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box around the arc tube."""
        return tube_bounds_lps_mm(self.centerline(256), self.radius_mm)

    def to_dict(self) -> dict:
        return {
            "kind": "arc_tube",
            "center_lps_mm": self.center_lps_mm.tolist(),
            "e1": self.e1.tolist(),
            "e2": self.e2.tolist(),
            "arc_radius_mm": self.arc_radius_mm,
            "angle_rad": self.angle_rad,
            "radius_mm": self.radius_mm,
        }


@dataclass(frozen=True, eq=False)
class AnalyticStructure:
    """A phantom structure with an exact surface.

    Attributes
    ----------
    name : str
    label : int
        Its value in the written label map.
    role : str
        Hint for a fixture set: ``"keep_out"`` or ``"keep_in"``.
    shape : Capsule, ArcTube or another shape
        With ``sdf``, ``pieces``, ``bounds_lps_mm``, ``volume_mm3`` and ``to_dict``, as those two
        (:mod:`ctfix.structures.temporal_bone` adds a tube chain and a cap sheet).
    color : tuple of float
        RGB in 0..1 (3D Slicer display).
    """

    name: str
    label: int
    role: str
    shape: object
    color: tuple = field(default=(1.0, 1.0, 1.0))

    def sdf(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance in mm (negative inside) at (..., 3) LPS mm points."""
        return self.shape.sdf(points_lps_mm)

    @property
    def volume_mm3(self) -> float:
        return self.shape.volume_mm3

    def bounds_lps_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box around the structure."""
        return self.shape.bounds_lps_mm()

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "label": self.label,
            "role": self.role,
            "volume_mm3": self.volume_mm3,
            "shape": self.shape.to_dict(),
        }


def head_direction(azimuth_deg: float, elevation_deg: float, side: float = 1.0) -> np.ndarray:
    """Unit LPS direction from the head centre: azimuth from the lateral (+L when ``side``
    is 1, -L when -1) towards posterior, elevation towards superior."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return np.array([side * np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def shell_point(params: PhantomParams, azimuth_deg: float, elevation_deg: float, depth: float, side=1.0, offset_mm=0.0):
    """LPS mm point at fraction ``depth`` of the bone (0 inner table, 1 outer table) plus
    ``offset_mm`` outward along the ray from the head centre."""
    u = head_direction(azimuth_deg, elevation_deg, side)
    r_out = float(outer_radius_mm(u, params.scale))
    t = float(thickness_mm(u, params.scale))
    return np.asarray(params.center_lps_mm, np.float64) + u * (r_out - t + depth * t + offset_mm)


def shell_normal(params: PhantomParams, azimuth_deg: float, elevation_deg: float, depth: float, side=1.0):
    """Outward unit normal of the surface at fraction ``depth`` of the bone (0: inner table),
    at the :func:`shell_point` of these angles (central differences of the surface)."""
    h = 1e-3
    d_az = shell_point(params, azimuth_deg + h, elevation_deg, depth, side) - shell_point(
        params, azimuth_deg - h, elevation_deg, depth, side
    )
    d_el = shell_point(params, azimuth_deg, elevation_deg + h, depth, side) - shell_point(
        params, azimuth_deg, elevation_deg - h, depth, side
    )
    n = np.cross(d_az, d_el)
    n /= np.linalg.norm(n)
    return n if n @ head_direction(azimuth_deg, elevation_deg, side) > 0 else -n


# Layout on the left side (azimuth from lateral towards posterior, elevation, degrees).
# The angles put every structure in bone at least 4.5 mm thick at the default parameters;
# tests/test_structures.py checks the clearances for the default phantom.
NERVE_AZIMUTH_DEG = 67.0
NERVE_ELEVATIONS_DEG = (4.0, -7.0, -18.0)
CANAL_AZIMUTH_DEG, CANAL_ELEVATION_DEG = 58.0, -12.0
CAVITY_AZIMUTH_DEG, CAVITY_ELEVATION_DEG = 72.0, -6.0
SINUS_AZIMUTH_DEG = 76.0
SINUS_ELEVATIONS_DEG = (2.0, -8.0, -18.0)


def phantom_structures(params: PhantomParams = PhantomParams()) -> list[AnalyticStructure]:
    """The four temporal-bone structures of the phantom head, in label order.

    Parameters
    ----------
    params : PhantomParams
        The head they are placed in (sizes scale with ``params.scale``).

    Returns
    -------
    list of AnalyticStructure
        ``facial_nerve`` (1), ``sigmoid_sinus`` (2), ``ear_canal`` (3), ``mastoid_cavity`` (4).
    """
    k = params.scale / 0.8  # the layout's sizes are for the bundled child-sized head
    nerve = ArcTube.through(*(shell_point(params, NERVE_AZIMUTH_DEG, el, 0.5) for el in NERVE_ELEVATIONS_DEG), 0.75 * k)
    sinus_r = 4.0 * k
    # Against the inner table: the axis one radius inside along the table's own normal (not
    # the ray from the centre, which meets the egg-shaped table obliquely).
    sinus = ArcTube.through(
        *(
            shell_point(params, SINUS_AZIMUTH_DEG, el, 0.0) - sinus_r * shell_normal(params, SINUS_AZIMUTH_DEG, el, 0.0)
            for el in SINUS_ELEVATIONS_DEG
        ),
        sinus_r,
    )
    canal_r = 2.5 * k
    canal = Capsule(
        shell_point(params, CANAL_AZIMUTH_DEG, CANAL_ELEVATION_DEG, 0.0, offset_mm=canal_r + 0.8 * k),
        shell_point(params, CANAL_AZIMUTH_DEG, CANAL_ELEVATION_DEG, 1.0, offset_mm=12.0 * k),
        canal_r,
    )
    cavity_r = 4.0 * k
    cavity = Capsule(
        shell_point(params, CAVITY_AZIMUTH_DEG, CAVITY_ELEVATION_DEG, 0.0, offset_mm=cavity_r + 1.5 * k),
        shell_point(params, CAVITY_AZIMUTH_DEG, CAVITY_ELEVATION_DEG, 1.0, offset_mm=4.0 * k),
        cavity_r,
    )
    return [
        AnalyticStructure("facial_nerve", 1, KEEP_OUT, nerve, (0.95, 0.85, 0.25)),
        AnalyticStructure("sigmoid_sinus", 2, KEEP_OUT, sinus, (0.25, 0.4, 0.95)),
        AnalyticStructure("ear_canal", 3, KEEP_OUT, canal, (0.95, 0.55, 0.7)),
        AnalyticStructure("mastoid_cavity", 4, KEEP_IN, cavity, (0.35, 0.85, 0.4)),
    ]


def structures_grid(
    structures: list[AnalyticStructure],
    params: PhantomParams = PhantomParams(),
    spacing_mm: float = 0.5,
    margin_mm: float = 2.0,
) -> tuple[np.ndarray, tuple]:
    """A fine grid over the structures, with the phantom CT's axes.

    Returns
    -------
    affine : numpy.ndarray
        4x4 index-to-LPS affine (the CT's direction, ``spacing_mm`` isotropic).
    shape_zyx : tuple of int
    """
    rotation = phantom_affine(params)[:3, :3] / np.asarray(params.spacing_mm)
    lo, hi = zip(*(s.bounds_lps_mm() for s in structures))
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)
    box_lps = np.min(lo, axis=0) + corners * (np.max(hi, axis=0) - np.min(lo, axis=0))
    box_grid = box_lps @ rotation  # coordinates along the grid axes
    start = np.floor((box_grid.min(axis=0) - margin_mm) / spacing_mm) * spacing_mm
    n_ijk = np.ceil((box_grid.max(axis=0) + margin_mm - start) / spacing_mm).astype(int) + 1
    affine = np.eye(4)
    affine[:3, :3] = rotation * spacing_mm
    affine[:3, 3] = rotation @ start
    return affine, tuple(int(n) for n in n_ijk[::-1])


def index_box(affine: np.ndarray, shape_zyx: tuple, lo_lps_mm, hi_lps_mm) -> tuple[slice, slice, slice] | None:
    """The ``[z, y, x]`` slices of the voxels whose centres may lie in an LPS box.

    Parameters
    ----------
    affine : numpy.ndarray
        4x4 index-to-LPS affine of the grid.
    shape_zyx : tuple of int
    lo_lps_mm, hi_lps_mm : array_like
        (3,) corners of the axis-aligned LPS box.

    Returns
    -------
    tuple of slice or None
        None when the box misses the grid.
    """
    lo, hi = np.asarray(lo_lps_mm, np.float64), np.asarray(hi_lps_mm, np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    inv = np.linalg.inv(affine)
    ijk = corners @ inv[:3, :3].T + inv[:3, 3]
    start = np.maximum(np.floor(ijk.min(axis=0)).astype(int), 0)
    stop = np.minimum(np.ceil(ijk.max(axis=0)).astype(int) + 1, np.asarray(shape_zyx[::-1]))
    if np.any(stop <= start):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(start[::-1], stop[::-1]))


def box_points_lps_mm(affine: np.ndarray, box: tuple[slice, slice, slice]) -> np.ndarray:
    """Voxel centres of a ``[z, y, x]`` box of the grid, (nz, ny, nx, 3) LPS mm."""
    kk, jj, ii = np.meshgrid(*(np.arange(b.start, b.stop) for b in box), indexing="ij")
    ijk = np.stack([ii, jj, kk], axis=-1).astype(np.float64)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def rasterize(structures: list[AnalyticStructure], affine: np.ndarray, shape_zyx: tuple) -> np.ndarray:
    """uint8 label map ``[z, y, x]``: a voxel gets a structure's label when its centre is inside.

    Each piece of a structure's shape is evaluated only in its bounding box.

    Raises
    ------
    ValueError
        If two structures share a voxel (a layout error: labels may not overlap).
    """
    labels = np.zeros(shape_zyx, np.uint8)
    for s in structures:
        for piece in s.shape.pieces():
            box = index_box(affine, shape_zyx, *piece.bounds_lps_mm())
            if box is None:
                continue
            inside = piece.sdf(box_points_lps_mm(affine, box)) < 0
            region = labels[box]
            if np.any((region[inside] != 0) & (region[inside] != s.label)):
                raise ValueError(f"{s.name} overlaps another structure")
            region[inside] = s.label
    return labels


def _stem(outdir_or_stem: str | os.PathLike) -> Path:
    path = Path(outdir_or_stem)
    if path.is_dir() or str(outdir_or_stem).endswith(("/", os.sep)):
        return path / "phantom_structures"
    name = path.name
    for suffix in (".seg.nrrd", ".nii.gz", ".nii", ".json", ".ctbl"):
        if name.lower().endswith(suffix):
            return path.with_name(name[: -len(suffix)])
    return path


def write_phantom_structures(
    outdir_or_stem: str | os.PathLike, params: PhantomParams = PhantomParams(), spacing_mm: float = 0.5
) -> dict[str, Path]:
    """Write the phantom's structures as a label map with its tables and as a ``.seg.nrrd``.

    Parameters
    ----------
    outdir_or_stem : str or os.PathLike
        An existing folder (files are named ``phantom_structures.*`` in it) or a path stem.
    params : PhantomParams
        The phantom head.
    spacing_mm : float
        Isotropic voxel size of the fine grid (0.5 mm puts 3 voxels across the nerve).

    Returns
    -------
    dict
        ``label_map`` (``<stem>.nii.gz``), ``json`` (``<stem>.json``: value -> name),
        ``ctbl`` (``<stem>.ctbl``: 3D Slicer colour table), ``seg_nrrd``
        (``<stem>.seg.nrrd``) and ``truth`` (``<stem>.truth.json``: each structure's
        analytic shape, role and exact volume).
    """
    stem = _stem(outdir_or_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    structures = phantom_structures(params)
    affine, shape = structures_grid(structures, params, spacing_mm)
    labels = rasterize(structures, affine, shape)
    truth = {
        "generator": "ctfix.structures.phantom.phantom_structures",
        "frame": {"coordinates": "LPS", "units": "mm"},
        "spacing_mm": spacing_mm,
        "structures": [s.to_dict() for s in structures],
    }
    return write_label_files(stem, labels, affine, structures, truth)


def write_label_files(stem: Path, labels: np.ndarray, affine: np.ndarray, regions, truth: dict) -> dict[str, Path]:
    """Write a label map with its tables, as a ``.seg.nrrd`` and with its truth, each atomically.

    Parameters
    ----------
    stem : pathlib.Path
        Path stem: ``<stem>.nii.gz``, ``.json``, ``.ctbl``, ``.seg.nrrd`` and ``.truth.json``
        are written; its folder must exist.
    labels : numpy.ndarray
        uint8 ``[z, y, x]`` label map.
    affine : numpy.ndarray
        4x4 index-to-LPS affine of its grid.
    regions : sequence
        Objects with ``name``, ``label`` and ``color`` (RGB in 0..1), in label order.
    truth : dict
        Written as ``<stem>.truth.json``.

    Returns
    -------
    dict
        ``label_map``, ``json``, ``ctbl``, ``seg_nrrd`` and ``truth`` paths.
    """
    from ctfix.structures.slicer import write_seg_nrrd

    paths = {
        "label_map": stem.with_name(stem.name + ".nii.gz"),
        "json": stem.with_name(stem.name + ".json"),
        "ctbl": stem.with_name(stem.name + ".ctbl"),
        "seg_nrrd": stem.with_name(stem.name + ".seg.nrrd"),
        "truth": stem.with_name(stem.name + ".truth.json"),
    }
    write_image(labels, affine, paths["label_map"])
    table = {str(r.label): r.name for r in regions}
    ctbl = ["# 3D Slicer colour table: value name r g b a", f"# {len(regions) + 1} values", "0 Background 0 0 0 0"]
    ctbl += [f"{r.label} {r.name} " + " ".join(str(int(round(255 * c))) for c in r.color) + " 255" for r in regions]
    for key, text in (
        ("json", json.dumps(table, indent=2)),
        ("ctbl", "\n".join(ctbl)),
        ("truth", json.dumps(truth, indent=2)),
    ):
        with atomic_file(paths[key]) as tmp:
            tmp.write_text(text + "\n")
    write_seg_nrrd(
        paths["seg_nrrd"],
        [labels == r.label for r in regions],
        [r.name for r in regions],
        affine,
        [r.color for r in regions],
    )
    return paths
