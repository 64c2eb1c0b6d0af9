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
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from ctfix.covtree import CovarianceTree
from ctfix.ct.chain import run_chain
from ctfix.mesh import apply_transform, load_mesh
from ctfix.register.register import register
from ctfix.register.scan import outer_faces, outer_surface, simulate_scan
from ctfix.register.uncertainty import displacement_covariance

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calibration", action="store_true", help="The covariance's calibration over simulated scans.")
    parser.add_argument("--trials", type=int, default=200)
    args = parser.parse_args()
    if not args.calibration:
        parser.error("choose a section: --calibration")
    with tempfile.TemporaryDirectory() as tmp:
        run_chain(ROOT / "data" / "phantom_head.nii.gz", Path(tmp) / "seg")
        calibration(load_mesh(Path(tmp) / "seg" / "bone.ply"), args.trials)


if __name__ == "__main__":
    main()
