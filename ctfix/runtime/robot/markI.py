"""Kinematics of a Galen Mark I style cooperative robot (5 joints).

Joints ``q = (q1, q2, q3, roll, tilt)``:

- ``q1..q3`` (mm): carriages of a linear delta stage, sliding on three vertical rails at
  azimuths 90, 210 and 330 degrees, ``rail_radius_mm`` from the axis. Each carriage
  drives a parallelogram of arm length ``arm_mm`` to the moving platform, whose joints
  sit ``platform_radius_mm`` from its centre. The platform only translates; its centre
  ``c`` satisfies, for each rail ``i`` at planar offset ``a_i`` = (R - r) * direction,
  ``|c - (a_i, q_i)| = L`` with the platform below the carriages. The forward map is
  three-sphere trilateration; the inverse is closed form,
  ``q_i = c_z + sqrt(L^2 - |c_xy - a_i|^2)``.
- ``roll`` (rad) about the vertical axis through the platform, then ``tilt`` (rad) about
  the rolled x axis.
- The tool: ``wrist_mm`` below the platform centre to the roll/tilt centre, then the
  drill of ``tool_mm`` along the tilted -z axis to its tip.

Frames: the robot base frame has z up along the rails; all lengths in mm.
The delta Jacobian is configuration dependent: with ``u_i = c - (a_i, q_i)``, the
constraints give ``u_i . dc = (u_i)_z dq_i``, so ``dc/dq = U^-1 diag(u_z)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit

RAIL_AZIMUTHS_DEG = (90.0, 210.0, 330.0)


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _platform_kernel(q_delta, rail_xy, arm):
    """Three-sphere trilateration; returns (platform, ok)."""
    p1 = np.array([rail_xy[0, 0], rail_xy[0, 1], q_delta[0]])
    p2 = np.array([rail_xy[1, 0], rail_xy[1, 1], q_delta[1]])
    p3 = np.array([rail_xy[2, 0], rail_xy[2, 1], q_delta[2]])
    d = np.sqrt(np.sum((p2 - p1) ** 2))
    ex = (p2 - p1) / d
    i = np.sum(ex * (p3 - p1))
    ey = p3 - p1 - i * ex
    ey = ey / np.sqrt(np.sum(ey**2))
    ez = _cross(ex, ey)
    j = np.sum(ey * (p3 - p1))
    x = d / 2.0
    y = (i * i + j * j - 2.0 * i * x) / (2.0 * j)
    z2 = arm * arm - x * x - y * y
    if z2 < 0.0:
        return np.zeros(3), False
    z = np.sqrt(z2)
    a = p1 + x * ex + y * ey + z * ez
    b = p1 + x * ex + y * ey - z * ez
    return (a if a[2] < b[2] else b), True  # the platform hangs below the carriages


@njit(cache=True)
def _orientation_kernel(roll, tilt):
    cr, sr, ct, st = np.cos(roll), np.sin(roll), np.cos(tilt), np.sin(tilt)
    # Rz(roll) @ Rx(tilt)
    return np.array([[cr, -sr * ct, sr * st], [sr, cr * ct, -cr * st], [0.0, st, ct]])


@njit(cache=True)
def _tip_kernel(q, rail_xy, arm, wrist, tool):
    c, ok = _platform_kernel(q[:3], rail_xy, arm)
    R = _orientation_kernel(q[3], q[4])
    tip = c - tool * R[:, 2]
    tip[2] -= wrist
    return tip, ok


@njit(cache=True)
def _jacobian_kernel(q, rail_xy, arm, wrist, tool):
    c, ok = _platform_kernel(q[:3], rail_xy, arm)
    J = np.zeros((6, 5))
    if not ok:
        return J, ok
    u = np.empty((3, 3))
    for k in range(3):
        u[k, 0] = c[0] - rail_xy[k, 0]
        u[k, 1] = c[1] - rail_xy[k, 1]
        u[k, 2] = c[2] - q[k]
    # U^-1 by cofactors (3x3, no LAPACK call), then scale column k by u_kz.
    det = (
        u[0, 0] * (u[1, 1] * u[2, 2] - u[1, 2] * u[2, 1])
        - u[0, 1] * (u[1, 0] * u[2, 2] - u[1, 2] * u[2, 0])
        + u[0, 2] * (u[1, 0] * u[2, 1] - u[1, 1] * u[2, 0])
    )
    if det == 0.0:
        return J, False
    for r in range(3):
        for k in range(3):
            # inverse[r, k] = cofactor[k, r] / det
            a, b = (k + 1) % 3, (k + 2) % 3
            c1, c2 = (r + 1) % 3, (r + 2) % 3
            J[r, k] = (u[a, c1] * u[b, c2] - u[a, c2] * u[b, c1]) / det * u[k, 2]
    R = _orientation_kernel(q[3], q[4])
    tool_vec = -tool * R[:, 2]
    z = np.array([0.0, 0.0, 1.0])
    x_rolled = np.array([np.cos(q[3]), np.sin(q[3]), 0.0])
    J[:3, 3] = _cross(z, tool_vec)
    J[:3, 4] = _cross(x_rolled, tool_vec)
    J[3:, 3] = z
    J[3:, 4] = x_rolled
    return J, ok


@njit(cache=True, inline="always")
def point_jacobian_kernel(J, axis, offset_mm, out):
    """Linear Jacobian of the tool point ``offset_mm`` behind the tip, into ``out``.

    The point is ``s = tip - offset_mm * axis``, fixed in the tool, so its velocity is
    ``v_tip + w x (s - tip) = v_tip + offset_mm * (axis x w)``. Allocation-free, for row
    assembly in numba; a row ``n . J_s`` is also ``n . J_tip + offset_mm (n x axis) . w``.

    Parameters
    ----------
    J : numpy.ndarray
        (6, n) tip Jacobian: rows 0-2 linear (mm), 3-5 angular (rad), per joint unit.
    axis : numpy.ndarray
        (3,) unit tool axis, wrist to tip (:meth:`MarkI.tool_axis`), same frame as ``J``.
    offset_mm : float
        Distance of the point from the tip toward the wrist (negative: beyond the tip).
    out : numpy.ndarray
        (3, n) receives the Jacobian.
    """
    for j in range(J.shape[1]):
        wx, wy, wz = J[3, j], J[4, j], J[5, j]
        out[0, j] = J[0, j] + offset_mm * (axis[1] * wz - axis[2] * wy)
        out[1, j] = J[1, j] + offset_mm * (axis[2] * wx - axis[0] * wz)
        out[2, j] = J[2, j] + offset_mm * (axis[0] * wy - axis[1] * wx)


@dataclass(frozen=True)
class MarkIGeometry:
    """Geometry and limits (defaults chosen for a bench-top delta with a 150 mm drill).

    Attributes
    ----------
    rail_radius_mm, platform_radius_mm, arm_mm : float
        Delta stage: rail circle radius, platform joint radius, parallelogram length.
    wrist_mm : float
        Platform centre to the roll/tilt centre, along -z.
    tool_mm : float
        Roll/tilt centre to the tool tip, along the tool axis.
    q_min, q_max : tuple of float
        Joint position limits (mm for q1..q3, rad for roll and tilt).
    qdot_max : tuple of float
        Joint velocity limits (mm/s, rad/s).
    """

    rail_radius_mm: float = 200.0
    platform_radius_mm: float = 50.0
    arm_mm: float = 250.0
    wrist_mm: float = 40.0
    tool_mm: float = 150.0
    q_min: tuple = (100.0, 100.0, 100.0, -np.deg2rad(170.0), -np.deg2rad(60.0))
    q_max: tuple = (420.0, 420.0, 420.0, np.deg2rad(170.0), np.deg2rad(60.0))
    qdot_max: tuple = (100.0, 100.0, 100.0, 1.0, 1.0)

    def perturbed(self, error_mm: float, seed: int = 0) -> "MarkIGeometry":
        """A copy with calibration errors of about ``error_mm`` on the lengths."""
        rng = np.random.default_rng(seed)
        e = rng.normal(0.0, error_mm, 5)
        return replace(
            self,
            rail_radius_mm=self.rail_radius_mm + e[0],
            platform_radius_mm=self.platform_radius_mm + e[1],
            arm_mm=self.arm_mm + e[2],
            wrist_mm=self.wrist_mm + e[3],
            tool_mm=self.tool_mm + e[4],
        )


class MarkI:
    """Forward and inverse kinematics and the 6x5 Jacobian of the Mark I.

    Satisfies :class:`ctfix.runtime.robot.base.Robot`.

    Parameters
    ----------
    geometry : MarkIGeometry
    """

    name = "markI"
    n_joints = 5

    def __init__(self, geometry: MarkIGeometry = MarkIGeometry()):
        self.geometry = geometry
        g = geometry
        az = np.deg2rad(RAIL_AZIMUTHS_DEG)
        self.rail_xy = (g.rail_radius_mm - g.platform_radius_mm) * np.stack([np.cos(az), np.sin(az)], axis=1)
        self.q_min = np.asarray(g.q_min, float)
        self.q_max = np.asarray(g.q_max, float)
        self.qdot_max = np.asarray(g.qdot_max, float)

    # -- delta stage -------------------------------------------------------------
    def platform(self, q_delta: np.ndarray) -> np.ndarray:
        """Platform centre (3,) mm for carriage positions (3,) mm (trilateration).

        Raises
        ------
        ValueError
            If the arms cannot reach a common point (outside the workspace).
        """
        c, ok = _platform_kernel(np.asarray(q_delta, float), self.rail_xy, self.geometry.arm_mm)
        if not ok:
            raise ValueError("delta stage configuration outside the workspace")
        return c

    def delta_ik(self, platform: np.ndarray) -> np.ndarray:
        """Carriage positions (3,) mm placing the platform centre at ``platform``."""
        r2 = np.sum((platform[:2] - self.rail_xy) ** 2, axis=1)
        L2 = self.geometry.arm_mm**2
        if np.any(r2 >= L2):
            raise ValueError("platform position outside the workspace")
        return platform[2] + np.sqrt(L2 - r2)

    # -- whole arm ---------------------------------------------------------------
    def orientation(self, q: np.ndarray) -> np.ndarray:
        """Tool rotation (3, 3): roll about z, then tilt about the rolled x axis."""
        return _orientation_kernel(float(q[3]), float(q[4]))

    def tool_axis(self, q: np.ndarray) -> np.ndarray:
        """Unit drill direction, wrist to tip (straight down at zero roll and tilt)."""
        return -self.orientation(q)[:, 2]

    def tip(self, q: np.ndarray) -> np.ndarray:
        """Tool tip (3,) mm in the robot base frame.

        Raises
        ------
        ValueError
            Outside the delta stage's workspace.
        """
        g = self.geometry
        tip, ok = _tip_kernel(np.asarray(q, float), self.rail_xy, g.arm_mm, g.wrist_mm, g.tool_mm)
        if not ok:
            raise ValueError("delta stage configuration outside the workspace")
        return tip

    def pose(self, q: np.ndarray) -> np.ndarray:
        """4x4 base-from-tool transform; the tool frame's origin is the tip."""
        T = np.eye(4)
        T[:3, :3] = self.orientation(q)
        T[:3, 3] = self.tip(q)
        return T

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Analytic 6x5 Jacobian: rows 0-2 tip linear velocity (mm), 3-5 angular (rad).

        The delta block is ``U^-1 diag(u_z)`` (see the module notes); roll and tilt add
        ``axis x (tip - wrist)`` to the linear rows and their axes to the angular rows.
        """
        g = self.geometry
        J, ok = _jacobian_kernel(np.asarray(q, float), self.rail_xy, g.arm_mm, g.wrist_mm, g.tool_mm)
        if not ok:
            raise ValueError("delta stage configuration outside the workspace")
        return J

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(tip(q), tool_axis(q), jacobian(q))``, the :class:`~ctfix.runtime.robot.base.Robot` tick call.

        Raises
        ------
        ValueError
            Outside the delta stage's workspace.
        """
        return self.tip(q), self.tool_axis(q), self.jacobian(q)

    def point_jacobian(self, q: np.ndarray, offset_mm: float) -> np.ndarray:
        """Linear 3x5 Jacobian of the tool point ``offset_mm`` from the tip toward the wrist.

        The point ``tip(q) - offset_mm * tool_axis(q)``, fixed in the tool (a point of the
        shaft, see :meth:`ctfix.runtime.tool.ToolModel.shaft_segment`), moves at
        ``v_tip + w x (s - tip)``: the tip's linear rows plus
        ``offset_mm * (tool_axis x w)`` (:func:`point_jacobian_kernel`).

        Parameters
        ----------
        q : numpy.ndarray
            (5,) joint positions.
        offset_mm : float
            Distance from the tip along the axis toward the wrist (0: the tip; negative:
            beyond the tip).

        Returns
        -------
        numpy.ndarray
            (3, 5) mm per joint unit (mm for q1..q3, rad for roll and tilt), base frame.

        Raises
        ------
        ValueError
            Outside the delta stage's workspace, or a non-finite offset.
        """
        if not np.isfinite(offset_mm):
            raise ValueError(f"offset must be finite, not {offset_mm}")
        out = np.empty((3, 5))
        point_jacobian_kernel(self.jacobian(q), self.tool_axis(q), float(offset_mm), out)
        return out

    def home(self, tip_height_mm: float = -150.0) -> np.ndarray:
        """Joint vector with the tool vertical and the tip on the axis at that height."""
        platform = np.array([0.0, 0.0, tip_height_mm + self.geometry.tool_mm + self.geometry.wrist_mm])
        return np.concatenate([self.delta_ik(platform), [0.0, 0.0]])

    def ik_tip(self, tip: np.ndarray, roll: float, tilt: float) -> np.ndarray:
        """Joints placing the tip at ``tip`` with the given roll and tilt (closed form)."""
        q = np.array([0.0, 0.0, 0.0, roll, tilt])
        platform = tip - self.geometry.tool_mm * self.tool_axis(q) + np.array([0.0, 0.0, self.geometry.wrist_mm])
        q[:3] = self.delta_ik(platform)
        return q
