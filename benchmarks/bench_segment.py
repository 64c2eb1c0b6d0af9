"""CT to repaired mesh on a 512 x 512 x 300 synthetic head, beside a naive chain.

Anchor (same run, same volume): scikit-image marching cubes on the whole volume at the
bone threshold, then Open3D quadric decimation to 10 % of the faces. Each chain runs in
its own process so its peak RSS is its own; "added" memory is the peak minus the RSS
after the chain's imports and one warm-up run on the small default phantom ("cold": minus
the RSS after the imports only). Targets (DESIGN.md): <= 20 s on 2 cores, added memory <= 3x
the int16 volume.

    .venv/bin/python benchmarks/bench_segment.py [--shape 512 512 300]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD_COMMON = """
import json, resource, sys, time, psutil
def rss(): return psutil.Process().memory_info().rss
"""

CTFIX_CHILD = (
    CHILD_COMMON
    + """
import tempfile
from ctfix.ct.chain import run_chain
cold = rss()
run_chain(sys.argv[3], tempfile.mkdtemp() + "/warm")
base = rss()
t0 = time.perf_counter()
m = run_chain(sys.argv[1], sys.argv[2])
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
mesh = m.metrics["mesh"]
print(json.dumps({"wall_s": wall, "cold_rss": cold, "base_rss": base, "peak_rss": peak, "faces_raw": mesh["faces_raw"],
                  "faces": mesh["faces"], "watertight": mesh["watertight"] and mesh["manifold"],
                  "hausdorff_mm": mesh["hausdorff_mm"], "timings": m.timings_s}))
"""
)

NAIVE_CHILD = (
    CHILD_COMMON
    + """
import numpy as np, SimpleITK as sitk, open3d as o3d
from skimage.measure import marching_cubes
def chain(path):
    hu = sitk.GetArrayFromImage(sitk.ReadImage(path))
    verts, faces, _, _ = marching_cubes(hu.astype(np.float32), level=226.0)
    t_mc = time.perf_counter() - t0
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts.astype(np.float64)),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    return faces, mesh.simplify_quadric_decimation(target_number_of_triangles=len(faces) // 10), t_mc
cold = rss()
t0 = time.perf_counter()
chain(sys.argv[2])
base = rss()
t0 = time.perf_counter()
faces, dec, t_mc = chain(sys.argv[1])
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"wall_s": wall, "mc_s": t_mc, "cold_rss": cold, "base_rss": base, "peak_rss": peak,
                  "faces_raw": len(faces),
                  "faces": len(dec.triangles), "watertight": bool(dec.is_watertight() and dec.is_edge_manifold()
                  and dec.is_vertex_manifold())}))
"""
)


def _run(code: str, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", type=int, nargs=3, default=[512, 512, 300], metavar=("I", "J", "K"))
    args = parser.parse_args()
    from ctfix.ct.phantom import PhantomParams, synthesize
    from ctfix.volume import write_image

    shape = tuple(args.shape)
    # Field of view about 205 x 205 x 180 mm: an adult head fills it like a clinical scan.
    params = PhantomParams(
        shape_ijk=shape,
        spacing_mm=(205.0 / shape[0], 205.0 / shape[1], 180.0 / shape[2]),
        scale=1.0,
        center_lps_mm=(0.0, 0.0, 0.0),
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "head.nii.gz"
        volume = synthesize(params)
        write_image(volume.hu, volume.affine, path)
        volume_bytes = volume.hu.nbytes
        del volume
        # Each chain first runs once on the small default phantom, so libraries' one-time
        # lazy loading (numba's cached kernels, Open3D and skimage internals) is part of
        # the base, not of the memory the stages add; the cold figure is printed too.
        warm = Path(tmp) / "warm.nii.gz"
        small = synthesize(PhantomParams())
        write_image(small.hu, small.affine, warm)
        del small
        ours = _run(CTFIX_CHILD, str(path), str(Path(tmp) / "out"), str(warm))
        naive = _run(NAIVE_CHILD, str(path), str(warm))
    gb = 2**30
    rows = []
    for name, r in (("ctfix segment", ours), ("naive: skimage MC + Open3D decimation", naive)):
        added = r["peak_rss"] - r["base_rss"]
        cold = r["peak_rss"] - r["cold_rss"]
        rows.append(
            (
                name,
                r["wall_s"],
                added / gb,
                added / volume_bytes,
                cold / volume_bytes,
                r["faces_raw"],
                r["faces"],
                r["watertight"],
            )
        )
    print(f"volume {shape[0]}x{shape[1]}x{shape[2]} int16 = {volume_bytes / gb:.3f} GiB")
    print(
        f"{'chain':40s} {'wall s':>8s} {'added GiB':>10s} {'x volume':>9s} {'x cold':>7s} {'raw faces':>10s} "
        f"{'faces':>9s} closed-manifold"
    )
    for name, wall, added, ratio, cold, raw, faces, ok in rows:
        print(f"{name:40s} {wall:8.1f} {added:10.2f} {ratio:9.2f} {cold:7.2f} {raw:10d} {faces:9d} {ok}")
    print(
        f"ratio naive/ctfix wall time: {naive['wall_s'] / ours['wall_s']:.2f}x; "
        f"ctfix Hausdorff to its raw surface {ours['hausdorff_mm']:.3f} mm"
    )
    print("ctfix stage timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in ours["timings"].items()))


if __name__ == "__main__":
    main()
