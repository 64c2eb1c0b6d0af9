"""Open3D's RaycastingScene as the independent oracle of the runtime's clearances
(float32; a signed distance's sign by 5 rays, since one ray's sign flips at an edge)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

# Spacing of the points sampled along a shaft, mm.
SHAFT_STEP_MM = 0.1


def _scene(vertices, faces) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
    )
    return scene


def _query(points) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))


def open3d_signed_distance(vertices, faces, points) -> np.ndarray:
    """(K,) signed distance of each point to the mesh (negative inside), mm."""
    return _scene(vertices, faces).compute_signed_distance(_query(points), nsamples=5).numpy().astype(float)


def shaft_points(tip_mm, end_mm, step_mm: float = SHAFT_STEP_MM) -> np.ndarray:
    """(ticks, P, 3) points every ``step_mm`` along each recorded shaft axis, both ends included."""
    length = float(np.linalg.norm(end_mm[0] - tip_mm[0]))
    u = np.linspace(0.0, 1.0, int(np.ceil(length / step_mm)) + 1)
    return tip_mm[:, None, :] + u[None, :, None] * (end_mm - tip_mm)[:, None, :]


def open3d_shaft_clearance(vertices, faces, tip_mm, end_mm, offset_mm, sign: float = 1.0) -> np.ndarray:
    """(ticks,) smallest clearance of the shaft axis points beyond ``offset_mm``, by Open3D.

    The points are at most :data:`SHAFT_STEP_MM` apart along a segment, so where each lies
    farther than half that from the surface, no part of the segment crosses it: every
    point is on its tip's side (the tip's 5-ray sign) and its unsigned distance, cheap, is
    its signed one. A shaft with a point nearer than that is measured point by point.
    """
    scene = _scene(vertices, faces)
    pts = shaft_points(np.asarray(tip_mm, float), np.asarray(end_mm, float))
    unsigned = scene.compute_distance(_query(pts)).numpy().astype(float).reshape(pts.shape[:2])
    step = float(np.linalg.norm(pts[0, 1] - pts[0, 0])) if pts.shape[1] > 1 else 0.0
    side = np.sign(scene.compute_signed_distance(_query(pts[:, 0]), nsamples=5).numpy().astype(float))
    sd = side[:, None] * unsigned
    near = unsigned.min(axis=1) <= step / 2 + 1e-4  # float32 slack
    if near.any():
        sd[near] = scene.compute_signed_distance(_query(pts[near]), nsamples=5).numpy().reshape(-1, pts.shape[1])
    return (sign * sd).min(axis=1) - offset_mm
