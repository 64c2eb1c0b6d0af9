"""Registration errors to simulate a fixture set against: a given transform, or the errors
of fresh simulated scans registered by ctfix, never drawn from the covariance under test.

Every pose is ``T_registered_from_true``: a point ``x`` of a structure mesh really sits
at ``T x`` in the registered frame the fixtures guard (the uncertainty model's
``x + w x (x - c) + v``, docs/method.md).
"""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np

from ctfix.covtree import CovarianceTree
from ctfix.errors import InputError
from ctfix.mesh import Mesh, load_mesh
from ctfix.register.register import register
from ctfix.register.scan import ScanConfig, outer_faces, outer_surface, simulate_scan
from ctfix.register.transform import load_json

SAMPLE = "sample"
# The scans sampled: as the register stage simulates one when a pipeline has no points
# (RegisterConfig.scan: the cranial cap, 200 points, 0.25 mm, 5 % outliers, 30 degrees).
SCAN = ScanConfig(points=200, noise_mm=0.25, region="cap", outliers=0.05, rotation_deg=30.0)
# A scan whose registration fails its verdict never reaches the runtime: another is drawn,
# up to this many times the trials asked for.
MAX_DRAWS_PER_TRIAL = 5


def sampled_registrations(mesh: Mesh, seed: int = 0, scan: ScanConfig = SCAN):
    """Registrations of fresh simulated scans of ``mesh``, each by
    :func:`ctfix.register.register.register` (``auto``) on the mesh's outer surface: an
    endless generator of ``(T_registered_from_true, registration)``, or ``(None, registration)``
    for one that failed its verdict (it never reaches the runtime).

    Scan ``i`` uses seed ``seed * 100_003 + i``.
    """
    tree = CovarianceTree.build(outer_surface(mesh))
    reach = outer_faces(mesh)
    drawn = 0
    while True:
        cfg = replace(scan, seed=seed * 100_003 + drawn)
        drawn += 1
        s = simulate_scan(
            mesh,
            cfg.points,
            cfg.noise_mm,
            cfg.region,
            cfg.outliers,
            cfg.rotation_deg,
            cfg.offset_mm,
            seed=cfg.seed,
            reachable=reach,
        )
        reg = register(tree, s.points, method="auto")
        yield (reg.T_mesh_from_points @ s.T_points_from_mesh if reg.passed else None), reg


def sampled_true_poses(mesh: Mesh, trials: int, seed: int = 0, scan: ScanConfig = SCAN) -> tuple[list, dict]:
    """``trials`` registration errors of simulated scans of ``mesh`` that passed their
    verdict (:func:`sampled_registrations`).

    Returns
    -------
    poses : list of numpy.ndarray
        ``T_registered_from_true`` of each.
    stats : dict
        ``scans`` drawn, ``failed`` verdicts, and the true error's largest displacement
        over the mesh's vertices per trial (``error_mm``: median and max).

    Raises
    ------
    InputError
        Fewer than ``trials`` of ``MAX_DRAWS_PER_TRIAL * trials`` scans registered.
    """
    poses, drawn, errors = [], 0, []
    registrations = sampled_registrations(mesh, seed, scan)
    while len(poses) < trials:
        if drawn >= MAX_DRAWS_PER_TRIAL * trials:
            raise InputError(None, f"only {len(poses)} of {drawn} simulated scans passed their registration verdict")
        T, _ = next(registrations)
        drawn += 1
        if T is None:
            continue
        poses.append(T)
        moved = mesh.vertices @ (T[:3, :3] - np.eye(3)).T + T[:3, 3]
        errors.append(float(np.linalg.norm(moved, axis=1).max()))
    stats = {
        "scans": drawn,
        "failed": drawn - len(poses),
        "error_mm": {"median": float(np.median(errors)), "max": float(np.max(errors))},
    }
    return poses, stats


def true_poses(source: str, fixture_set, trials: int, seed: int = 0) -> tuple[list, dict]:
    """The poses ``--registration-error`` names: a transform JSON (one trial) or ``sample``.

    ``sample`` scans the mesh the set's ``[registration] mesh`` names.

    Raises
    ------
    InputError
        An unreadable transform, several trials of one transform, ``sample`` without a
        ``[registration] mesh``.
    """
    if source != SAMPLE:
        if trials != 1:
            raise InputError(source, f"a given registration error is one trial, not {trials} (--trials is for sample)")
        return [load_json(source)], {"source": str(source)}
    mesh_path = _registered_mesh(fixture_set)
    poses, stats = sampled_true_poses(load_mesh(mesh_path), trials, seed)
    return poses, {"source": SAMPLE, "mesh": str(mesh_path), "scan": _scan_record(SCAN), **stats}


def _registered_mesh(fixture_set) -> os.PathLike:
    r = fixture_set.registration
    if r is None or r.mesh is None:
        raise InputError(
            fixture_set.path,
            "--registration-error sample scans the mesh the registration is of: give it as [registration] mesh",
        )
    return r.mesh


def _scan_record(scan: ScanConfig) -> dict:
    return {"points": scan.points, "noise_mm": scan.noise_mm, "region": scan.region, "outliers": scan.outliers}


__all__ = ["SAMPLE", "SCAN", "sampled_registrations", "sampled_true_poses", "true_poses"]
