"""Registration uncertainty: is the covariance every registration carries calibrated?

``--calibration``: on the phantom skull (``ctfix segment data/phantom_head.nii.gz``),
``--trials`` simulated scans per coverage (half head, lateral 35 mm patch, cranial cap),
200 points, 3D RMS noise uniform in 0.2-0.5 mm, 5 % outliers, posed 20 degrees about a
random axis and 10 mm off, each registered by ctfix ``register`` as the command runs it
(``auto`` from the identity; ``fiducials`` with the scan's six fiducials). For each
registration that passes its verdict (failed ones never reach the runtime), the squared
Mahalanobis distance ``d^T (J S J^T)^-1 d`` of the true error ``d`` at each of the
scan's 7 intracranial targets. Calibrated (issue 23): within chi-square(3)'s 99 %
quantile (11.34) in >= 97 % of cases, median within 0.5x-2x of chi-square(3)'s (2.37).

    .venv/bin/python benchmarks/bench_uncertainty.py --calibration [--trials 200]

``--runtime``: the phantom mastoidectomy (``pipelines/mastoidectomy.toml`` on the bundled
phantom and its structures; fixture set ``pipelines/fixture_sets/mastoidectomy.toml``).
Each trial registers a fresh simulated cap scan of the bone (200 points, 0.25 mm, 5 %
outliers, 30 degrees; a failed verdict is redrawn, it never reaches the runtime), inflates
the margins of the set's keep-out fixtures (without the planned cavity, which keeps the
tip 0.9 mm or more from the nerve) from that registration's own covariance at ``--confidence``, drives
``--duration`` s of random pushes at every structure (the trial's own seed) and measures
the tip against the structures at their true pose (that registration's true error). Three
runs per trial: k from chi-square at the covariance's rank (simultaneous), the per-point
one-sided normal k, and no inflation. Printed per keep-out structure: the fraction of
trials whose true clearance went below zero (target <= 2 % at 0.99 for the nerve), the
oracle (the smallest constant inflation keeping 99 % of the uninflated trials clear:
the 99th percentile of their true penetration, a first-order stand-in for re-running
with each constant) and the mean local inflation over it (target <= 1.5x); tick p99
with and without inflation (target <= 1.1x).

    .venv/bin/python benchmarks/bench_uncertainty.py --runtime [--trials 200] [--duration 2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ctfix.covtree import CovarianceTree
from ctfix.ct.chain import run_chain
from ctfix.mesh import apply_transform, load_mesh
from ctfix.register.register import register
from ctfix.register.scan import outer_faces, outer_surface, simulate_scan
from ctfix.register.uncertainty import displacement_covariance
from ctfix.runtime.virtual_fixtures.inflation import (
    coverage_factor,
    error_rank,
    feature_inflations_mm,
    vertex_sigmas_mm,
)
from ctfix.runtime.virtual_fixtures.set import Registration, load_fixture_set
from ctfix.sim.registration_error import sampled_registrations
from ctfix.sim.run import SimConfig
from ctfix.sim.set_run import simulate_set

ROOT = Path(__file__).resolve().parents[1]
CASES = (("half", "auto"), ("lateral", "auto"), ("cap", "auto"), ("half", "fiducials"), ("lateral", "fiducials"))


def calibration(mesh, trials: int) -> None:
    tree = CovarianceTree.build(outer_surface(mesh))
    reach = outer_faces(mesh)
    q99, median = chi2.ppf(0.99, 3), chi2.median(3)
    print(f"chi-square(3): 99 % quantile {q99:.2f}, median {median:.2f}")
    print("coverage  method     passed   targets  within q99  median m2  worst m2  s/registration")
    for region, method in CASES:
        m2, passed, t0 = [], 0, time.perf_counter()
        for seed in range(trials):
            rng = np.random.default_rng(10_000 + seed)
            scan = simulate_scan(
                mesh, 200, rng.uniform(0.2, 0.5), region, outliers=0.05, rotation_deg=20.0, seed=seed, reachable=reach
            )
            kw = {"fiducials_mesh": scan.fiducials_mesh, "fiducials_points": scan.fiducials_points}
            reg = register(tree, scan.points, method=method, **(kw if method == "fiducials" else {}))
            if not reg.passed:
                continue
            passed += 1
            E = reg.T_mesh_from_points @ scan.T_points_from_mesh
            d = apply_transform(E, scan.targets_mesh) - scan.targets_mesh
            C = displacement_covariance(reg.covariance, reg.about_mm, scan.targets_mesh)
            m2.extend(np.einsum("ni,ni->n", d, np.linalg.solve(C, d[..., None])[..., 0]))
        m2 = np.array(m2)
        seconds = (time.perf_counter() - t0) / trials
        print(
            f"{region:9s} {method:10s} {passed:3d}/{trials:<4d} {len(m2):7d}  {100 * np.mean(m2 <= q99):9.1f} %"
            f"  {np.median(m2):9.2f}  {m2.max():8.1f}  {seconds:.3f}"
        )


RUNS = ("simultaneous", "per_point", "none")


def _inflated(fixture_set, reg, confidence: float, statistic: str):
    """The set with margins inflated from ``reg``'s covariance (no inflation for ``none``)."""
    if statistic == "none":
        return fixture_set
    S, c = reg.covariance, reg.about_mm
    k = coverage_factor(confidence, error_rank(S), statistic)
    r = Registration(Path("trial"), confidence, k, S, c, reg.covariance_method, False)
    inflations = tuple(feature_inflations_mm(t, S, c, k) for t in fixture_set.trees)
    local = tuple(k * vertex_sigmas_mm(t, S, c)[0] for t in fixture_set.trees)
    return replace(fixture_set, registration=r, inflations_mm=inflations, local_inflation_mm=local)


def keep_out_set(run: Path) -> Path:
    """The mastoidectomy set's keep-out fixtures alone: inside the planned cavity the tip
    never comes within 0.9 mm of the nerve, and the pushes are to reach every margin."""
    planned = load_fixture_set(
        ROOT / "pipelines" / "fixture_sets" / "mastoidectomy.toml", structures_dir=run / "structures"
    )
    lines = [f'structures = "{run / "structures"}"', "[tool]", f"burr_radius_mm = {planned.tool.burr_radius_mm}"]
    for f in planned.fixtures:
        if f.role == "keep_out":
            lines += ["[[fixture]]", f'structure = "{f.structure}"', 'role = "keep_out"', f"margin_mm = {f.margin_mm}"]
    path = run / "keep_out.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def runtime(run: Path, trials: int, duration_s: float, confidence: float) -> None:
    fixture_set = load_fixture_set(keep_out_set(run))
    keep_out = list(range(len(fixture_set)))
    names = [fixture_set.names[k] for k in keep_out]
    worst = {s: np.zeros((trials, len(keep_out))) for s in RUNS}  # min true clearance per trial
    mean_inflation = {s: np.zeros((trials, len(keep_out))) for s in RUNS[:2]}
    p99 = {s: [] for s in RUNS}
    registrations = sampled_registrations(load_mesh(run / "segment" / "bone.ply"), seed=1)
    t0, failed = time.perf_counter(), 0
    for i in range(trials):
        T, reg = next(registrations)
        while T is None:
            failed += 1
            T, reg = next(registrations)
        for s in RUNS:
            fs = _inflated(fixture_set, reg, confidence, s)
            result = simulate_set(fs, SimConfig(duration_s=duration_s, seed=i), true_poses=[T])
            p99[s].append(result.metrics["tick_us"]["p99"])
            worst[s][i] = [result.metrics["fixtures"][k]["min_clearance_true_mm"] for k in keep_out]
            if s != "none":
                mean_inflation[s][i] = [fs.local_inflation_mm[k].mean() for k in keep_out]
    seconds = time.perf_counter() - t0
    print(f"{trials} trials ({failed} failed verdicts redrawn), {duration_s:g} s of pushes, confidence {confidence}")
    oracle = np.quantile(np.maximum(-worst["none"], 0.0), 0.99, axis=0)
    print("structure        run            below 0   min true mm   mean inflation mm   oracle mm   inflation/oracle")
    for j, name in enumerate(names):
        for s in RUNS:
            below = 100 * np.mean(worst[s][:, j] < 0.0)
            infl = mean_inflation[s][:, j].mean() if s != "none" else 0.0
            ratio = f"{infl / oracle[j]:.2f}" if s != "none" and oracle[j] > 0 else "-"
            print(
                f"{name:16s} {s:13s} {below:7.1f} %  {worst[s][:, j].min():11.3f}   {infl:17.3f}   {oracle[j]:9.3f}"
                f"   {ratio}"
            )
    base = np.median(p99["none"])
    for s in RUNS[:2]:
        print(f"tick p99 ({s} / none): {np.median(p99[s]):.0f} / {base:.0f} us = {np.median(p99[s]) / base:.2f}x")
    print(f"{seconds / trials:.1f} s per trial")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration", action="store_true", help="The covariance's calibration over simulated scans.")
    parser.add_argument("--runtime", action="store_true", help="True clearance of the inflated mastoidectomy set.")
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--duration", type=float, default=2.0, help="--runtime: seconds of pushes per trial.")
    parser.add_argument("--confidence", type=float, default=0.99, help="--runtime: the [registration] confidence.")
    args = parser.parse_args()
    if not (args.calibration or args.runtime):
        parser.error("choose a section: --calibration or --runtime")
    with tempfile.TemporaryDirectory() as tmp:
        if args.calibration:
            run_chain(ROOT / "data" / "phantom_head.nii.gz", Path(tmp) / "seg")
            calibration(load_mesh(Path(tmp) / "seg" / "bone.ply"), args.trials)
        if args.runtime:
            run = Path(tmp) / "mastoidectomy"
            subprocess.run(
                [str(Path(sys.executable).parent / "ctfix"), "run", str(ROOT / "pipelines" / "mastoidectomy.toml"),
                 str(ROOT / "data" / "phantom_head.nii.gz"), "--segmentation",
                 str(ROOT / "data" / "phantom_head_structures.seg.nrrd"), "-o", str(run), "--quiet"],
                check=True,
            )  # fmt: skip
            runtime(run, args.trials, args.duration, args.confidence)


if __name__ == "__main__":
    main()
