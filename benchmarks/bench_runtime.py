"""Full control tick (query + rows + QP) on meshes of 20k to 1.3M triangles, and the
tick time against the number of active plane constraints, for both QP back ends.

The whole tool (burr + 60 mm shaft) is timed beside the tip alone on the 1.3M-face
mesh, the same pushes for both (target: p99 <= 1.5x tip-only).

Each mesh runs the ``random`` scenario (pushes toward random faces, edges and vertices
at up to 50 mm/s) at 1 kHz with the compiled tick (``numba``, the default) and with the
Python reference tick on DAQP and on OSQP in the same run. The plane sweep repeats the
original report's experiment: K planes, all within the travel box and all in the QP,
timed per tick. Targets (DESIGN.md): p99 <= 250 us at 1M triangles (Li et al. IROS 2020:
180 Hz, 5.6 ms, at 989,376 triangles, a published figure, not rerun here); max
penetration <= 0.05 mm.

The compiled tick is timed beside an older commit's tick on the same mesh, side by side
in one run (``--against COMMIT``, a temporary git worktree of it runs
the same driver, alternating with this tree, best median of each kept), and the
temporal-bone phantom's fixture set (``ctfix phantom --kind temporal-bone``, a 1 mm burr
on a 60 mm shaft held off the structures' 0.1 mm proxies, stored by the ``ctfix
structures`` command the set names) beside the same set with the shaft on the exact
meshes, the same set without the shaft and the tip-only tick on the phantom head's
segmented skull (``--temporal-bone``, alternating rounds; beside each p99 the p99 of
every tick's best time over the rounds, which repeat the same ticks: the computation
without the machine's interruptions); that set's shaft query on the
segments of its slowest ticks with the exact meshes beside an older commit's
(``--shaft-query COMMIT``, the same worktree alternation). ``--robots`` times the whole
tool on the 1.3M-face mesh driven by the Mark I, the UR5 and the Panda in one run, the
same pushes for each (target: Panda p99 <= 1.3x the Mark I's).

    .venv/bin/python benchmarks/bench_runtime.py [--quick] [--shaft-only]
    .venv/bin/python benchmarks/bench_runtime.py --against 66c77e2 [--mesh BONE.ply]
    .venv/bin/python benchmarks/bench_runtime.py --temporal-bone [--duration 10] [--rounds 3]
    .venv/bin/python benchmarks/bench_runtime.py --shaft-query e17d774 [--duration 5]
    .venv/bin/python benchmarks/bench_runtime.py --robots [--duration 5]
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_covtree import bumpy_sphere  # noqa: E402

from ctfix.covtree import CovarianceTree  # noqa: E402
from ctfix.runtime.control import ControlConfig, FixtureController  # noqa: E402
from ctfix.runtime.robot import MarkI, make_robot  # noqa: E402
from ctfix.runtime.virtual_fixtures import MultiPlane  # noqa: E402
from ctfix.sim.run import SimConfig, simulate  # noqa: E402
from ctfix.sim.scenarios import make_scenario  # noqa: E402
from ctfix.structures.temporal_bone import SHAFT_PROXY_MM  # noqa: E402


def mesh_rows(subdivisions, duration):
    rows = []
    for sub in subdivisions:
        tree = CovarianceTree.build(bumpy_sphere(sub))
        for solver in ("numba", "daqp", "osqp"):
            res = simulate(
                tree, SimConfig(scenario="random", duration_s=duration, seed=1), ControlConfig(solver=solver)
            )
            m = res.metrics
            rows.append(
                (
                    tree.topology.n_faces,
                    solver,
                    m["tick_us"]["median"],
                    m["tick_us"]["p99"],
                    m["tick_us"]["max"],
                    m["deadline_misses"],
                    m["penetration_mm"]["max"],
                    m["max_active_rows"],
                )
            )
    return rows


def shaft_rows(subdivisions, duration, shaft_length_mm=60.0):
    """Tip-only against burr + shaft ticks on one mesh, the same pushes for both.

    The random scenario with sideways pushes on the handle (a shaft's), built once, so
    the two runs differ only in the guarded tool.
    """
    tree = CovarianceTree.build(bumpy_sphere(subdivisions))
    shaft = ControlConfig(tool_radius_mm=1.0, shaft_radius_mm=1.5, shaft_length_mm=shaft_length_mm)
    scenario = make_scenario("random", tree, duration, np.random.default_rng(1), tool=shaft.tool)
    out = {}
    for label, control in (("tip only", ControlConfig(tool_radius_mm=1.0)), ("burr + shaft", shaft)):
        m = simulate(tree, SimConfig(duration_s=duration, seed=1), control, scenario=scenario).metrics
        out[label] = (m["tick_us"]["median"], m["tick_us"]["p99"], m["max_active_rows"], m.get("shaft"))
    return tree.topology.n_faces, out


ROBOTS = ("markI", "ur5", "panda")


def robot_rows(subdivisions, duration, robots=ROBOTS):
    """Burr + 60 mm shaft ticks on one mesh for each robot, the same pushes for all.

    The random scenario is built once in the mesh's frame; each robot's home tip is placed
    at its start (as ``ctfix simulate --robot`` places it). Each robot first runs 0.1 s on
    a small mesh, so no run pays for loading its kernels. Every robot runs the Python
    loop, as an arm must (its kinematics are Pinocchio's): the Mark I's compiled loop
    would leave out the per-call Python the arms pay.
    """
    tree = CovarianceTree.build(bumpy_sphere(subdivisions))
    small = CovarianceTree.build(bumpy_sphere(3))
    control = ControlConfig(tool_radius_mm=1.0, shaft_radius_mm=1.5, shaft_length_mm=60.0)
    scenario = make_scenario("random", tree, duration, np.random.default_rng(1), tool=control.tool)
    out = {}
    for name in robots:
        robot = None if name == "markI" else make_robot(name)
        simulate(small, SimConfig(duration_s=0.1, seed=1, python_loop=True), control, robot=robot)
        config = SimConfig(duration_s=duration, seed=1, python_loop=True)
        m = simulate(tree, config, control, scenario=scenario, robot=robot).metrics
        out[name] = m
    return tree.topology.n_faces, out


def plane_sweep(counts, ticks):
    robot = MarkI()
    q0 = robot.home()
    tip = robot.tip(q0)
    rng = np.random.default_rng(0)
    out = []
    for k in counts:
        normals = rng.normal(size=(k, 3))
        normals[:, 2] = np.abs(normals[:, 2]) + 0.5  # planes below and around the tip
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        points = tip - 1.0 * normals  # each plane 1 mm from the tip: all active
        for solver in ("daqp", "osqp"):
            fixture = MultiPlane(points, normals, travel_box_mm=5.0)
            ctl = FixtureController(robot, [fixture], ControlConfig(solver=solver, max_rows=k + 16))
            q = q0.copy()
            times, stops = [], 0
            for i in range(ticks):
                dx = ctl.desired_from_wrench(np.array([np.sin(i / 50), np.cos(i / 70), -3.0, 0, 0, 0]))
                t = time.perf_counter()
                res = ctl.tick(q, dx)
                times.append(time.perf_counter() - t)
                stops += res.fail_safe
                q = q + res.dq
            us = np.array(times[5:]) * 1e6
            out.append((k, solver, float(np.median(us)), float(np.percentile(us, 99)), stops))
    return out


# The driver both trees run: the random scenario on one mesh, tip only, default settings;
# it prints the tick median and p99 (us) per loop. Only APIs both trees have (the controller
# moved into ctfix.runtime after 66c77e2); a tree with the compiled simulation loop runs it
# and the Python loop, whose tick time counts each call's Python as the old tree's does.
DRIVER = """
import dataclasses, json, sys
try:
    from ctfix.runtime.control import ControlConfig
except ImportError:
    from ctfix.control import ControlConfig
from ctfix.covtree import CovarianceTree
from ctfix.mesh import load_mesh
from ctfix.sim.run import SimConfig, simulate
tree = CovarianceTree.build(load_mesh(sys.argv[1]))
loops = {"Python loop": {}}
if "python_loop" in {f.name for f in dataclasses.fields(SimConfig)}:
    loops = {"Python loop": {"python_loop": True}, "compiled loop": {"python_loop": False}}
out = {}
for label, kw in loops.items():
    simulate(tree, SimConfig(scenario="random", duration_s=0.2, seed=1, **kw), ControlConfig())
    config = SimConfig(scenario="random", duration_s=float(sys.argv[2]), seed=1, **kw)
    m = simulate(tree, config, ControlConfig()).metrics
    out[label] = (m["tick_us"]["median"], m["tick_us"]["p99"], m["penetration_mm"]["max"])
print(json.dumps(out))
"""


def _alternating(commit: str, driver: str, args: list, rounds: int = 3) -> dict:
    """``driver`` (a Python script printing one JSON object of labelled rows last) run with
    ``args`` in this tree and in a temporary git worktree of ``commit``, in alternating
    subprocesses: per tree and label, each round's row."""
    import json
    import os
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parents[1]
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        old = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", str(old), commit], check=True,
                       capture_output=True)  # fmt: skip
        try:
            for _ in range(rounds):
                for label, tree_root in (("this tree", root), (commit, old)):
                    proc = subprocess.run(
                        [sys.executable, "-c", driver, *map(str, args)],
                        cwd=tree_root,
                        env={**os.environ, "PYTHONPATH": str(tree_root)},
                        capture_output=True,
                        text=True,
                        check=True,
                    )
                    for key, row in json.loads(proc.stdout.strip().splitlines()[-1]).items():
                        results.setdefault(f"{label}, {key}", []).append(row)
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(old)], capture_output=True)
    return results


def against_commit(commit: str, mesh: Path, duration: float, rounds: int = 3) -> dict:
    """This tree's and ``commit``'s tick on ``mesh``, in alternating subprocesses: per tree
    and loop, each round's (median, p99, max penetration)."""
    return _alternating(commit, DRIVER, [mesh, duration], rounds)


# Times the shaft's segment query of each fixture of a set on saved segments (compiled
# timing, best of 10 per segment): per fixture, the median over the segments it finds
# features near, their count and the features found.
QUERY_DRIVER = """
import json, sys
import numpy as np
from numba import njit
from ctfix.covtree.segment import segment_features_kernel, segment_outputs, segment_workspace
from ctfix.runtime.virtual_fixtures.set import load_fixture_set
from ctfix.sim.loop import _monotonic_ns

@njit
def best_us(segs, radius, nf, ni, tri, tri_feat, normals, offsets, perm, stack, seen, scratch, out_f, out_i):
    best = np.full(segs.shape[0], np.inf)
    found = np.zeros(segs.shape[0], np.int64)
    for rep in range(10):
        for i in range(segs.shape[0]):
            a, b = segs[i, :3], segs[i, 3:]
            t0 = _monotonic_ns()
            found[i] = segment_features_kernel(a[0], a[1], a[2], b[0], b[1], b[2], radius, nf, ni, tri, tri_feat,
                                               normals, offsets, perm, stack, seen, scratch, out_f, out_i)
            best[i] = min(best[i], (_monotonic_ns() - t0) / 1e3)
    return best, found

fs = load_fixture_set(sys.argv[1])
z = np.load(sys.argv[2])
out = {}
for k, (name, tree) in enumerate(zip(fs.names, fs.trees)):
    A = tree.arrays
    out_f, out_i = segment_outputs(1 << 15)
    best, found = best_us(z["segments"], float(z["radii"][k]), A.nodes_f, A.nodes_i, A.tri, A.tri_feat,
                          A.feat_normals, A.offsets, A.perm, tree._stack, A.seen, segment_workspace(), out_f, out_i)
    near = found > 0
    out[name] = (float(np.median(best[near])) if near.any() else 0.0, int(near.sum()), int(found.sum()))
print(json.dumps(out))
"""


def shaft_query_against(commit: str, duration: float) -> tuple:
    """The temporal-bone set's shaft query in this tree and ``commit``'s, on the segments
    of the slowest 1 % of ticks of a ``random`` and a ``lever`` run with the shaft (this
    tree's runs), in alternating subprocesses. Each fixture's query radius is its widest in a tick: shaft
    radius, margin and largest inflation, plus the shaft's reach at the tool speed limit
    over ``eta``."""
    import tempfile

    from ctfix.runtime.virtual_fixtures.base import SQRT3
    from ctfix.runtime.virtual_fixtures.set import load_fixture_set
    from ctfix.sim.set_run import simulate_set

    with tempfile.TemporaryDirectory() as tmp:
        toml = exact_meshes(temporal_bone_set(Path(tmp))[0])
        fs = load_fixture_set(toml)
        control = fs.control_config(ControlConfig())
        segments = []
        for scenario in ("random", "lever"):
            result = simulate_set(fs, SimConfig(scenario=scenario, duration_s=duration, seed=1), control)
            slow = np.flatnonzero(result.tick_us >= np.percentile(result.tick_us, 99))
            slow = slow[slow > 0] - 1  # the tick's query used the tool where the tick before left it
            segments.append(np.hstack([result.tip_mm[slow], result.shaft_end_mm[slow]]))
        segments = np.vstack(segments)
        reach = SQRT3 * control.max_tool_speed_mm_s * control.dt / control.eta
        grow = [0.0] * len(fs) if fs.inflations_mm is None else [float(np.max(g)) for g in fs.inflations_mm]
        radii = [control.shaft_radius_mm + f.margin_mm + g + reach for f, g in zip(fs.fixtures, grow)]
        saved = Path(tmp) / "segments.npz"
        np.savez(saved, segments=segments, radii=np.array(radii))
        return len(segments), _alternating(commit, QUERY_DRIVER, [toml, saved])


def head_skull(folder: Path) -> Path:
    """The bundled phantom head's segmented bone (``ctfix segment``), the tip-only anchor mesh."""
    import subprocess

    exe = Path(sys.executable).with_name("ctfix")
    phantom = Path(__file__).resolve().parents[1] / "data" / "phantom_head.nii.gz"
    subprocess.run([str(exe), "segment", str(phantom), "-o", str(folder / "segment")], check=True, capture_output=True)
    return folder / "segment" / "bone.ply"


def exact_meshes(toml: Path) -> Path:
    """A copy of a fixture set beside it that holds the shaft off the exact meshes."""
    exact = toml.with_name(f"{toml.stem}_exact.toml")
    exact.write_text(re.sub(r"(?m)^shaft_proxy_mm = .*\n", "", toml.read_text()))
    return exact


def temporal_bone_set(folder: Path) -> tuple:
    """The temporal-bone phantom (``ctfix phantom --kind temporal-bone``) and its
    structures meshed into ``folder`` by the command its set names (with the shaft proxies
    stored): the set's file and the seconds ``ctfix structures`` spent on the proxies."""
    import json
    import shlex
    import subprocess

    from ctfix.structures.temporal_bone import structures_command

    exe = Path(sys.executable).with_name("ctfix")
    ct = folder / "tb.nii.gz"
    subprocess.run([str(exe), "phantom", "--kind", "temporal-bone", "-o", str(ct)], check=True, capture_output=True)
    seg, meshes = folder / "tb_structures.seg.nrrd", folder / "tb_meshes"
    command = shlex.split(structures_command(seg, meshes, ct))[1:]
    subprocess.run([str(exe), *command], check=True, capture_output=True)
    manifest = json.loads((meshes / "manifest.json").read_text())
    return folder / "tb_fixtures.toml", manifest["timings_s"]["shaft_proxy"]


def temporal_bone(duration: float, rounds: int = 3) -> dict:
    """The temporal-bone phantom's set (burr + 60 mm shaft, the shaft held off the
    structures' stored proxies) against the same set with the shaft on the exact meshes
    (no ``shaft_proxy_mm``) and without the shaft, and the tip-only tick on the phantom
    head's skull, ``rounds`` alternating rounds in one process (each configuration's run
    of median p99 reported, and the p99 of each tick's best time over the rounds)."""
    import tempfile
    from dataclasses import replace

    from ctfix.mesh import load_mesh
    from ctfix.runtime.virtual_fixtures.set import Tool, load_fixture_set
    from ctfix.sim.set_run import simulate_set

    with tempfile.TemporaryDirectory() as tmp:
        toml, proxy_s = temporal_bone_set(Path(tmp))
        t0 = time.perf_counter()
        proxy_set = load_fixture_set(toml)
        out = {"proxy build s": proxy_s, "load s": time.perf_counter() - t0}
        out["faces"] = {f.name: t.topology.n_faces for f, t in zip(proxy_set.fixtures, proxy_set.trees)}
        out["proxies"] = {
            f.name: (p[0].topology.n_faces, p[1]) for f, p in zip(proxy_set.fixtures, proxy_set.shaft_proxies) if p
        }
        fs = load_fixture_set(exact_meshes(toml))
        burr_only = replace(fs, tool=Tool(burr_radius_mm=fs.tool.burr_radius_mm))
        skull = head_skull(Path(tmp))
        tree = CovarianceTree.build(load_mesh(skull))
        out["skull faces"] = tree.topology.n_faces
        runs: dict = {}
        for _ in range(rounds):  # alternating, so that a slow spell of the machine hits every run
            for scenario in ("random", "lever"):
                sets = (("burr + shaft, exact", fs), ("burr + shaft, proxies", proxy_set), ("burr only", burr_only))
                for label, set_ in sets:
                    config = SimConfig(scenario=scenario, duration_s=duration, seed=1)
                    result = simulate_set(set_, config, set_.control_config(ControlConfig()))
                    runs.setdefault(f"{label}, {scenario}", []).append(result)
            config = SimConfig(scenario="random", duration_s=duration, seed=1)
            runs.setdefault("tip only, skull", []).append(simulate(tree, config, ControlConfig()))
    for label, results in runs.items():
        # The run whose p99 is the median of the rounds' stands for the configuration.
        ms = sorted((r.metrics for r in results), key=lambda m: m["tick_us"]["p99"])
        out[label] = {**ms[len(ms) // 2], "p99s": [m["tick_us"]["p99"] for m in ms]}
        # The rounds repeat the same ticks (the loop is deterministic): each tick's best
        # time is its computation without the machine's interruptions.
        if any(not np.array_equal(r.q, results[0].q) for r in results):
            raise RuntimeError(f"{label}: the rounds' trajectories differ")
        best = np.min([r.tick_us for r in results], axis=0)
        slowest = [r.tick_us >= np.percentile(r.tick_us, 99) for r in results]
        out[label]["raw p99"] = out[label]["tick_us"]["p99"]
        out[label]["best p99"] = float(np.percentile(best, 99))
        out[label]["shared slowest"] = int(np.sum(slowest[0] & slowest[1])) if len(results) > 1 else None
        out[label]["slowest count"] = int(np.sum(slowest[0]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--shaft-only", action="store_true", help="Only the whole-tool comparison.")
    parser.add_argument("--against", metavar="COMMIT", help="Only: this tree's tick beside COMMIT's, same mesh.")
    parser.add_argument("--mesh", type=Path, help="Mesh for --against (default: the phantom's segmented bone).")
    parser.add_argument("--temporal-bone", action="store_true", help="Only: the temporal-bone fixture set.")
    parser.add_argument("--robots", action="store_true", help="Only: the whole tool driven by each robot.")
    parser.add_argument(
        "--shaft-query", metavar="COMMIT", help="Only: the temporal-bone set's shaft query beside COMMIT's."
    )
    parser.add_argument(
        "--duration", type=float, default=5.0, help="Simulated seconds per run (--against, set, robots)."
    )
    parser.add_argument("--rounds", type=int, default=3, help="Alternating rounds of --temporal-bone's runs.")
    args = parser.parse_args()
    if args.robots:
        faces, runs = robot_rows(8, args.duration)
        print(f"burr + 60 mm shaft, {faces} faces, random pushes, {args.duration:g} s at 1 kHz, Python loop")
        print(
            f"{'robot':>6s} {'joints':>6s} {'median us':>10s} {'p99 us':>8s} {'misses':>7s} {'stops':>6s} "
            f"{'max pen mm':>11s}"
        )
        for name, m in runs.items():
            print(
                f"{name:>6s} {m.get('joints', 5):6d} {m['tick_us']['median']:10.1f} {m['tick_us']['p99']:8.1f} "
                f"{m['deadline_misses']:7d} {m['fail_safe_stops']:6d} {m['penetration_mm']['max']:11.5f}"
            )
        p99 = {k: m["tick_us"]["p99"] for k, m in runs.items()}
        print(f"  Panda / Mark I p99 ratio {p99['panda'] / p99['markI']:.2f} (target <= 1.3)")
        print(f"  UR5 / Mark I p99 ratio {p99['ur5'] / p99['markI']:.2f}")
        return
    if args.against:
        mesh = args.mesh
        if mesh is None:
            import tempfile

            mesh = head_skull(Path(tempfile.mkdtemp()))
        from ctfix.mesh import load_mesh

        res = against_commit(args.against, mesh, args.duration)
        print(f"tip-only tick, random scenario at 1 kHz, {len(load_mesh(mesh).faces)} faces ({mesh.name})")
        print(f"{'tree, loop':>26s} {'best median us':>15s} {'medians us':>22s} {'p99 us':>16s} {'max pen mm':>11s}")
        for label, runs in res.items():
            meds = ", ".join(f"{r[0]:.1f}" for r in runs)
            p99s = ", ".join(f"{r[1]:.0f}" for r in runs)
            print(
                f"{label:>26s} {min(r[0] for r in runs):15.1f} {meds:>22s} {p99s:>16s} {max(r[2] for r in runs):11.5f}"
            )
        old = min(r[0] for r in res[f"{args.against}, Python loop"])
        for loop in ("Python loop", "compiled loop"):
            new = min(r[0] for r in res[f"this tree, {loop}"])
            print(f"  median ratio this tree ({loop}) / {args.against}: {new / old:.2f} (target <= 0.5)")
        return
    if args.shaft_query:
        n, res = shaft_query_against(args.shaft_query, args.duration)
        print(f"shaft query of the temporal-bone set on the segments of the slowest 1 % of ticks ({n}), best of 10")
        print(f"{'tree, fixture':>36s} {'medians us':>24s} {'segments near':>14s} {'features':>9s}")
        for label, runs in res.items():
            print(f"{label:>36s} {', '.join(f'{r[0]:.1f}' for r in runs):>24s} {runs[0][1]:14d} {runs[0][2]:9d}")
        for name in sorted({label.split(", ", 1)[1] for label in res}):
            new, old = (min(r[0] for r in res[f"{t}, {name}"]) for t in ("this tree", args.shaft_query))
            if old > 0:
                print(f"  {name}: best median ratio this tree / {args.shaft_query} {new / old:.2f}")
        return
    if args.temporal_bone:
        tb = temporal_bone(args.duration, args.rounds)
        print(f"temporal-bone set, {args.duration:g} s at 1 kHz per run; faces {tb['faces']}")
        proxies = ", ".join(f"{k} {n} faces within {b:.3f} mm" for k, (n, b) in tb["proxies"].items())
        print(
            f"shaft proxies ({SHAFT_PROXY_MM:g} mm, {tb['proxy build s']:.1f} s in ctfix structures; the set "
            f"loaded in {tb['load s']:.1f} s): {proxies}"
        )
        tools = ("burr + shaft, exact", "burr + shaft, proxies", "burr only")
        labels = [f"{t}, {s}" for s in ("random", "lever") for t in tools]
        head = f"{'tool, pushes':>30s} {'median us':>10s} {'p99 us':>8s} {'best p99':>9s} {'misses':>7s}"
        print(f"{head} {'stops':>6s} {'min clearance mm':>17s} {'shaft min clearance mm':>23s}")
        for label in [*labels, "tip only, skull"]:
            m = tb[label]
            shaft = m.get("shaft", {}).get("min_clearance_mm", float("nan"))
            print(
                f"{label:>30s} {m['tick_us']['median']:10.1f} {m['tick_us']['p99']:8.1f} {m['best p99']:9.1f} "
                f"{m['deadline_misses']:7d} {m['fail_safe_stops']:6d} {m.get('min_clearance_mm', float('nan')):17.4f} "
                f"{shaft:23.4f}   p99s {', '.join(f'{v:.1f}' for v in m['p99s'])}; slowest 1 % of rounds 1 and 2 "
                f"share {m['shared slowest']} of {m['slowest count']} ticks"
            )
        for key in ("raw p99", "best p99"):
            tip_only = tb["tip only, skull"][key]
            for s in ("random", "lever"):
                burr = tb[f"burr only, {s}"][key]
                for t in tools[:2]:
                    shaft = tb[f"{t}, {s}"][key]
                    print(f"  {s}, {t}: shaft / no-shaft {key} ratio {shaft / burr:.2f} (target <= 1.3)")
                    print(
                        f"  {s}, {t}: set with shaft / tip-only skull ({tb['skull faces']} faces) {key} ratio "
                        f"{shaft / tip_only:.2f} (target <= 2)"
                    )
        return
    subs = (5, 6) if args.quick else (5, 6, 7, 8)
    CovarianceTree.build(bumpy_sphere(2))
    simulate(CovarianceTree.build(bumpy_sphere(3)), SimConfig(duration_s=0.1))  # compile
    print("full tick, random scenario at 1 kHz")
    print(
        f"{'faces':>9s} {'solver':>6s} {'median us':>10s} {'p99 us':>8s} {'max us':>8s} {'misses':>7s} "
        f"{'max pen mm':>11s} {'max rows':>8s}"
    )
    rows = [] if args.shaft_only else mesh_rows(subs, 2.0 if args.quick else 5.0)
    for faces, solver, med, p99, mx, miss, pen, nrows in rows:
        print(f"{faces:9d} {solver:>6s} {med:10.1f} {p99:8.1f} {mx:8.0f} {miss:7d} {pen:11.5f} {nrows:8d}")
    by = {(f, s): p for f, s, _, p, *_ in rows}
    for faces in sorted({r[0] for r in rows}):
        numba, daqp, osqp = (by[(faces, k)] for k in ("numba", "daqp", "osqp"))
        print(f"  {faces:9d} faces: p99 ratio compiled tick / DAQP {numba / daqp:.2f}, OSQP / DAQP {osqp / daqp:.2f}")
    faces, shaft = shaft_rows(8, 2.0 if args.quick else 5.0)
    print(f"\nwhole tool: {faces} faces, random scenario with sideways pushes, 1 kHz, {ControlConfig().solver}")
    print(f"{'tool':>13s} {'median us':>10s} {'p99 us':>8s} {'max rows':>8s} {'min shaft clearance mm':>23s}")
    for label, (med, p99, nrows, sm) in shaft.items():
        clear = "" if sm is None else f"{sm['min_clearance_mm']:23.4f}"
        print(f"{label:>13s} {med:10.1f} {p99:8.1f} {nrows:8d} {clear}")
    ratio = shaft["burr + shaft"][1] / shaft["tip only"][1]
    print(f"  shaft / tip-only p99 ratio {ratio:.2f} (target <= 1.5)")
    if args.shaft_only:
        return
    print("\nplane sweep: tick time against active plane constraints")
    print(f"{'planes':>7s} {'solver':>6s} {'median us':>10s} {'p99 us':>9s} {'stops':>6s}")
    counts = (500, 1000, 2000) if args.quick else (500, 1000, 1500, 2000, 2500, 5000, 10000)
    sweep = plane_sweep(counts, 60 if args.quick else 200)
    for k, solver, med, p99, stops in sweep:
        print(f"{k:7d} {solver:>6s} {med:10.1f} {p99:9.1f} {stops:6d}")


if __name__ == "__main__":
    main()
