"""Critical-structure fixtures: the control tick with five structures and a 1M-triangle
bone in one set, beside the bone alone as a one-fixture set, in the same process; and
``ctfix structures`` per structure beside a marching-cubes-only baseline.

Tick: the ``random`` fixture-set scenario (pushes toward each keep-out margin and out
through the keep-in wall at up to 50 mm/s) at 1 kHz. The six-fixture set is the bumpy
sphere of bench_covtree (1,310,720 faces) kept out at 0.5 mm, four small structures
(tubes and balls of 2k-5k faces, 1.5-8 mm across) beside its surface kept out at
0.3-1 mm, and a keep-in ball around them all (the working volume). Targets (DESIGN.md):
p99 <= 250 us, and <= 1.5x the single fixture's.

Meshing: the bundled phantom's four structures (``data/phantom_head_structures.seg.nrrd``,
0.5 mm grid): ``run_structures`` per structure (read, mesh, QA, write) beside
scikit-image's marching cubes on the same masks (no smoothing, no checks, no files).

    .venv/bin/python benchmarks/bench_structures.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
from bench_covtree import bumpy_sphere  # noqa: E402

from ctfix.mesh import save_mesh  # noqa: E402
from ctfix.runtime.control import ControlConfig  # noqa: E402
from ctfix.runtime.virtual_fixtures.set import load_fixture_set  # noqa: E402
from ctfix.sim.run import SimConfig  # noqa: E402
from ctfix.sim.set_run import simulate_set  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def write_structures(folder: Path, subdivisions: int) -> None:
    """The bone and five structures as a structures folder (meshes + structures.json)."""
    bone = bumpy_sphere(subdivisions)
    save_mesh(bone, folder / "bone.ply")
    # Small structures just outside the bone's surface, around its +x pole.
    pole = bone.vertices[np.argmax(bone.vertices[:, 0])]
    shapes = {
        "nerve": trimesh.creation.capsule(height=20.0, radius=0.75, count=[48, 48]),
        "sinus": trimesh.creation.capsule(height=25.0, radius=4.0, count=[48, 48]),
        "canal": trimesh.creation.capsule(height=15.0, radius=3.0, count=[32, 32]),
        "cochlea": trimesh.creation.icosphere(subdivisions=4, radius=2.5),
    }
    offsets = {"nerve": [6, 0, 0], "sinus": [14, 12, 0], "canal": [12, -12, 6], "cochlea": [8, 4, -14]}
    for name, shape in shapes.items():
        shape.apply_translation(pole + np.asarray(offsets[name], float))
        shape.export(folder / f"{name}.ply")
    room = trimesh.creation.icosphere(subdivisions=5, radius=45.0).apply_translation(pole + [10.0, 0.0, 0.0])
    room.export(folder / "room.ply")
    names = ["bone", *shapes, "room"]
    (folder / "structures.json").write_text(json.dumps({"structures": [{"name": n} for n in names]}))


def write_set(folder: Path, fixtures: list[tuple[str, str, float]]) -> Path:
    text = 'structures = "."\n[tool]\nburr_radius_mm = 0.5\n'
    for name, role, margin in fixtures:
        text += f'[[fixture]]\nstructure = "{name}"\nrole = "{role}"\nmargin_mm = {margin}\n'
    path = folder / f"set_{len(fixtures)}.toml"
    path.write_text(text)
    return path


def tick_rows(subdivisions: int, duration_s: float, repeats: int):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_structures(folder, subdivisions)
        single = write_set(folder, [("bone", "keep_out", 0.5)])
        full = write_set(
            folder,
            [
                ("bone", "keep_out", 0.5),
                ("nerve", "keep_out", 1.0),
                ("sinus", "keep_out", 0.5),
                ("canal", "keep_out", 0.3),
                ("cochlea", "keep_out", 0.5),
                ("room", "keep_in", 0.0),
            ],
        )
        sets = {"bone alone (1 fixture)": load_fixture_set(single), "bone + 5 structures": load_fixture_set(full)}
        for fs in sets.values():  # compile outside the timed runs
            simulate_set(fs, SimConfig(duration_s=0.05), ControlConfig())
        rows = {name: [] for name in sets}
        for r in range(repeats):  # interleaved, so both see the same machine
            for name, fs in sets.items():
                m = simulate_set(fs, SimConfig(duration_s=duration_s, seed=r), ControlConfig()).metrics
                rows[name].append(
                    (m["tick_us"]["median"], m["tick_us"]["p99"], m["min_clearance_mm"], m["fail_safe_stops"])
                )
        faces = {name: int(sum(t.topology.n_faces for t in fs.trees)) for name, fs in sets.items()}
    return rows, faces


def meshing_rows():
    from skimage.measure import marching_cubes

    from ctfix.structures.readers import read_segmentation
    from ctfix.structures.stage import run_structures

    seg_path = ROOT / "data" / "phantom_head_structures.seg.nrrd"
    seg = read_segmentation(seg_path)
    run_structures(seg_path, Path(tempfile.mkdtemp()) / "warm")  # compile
    rows = []
    for s in seg.structures:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            record = run_structures(seg_path, Path(tmp) / "out", select=[s.name])
        ours = time.perf_counter() - t0
        t0 = time.perf_counter()
        verts, faces, _, _ = marching_cubes(np.pad(s.mask, 1).astype(np.float32), level=0.5)
        mc = time.perf_counter() - t0
        faces_ours = record["structures"][0]["faces"]
        rows.append((s.name, s.voxels, faces_ours, ours, len(faces), mc))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 20k-face bone, 1 s runs")
    args = parser.parse_args()
    sub, duration, repeats = (5, 1.0, 1) if args.quick else (8, 5.0, 3)
    rows, faces = tick_rows(sub, duration, repeats)
    print("## Control tick at 1 kHz (us; median / p99 over each run)")
    print("| set | faces | run | median | p99 | min clearance mm | fail-safe stops |")
    print("|---|---|---|---|---|---|---|")
    for name, runs in rows.items():
        for r, (med, p99, clear, stops) in enumerate(runs):
            print(f"| {name} | {faces[name]:,} | {r + 1} | {med:.1f} | {p99:.1f} | {clear:.4f} | {stops} |")
    single, full = rows["bone alone (1 fixture)"], rows["bone + 5 structures"]
    for r in range(len(single)):
        median_ratio, p99_ratio = full[r][0] / single[r][0], full[r][1] / single[r][1]
        print(f"run {r + 1}: six/one median {median_ratio:.2f}x, p99 {p99_ratio:.2f}x (target p99 <= 250 us, <= 1.5x)")
    print("\n## ctfix structures per structure vs marching cubes only (s)")
    print("| structure | voxels | faces | ctfix structures | marching cubes faces | marching cubes | ratio |")
    print("|---|---|---|---|---|---|---|")
    for name, vox, f_ours, t_ours, f_mc, t_mc in meshing_rows():
        print(f"| {name} | {vox:,} | {f_ours:,} | {t_ours:.3f} | {f_mc:,} | {t_mc:.4f} | {t_ours / t_mc:.0f}x |")


if __name__ == "__main__":
    main()
