"""Per-feature margin inflation (the registration's uncertainty in every row), against
independent truths: a uniform inflation is the same fixture as a wider margin, and a
varying one keeps the tool clear of the inflated margin measured with Open3D."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
import trimesh
from test_compiled_tick import hand_force, lockstep

from ctfix.covtree import CovarianceTree
from ctfix.mesh import Mesh
from ctfix.runtime.control import ControlConfig
from ctfix.runtime.robot.markI import MarkIGeometry
from ctfix.runtime.tick import make_controller
from ctfix.runtime.virtual_fixtures.mesh import MeshFixtures
from ctfix.sim.run import Placement, SimConfig
from ctfix.sim.scenarios import make_scenario

RADIUS_MM = 10.0
TOLERANCE_MM = 0.05


@pytest.fixture(scope="module")
def ball():
    m = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS_MM)
    return CovarianceTree.build(Mesh(np.asarray(m.vertices, float), np.asarray(m.faces)))


def field_mm(points):
    """An inflation that grows across the ball: 0.1 mm at z = -R to 0.9 mm at z = +R."""
    return 0.1 + 0.8 * (np.asarray(points)[..., 2] + RADIUS_MM) / (2 * RADIUS_MM)


def per_feature(tree, vertex_values):
    """Each face, edge and vertex the largest of its vertices' values (a linear field's
    maximum over a triangle or segment is at a vertex)."""
    topo = tree.topology
    return np.concatenate(
        [vertex_values[tree.mesh.faces].max(axis=1), vertex_values[topo.edges].max(axis=1), vertex_values]
    )


@pytest.mark.parametrize("name, shaft", [("random", True), ("approach", False), ("lever", True)])
def test_a_uniform_inflation_is_a_wider_margin(ball, name, shaft):
    control = ControlConfig(tool_radius_mm=0.5, shaft_length_mm=40.0 if shaft else 0.0, shaft_radius_mm=0.8)
    sc = make_scenario(name, ball, 1.0, np.random.default_rng(3), tool=control.tool)
    n_features = len(ball.topology.feature_normals)
    inflated = lambda T: MeshFixtures([ball], T, ["keep_out"], [0.2], inflations_mm=[np.full(n_features, 0.3)])  # noqa: E731
    wider = lambda T: MeshFixtures([ball], T, ["keep_out"], [0.5])  # noqa: E731
    config = SimConfig()
    place = Placement.at_start(sc, config, MarkIGeometry())
    a = make_controller(place.model, [inflated(place.T_mesh_from_robot)], control)
    b = make_controller(place.model, [wider(place.T_mesh_from_robot)], control)
    q = place.q0.copy()
    for i in range(600):
        dx = a.desired_from_wrench(hand_force(sc, place, control, q, i))
        ra, rb = a.tick(q, dx), b.tick(q, dx)
        assert np.abs(ra.dq - rb.dq).max() <= 1e-12, i
        assert ra.clearances_mm[0] == pytest.approx(rb.clearances_mm[0], abs=1e-12)
        q = q + ra.dq


@pytest.mark.parametrize("name, shaft", [("random", True), ("approach", False), ("random", False)])
def test_a_varying_inflation_holds_against_open3d(ball, name, shaft):
    control = ControlConfig(tool_radius_mm=0.5, shaft_length_mm=40.0 if shaft else 0.0, shaft_radius_mm=0.5)
    margin = 0.2
    inflation = per_feature(ball, field_mm(ball.mesh.vertices))
    # The scenario starts clear of the largest inflated margin (0.9 mm at the top).
    start_tool = replace(control.tool, burr_radius_mm=control.tool_radius_mm + margin + 0.9)
    sc = make_scenario(name, ball, 2.0, np.random.default_rng(5), tool=start_tool)
    place = Placement.at_start(sc, SimConfig(), MarkIGeometry())
    make = lambda T: MeshFixtures([ball], T, ["keep_out"], [margin], inflations_mm=[inflation])  # noqa: E731
    ctl = make_controller(place.model, [make(place.T_mesh_from_robot)], control)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(ball.mesh.vertices.astype(np.float32)), o3d.core.Tensor(ball.mesh.faces.astype(np.uint32))
    )
    q, tips, engaged = place.q0.copy(), [], 0
    for i in range(int(2.0 * control.rate_hz)):
        res = ctl.tick(q, ctl.desired_from_wrench(hand_force(sc, place, control, q, i)))
        assert not res.fail_safe, (i, res.status)
        engaged += res.mode == "fixture"
        q = q + res.dq
        tip = place.to_mesh(place.model.tip(q))
        axis = place.T_mesh_from_robot[:3, :3] @ place.model.tool_axis(q)
        tips.append([(tip - t * control.shaft_length_mm * axis, r) for t, r in _tool_points(control)])
    assert engaged > 50
    for i, points in enumerate(tips):
        pts = np.array([p for p, _ in points])
        radii = np.array([r for _, r in points])
        ans = scene.compute_closest_points(o3d.core.Tensor(pts.astype(np.float32)))
        closest = ans["points"].numpy().astype(float)
        sd = scene.compute_signed_distance(o3d.core.Tensor(pts.astype(np.float32)), nsamples=5).numpy()
        # The field at the true closest point, which every feature there bounds from above.
        clearance = sd - radii - margin - field_mm(closest)
        assert clearance.min() >= -TOLERANCE_MM, (i, clearance.min())


def _tool_points(control):
    ts = [0.0] if control.shaft_length_mm == 0 else np.linspace(0.0, 1.0, 9)
    return [(t, control.tool_radius_mm if t == 0 else control.shaft_radius_mm) for t in ts]


def test_bad_inflation_is_refused(ball):
    n = len(ball.topology.feature_normals)
    for bad in (np.zeros(n - 1), np.full(n, -0.1), np.full(n, np.nan)):
        with pytest.raises(ValueError, match="inflation needs"):
            MeshFixtures([ball], np.eye(4), ["keep_out"], [0.0], inflations_mm=[bad])
    with pytest.raises(ValueError, match="inflation arrays"):
        MeshFixtures([ball], np.eye(4), ["keep_out"], [0.0], inflations_mm=[None, None])


def test_compiled_and_reference_agree_with_inflation(ball):
    inflation = per_feature(ball, field_mm(ball.mesh.vertices))
    control = ControlConfig(tool_radius_mm=0.5, shaft_length_mm=40.0, shaft_radius_mm=0.8)
    sc = make_scenario("random", ball, 1.0, np.random.default_rng(8), tool=control.tool)
    make = lambda T: MeshFixtures([ball], T, ["keep_out"], [0.2], [1.0], [5.0], inflations_mm=[inflation])  # noqa: E731
    worst, seen = lockstep(make, sc, control, 800)
    assert worst <= 1e-9 and "fixture" in seen
