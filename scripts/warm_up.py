"""Fill numba's cache: both bundled pipelines on a tiny phantom CT, a scan its bone fills, single ticks.

numba compiles a kernel the first time it is called with given argument types and keeps
the machine code in ``__pycache__`` (``cache=True``); a first ``make demo`` spent over a
minute compiling. The bootstrap runs this instead, on a coarse phantom (36 x 42 x 21
voxels of 4 x 4 x 6 mm) and a short simulation, so every kernel the demo calls is compiled
once, with the argument types the demo uses. It writes only to a temporary folder.

    .venv/bin/python scripts/warm_up.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Short runs: the kernels are what matters, not the figures. A registration of a tiny
# phantom may fail its verdict; the evaluate stage after it must still run.
OVERRIDES = ["evaluate.duration_s=0.05", "register.allow_poor=true"]


def main() -> int:
    from ctfix.ct.chain import SegmentConfig, run_chain
    from ctfix.ct.phantom import PhantomParams, synthesize
    from ctfix.pipeline.run import run_pipeline
    from ctfix.pipeline.schema import load_pipeline
    from ctfix.structures.phantom import write_phantom_structures
    from ctfix.volume import write_image

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ctfix-warm-up-") as tmp:
        folder = Path(tmp)
        # Air around the head, as in the bundled CT: the bone's box is then a strided view
        # of the mask, the array layout numba compiles the run-length kernels for.
        params = replace(PhantomParams(), shape_ijk=(36, 42, 21), spacing_mm=(4.0, 4.0, 6.0))
        volume = synthesize(params)
        ct = folder / "tiny.nii.gz"
        write_image(volume.hu, volume.affine, ct)
        segmentation = write_phantom_structures(folder / "tiny_structures", params, spacing_mm=1.0)["seg_nrrd"]
        for name, extra in (("default", {}), ("mastoidectomy", {"segmentation": segmentation})):
            pipeline = load_pipeline(ROOT / "pipelines" / f"{name}.toml", OVERRIDES)
            run_pipeline(pipeline, ct, folder / name, **extra)
        # A scan whose bone reaches its edges (a skull filling the field of view): the
        # bone's box is the whole mask, a contiguous array, the run-length kernels'
        # other layout.
        params = replace(PhantomParams(), shape_ijk=(30, 36, 17), spacing_mm=(4.0, 4.0, 6.0))
        filled = folder / "filled.nii.gz"
        volume = synthesize(params)
        write_image(volume.hu, volume.affine, filled)
        run_chain(filled, folder / "filled", SegmentConfig(target_faces=2000, smoothing="none"))
        _single_ticks()
    print(f"warm-up: numba kernels compiled and cached in {time.perf_counter() - t0:.0f} s")
    return 0


def _single_ticks() -> None:
    """The compiled tick called from Python: with an arm's kinematics passed in (the
    Panda, 7 joints) and on the Mark I (``serve``'s call), which the pipelines, whose
    simulation loop is compiled whole, do not compile; and the reference controller's QP."""
    import numpy as np
    import trimesh

    from ctfix.covtree import CovarianceTree
    from ctfix.mesh import Mesh
    from ctfix.runtime.control import ControlConfig
    from ctfix.runtime.robot.examples import make_robot
    from ctfix.runtime.tick import make_controller
    from ctfix.runtime.virtual_fixtures.mesh import MeshFixture
    from ctfix.runtime.virtual_fixtures.plane import Plane

    ball = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    tree = CovarianceTree.build(Mesh(np.asarray(ball.vertices, float), np.asarray(ball.faces)))
    for robot in (make_robot("panda"), make_robot("markI")):
        for shaft in (0.0, 40.0):
            control = ControlConfig(tool_radius_mm=1.0, shaft_length_mm=shaft, shaft_radius_mm=1.0)
            make_controller(robot, [MeshFixture(tree, np.eye(4))], control).tick(robot.home(), np.zeros(6))
    # Another fixture kind (a plane) runs the Python reference controller, whose call of the
    # QP kernel (ctfix.runtime.solver) is an overload of its own.
    robot = make_robot("markI")
    plane = Plane(robot.tip(robot.home()) - [0.0, 0.0, 5.0], [0.0, 0.0, 1.0])
    make_controller(robot, [plane], ControlConfig()).tick(robot.home(), np.zeros(6))
    # The Python API's own calls of kernels the tick compiles into itself.
    tree.features_near_segment(np.zeros(3), np.array([0.0, 0.0, 30.0]), 2.0)
    robot.point_jacobian(robot.home(), 10.0)


if __name__ == "__main__":
    sys.exit(main())
