"""Handle-force scenarios: where the tip starts and where the surgeon pushes it.

A scenario picks surface targets on the mesh (mesh frame) and returns, per tick, the
point the simulated hand pulls the tip toward and the free-motion speed of that pull.
Targets sit below the surface (``c - depth * n``), so every push drives the tip into the
forbidden region unless the fixture stops it. For a fixture set
(:func:`make_set_scenario`) "below" is the forbidden side of each fixture: into a
keep-out structure, out through a keep-in wall.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctfix.covtree import FEATURE_EDGE, FEATURE_FACE, FEATURE_VERTEX, CovarianceTree
from ctfix.runtime.tool import ToolModel
from ctfix.runtime.virtual_fixtures.mesh import segment_clearance_mm

SCENARIOS = ("approach", "slide", "corner", "insertion", "plane", "random", "lever", "forbidden")
# The hand's sideways push on the handle in the random scenario with a shaft, and in
# lever: a lateral force at the tip and a torque that tilts the tool (N, N mm).
LATERAL_FORCE_N = (0.3, 2.0)
LATERAL_TORQUE_NMM = (80.0, 300.0)
LEVER_FORCE_N, LEVER_TORQUE_NMM = 0.5, 250.0


@dataclass
class Segment:
    """Pull toward ``target`` (mesh frame, mm) at ``speed`` (mm/s) until ``t_end`` (s).

    ``force_n`` and ``torque_nmm`` (mesh frame) are added to the hand's wrench: a push
    on the handle sideways that tilts the tool about its tip.
    """

    t_end: float
    target: np.ndarray
    speed: float
    velocity: np.ndarray | None = None  # the target moves (slide) at this rate, mm/s
    force_n: np.ndarray | None = None
    torque_nmm: np.ndarray | None = None

    def target_at(self, t: float, t_start: float) -> np.ndarray:
        if self.velocity is None:
            return self.target
        return self.target + self.velocity * (t - t_start)


def _lateral_pushes(segments: list[Segment], rng: np.random.Generator) -> None:
    """Give each segment a random sideways push on the handle (a shaft is guarded).

    Horizontal force and torque: at the tool's home pose the wrist tilts about the x
    axis only, so the torques lean on it and roll turns the rest into tilt later.
    """
    for seg in segments:
        side = rng.normal(size=3)
        side[2] = 0.0
        side /= max(np.linalg.norm(side), 1e-12)
        axis = np.array([rng.choice([-1.0, 1.0]), 0.5 * rng.normal(), 0.0])
        seg.force_n = float(rng.uniform(*LATERAL_FORCE_N)) * side
        seg.torque_nmm = float(rng.uniform(*LATERAL_TORQUE_NMM)) * axis / np.linalg.norm(axis)


def _lever(tree: CovarianceTree, tool, rng: np.random.Generator, candidates: int = 256) -> Scenario:
    """The burr rests on an upward face while the hand levers the handle sideways.

    Of random upward faces ``c`` (normal ``n``), the start ``c + (r + 1) n`` is taken
    whose vertical shaft clears the mesh by 1 mm and from which, tilted toward ``+-y``
    (the wrist's tilt axis at home is x) by the smallest angle in 10..50 degrees, the
    shaft meets the mesh 3 mm or more behind the tip while the burr has 5 mm of room
    toward it: the shaft, not the burr, meets the structure first (a cavity's rim).
    Without such a face (a convex mesh) the lever pushes on an upward face toward +y.
    """
    r = tool.burr_radius_mm
    shaft_r, length = tool.shaft_radius_mm, tool.shaft_length_mm if tool.has_shaft else 60.0
    normals = tree.topology.face_normals
    up = np.flatnonzero(normals[:, 2] > 0.7)
    faces = (
        rng.choice(up, size=min(candidates, len(up)), replace=False) if len(up) else rng.integers(len(normals), size=1)
    )
    z = np.array([0.0, 0.0, 1.0])
    best = None
    for f in faces:
        c, n = _feature_point(tree, FEATURE_FACE, int(f))
        tip = c + (r + 1.0) * n
        if tree.features_near_segment(tip + 3.0 * z, tip + length * z, shaft_r + 1.0).distance.size:
            continue  # the vertical shaft at the start is not clear
        for e in (np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])):
            for deg in (10.0, 20.0, 30.0, 40.0, 50.0):
                if best is not None and deg >= best[0]:
                    break
                th = np.deg2rad(deg)
                u = np.cos(th) * z + np.sin(th) * e
                if len(tree.features_near_segment(tip + 3.0 * u, tip + length * u, shaft_r + 0.5)):
                    if tree.closest_point(tip + 5.0 * e).signed_distance > r + 1.0:
                        best = (deg, tip, n, e)
                    break
    if best is None:
        c, n = _feature_point(tree, FEATURE_FACE, _upper_face(tree, rng))
        best = (None, c + (r + 1.0) * n, n, np.array([0.0, 1.0, 0.0]))
    _, tip, n, e = best
    # The torque about n x e tilts the shaft's far end toward e.
    push = Segment(1e9, tip - 3.0 * n, 5.0, force_n=LEVER_FORCE_N * e, torque_nmm=LEVER_TORQUE_NMM * np.cross(z, e))
    return Scenario("lever", tip, n, [push])


@dataclass
class Scenario:
    """Start point, outward normal there, and the pull segments, all in the mesh frame."""

    name: str
    start: np.ndarray
    start_normal: np.ndarray
    segments: list[Segment]


def _feature_point(tree: CovarianceTree, kind: int, fid: int) -> tuple[np.ndarray, np.ndarray]:
    """A point on a feature and its outward (pseudo)normal."""
    mesh, topo = tree.mesh, tree.topology
    if kind == FEATURE_FACE:
        p = mesh.vertices[mesh.faces[fid]].mean(axis=0)
    elif kind == FEATURE_EDGE:
        p = mesh.vertices[topo.edges[fid]].mean(axis=0)
    else:
        p = mesh.vertices[fid]
    return p, topo.feature_normals[topo.global_feature_id(kind, fid)]


def _upper_face(tree: CovarianceTree, rng) -> int:
    """A face that points up (reachable by a vertical tool from above)."""
    n = tree.topology.face_normals
    area_ok = np.flatnonzero(n[:, 2] > 0.7)
    return int(rng.choice(area_ok)) if len(area_ok) else int(rng.integers(len(n)))


def _sharpest_vertex(tree: CovarianceTree) -> int:
    """The vertex with the largest angle deficit among upward-facing ones (a corner)."""
    mesh = tree.mesh
    tri = mesh.vertices[mesh.faces]
    angles = np.zeros(len(mesh.vertices))
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-300)
        np.add.at(angles, mesh.faces[:, k], np.arccos(np.clip(cos, -1, 1)))
    deficit = 2 * np.pi - angles
    up = tree.topology.vertex_normals[:, 2] > 0.3
    deficit[~up] = -np.inf
    return int(np.argmax(deficit))


def forbidden_point(
    tree: CovarianceTree, sign: float, offset_mm: float, depth_mm: float, rng: np.random.Generator, tries: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """A point ``depth_mm`` past a fixture's margin on its forbidden side, and the way deeper.

    The clearance ``sign * d - offset_mm`` (``d`` the signed distance) is continuous, so
    along a path from a point on the allowed side through a surface point to a point
    deeper than ``depth_mm`` bisection finds one at ``-depth_mm``: into a keep-out mesh
    the path ends at its deepest interior point (:func:`~ctfix.runtime.virtual_fixtures.set.deepest_point`),
    out of a keep-in mesh it runs along the face normal.

    Parameters
    ----------
    tree : CovarianceTree
    sign : float
        +1 keep-out, -1 keep-in.
    offset_mm : float
        Margin plus burr radius.
    depth_mm : float
        > 0, mm past the margin.
    rng : numpy.random.Generator
        Picks the surface points tried.
    tries : int

    Returns
    -------
    point : numpy.ndarray
        (3,) the start, mesh frame.
    deeper : numpy.ndarray
        (3,) a point farther onto the forbidden side, for the first push.

    Raises
    ------
    ValueError
        No point of that depth (a keep-out structure thinner than it).
    """
    from ctfix.runtime.virtual_fixtures.set import deepest_point

    def clearance(x):
        return sign * tree.closest_point(x).signed_distance - offset_mm

    if sign > 0:
        core, core_depth, _ = deepest_point(tree, need_mm=depth_mm - offset_mm + 1e-3)
        if core_depth + offset_mm < depth_mm:
            raise ValueError(
                f"no point is {depth_mm:g} mm past the margin: the mesh is at most {core_depth + offset_mm:.3f} mm deep"
            )
    topo = tree.topology
    for _ in range(tries):
        f = int(rng.integers(topo.n_faces))
        c = tree.mesh.vertices[tree.mesh.faces[f]].mean(axis=0)
        n = topo.face_normals[f]
        outside = c + sign * (offset_mm + 1.0) * n
        end = core if sign > 0 else c + (depth_mm + offset_mm + 5.0) * n
        path = [outside, c, end]
        lengths = np.array([np.linalg.norm(path[1] - path[0]), np.linalg.norm(path[2] - path[1])])

        def at(u, path=path, lengths=lengths):
            s = u * lengths.sum()
            if s <= lengths[0]:
                return path[0] + (path[1] - path[0]) * (s / lengths[0])
            return path[1] + (path[2] - path[1]) * ((s - lengths[0]) / max(lengths[1], 1e-12))

        lo, hi = 0.0, 1.0
        if not (clearance(at(lo)) > -depth_mm > clearance(at(hi))):
            continue
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if clearance(at(mid)) > -depth_mm else (lo, mid)
        point = at(hi)
        deeper = end if sign > 0 else point + 10.0 * n
        return point, deeper
    raise ValueError(f"found no point {depth_mm:g} mm past the margin in {tries} tries")


def _start_clearance_mm(tree: CovarianceTree, tool, tip: np.ndarray) -> float:
    """Clearance of a vertical tool with its tip at ``tip``: the burr's (a capsule of no
    length), and its shaft's."""
    burr = segment_clearance_mm(tree, tip, tip, tool.burr_radius_mm)
    if not tool.has_shaft:
        return burr
    end = tip + np.array([0.0, 0.0, tool.shaft_length_mm])
    return min(burr, segment_clearance_mm(tree, tip, end, tool.shaft_radius_mm))


def make_scenario(
    name: str,
    tree: CovarianceTree,
    duration_s: float,
    rng: np.random.Generator,
    max_speed_mm_s: float = 50.0,
    tool: ToolModel | None = None,
    start_depth_mm: float = 1.0,
) -> Scenario:
    """Build one of :data:`SCENARIOS` on the mesh of ``tree``.

    ``tool`` (default: a point tip) shapes ``lever`` (:func:`_lever`) and, with a shaft,
    gives the ``random`` pushes sideways pushes on the handle (:func:`_lateral_pushes`).
    ``forbidden`` starts the tip ``start_depth_mm`` inside the burr's margin of the mesh
    (:func:`forbidden_point`) and pushes it deeper, then as ``random``.

    Raises
    ------
    ValueError
        Unknown scenario name, or no start that deep.
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    tool = ToolModel() if tool is None else tool
    if name == "forbidden":
        start, deeper = forbidden_point(tree, 1.0, tool.burr_radius_mm, start_depth_mm, rng)
        rest = make_scenario("random", tree, duration_s, rng, max_speed_mm_s, tool)
        return _starting_deeper(name, start, deeper, rest, duration_s)
    if name == "lever":
        lever = _lever(tree, tool, rng)
        lever.segments[0].t_end = duration_s
        return lever
    if name == "corner":
        c, n = _feature_point(tree, FEATURE_VERTEX, _sharpest_vertex(tree))
    else:
        c, n = _feature_point(tree, FEATURE_FACE, _upper_face(tree, rng))
    if name == "random":
        # A start 5 mm along an upward face's normal can still be within reach of other
        # bone (a cavity's floor under its roof): the first of 64 whose tool is clear by 1 mm.
        for _ in range(64):
            if _start_clearance_mm(tree, tool, c + 5.0 * n) >= 1.0:
                break
            c, n = _feature_point(tree, FEATURE_FACE, _upper_face(tree, rng))
    if name == "approach":
        return Scenario(name, c + 10.0 * n, n, [Segment(duration_s, c - 5.0 * n, 20.0)])
    if name == "slide":
        t = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        t /= np.linalg.norm(t)
        return Scenario(name, c + 1.0 * n, n, [Segment(duration_s, c - 3.0 * n, 15.0, velocity=10.0 * t)])
    if name == "corner":
        return Scenario(name, c + 8.0 * n, n, [Segment(duration_s, c - 5.0 * n, 30.0)])
    if name in ("insertion", "plane"):
        # Push down the tool axis and sideways at once: the fixture keeps what it allows.
        side = rng.normal(size=3)
        side -= side[2] * np.array([0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        start = c + 8.0 * n + np.array([0.0, 0.0, 4.0])
        return Scenario(name, start, n, [Segment(duration_s, start - np.array([0.0, 0.0, 30.0]) + 10.0 * side, 20.0)])
    # random: faces, edges (convex and concave) and vertices, pushed at up to max speed.
    segments, t = [], 0.0
    topo = tree.topology
    start_c = c
    while t < duration_s:
        kind = int(rng.integers(3))
        count = (topo.n_faces, topo.n_edges, topo.n_vertices)[kind]
        for _ in range(50):
            fid = int(rng.integers(count))
            p, nn = _feature_point(tree, kind, fid)
            if nn[2] > -0.2 and np.linalg.norm(p - start_c) < 60.0:
                break
        t = min(t + float(rng.uniform(0.3, 1.0)), duration_s)
        segments.append(Segment(t, p - 3.0 * nn, float(rng.uniform(5.0, max_speed_mm_s))))
    if tool.has_shaft:
        _lateral_pushes(segments, rng)
    return Scenario(name, c + 5.0 * n, n, segments)


def _starting_deeper(name: str, start, deeper, rest: Scenario, duration_s: float) -> Scenario:
    """``rest``'s pushes after a first second pulling from ``start`` toward ``deeper``."""
    first = min(1.0, duration_s)
    segments = [Segment(first, deeper, 20.0)]
    for seg in rest.segments:
        if seg.t_end > first:
            segments.append(seg)
    normal = (start - deeper) / max(np.linalg.norm(start - deeper), 1e-12)
    return Scenario(name, np.asarray(start, float), normal, segments)


def set_start(
    fixture_set,
    rng: np.random.Generator,
    clearance_mm: float = 1.0,
    candidates: int = 64,
    tool: ToolModel | None = None,
) -> np.ndarray:
    """A tip start that clears every fixture of a set by ``clearance_mm``, near them all.

    Candidates are each keep-in region's deepest point and points ``margin + burr +
    clearance_mm + u`` (``u`` in 0..4 mm) off random faces of every fixture, on its
    allowed side; of those that clear every fixture, the one with the smallest sum of
    clearances (capped at 50 mm) is taken, so the pushes soon reach every structure.

    Parameters
    ----------
    fixture_set : ctfix.runtime.virtual_fixtures.set.FixtureSet
    rng : numpy.random.Generator
    clearance_mm : float
    candidates : int
        Faces tried per fixture.
    tool : ToolModel, optional
        With a shaft, a candidate must also keep the shaft (vertical, as the tool starts)
        ``clearance_mm`` clear of every keep-out fixture's margin.

    Raises
    ------
    ValueError
        No candidate clears every fixture.
    """
    points = [d[0] for d in fixture_set.deepest_mm if d is not None]
    for tree, sign, offset in zip(fixture_set.trees, fixture_set.signs, fixture_set.offsets_mm):
        faces = rng.integers(tree.topology.n_faces, size=candidates)
        centre = tree.mesh.vertices[tree.mesh.faces[faces]].mean(axis=1)
        lift = offset + clearance_mm + rng.uniform(0.0, 4.0, size=(candidates, 1))
        points.extend(centre + sign * lift * tree.topology.face_normals[faces])
    points = np.asarray(points)
    g = fixture_set.clearances_mm(points)
    ok = g.min(axis=1) >= clearance_mm
    if tool is not None and tool.has_shaft:
        up = np.array([0.0, 0.0, tool.shaft_length_mm])
        for tree, sign, spec in zip(fixture_set.trees, fixture_set.signs, fixture_set.fixtures):
            if sign > 0:
                for i in np.flatnonzero(ok):
                    gap = segment_clearance_mm(tree, points[i], points[i] + up, tool.shaft_radius_mm + spec.margin_mm)
                    ok[i] = gap >= clearance_mm
    if not ok.any():
        raise ValueError(
            f"{fixture_set.path}: no start point clears every fixture by {clearance_mm} mm "
            f"(tried {len(points)} near the fixtures); the margins may leave no room"
        )
    score = np.minimum(g, 50.0).sum(axis=1)
    return points[np.flatnonzero(ok)[np.argmin(score[ok])]].copy()


def make_set_scenario(
    fixture_set,
    duration_s: float,
    rng: np.random.Generator,
    max_speed_mm_s: float = 50.0,
    start: np.ndarray | None = None,
    reach_mm: float = 60.0,
    tool: ToolModel | None = None,
    forbidden: tuple[int, float] | None = None,
    lever: bool = False,
) -> Scenario:
    """The ``random`` scenario for a fixture set: push toward every fixture in turn.

    With ``forbidden = (k, depth_mm)`` it is the ``forbidden`` scenario: the tip starts
    ``depth_mm`` past fixture ``k``'s margin on its forbidden side (:func:`forbidden_point`)
    and is pulled deeper for the first second, then pushed as in ``random``.

    Each segment takes the next fixture of a shuffled round (so each keep-out margin and
    each keep-in wall is pushed at), a random face, edge or vertex of it within
    ``reach_mm`` of the start, and pulls toward 3 mm beyond it on the forbidden side at
    5 mm/s to ``max_speed_mm_s`` for 0.3-1 s.

    With ``lever`` it is the ``lever`` scenario for a set: each segment pulls slowly (5 mm/s)
    toward its feature while the hand levers the handle toward it (the single-mesh lever's
    force and torque, horizontal toward the feature), so the shaft is laid against the
    structures rather than the burr pushed into them.

    Parameters
    ----------
    fixture_set : ctfix.runtime.virtual_fixtures.set.FixtureSet
    duration_s : float
    rng : numpy.random.Generator
    max_speed_mm_s : float
    start : numpy.ndarray, optional
        (3,) start in the structures' frame (default :func:`set_start`).
    reach_mm : float
    tool : ToolModel, optional
        With a shaft, the start also clears the vertical shaft (:func:`set_start`) and
        each segment gets a sideways push on the handle (:func:`_lateral_pushes`).

    Returns
    -------
    Scenario
        Named ``random`` (or ``lever``), in the structures' frame.
    """
    tool = ToolModel() if tool is None else tool
    deeper = None
    if forbidden is not None:
        k, depth_mm = forbidden
        tree, sign, offset = fixture_set.trees[k], fixture_set.signs[k], fixture_set.offsets_mm[k]
        start, deeper = forbidden_point(tree, sign, offset, depth_mm, rng)
    start = set_start(fixture_set, rng, tool=tool) if start is None else np.asarray(start, float)
    trees, signs = fixture_set.trees, fixture_set.signs
    segments, t, order = [], 0.0, []
    while t < duration_s:
        if not order:
            order = list(rng.permutation(len(trees)))
        k = int(order.pop())
        tree, topo = trees[k], trees[k].topology
        for _ in range(50):
            kind = int(rng.integers(3))
            fid = int(rng.integers((topo.n_faces, topo.n_edges, topo.n_vertices)[kind]))
            p, nn = _feature_point(tree, kind, fid)
            if np.linalg.norm(p - start) < reach_mm:
                break
        t = min(t + float(rng.uniform(0.3, 1.0)), duration_s)
        if lever:
            e = p - start
            e[2] = 0.0
            e /= max(float(np.linalg.norm(e)), 1e-12)
            z = np.array([0.0, 0.0, 1.0])
            # The torque about z x e tilts the shaft's far end toward e (as the single-mesh lever).
            segments.append(
                Segment(
                    t,
                    p - 3.0 * signs[k] * nn,
                    5.0,
                    force_n=LEVER_FORCE_N * e,
                    torque_nmm=LEVER_TORQUE_NMM * np.cross(z, e),
                )
            )
        else:
            segments.append(Segment(t, p - 3.0 * signs[k] * nn, float(rng.uniform(5.0, max_speed_mm_s))))
    if tool.has_shaft and not lever:
        _lateral_pushes(segments, rng)
    if deeper is not None:
        return _starting_deeper("forbidden", start, deeper, Scenario("random", start, start, segments), duration_s)
    g = fixture_set.clearances_mm(start)
    nearest = int(np.argmin(g))
    c = trees[nearest].closest_point(start)
    normal = signs[nearest] * c.normal
    return Scenario("lever" if lever else "random", start, normal, segments)
