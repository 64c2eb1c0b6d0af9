"""The build stage: a mesh file to its covariance tree (``tree.npz``) and manifest."""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ctfix.atomic import check_not_input, check_output_folder, staged_dir
from ctfix.config import Config, option
from ctfix.covtree.timing import time_queries
from ctfix.covtree.tree import CovarianceTree
from ctfix.errors import InputError
from ctfix.manifest import Manifest
from ctfix.mesh import load_mesh
from ctfix.mesh.intersect import self_intersecting_pairs
from ctfix.stage import Stage


@dataclass(frozen=True)
class BuildConfig(Config):
    """``ctfix build`` options and the ``[build]`` table."""

    leaf_size: int = option(4, "Most triangles per leaf.", ge=1, le=1024)
    time_queries: bool = option(False, "Also time 2,000 closest-point and 5 mm feature queries on a surface path.")


def build_tree(config: BuildConfig, mesh_path: str | os.PathLike) -> tuple[CovarianceTree, Manifest]:
    """Build the tree of a mesh file and the manifest that describes it.

    Returns
    -------
    tree : CovarianceTree
    manifest : Manifest
        Metrics: faces, nodes, depth, build time, watertight, inside out, enclosed
        volume, crossing face pairs, and the query timings when asked for.

    Raises
    ------
    InputError
        An unreadable or invalid mesh.
    """
    manifest = Manifest(stage="build", parameters=asdict(config))
    manifest.add_input("mesh", mesh_path)
    mesh = load_mesh(mesh_path)
    t0 = time.perf_counter()
    tree = CovarianceTree.build(mesh, leaf_size=config.leaf_size, source=mesh_path)
    build_s = time.perf_counter() - t0
    manifest.timings_s["build"] = build_s
    manifest.metrics = {
        "faces": mesh.n_faces,
        "nodes": tree.n_nodes,
        "depth": tree.depth,
        "build_s": build_s,
        "leaf_size": config.leaf_size,
        "watertight": tree.watertight,
        "inside_out": tree.inside_out,
        "signed_volume_mm3": tree.topology.signed_volume_mm3,
        "self_intersecting_pairs": len(self_intersecting_pairs(mesh.vertices, mesh.faces)),
    }
    if config.time_queries:
        manifest.metrics.update(time_queries(tree))
    manifest.outputs = {"mesh_sha256": tree.mesh_sha256}
    return tree, manifest


def write_tree(tree: CovarianceTree, manifest: Manifest, tree_path: str | os.PathLike) -> Path:
    """Save the tree and, beside it, its manifest (``<stem>.manifest.json``), atomically.

    Raises
    ------
    InputError
        ``tree_path`` does not end in ``.npz`` (what ``simulate`` and ``serve`` read as a
        tree), or is the mesh it was built on.
    """
    tree_path = Path(tree_path)
    if tree_path.suffix.lower() != ".npz":
        raise InputError(tree_path, "a tree file is written as .npz; give a name ending in .npz")
    check_not_input(tree_path, [record["path"] for record in manifest.inputs.values()])
    manifest.outputs["tree"] = tree_path.name
    tree.save(tree_path)
    manifest.write(tree_path.with_name(tree_path.name.removesuffix(".npz") + ".manifest.json"))
    return tree_path


def run_stage(config: BuildConfig, inputs: dict, folder, progress=None) -> Manifest:
    """The registered stage: ``tree.npz`` and ``manifest.json`` in ``folder``."""
    check_output_folder(folder, [inputs["mesh"]])
    tree, manifest = build_tree(config, inputs["mesh"])
    manifest.outputs["tree"] = "tree.npz"
    with staged_dir(folder) as tmp:
        tree.save(tmp / "tree.npz")
        manifest.write(tmp / "manifest.json")
    return manifest


STAGE = Stage(
    name="build",
    command="build",
    title="Covariance tree",
    config=BuildConfig,
    run=run_stage,
    inputs=("mesh",),
    outputs={"tree": "tree.npz"},
)
