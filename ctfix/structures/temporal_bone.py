"""A synthetic temporal bone as dense as a segmented cadaveric one, deterministic from a seed.

A left temporal bone block (lateral is +L) on a fine isotropic grid, 0.2 mm by default over
40 x 40 x 30 mm (L, P, S), with five labels:

- ``facial_nerve``: a tube 1.2-1.8 mm across about a tortuous centreline that follows the
  nerve's course (labyrinthine segment, first genu, tympanic segment, second genu and the
  vertical mastoid segment): a pursuit of those waypoints in circular arcs of random length,
  bend and plane, so the centreline is smooth (tangent-continuous) and the surface exact.
  It lies in bone everywhere, at least ``NERVE_BONE_MM`` from the bone's outside and from
  every air cell.
- ``sigmoid_sinus``: a tube 8-10 mm across along an S-shaped chain of three arcs lying in a
  groove of the posterior fossa plate, descending to the jugular bulb.
- ``carotid_artery``: a tube about 5 mm across: vertical segment, genu, horizontal segment.
- ``dura``: a sheet 1 mm thick, a spherical cap lying on the middle fossa floor (tegmen).
- ``temporal_bone``: the bone block (saw cuts, a bumpy lateral cortex tapering to the
  mastoid tip, the tegmen under the dura, the posterior fossa plate) less its air cells and
  the structures. The cells are a honeycomb: seeds on a jittered lattice, each cell a ball
  0.5-3 mm across about its seed cut back ``septum_mm / 2`` from the seed's Voronoi
  boundary, shrunk to keep a cortex to the bone's outside and bone to every structure;
  at the defaults some three thousand separate cavities, a fifth of the bone's volume
  (separate balls placed at random fill only about 5 % before no more fit).

The four structures have exact signed distances (a chain of segments and arcs is exact as
the minimum of its parts'); the bone is given by its envelope's pieces and the cells'
seeds and radii. The CT on the same grid is bone 1100-1700 HU (denser at the cortex), air
cells -1000 HU, soft tissue 40 HU elsewhere, blurred by the scanner's point-spread
function, with Gaussian noise.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ctfix.atomic import atomic_file
from ctfix.structures.phantom import (
    KEEP_OUT,
    AnalyticStructure,
    ArcTube,
    Capsule,
    box_points_lps_mm,
    index_box,
    rasterize,
    write_label_files,
)
from ctfix.volume import Volume, write_image


@dataclass(frozen=True)
class TemporalBoneParams:
    """Generator parameters; the defaults make the benchmark case.

    Attributes
    ----------
    spacing_mm : float
        Isotropic voxel size.
    extent_mm : tuple of float
        Size of the grid along L, P, S; the anatomy is laid out for the default.
    center_lps_mm : tuple of float
        Grid centre (a left temporal bone's place in a head).
    cell_spacing_mm : float
        Mean distance between neighbouring air cells' seeds (a jittered lattice).
    cell_diameter_mm : tuple of float
        Smallest and largest diameter of a cell's ball (uniform between them); every cell
        holds a ball of the smallest.
    septum_mm : float
        Least bone between two cells (more than a voxel keeps them apart on the grid).
    blur_mm : float
        Standard deviation of the CT's Gaussian point-spread function.
    noise_hu : float
        Standard deviation of the CT's additive noise.
    seed : int
        Anatomy, cells and noise all follow from it.
    """

    spacing_mm: float = 0.2
    extent_mm: tuple[float, float, float] = (40.0, 40.0, 30.0)
    center_lps_mm: tuple[float, float, float] = (48.0, 12.0, -18.0)
    cell_spacing_mm: float = 1.5
    cell_diameter_mm: tuple[float, float] = (0.5, 3.0)
    septum_mm: float = 0.3
    blur_mm: float = 0.15
    noise_hu: float = 20.0
    seed: int = 0


BONE_HU, CORTEX_HU, AIR_HU, SOFT_TISSUE_HU = 1100.0, 600.0, -1000.0, 40.0
CORTEX_DECAY_MM = 0.7
CELL_CORTEX_MM = 0.5  # bone between an air cell and the block's outside
CELL_BONE_MM = 0.4  # bone between an air cell and the sinus, carotid or dura
NERVE_BONE_MM = 0.8  # bone around the facial nerve: to the outside and to every cell
STRUCTURE_GAP_MM = 1.0  # least distance between two structures
GAP_REACH_MM = 5.0  # check_layout reports the gaps of structures closer than this
GRID_MARGIN_MM = 0.5  # every structure this far inside the grid
SAW_MARGIN_MM = 2.0  # the saw cuts this far inside the grid
BONE_LABEL = 5


# --- shapes -------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TubeChain:
    """Points within ``radius_mm`` of a chain of segments and circular arcs.

    Each part (a :class:`Capsule` or :class:`ArcTube` of the same radius) starts where the
    previous ends, with its tangent, so the centreline is smooth. The distance to the
    chain is the least distance to its parts: exact.
    """

    parts: tuple
    radius_mm: float

    def axis_distance(self, points_lps_mm: np.ndarray) -> np.ndarray:
        d = self.parts[0].axis_distance(points_lps_mm)
        for part in self.parts[1:]:
            d = np.minimum(d, part.axis_distance(points_lps_mm))
        return d

    def sdf(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance in mm, negative inside, for (..., 3) LPS mm points."""
        return self.axis_distance(points_lps_mm) - self.radius_mm

    @property
    def length_mm(self) -> float:
        return float(sum(p.length_mm for p in self.parts))

    def centerline(self, n: int = 64) -> np.ndarray:
        """About ``n`` centreline points, spread over the parts by length (joints repeated)."""
        total = self.length_mm
        return np.concatenate([p.centerline(max(2, int(round(n * p.length_mm / total)))) for p in self.parts])

    def core_points_lps_mm(self, step_mm: float) -> np.ndarray:
        """Centreline points at most ``step_mm`` apart: the tube is their union of balls."""
        return np.concatenate([p.centerline(int(math.ceil(p.length_mm / step_mm)) + 1) for p in self.parts])

    @property
    def core_radius_mm(self) -> float:
        return self.radius_mm

    @property
    def volume_mm3(self) -> float:
        # A tube about a smooth curve whose curvature radius exceeds the tube's and that does
        # not come back within a diameter of itself (the generator checks both) sweeps
        # pi r^2 per unit length; the ends add a ball.
        r = self.radius_mm
        return float(np.pi * r * r * self.length_mm + 4.0 / 3.0 * np.pi * r**3)

    def pieces(self) -> tuple:
        """The parts :func:`~ctfix.structures.phantom.rasterize` fills one box at a time."""
        return self.parts

    def bounds_lps_mm(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(p.bounds_lps_mm() for p in self.parts))
        return np.min(lo, axis=0), np.max(hi, axis=0)

    def to_dict(self) -> dict:
        return {"kind": "tube_chain", "radius_mm": self.radius_mm, "parts": [p.to_dict() for p in self.parts]}


@dataclass(frozen=True, eq=False)
class CapSheet:
    """Points within ``half_thickness_mm`` of a spherical cap: a curved sheet, rounded rim.

    The cap is the part of the sphere (``center_lps_mm``, ``sphere_radius_mm``) within
    ``half_angle_rad`` of the unit ``axis`` seen from the centre.
    """

    center_lps_mm: np.ndarray
    axis: np.ndarray
    sphere_radius_mm: float
    half_angle_rad: float
    half_thickness_mm: float

    def surface_distance(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact distance in mm to the cap surface (a 2-D patch), for (..., 3) LPS mm points."""
        q = np.asarray(points_lps_mm, np.float64) - self.center_lps_mm
        rho = np.linalg.norm(q, axis=-1)
        R, a = self.sphere_radius_mm, self.half_angle_rad
        beta = np.arccos(np.clip((q @ self.axis) / np.maximum(rho, 1e-300), -1.0, 1.0))
        # Within the cone the nearest cap point is the radial one; beyond it, the rim point
        # in the same meridian plane (the law of cosines in that plane).
        to_rim = np.sqrt(np.maximum(rho * rho + R * R - 2.0 * rho * R * np.cos(beta - a), 0.0))
        return np.where(beta <= a, np.abs(rho - R), to_rim)

    def sdf(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance in mm, negative inside, for (..., 3) LPS mm points."""
        return self.surface_distance(points_lps_mm) - self.half_thickness_mm

    def core_points_lps_mm(self, step_mm: float) -> np.ndarray:
        """Cap points at most about ``step_mm`` apart: the sheet is their union of balls."""
        R, a = self.sphere_radius_mm, self.half_angle_rad
        e1 = np.cross(self.axis, [1.0, 0.0, 0.0] if abs(self.axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(self.axis, e1)
        rings = []
        for beta in np.linspace(0.0, a, int(math.ceil(R * a / step_mm)) + 1):
            n = max(1, int(math.ceil(2.0 * np.pi * R * np.sin(beta) / step_mm)))
            phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)[:, None]
            u = np.cos(beta) * self.axis + np.sin(beta) * (np.cos(phi) * e1 + np.sin(phi) * e2)
            rings.append(self.center_lps_mm + R * u)
        return np.concatenate(rings)

    @property
    def core_radius_mm(self) -> float:
        return self.half_thickness_mm

    @property
    def volume_mm3(self) -> float:
        # The shell within the cone, plus the rim: a half disc of radius h swept about the
        # axis (Pappus: its centroid 4h / 3pi from the rim, along the meridian's tangent).
        R, a, h = self.sphere_radius_mm, self.half_angle_rad, self.half_thickness_mm
        shell = 2.0 * np.pi / 3.0 * (1.0 - np.cos(a)) * ((R + h) ** 3 - (R - h) ** 3)
        rim = 0.5 * np.pi * h * h * 2.0 * np.pi * (R * np.sin(a) + 4.0 * h * np.cos(a) / (3.0 * np.pi))
        return float(shell + rim)

    def pieces(self) -> tuple:
        return (self,)

    def bounds_lps_mm(self) -> tuple[np.ndarray, np.ndarray]:
        R, a = self.sphere_radius_mm, self.half_angle_rad
        # The extremes along each axis lie on the rim, or at the sphere point along that
        # axis when it falls inside the cap.
        pts = [self.core_points_lps_mm(R * a / 256.0)]
        for e in np.vstack([np.eye(3), -np.eye(3)]):
            if e @ self.axis >= np.cos(a):
                pts.append((self.center_lps_mm + R * e)[None])
        pts = np.concatenate(pts)
        pad = self.half_thickness_mm + 0.01  # ring samples are at most 0.4 % of R a apart
        return pts.min(axis=0) - pad, pts.max(axis=0) + pad

    def to_dict(self) -> dict:
        return {
            "kind": "cap_sheet",
            "center_lps_mm": self.center_lps_mm.tolist(),
            "axis": self.axis.tolist(),
            "sphere_radius_mm": self.sphere_radius_mm,
            "half_angle_rad": self.half_angle_rad,
            "half_thickness_mm": self.half_thickness_mm,
        }


@dataclass(frozen=True, eq=False)
class BoneEnvelope:
    """The bone block before the air cells and structures are taken out.

    Inside every piece: six saw cuts (an axis-aligned box), the lateral cortex
    ``x < x_lat(y, z)`` (a base plane with three sinusoidal bumps, receding quadratically
    below ``tip_z_mm`` into the mastoid tip), the tegmen (inside a sphere), and the
    posterior fossa plate (a plane). Coordinates here are local: LPS mm from ``center_lps_mm``.
    """

    center_lps_mm: np.ndarray
    box_lo_mm: np.ndarray
    box_hi_mm: np.ndarray
    lateral_x_mm: float
    bump_amplitude_mm: np.ndarray  # (3,)
    bump_wavevector: np.ndarray  # (3, 2) over (y, z), rad / mm
    bump_phase: np.ndarray  # (3,)
    tip_z_mm: float
    tip_curvature: float  # 1 / mm
    tegmen_center_mm: np.ndarray
    tegmen_radius_mm: float
    fossa_normal: np.ndarray  # unit, out of the bone
    fossa_offset_mm: float

    def lateral_surface_x_mm(self, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        y, z = np.asarray(y, np.float64), np.asarray(z, np.float64)
        phase = y[..., None] * self.bump_wavevector[:, 0] + z[..., None] * self.bump_wavevector[:, 1]
        bumps = (self.bump_amplitude_mm * np.sin(phase + self.bump_phase)).sum(axis=-1)
        return self.lateral_x_mm + bumps - self.tip_curvature * np.maximum(self.tip_z_mm - z, 0.0) ** 2

    @property
    def lateral_lipschitz(self) -> float:
        """A bound on ``|grad (x - x_lat)|`` over the box: ``-(x - x_lat) / L`` bounds the
        distance to the lateral surface from inside."""
        bumps = np.abs(self.bump_amplitude_mm[:, None] * self.bump_wavevector).sum(axis=0)
        tip = 2.0 * self.tip_curvature * max(self.tip_z_mm - self.box_lo_mm[2], 0.0)
        return float(np.hypot(1.0, np.hypot(bumps[0], bumps[1] + tip)))

    def margin_mm(self, points_lps_mm: np.ndarray) -> np.ndarray:
        """A lower bound on the distance from each point to the outside of the envelope,
        mm; <= 0 outside. 1-Lipschitz, as each piece's bound is."""
        q = np.asarray(points_lps_mm, np.float64) - self.center_lps_mm
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        m = np.min(np.stack([q - self.box_lo_mm, self.box_hi_mm - q], axis=-1), axis=(-2, -1))
        m = np.minimum(m, (self.lateral_surface_x_mm(y, z) - x) / self.lateral_lipschitz)
        m = np.minimum(m, self.tegmen_radius_mm - np.linalg.norm(q - self.tegmen_center_mm, axis=-1))
        return np.minimum(m, self.fossa_offset_mm - q @ self.fossa_normal)

    def to_dict(self) -> dict:
        return {
            "kind": "bone_envelope",
            "frame": "LPS mm from center_lps_mm",
            **{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()},
        }


@dataclass(frozen=True, eq=False)
class AirCells:
    """Mastoid air cells: a honeycomb of balls cut back from their Voronoi neighbours.

    Cell ``k`` is the ball of radius ``radii_mm[k]`` about ``seeds_lps_mm[k]`` less every
    point within ``septum_mm / 2`` of the boundary of the seed's Voronoi region: convex,
    and at least ``septum_mm`` from every other cell.
    """

    seeds_lps_mm: np.ndarray  # (N, 3)
    radii_mm: np.ndarray  # (N,)
    septum_mm: float

    def __len__(self) -> int:
        return len(self.seeds_lps_mm)

    @cached_property
    def neighbours(self) -> list[np.ndarray]:
        """Per cell, the seeds whose bisector planes can cut its ball (closer than ``2 r + septum``)."""
        if not len(self):
            return []
        tree = cKDTree(self.seeds_lps_mm)
        reach = 2.0 * self.radii_mm + self.septum_mm
        return [
            np.array([j for j in tree.query_ball_point(s, r) if j != k], int)
            for k, (s, r) in enumerate(zip(self.seeds_lps_mm, reach))
        ]

    def inside(self, k: int, points_lps_mm: np.ndarray) -> np.ndarray:
        """Whether points lie strictly inside cell ``k``."""
        p = np.asarray(points_lps_mm, np.float64)
        seed, others = self.seeds_lps_mm[k], self.seeds_lps_mm[self.neighbours[k]]
        inside = np.einsum("...i,...i->...", p - seed, p - seed) < self.radii_mm[k] ** 2
        # Signed distance to each bisector plane, positive on this seed's side.
        u = seed - others
        length = np.linalg.norm(u, axis=1)
        u = u / length[:, None]
        offset = ((seed + others) / 2.0 * u).sum(axis=1) + self.septum_mm / 2.0
        return inside & np.all(p @ u.T > offset, axis=-1)

    def inner_radii_mm(self) -> np.ndarray:
        """Per cell, the radius of a ball about its seed that lies inside it."""
        gaps = [
            np.linalg.norm(self.seeds_lps_mm[nb] - s, axis=1).min(initial=np.inf)
            for s, nb in zip(self.seeds_lps_mm, self.neighbours)
        ]
        return np.minimum(self.radii_mm, (np.asarray(gaps) - self.septum_mm) / 2.0)

    def rasterize(self, affine: np.ndarray, shape_zyx: tuple) -> np.ndarray:
        """bool ``[z, y, x]``: voxel centres inside any cell."""
        air = np.zeros(shape_zyx, bool)
        for k in range(len(self)):
            r = self.radii_mm[k]
            box = index_box(affine, shape_zyx, self.seeds_lps_mm[k] - r, self.seeds_lps_mm[k] + r)
            if box is not None:
                air[box] |= self.inside(k, box_points_lps_mm(affine, box))
        return air

    def to_dict(self) -> dict:
        return {
            "kind": "voronoi_balls",
            "definition": "ball of the radius about the seed, less the points within septum / 2 of the "
            "boundary of the seed's Voronoi region",
            "count": len(self),
            "septum_mm": self.septum_mm,
            "seeds_lps_mm": self.seeds_lps_mm.tolist(),
            "radii_mm": self.radii_mm.tolist(),
        }


@dataclass(frozen=True, eq=False)
class BoneRegion:
    """The bone label: the envelope less the air cells and the structures."""

    envelope: BoneEnvelope
    cells: AirCells
    name: str = "temporal_bone"
    label: int = BONE_LABEL
    color: tuple = field(default=(0.95, 0.92, 0.84))

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "label": self.label,
            "definition": "envelope less the air cells and the other structures, at voxel centres",
            "envelope": self.envelope.to_dict(),
            "air_cells": self.cells.to_dict(),
        }


@dataclass(frozen=True, eq=False)
class TemporalBone:
    """The phantom's geometry: structures in label order, the bone, and the grid."""

    params: TemporalBoneParams
    structures: list
    bone: BoneRegion
    affine: np.ndarray
    shape_zyx: tuple

    def structure(self, name: str) -> AnalyticStructure:
        return next(s for s in self.structures if s.name == name)


# --- layout -------------------------------------------------------------------------------

# The nerve's course, local mm: internal auditory canal fundus, geniculate ganglion, end of
# the tympanic segment, second genu, stylomastoid end of the mastoid segment.
NERVE_WAYPOINTS_MM = ((-11.0, -11.0, 4.2), (-7.0, -13.0, 4.6), (1.0, -4.0, 3.3), (3.5, -1.0, 0.0), (4.0, 0.0, -9.5))
NERVE_RADIUS_MM = (0.6, 0.9)
NERVE_MIN_BEND_MM = 1.5  # least curvature radius (the first genu is this tight)
NERVE_STEP_MM = (0.8, 1.6)
NERVE_LOOKAHEAD_MM = 2.0  # the pursuit turns toward the next waypoint over this length
NERVE_WIGGLE_PER_MM = 0.25  # largest random curvature added per arc: the tortuosity
FOSSA_NORMAL_XY = (-0.55, 0.83)  # posteromedial, out of the bone
FOSSA_FROM_NERVE_MM = 12.0  # the plate's distance from the mastoid segment
SINUS_IN_BONE_MM = 1.5  # the sinus axis lies this deep in the plate's groove
SINUS_RADIUS_MM = 4.5
SINUS_ARCS = ((9.0, 40.0, -1.0), (9.0, 40.0, 1.0), (6.0, 65.0, -1.0))  # radius mm, angle deg, side
CAROTID_RADIUS_MM = 2.5
CAROTID_START_MM = (-5.0, -11.0, -11.0)
CAROTID_HORIZONTAL = (-0.92, -0.3, 0.0)
CAROTID_LENGTHS_MM = (4.0, 5.0)  # vertical, horizontal
CAROTID_GENU_MM = 5.5
DURA_CENTER_XY_MM = (-5.0, -5.0)
DURA_TOP_Z_MM = 9.0
DURA_SPHERE_MM = 60.0
DURA_RIM_MM = 10.5  # the cap's radius across
DURA_HALF_THICKNESS_MM = 0.5
CELL_JITTER = 0.4  # seeds move up to this fraction of the spacing: at least 1 - this apart


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _arc(p: np.ndarray, t: np.ndarray, toward: np.ndarray, R: float, angle: float, radius: float):
    """The arc leaving ``p`` along unit ``t``, bending toward ``toward`` (any vector not
    along ``t``) with radius ``R`` through ``angle``; returns it with its end and end tangent."""
    n = _unit(toward - (toward @ t) * t)
    center = p + R * n
    arc = ArcTube(center, -n, t.copy(), float(R), float(angle), float(radius))
    end = center + R * (-np.cos(angle) * n + np.sin(angle) * t)
    return arc, end, np.sin(angle) * n + np.cos(angle) * t


def _nerve(rng: np.random.Generator, center: np.ndarray) -> TubeChain:
    """Pursue the nerve's waypoints with arcs of random length, bend plane and wiggle."""
    radius = float(rng.uniform(*NERVE_RADIUS_MM))
    points = [center + np.asarray(w) for w in NERVE_WAYPOINTS_MM]
    p, t = points[0].copy(), _unit(points[1] - points[0])
    parts, target = [], 1
    for _ in range(400):
        step = float(rng.uniform(*NERVE_STEP_MM))
        while target < len(points) - 1 and np.linalg.norm(points[target] - p) < NERVE_LOOKAHEAD_MM:
            target += 1
        to = points[target] - p
        if target == len(points) - 1 and np.linalg.norm(to) < step:
            break
        d = _unit(to)
        theta = float(np.arccos(np.clip(d @ t, -1.0, 1.0)))
        side = d - (d @ t) * t
        wiggle = rng.normal(size=3)
        wiggle -= (wiggle @ t) * t
        curvature = (theta / NERVE_LOOKAHEAD_MM) * _unit(side) if np.linalg.norm(side) > 1e-9 else np.zeros(3)
        curvature = curvature + rng.uniform(0.05, NERVE_WIGGLE_PER_MM) * _unit(wiggle)
        kappa = min(float(np.linalg.norm(curvature)), 1.0 / NERVE_MIN_BEND_MM)
        arc, p, t = _arc(p, t, curvature, 1.0 / kappa, step * kappa, radius)
        parts.append(arc)
    else:
        raise ValueError("the facial nerve's course did not reach its last waypoint")
    return TubeChain(tuple(parts), radius)


def _fossa(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The posterior fossa plate: unit normal out of the bone and offset, local mm."""
    tilt = np.deg2rad(rng.uniform(-4.0, 4.0))
    c, s = np.cos(tilt), np.sin(tilt)
    nx, ny = FOSSA_NORMAL_XY
    normal = _unit([c * nx - s * ny, s * nx + c * ny, 0.0])
    mastoid_segment = np.asarray(NERVE_WAYPOINTS_MM[-1])
    return normal, float(mastoid_segment @ normal + FOSSA_FROM_NERVE_MM)


def _sinus(rng: np.random.Generator, center: np.ndarray, fossa_normal: np.ndarray, fossa_offset: float) -> TubeChain:
    """An S of three arcs in the plane ``SINUS_IN_BONE_MM`` inside the fossa plate."""
    radius = SINUS_RADIUS_MM * float(rng.uniform(0.9, 1.1))
    along = np.array([fossa_normal[1], -fossa_normal[0], 0.0])  # lateral-posterior, in the plate
    # Level with the nerve's mastoid segment, in the groove, then 5 mm along the plate.
    mastoid_segment = np.array([*NERVE_WAYPOINTS_MM[-1][:2], 0.0])
    foot = mastoid_segment + (fossa_offset - SINUS_IN_BONE_MM - mastoid_segment @ fossa_normal) * fossa_normal
    p = center + foot + 5.0 * along + np.array([0.0, 0.0, DURA_TOP_Z_MM])
    t = np.array([0.0, 0.0, -1.0])
    parts = []
    for R, angle_deg, side in SINUS_ARCS:
        arc, p, t = _arc(
            p, t, side * along, R * rng.uniform(0.95, 1.05), np.deg2rad(angle_deg * rng.uniform(0.95, 1.05)), radius
        )
        parts.append(arc)
    return TubeChain(tuple(parts), radius)


def _carotid(rng: np.random.Generator, center: np.ndarray) -> TubeChain:
    """Vertical segment, genu, horizontal segment toward the petrous apex."""
    radius = CAROTID_RADIUS_MM * float(rng.uniform(0.9, 1.1))
    p0 = center + np.asarray(CAROTID_START_MM) + rng.uniform(-0.5, 0.5, 3)
    t = _unit(np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.08, 0.08, 3) * [1.0, 1.0, 0.0])
    horizontal = _unit(np.asarray(CAROTID_HORIZONTAL) + rng.uniform(-0.05, 0.05, 3))
    vertical_mm, horizontal_mm = (L * float(rng.uniform(0.95, 1.05)) for L in CAROTID_LENGTHS_MM)
    p1 = p0 + vertical_mm * t
    genu, p2, t2 = _arc(p1, t, horizontal, CAROTID_GENU_MM, float(np.arccos(np.clip(t @ horizontal, -1, 1))), radius)
    return TubeChain((Capsule(p0, p1, radius), genu, Capsule(p2, p2 + horizontal_mm * t2, radius)), radius)


def _dura(rng: np.random.Generator, center: np.ndarray) -> CapSheet:
    R = DURA_SPHERE_MM * float(rng.uniform(0.9, 1.1))
    axis = _unit(np.array([0.0, 0.0, 1.0]) + np.append(rng.uniform(-0.07, 0.07, 2), 0.0))
    top = center + np.array([*DURA_CENTER_XY_MM, DURA_TOP_Z_MM])
    return CapSheet(top - R * axis, axis, R, float(np.arcsin(DURA_RIM_MM / R)), DURA_HALF_THICKNESS_MM)


def _envelope(rng: np.random.Generator, params: TemporalBoneParams, dura: CapSheet, fossa) -> BoneEnvelope:
    center = np.asarray(params.center_lps_mm, np.float64)
    half = np.asarray(params.extent_mm) / 2.0 - SAW_MARGIN_MM
    wavelength = rng.uniform(8.0, 16.0, 3)
    direction = rng.uniform(0.0, np.pi, 3)
    wavevector = (2.0 * np.pi / wavelength)[:, None] * np.stack([np.cos(direction), np.sin(direction)], 1)
    return BoneEnvelope(
        center_lps_mm=center,
        box_lo_mm=-half,
        box_hi_mm=half,
        lateral_x_mm=12.5,
        bump_amplitude_mm=rng.uniform(0.3, 0.7, 3),
        bump_wavevector=wavevector,
        bump_phase=rng.uniform(0.0, 2.0 * np.pi, 3),
        tip_z_mm=-4.0,
        tip_curvature=0.08,
        # The tegmen is the sphere the dura lies on.
        tegmen_center_mm=dura.center_lps_mm - center,
        tegmen_radius_mm=dura.sphere_radius_mm - dura.half_thickness_mm,
        fossa_normal=fossa[0],
        fossa_offset_mm=fossa[1],
    )


def _air_cells(
    rng: np.random.Generator, params: TemporalBoneParams, envelope: BoneEnvelope, structures: list
) -> AirCells:
    """Seeds on a jittered lattice over the bone; balls shrunk to keep bone all round, too small ones dropped."""
    spacing, d_min = params.cell_spacing_mm, params.cell_diameter_mm[0]
    if spacing * (1.0 - CELL_JITTER) < d_min + params.septum_mm:
        raise ValueError(
            f"cell spacing {spacing} mm leaves cells under {d_min} mm across with a {params.septum_mm} mm septum"
        )
    axes = [np.arange(lo + spacing / 2.0, hi, spacing) for lo, hi in zip(envelope.box_lo_mm, envelope.box_hi_mm)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    seeds = envelope.center_lps_mm + lattice + rng.uniform(-0.5, 0.5, lattice.shape) * CELL_JITTER * spacing
    radii = rng.uniform(d_min / 2.0, params.cell_diameter_mm[1] / 2.0, len(seeds))
    # Each bound is 1-Lipschitz: a ball of the room left about the seed keeps that much bone.
    room = envelope.margin_mm(seeds) - CELL_CORTEX_MM
    for s in structures:
        room = np.minimum(room, s.sdf(seeds) - (NERVE_BONE_MM if s.name == "facial_nerve" else CELL_BONE_MM))
    radii = np.minimum(radii, room)
    keep = radii >= d_min / 2.0
    return AirCells(seeds[keep], radii[keep], float(params.septum_mm))


def temporal_bone_grid(params: TemporalBoneParams) -> tuple[np.ndarray, tuple]:
    """Axis-aligned LPS grid of ``extent_mm`` at ``spacing_mm`` about ``center_lps_mm``.

    Returns
    -------
    affine : numpy.ndarray
        4x4 index-to-LPS affine.
    shape_zyx : tuple of int
    """
    n_ijk = np.rint(np.asarray(params.extent_mm) / params.spacing_mm).astype(int) + 1
    affine = np.diag([params.spacing_mm] * 3 + [1.0])
    affine[:3, 3] = np.asarray(params.center_lps_mm) - (n_ijk - 1) / 2.0 * params.spacing_mm
    return affine, tuple(int(n) for n in n_ijk[::-1])


def check_layout(structures: list, envelope: BoneEnvelope, affine, shape_zyx, step_mm: float = 0.1) -> dict:
    """Check the clearances the layout promises, from the exact distances.

    Every structure lies ``GRID_MARGIN_MM`` inside the grid; the nerve ``NERVE_BONE_MM``
    inside the bone envelope; every two structures ``STRUCTURE_GAP_MM`` apart (the least
    of one's signed distance over the other's core points, sampled ``step_mm`` apart, less
    the other's core radius and ``step_mm``); no tube comes back within its diameter of itself (beyond
    ``pi`` times its least bend radius along it).

    Parameters
    ----------
    structures : list of AnalyticStructure
        In label order, ``facial_nerve`` first.
    envelope : BoneEnvelope
    affine : numpy.ndarray
        The grid's (axis-aligned) index-to-LPS affine.
    shape_zyx : tuple of int
    step_mm : float

    Returns
    -------
    dict
        The measured clearances, mm: ``nerve_in_bone_mm``, and ``gaps_mm`` for each pair
        closer than ``GAP_REACH_MM``.

    Raises
    ------
    ValueError
        A promise is broken (the parameters leave no room).
    """
    corners = np.array([[0, 0, 0], list(np.asarray(shape_zyx[::-1]) - 1)], np.float64)
    grid_lo, grid_hi = corners @ affine[:3, :3].T + affine[:3, 3]
    report = {"gaps_mm": {}}
    for s in structures:
        lo, hi = s.bounds_lps_mm()
        inside = min((lo - grid_lo).min(), (grid_hi - hi).min())
        if inside < GRID_MARGIN_MM:
            raise ValueError(f"{s.name} reaches {GRID_MARGIN_MM - inside:.2f} mm too close to the grid's edge")
    nerve = structures[0].shape
    core = nerve.core_points_lps_mm(step_mm)
    report["nerve_in_bone_mm"] = float(envelope.margin_mm(core).min() - step_mm - nerve.radius_mm)
    if report["nerve_in_bone_mm"] < NERVE_BONE_MM:
        raise ValueError(f"the facial nerve comes within {report['nerve_in_bone_mm']:.2f} mm of the bone's outside")
    for i, a in enumerate(structures):
        lo, hi = a.bounds_lps_mm()
        for b in structures[i + 1 :]:
            # Only b's core points near a's box can bring b within GAP_REACH_MM of a.
            core, reach = b.shape.core_points_lps_mm(step_mm), GAP_REACH_MM + b.shape.core_radius_mm
            near = core[np.all((core > lo - reach) & (core < hi + reach), axis=1)]
            if not len(near):
                continue
            gap = float(a.sdf(near).min() - b.shape.core_radius_mm - step_mm)
            report["gaps_mm"][f"{a.name}/{b.name}"] = gap
            if gap < STRUCTURE_GAP_MM:
                raise ValueError(f"{a.name} and {b.name} are only {gap:.2f} mm apart")
    for s in structures:
        if isinstance(s.shape, TubeChain):
            _check_embedded(s.shape, step_mm, s.name)
    return report


def _check_embedded(chain: TubeChain, step_mm: float, name: str) -> None:
    """A tube sweeps ``pi r^2`` per unit length when it bends no tighter than a radius
    ``R > r`` and no two centreline points more than ``pi R`` apart along it come within
    ``2 r``: closer along it, a curve of curvature at most ``1 / R`` keeps its points at
    least as far apart as an arc of radius ``R`` does (Schur's comparison theorem)."""
    bend = min((p.arc_radius_mm for p in chain.parts if isinstance(p, ArcTube)), default=np.inf)
    if bend <= chain.radius_mm:
        raise ValueError(f"{name} bends tighter than its radius")
    pts = chain.core_points_lps_mm(step_mm)
    arclength = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    pairs = cKDTree(pts).query_pairs(2.0 * chain.radius_mm, output_type="ndarray")
    if len(pairs) and np.any(np.abs(arclength[pairs[:, 0]] - arclength[pairs[:, 1]]) > np.pi * bend):
        raise ValueError(f"{name} comes back within its diameter of itself")


def temporal_bone(params: TemporalBoneParams = TemporalBoneParams()) -> TemporalBone:
    """Lay out the phantom: the four structures, the bone envelope and the air cells.

    Parameters
    ----------
    params : TemporalBoneParams

    Returns
    -------
    TemporalBone

    Raises
    ------
    ValueError
        The layout breaks a clearance (:func:`check_layout`) or the cells do not fit.
    """
    center = np.asarray(params.center_lps_mm, np.float64)
    rng_nerve, rng_sinus, rng_carotid, rng_dura, rng_bone, rng_cells = (
        np.random.default_rng(s) for s in np.random.SeedSequence(params.seed).spawn(6)
    )
    fossa = _fossa(rng_bone)
    dura = _dura(rng_dura, center)
    structures = [
        AnalyticStructure("facial_nerve", 1, KEEP_OUT, _nerve(rng_nerve, center), (0.95, 0.85, 0.25)),
        AnalyticStructure("sigmoid_sinus", 2, KEEP_OUT, _sinus(rng_sinus, center, *fossa), (0.25, 0.4, 0.95)),
        AnalyticStructure("carotid_artery", 3, KEEP_OUT, _carotid(rng_carotid, center), (0.85, 0.2, 0.2)),
        AnalyticStructure("dura", 4, KEEP_OUT, dura, (0.6, 0.45, 0.75)),
    ]
    envelope = _envelope(rng_bone, params, dura, fossa)
    affine, shape = temporal_bone_grid(params)
    check_layout(structures, envelope, affine, shape)
    cells = _air_cells(rng_cells, params, envelope, structures)
    return TemporalBone(params, structures, BoneRegion(envelope, cells), affine, shape)


# --- rasters and the CT -------------------------------------------------------------------


def temporal_bone_labels(tb: TemporalBone) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The label map and the masks it is made of.

    Returns
    -------
    labels : numpy.ndarray
        uint8 ``[z, y, x]``: the structures' labels, ``BONE_LABEL`` for bone, 0 elsewhere.
    air : numpy.ndarray
        bool, voxel centres inside an air cell.
    margin : numpy.ndarray
        float32, :meth:`BoneEnvelope.margin_mm` at every voxel centre (> 0 in the envelope).
    """
    labels = rasterize(tb.structures, tb.affine, tb.shape_zyx)
    air = tb.bone.cells.rasterize(tb.affine, tb.shape_zyx)
    margin = np.empty(tb.shape_zyx, np.float32)
    nz = tb.shape_zyx[0]
    for k0 in range(0, nz, 16):  # slabs keep the float64 temporaries small
        box = (slice(k0, min(k0 + 16, nz)), slice(0, tb.shape_zyx[1]), slice(0, tb.shape_zyx[2]))
        margin[box] = tb.bone.envelope.margin_mm(box_points_lps_mm(tb.affine, box))
    labels[(margin > 0) & ~air & (labels == 0)] = tb.bone.label
    return labels, air, margin


def temporal_bone_ct(tb: TemporalBone, labels: np.ndarray, air: np.ndarray, margin: np.ndarray) -> Volume:
    """The CT of the phantom on its grid.

    Parameters
    ----------
    tb : TemporalBone
    labels, air, margin : numpy.ndarray
        From :func:`temporal_bone_labels`.

    Returns
    -------
    Volume
        int16 HU ``[z, y, x]``; ``meta["phantom"]`` holds the parameters.
    """
    p = tb.params
    bone = labels == tb.bone.label
    hu = np.full(tb.shape_zyx, SOFT_TISSUE_HU, np.float32)
    hu[bone] = BONE_HU + CORTEX_HU * np.exp(-np.maximum(margin[bone], 0.0) / CORTEX_DECAY_MM)
    hu[air] = AIR_HU
    ndimage.gaussian_filter(hu, p.blur_mm / p.spacing_mm, output=hu, mode="nearest")
    rng = np.random.default_rng(np.random.SeedSequence(p.seed).spawn(7)[6])
    hu += rng.normal(0.0, p.noise_hu, size=hu.shape).astype(np.float32)
    meta = {"format": "phantom", "phantom": {"kind": "temporal_bone", **asdict(p)}, "warnings": []}
    return Volume(hu=np.clip(np.rint(hu), -1024, 3071).astype(np.int16), affine=tb.affine, meta=meta)


# The structures the phantom's set guards, each with its slow speed at the margin (mm/s),
# and the tolerance of their shaft proxies.
GUARDED_SLOW_MM_S = {"facial_nerve": 5.0, "carotid_artery": 10.0, "sigmoid_sinus": 10.0}
GUARDED = tuple(GUARDED_SLOW_MM_S)
SHAFT_PROXY_MM = 0.1

FIXTURE_SET = """\
# Fixture set for the synthetic temporal bone {ct} (ctfix phantom --kind temporal-bone --seed {seed}):
# a 1 mm burr on a 60 mm shaft kept 0.5 mm off the facial nerve, the carotid and the sigmoid
# sinus, with 2 mm slow zones. Mesh the structures, with their shaft proxies, into the
# folder named here first:
#   {command}
# shaft_proxy_mm holds the shaft (not the burr) off a decimated copy of each structure,
# proven within about 0.12 mm of it: about twice as fast a tick along the sinus, the shaft
# kept up to about 0.25 mm farther than its margin (docs/method.md, shaft proxies). Without
# the key the shaft is held off the exact meshes.
structures = "{meshes}"

[tool]
burr_radius_mm = 0.5
shaft_radius_mm = 0.6
shaft_length_mm = 60.0
{fixtures}"""

FIXTURE = """
[[fixture]]
structure = "{name}"
role = "keep_out"
margin_mm = 0.5
slow_zone_mm = 2.0
slow_speed_mm_s = {slow}
shaft_proxy_mm = {proxy}
"""


def structures_command(seg, meshes, ct) -> str:
    """The ``ctfix structures`` command that meshes the phantom's structures, with the
    shaft proxies its set asks for, into the folder the set names."""
    select = " ".join(f"--shaft-proxy-select {name}" for name in GUARDED)
    return f"ctfix structures {seg} -o {meshes} --ct {ct} --shaft-proxy-mm {SHAFT_PROXY_MM:g} {select}"


def write_temporal_bone(output: str | os.PathLike, params: TemporalBoneParams = TemporalBoneParams()) -> dict:
    """Generate the phantom and write its CT, structures and fixture set.

    Parameters
    ----------
    output : str or os.PathLike
        The CT file (``.nii.gz``, ``.nrrd``, ``.mha``); the rest is written beside it.
    params : TemporalBoneParams

    Returns
    -------
    dict
        Paths: ``ct``; ``params`` (``<stem>.params.json``); ``label_map``, ``json``,
        ``ctbl``, ``seg_nrrd``, ``truth`` (``<stem>_structures.*``, as
        :func:`~ctfix.structures.phantom.write_label_files` writes them); ``fixtures``
        (``<stem>_fixtures.toml``); ``meshes``, the folder that set names for the
        structures' meshes (``<stem>_meshes``, not written); and ``volume``, the CT as written.

    Raises
    ------
    ValueError
        The parameters leave no room for the layout (:func:`temporal_bone`).
    """
    output = Path(output)
    stem = output.name.split(".")[0]
    tb = temporal_bone(params)
    labels, air, margin = temporal_bone_labels(tb)
    volume = temporal_bone_ct(tb, labels, air, margin)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_image(volume.hu, volume.affine, output)
    paths = {"ct": output, "params": output.with_name(stem + ".params.json")}
    with atomic_file(paths["params"]) as tmp:
        record = {"generator": "ctfix.structures.temporal_bone.temporal_bone", **asdict(params)}
        tmp.write_text(json.dumps(record, indent=2) + "\n")
    truth = {
        "generator": "ctfix.structures.temporal_bone.temporal_bone",
        "frame": {"coordinates": "LPS", "units": "mm"},
        "spacing_mm": params.spacing_mm,
        "structures": [s.to_dict() for s in tb.structures],
        "bone": tb.bone.to_dict(),
    }
    seg_stem = output.with_name(stem + "_structures")
    paths.update(write_label_files(seg_stem, labels, tb.affine, [*tb.structures, tb.bone], truth))
    paths["fixtures"] = output.with_name(stem + "_fixtures.toml")
    meshes = output.with_name(stem + "_meshes")
    command = structures_command(paths["seg_nrrd"].name, meshes.name, output.name)
    fixtures = "".join(
        FIXTURE.format(name=name, slow=slow, proxy=SHAFT_PROXY_MM) for name, slow in GUARDED_SLOW_MM_S.items()
    )
    text = FIXTURE_SET.format(ct=output.name, seed=params.seed, command=command, meshes=meshes.name, fixtures=fixtures)
    with atomic_file(paths["fixtures"]) as tmp:
        tmp.write_text(text)
    return {**paths, "volume": volume, "meshes": meshes}
