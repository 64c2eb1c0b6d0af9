"""Simulated digitizer and surface scans of a mesh, with ground truth.

Points are sampled area-uniformly on the faces of the mesh a probe can reach (all of
them; the cranial cap: upward faces in the top part; the left half; or a lateral patch
around the leftmost point, partial coverages that leave some motions weakly constrained), given isotropic Gaussian noise
whose 3D RMS is ``noise_mm`` (a digitizer's accuracy figure; per axis it is
``noise_mm / sqrt(3)``), a fraction replaced by outliers 5-30 mm off the surface, and
expressed in a phantom frame related to the mesh frame by a known rigid
``T_points_from_mesh``: a rotation about the points' centroid (random axis, a given or
uniformly random angle) and an offset.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.config import Config, option
from ctfix.errors import InputError
from ctfix.mesh import Mesh, apply_transform, face_normals, triangle_normals
from ctfix.mesh.sampling import sample_faces
from ctfix.process import open3d
from ctfix.register.io import write_fiducials_csv, write_ply
from ctfix.register.transform import from_rt, rotation_about, save_json

REGIONS = ("cap", "all", "half", "lateral")
# The lateral patch: faces within this distance of the mesh's most lateral (+x, left) point,
# about what a mastoidectomy's exposure lets a probe reach.
LATERAL_PATCH_MM = 35.0


@dataclass(frozen=True)
class ScanConfig(Config):
    """``ctfix phantom-scan`` options: a simulated digitizer scan of a mesh."""

    points: int = option(200, "Points to sample.", ge=3, le=1_000_000)
    noise_mm: float = option(0.25, "3D RMS localisation noise, mm.", ge=0.0, le=10.0)
    region: str = option(
        "cap",
        "Where the probe touches: cap (cranial cap), all, half (the left half) or lateral (a 35 mm patch on the left).",
        choices=REGIONS,
    )
    outliers: float = option(0.0, "Fraction of outliers.", ge=0.0, le=0.9)
    rotation_deg: float | None = option(
        None, "Pose angle about a random axis (default: any rotation).", ge=0.0, le=180.0
    )
    offset_mm: float = option(10.0, "Pose translation, mm.", ge=0.0, le=1000.0)
    seed: int = option(0, "Random seed.")


@dataclass
class Scan:
    """Attributes: ``points`` (N, 3) phantom frame; ``T_points_from_mesh``;
    ``is_outlier`` (N,); ``fiducials_mesh`` and ``fiducials_points`` (label -> (3,));
    ``targets_mesh`` (K, 3) intracranial targets in the mesh frame."""

    points: np.ndarray
    T_points_from_mesh: np.ndarray
    is_outlier: np.ndarray
    fiducials_mesh: dict
    fiducials_points: dict
    targets_mesh: np.ndarray


def _faces_in_region(mesh: Mesh, region: str) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    normal = triangle_normals(tri)
    area = 0.5 * np.linalg.norm(normal, axis=1)
    if region == "all":
        return area
    if region not in REGIONS:
        raise ValueError(f"region must be one of {', '.join(REGIONS)}, not {region!r}")
    unit = normal / np.maximum(2 * area, 1e-300)[:, None]
    centre = tri.mean(axis=1)
    if region == "half":
        return np.where((centre[:, 0] > mesh.vertices[:, 0].mean()) & (unit[:, 0] > 0.0), area, 0.0)
    if region == "lateral":
        side = mesh.vertices[np.argmax(mesh.vertices[:, 0])]
        return np.where(np.linalg.norm(centre - side, axis=1) < LATERAL_PATCH_MM, area, 0.0)
    z = centre[:, 2]
    lo, hi = mesh.vertices[:, 2].min(), mesh.vertices[:, 2].max()
    cap = (z > lo + 0.55 * (hi - lo)) & (unit[:, 2] > 0.3)
    return np.where(cap, area, 0.0)


def _sample(mesh: Mesh, weights: np.ndarray, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Points drawn on the weighted faces and their faces' unit normals."""
    p, face = sample_faces(mesh, weights, n, rng)
    nrm = face_normals(mesh.vertices, mesh.faces[face])
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def random_rotation(rng, angle_deg: float | None = None) -> np.ndarray:
    """A rotation by ``angle_deg`` about a random axis, or uniformly random if None."""
    if angle_deg is None:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    axis = rng.normal(size=3)
    return rotation_about(axis / np.linalg.norm(axis), np.deg2rad(angle_deg))


def simulate_scan(
    mesh: Mesh,
    n_points: int = 200,
    noise_mm: float = 0.25,
    region: str = "cap",
    outliers: float = 0.0,
    rotation_deg: float | None = None,
    offset_mm: float = 10.0,
    n_fiducials: int = 6,
    seed: int = 0,
    reachable: np.ndarray | None = None,
) -> Scan:
    """Sample a digitizer scan of ``mesh`` in a random pose (see the module notes).

    Points and fiducials lie on faces a probe can reach: ``reachable`` (M,) bool, by
    default :func:`outer_faces` (a ray cast over every face; pass it in when scanning one
    mesh many times).
    """
    rng = np.random.default_rng(seed)
    if reachable is None:
        reachable = outer_faces(mesh)
    weights = _faces_in_region(mesh, region) * reachable
    if weights.sum() <= 0:
        weights = _faces_in_region(mesh, "all") * reachable
    p, nrm = _sample(mesh, weights, n_points, rng)
    sigma = noise_mm / np.sqrt(3.0)
    p_noisy = p + rng.normal(0.0, sigma, p.shape)
    is_out = np.zeros(n_points, bool)
    n_out = int(round(outliers * n_points))
    if n_out:
        idx = rng.choice(n_points, n_out, replace=False)
        is_out[idx] = True
        p_noisy[idx] = p[idx] + nrm[idx] * rng.uniform(5.0, 30.0, (n_out, 1)) * rng.choice([-1, 1], (n_out, 1))
    # Fiducials: well-spread surface points of the region (farthest-point order).
    fp, _ = _sample(mesh, weights, 400, rng)
    chosen = [0]
    for _ in range(max(n_fiducials, 0) - 1):
        d = np.min(np.linalg.norm(fp[:, None] - fp[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    fid_mesh = {f"F{i + 1}": fp[j] for i, j in enumerate(chosen[:n_fiducials])}
    center = p.mean(axis=0)
    R = random_rotation(rng, rotation_deg)
    offset = rng.normal(size=3)
    offset *= offset_mm / np.linalg.norm(offset)
    T = from_rt(R, center + offset - R @ center)
    fid_points = {k: apply_transform(T, v[None])[0] + rng.normal(0.0, sigma, 3) for k, v in fid_mesh.items()}
    # Intracranial targets: the mesh centre and points 25 mm around it.
    c = mesh.vertices.mean(axis=0)
    targets = c + np.vstack([np.zeros(3), 25.0 * np.eye(3), -25.0 * np.eye(3)])
    return Scan(apply_transform(T, p_noisy), T, is_out, fid_mesh, fid_points, targets)


def scan_from_config(mesh: Mesh, config: ScanConfig) -> Scan:
    """:func:`simulate_scan` with a :class:`ScanConfig`."""
    return simulate_scan(
        mesh,
        config.points,
        config.noise_mm,
        config.region,
        config.outliers,
        config.rotation_deg,
        config.offset_mm,
        seed=config.seed,
    )


def write_scan(scan: Scan, output: str | os.PathLike) -> list[Path]:
    """Write a simulated scan: the points (``.ply``, or CSV for ``.csv``/``.xyz``) and,
    beside them, ``<stem>.truth.json`` (the true ``T_mesh_from_points``, the inverse
    pose and the outlier indices), ``<stem>.fiducials_mesh.csv``,
    ``<stem>.fiducials_points.csv`` and ``<stem>.targets.csv``.

    Returns
    -------
    list of Path
        The files written.

    Raises
    ------
    InputError
        ``output`` is not ``.ply``, ``.csv`` or ``.xyz``.
    """
    output = Path(output)
    if output.suffix.lower() not in (".ply", ".csv", ".xyz"):
        raise InputError(output, "a scan is written as .ply, .csv or .xyz; give one of those suffixes")
    output.parent.mkdir(parents=True, exist_ok=True)
    stem = output.with_suffix("")
    if output.suffix.lower() == ".ply":
        write_ply(scan.points, output)
    else:
        with atomic_file(output) as tmp:
            np.savetxt(tmp, scan.points, fmt="%.6f", delimiter=",", header="x,y,z", comments="")
    truth = Path(f"{stem}.truth.json")
    save_json(
        np.linalg.inv(scan.T_points_from_mesh),
        truth,
        name="T_mesh_from_points",
        extra={
            "T_points_from_mesh": scan.T_points_from_mesh.tolist(),
            "outliers": np.flatnonzero(scan.is_outlier).tolist(),
        },
    )
    written = [output, truth]
    for name, points in (
        ("fiducials_mesh", scan.fiducials_mesh),
        ("fiducials_points", scan.fiducials_points),
        ("targets", {f"T{i + 1}": t for i, t in enumerate(scan.targets_mesh)}),
    ):
        written.append(Path(f"{stem}.{name}.csv"))
        write_fiducials_csv(points, written[-1])
    return written


def tre(
    T_est_mesh_from_points: np.ndarray, T_true_points_from_mesh: np.ndarray, targets_mesh: np.ndarray
) -> np.ndarray:
    """Target registration error (mm) at mesh-frame targets."""
    # A target at x in the mesh is at T_true x in the points frame; the estimate maps it back.
    back = apply_transform(T_est_mesh_from_points, apply_transform(T_true_points_from_mesh, targets_mesh))
    return np.linalg.norm(back - targets_mesh, axis=1)


def outer_faces(mesh: Mesh) -> np.ndarray:
    """(M,) bool: the faces a probe or scanner can reach from outside.

    A face is kept when a ray leaving it along its outward normal escapes without hitting
    the mesh again. That drops cavity shells (the cranial cavity's surface), the inner
    table where it joins the outer one through foramina or a cut, and inserts inside a
    phantom's shell. If almost nothing would be left (an inside-out or very open mesh),
    every face is kept.
    """
    o3d = open3d()

    tri = mesh.vertices[mesh.faces]
    normal = triangle_normals(tri)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 0
    unit = np.zeros_like(normal)
    unit[ok] = normal[ok] / length[ok, None]
    center = mesh.vertices.mean(axis=0)
    eps = 1e-4 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor((mesh.vertices - center).astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    rays = np.hstack([tri.mean(axis=1) - center + eps * unit, unit]).astype(np.float32)
    hits = scene.count_intersections(o3d.core.Tensor(rays)).numpy()
    keep = ok & (hits == 0)
    if keep.sum() < 0.05 * len(keep):
        return np.ones(len(keep), bool)
    return keep


def outer_surface(mesh: Mesh) -> Mesh:
    """The part of the mesh a probe or scanner can reach (:func:`outer_faces`):
    registering digitizer points against the rest invites matches to the wrong side of
    the bone."""
    keep = outer_faces(mesh)
    if keep.all():
        return mesh
    faces = mesh.faces[keep]
    used, local = np.unique(faces, return_inverse=True)
    return Mesh(mesh.vertices[used], local.reshape(-1, 3))
