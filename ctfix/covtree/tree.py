"""The covariance tree: build, query, save and load."""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.covtree.build import build_tree, slot_features
from ctfix.covtree.query import (
    closest_point_kernel,
    closest_points_kernel,
    feature_outputs,
    feature_workspace,
    features_kernel,
)
from ctfix.covtree.segment import SegmentFeatures, segment_features_kernel, segment_outputs, segment_workspace
from ctfix.covtree.topology import FEATURE_EDGE, FEATURE_FACE, FEATURE_VERTEX, MeshTopology
from ctfix.errors import InputError
from ctfix.mesh import Mesh, validate_mesh

FORMAT_VERSION = 1


class ClosestPoint(NamedTuple):
    """Result of :meth:`CovarianceTree.closest_point` (all lengths in mm, mesh frame).

    ``signed_distance`` is positive outside and negative inside; it is exact on a
    watertight mesh and ``nan`` on any other (see :attr:`CovarianceTree.watertight`).
    ``kind`` is ``FEATURE_FACE`` (interior), ``FEATURE_EDGE`` or ``FEATURE_VERTEX``;
    ``feature_id`` is the face, edge or vertex id within that kind.
    """

    point: np.ndarray
    distance: float
    signed_distance: float
    face: int
    kind: int
    feature_id: int
    normal: np.ndarray


@dataclass
class Features:
    """Features near a query point, one row per feature (each reported once).

    Attributes
    ----------
    kind : numpy.ndarray
        (K,) ``FEATURE_FACE``, ``FEATURE_EDGE`` or ``FEATURE_VERTEX``.
    feature_id : numpy.ndarray
        (K,) face, edge or vertex id within its kind.
    face : numpy.ndarray
        (K,) a face that holds the feature (the one whose closest point found it).
    point : numpy.ndarray
        (K, 3) closest point of the feature to the query, mm.
    distance : numpy.ndarray
        (K,) |p - point|, mm.
    normal : numpy.ndarray
        (K, 3) constraint normal: face normal for a face interior, (p - c)/|p - c| for an
        edge or vertex, or its pseudonormal when p lies on it (zero only for a feature
        all of whose faces have zero area: such a feature constrains nothing).
    """

    kind: np.ndarray
    feature_id: np.ndarray
    face: np.ndarray
    point: np.ndarray
    distance: np.ndarray
    normal: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)


@dataclass(frozen=True)
class BuildParams:
    """Attributes: ``leaf_size``, the most triangles a leaf holds."""

    leaf_size: int = 4


class TreeArrays(NamedTuple):
    """The arrays a tree's compiled queries read (:mod:`ctfix.covtree.query`,
    :mod:`ctfix.covtree.segment`), for kernels that call them directly.

    ``tri`` is (9, slots) triangle coordinates in slot order, ``tri_feat`` each slot's
    feature ids, ``feat_normals`` every feature's (pseudo)normal, ``offsets`` the first
    feature id of each kind (faces, edges, vertices) and ``seen`` the query's per-feature
    flags (all False between queries).
    """

    nodes_f: np.ndarray
    nodes_i: np.ndarray
    tri: np.ndarray
    tri_feat: np.ndarray
    feat_normals: np.ndarray
    offsets: np.ndarray
    perm: np.ndarray
    seen: np.ndarray


class CovarianceTree:
    """Covariance tree over a triangle mesh with exact float64 queries.

    Build with :meth:`build`; query with :meth:`closest_point`,
    :meth:`features_within` and :meth:`features_in_box` (single point) or
    :meth:`closest_points` (batch). Degenerate (zero-area) faces are kept and act
    through their edges and vertices only; duplicate faces are kept (their features
    are reported once). On a mesh that is not watertight the closest points stay exact
    but signed distances are ``nan``.
    """

    def __init__(
        self,
        mesh: Mesh,
        topology: MeshTopology,
        nodes_f,
        nodes_i,
        perm,
        depth: int,
        params: BuildParams,
        mesh_sha256: str,
        tri_slots: np.ndarray | None = None,
    ):
        self.mesh = mesh
        self.topology = topology
        self.nodes_f, self.nodes_i, self.perm = nodes_f, nodes_i, perm
        self.depth = int(depth)
        self.params = params
        self.mesh_sha256 = mesh_sha256
        if tri_slots is None:
            tri_slots = mesh.vertices[mesh.faces[perm]].reshape(-1, 9).T
        self._tri = np.ascontiguousarray(tri_slots)
        m, e = topology.n_faces, topology.n_edges
        self._tri_feat = slot_features(mesh.faces, topology.face_edges, perm, m, e, topology.n_vertices)
        self._feat_normals = topology.feature_normals
        self._offsets = np.array([0, m, m + e], np.int64)
        self._stack = np.zeros((self.depth + 3, 2))
        self._out = np.zeros(8)
        self._seen, self._scratch = feature_workspace(m + e + topology.n_vertices)
        # The features kernel's array arguments in its order, all but the outputs.
        self._feature_args = (
            self.nodes_f,
            self.nodes_i,
            self._tri,
            self._tri_feat,
            self._feat_normals,
            self._offsets,
            self.perm,
            self._stack,
            self._seen,
            self._scratch,
        )
        self._feature_capacity = 256  # doubled past the largest result so far
        self._segment_capacity = 256  # the same, for features_near_segment
        self._segment_scratch = segment_workspace()
        self._warm = -1
        self._watertight = topology.watertight

    # -- construction ----------------------------------------------------------------
    @classmethod
    def build(cls, mesh: Mesh, leaf_size: int = 4, source: str | os.PathLike | None = None) -> "CovarianceTree":
        """Build the tree over ``mesh``.

        Parameters
        ----------
        mesh : Mesh
            Vertices in mm; any frame (queries answer in the same frame).
        leaf_size : int
            Most triangles per leaf (default 4: small leaves keep queries exact and fast
            on million-triangle meshes, unlike a fixed leaf size in mm).
        source : path, optional
            Named in error messages.

        Raises
        ------
        InputError
            See :func:`validate_mesh`; ``leaf_size`` below 1.
        """
        if leaf_size < 1:
            raise InputError(source, f"leaf size must be at least 1, not {leaf_size}")
        validate_mesh(mesh, source)
        topology = MeshTopology.from_mesh(mesh.vertices, mesh.faces)
        nodes_f, nodes_i, perm, depth, tri_slots = build_tree(mesh.vertices, mesh.faces, int(leaf_size))
        return cls(mesh, topology, nodes_f, nodes_i, perm, depth, BuildParams(leaf_size), mesh.sha256(), tri_slots)

    @property
    def watertight(self) -> bool:
        """Whether signed distances are exact (closed, consistently wound mesh)."""
        return self.topology.watertight

    @property
    def inside_out(self) -> bool:
        """Whether the mesh is watertight but wound inward (negative enclosed volume):
        its signed distances are exact for that winding, negative outside the solid."""
        return self.topology.inside_out

    @property
    def arrays(self) -> TreeArrays:
        """The tree's arrays as its compiled queries take them (shared, not copied)."""
        return TreeArrays(
            self.nodes_f, self.nodes_i, self._tri, self._tri_feat, self._feat_normals, self._offsets, self.perm,
            self._seen,
        )  # fmt: skip

    @property
    def n_nodes(self) -> int:
        return len(self.nodes_i)

    # -- queries ---------------------------------------------------------------------
    def _split_feature(self, feature: int) -> tuple[int, int]:
        kind = 2 if feature >= self._offsets[2] else (1 if feature >= self._offsets[1] else 0)
        return kind, int(feature - self._offsets[kind])

    def closest_point(self, p, warm_start: bool = True) -> ClosestPoint:
        """Exact closest point on the mesh to ``p`` (3,) mm.

        Parameters
        ----------
        p : array_like
            Query point in the mesh frame, mm.
        warm_start : bool
            Start from the previous query's triangle (a tool tip moves little between
            control ticks); the answer is exact either way.
        """
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        slot, _, feature = closest_point_kernel(
            x,
            y,
            z,
            self._warm if warm_start else -1,
            self.nodes_f,
            self.nodes_i,
            self._tri,
            self._tri_feat,
            self._feat_normals,
            self._stack,
            self._out,
        )
        self._warm = slot
        out = self._out.copy()  # one copy; point and normal are views of it
        kind, local = self._split_feature(feature)
        signed = float(out[4]) if self._watertight else float("nan")
        return ClosestPoint(out[:3], float(out[3]), signed, int(self.perm[slot]), kind, local, out[5:8])

    def closest_points(self, points, warm_slots: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Batch closest points for (K, 3) mm points.

        Parameters
        ----------
        points : array_like
            (K, 3) query points, mm.
        warm_slots : numpy.ndarray, optional
            (K,) int64 updated in place: each point starts from its previous answer
            (for iterative registration). Without it each point starts from the one
            before it.

        Returns
        -------
        dict
            ``point`` (K, 3), ``distance`` (K,), ``signed_distance`` (K,) (nan unless
            watertight), ``face`` (K,), ``kind`` (K,), ``feature_id`` (K,), ``normal``
            (K, 3): the pseudonormal of the closest feature.
        """
        pts = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
        if not np.isfinite(pts).all():
            raise ValueError("query points must be finite")
        out_f = np.empty((len(pts), 8))
        out_i = np.empty((len(pts), 3), np.int64)
        warm = np.full(len(pts), -1, np.int64) if warm_slots is None else warm_slots
        if len(pts):
            closest_points_kernel(
                pts,
                warm,
                self.nodes_f,
                self.nodes_i,
                self._tri,
                self._tri_feat,
                self._feat_normals,
                self._stack,
                out_f,
                out_i,
            )
        if warm_slots is not None:
            warm_slots[:] = out_i[:, 0]
        feature = out_i[:, 2]
        kind = np.searchsorted(self._offsets, feature, side="right") - 1
        signed = out_f[:, 4] if self.topology.watertight else np.full(len(pts), np.nan)
        return {
            "point": out_f[:, :3],
            "distance": out_f[:, 3],
            "signed_distance": signed,
            "face": self.perm[out_i[:, 0]],
            "kind": kind,
            "feature_id": feature - self._offsets[kind],
            "normal": out_f[:, 5:8],
        }

    def _features(self, p, radius: float, hx: float, hy: float, hz: float) -> Features:
        # A control loop calls this every tick: the kernel writes into new buffers that
        # become the result (no copy); the fields are views of them.
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        while True:
            f, i = feature_outputs(self._feature_capacity)
            n = features_kernel(x, y, z, radius, hx, hy, hz, *self._feature_args, f, i)
            if n <= self._feature_capacity:
                break
            self._feature_capacity = 2 * n
        if 4 * n < self._feature_capacity:  # do not keep a much larger buffer alive
            f, i = f[:n].copy(), i[:n].copy()
        return Features(
            kind=i[:n, 1], feature_id=i[:n, 2], face=i[:n, 3], point=f[:n, :3], distance=f[:n, 3], normal=f[:n, 4:7]
        )

    def features_within(self, p, radius: float) -> Features:
        """Every feature whose closest point to ``p`` is within ``radius`` mm."""
        if not radius >= 0:
            raise ValueError(f"radius must be >= 0, not {radius}")
        return self._features(p, float(radius), 0.0, 0.0, 0.0)

    def features_in_box(self, p, half_extent) -> Features:
        """Every feature whose closest point ``c`` to ``p`` has ``|c - p| <= half_extent``
        on each axis: the travel box of the tool tip, axis-aligned in the mesh frame."""
        h = np.broadcast_to(np.asarray(half_extent, np.float64), (3,))
        if not (h >= 0).all():
            raise ValueError(f"half extents must be >= 0, not {h}")
        return self._features(p, -1.0, float(h[0]), float(h[1]), float(h[2]))

    def features_near_segment(self, a, b, radius: float) -> SegmentFeatures:
        """Every feature whose closest point to the segment ``ab`` is within ``radius`` mm.

        The segment counterpart of :meth:`features_within` (a tool's shaft, the capsule of
        ``radius`` around ``ab``): each triangle within ``radius`` of the segment gives the
        face, edge or vertex that holds its closest point, and each feature is reported
        once, with both closest points; see :mod:`ctfix.covtree.segment`. ``a == b`` gives
        the features within ``radius`` of that point. Numba callers use
        :func:`~ctfix.covtree.segment.segment_features_kernel` directly.

        Parameters
        ----------
        a, b : array_like
            (3,) the segment's ends in the mesh frame, mm.
        radius : float
            mm, >= 0.

        Returns
        -------
        SegmentFeatures
            Views of buffers of its own (later queries do not overwrite them).

        Raises
        ------
        ValueError
            Ends that are not finite 3-vectors, or a negative or NaN radius.
        """
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if a.shape != (3,) or b.shape != (3,) or not (np.isfinite(a).all() and np.isfinite(b).all()):
            raise ValueError(f"segment ends must be finite 3-vectors, not {a} and {b}")
        if not radius >= 0:
            raise ValueError(f"radius must be >= 0, not {radius}")
        args = (self.nodes_f, self.nodes_i, self._tri, self._tri_feat, self._feat_normals, self._offsets, self.perm)
        while True:
            f, i = segment_outputs(self._segment_capacity)
            n = segment_features_kernel(
                *a, *b, float(radius), *args, self._stack, self._seen, self._segment_scratch, f, i
            )
            if n <= self._segment_capacity:
                break
            self._segment_capacity = 2 * n
        if 4 * n < self._segment_capacity:  # do not keep a much larger buffer alive
            f, i = f[:n].copy(), i[:n].copy()
        return SegmentFeatures.from_rows(f, i, n)

    # -- persistence -----------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the tree to ``.npz`` (atomically) with the mesh hash and build parameters.

        The mesh's arrays are stored too, so a tree file stands alone (``load(path)``);
        loading it against a separate mesh file still checks that mesh's hash.
        """
        path = Path(path)
        header = {
            "format_version": FORMAT_VERSION,
            "mesh_sha256": self.mesh_sha256,
            "build": asdict(self.params),
            "depth": self.depth,
            "n_faces": self.topology.n_faces,
            "n_vertices": self.topology.n_vertices,
        }
        with atomic_file(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    header=np.array(json.dumps(header)),
                    nodes_f=self.nodes_f,
                    nodes_i=self.nodes_i,
                    perm=self.perm,
                    vertices=self.mesh.vertices,
                    faces=self.mesh.faces,
                )
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, mesh: Mesh | None = None) -> "CovarianceTree":
        """Load a tree saved by :meth:`save`, for ``mesh`` or for the mesh it embeds.

        Raises
        ------
        InputError
            Missing or unreadable file, unknown format, or a mesh whose SHA-256 differs
            from the one the tree was built on.
        """
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "no such file")
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                nodes_f, nodes_i, perm = data["nodes_f"], data["nodes_i"], data["perm"]
                if mesh is None:
                    mesh = Mesh(data["vertices"], data["faces"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(path, f"not a ctfix tree file, or truncated ({type(exc).__name__}: {exc})") from None
        if header.get("format_version") != FORMAT_VERSION:
            raise InputError(path, f"tree format {header.get('format_version')} is not {FORMAT_VERSION}")
        digest = mesh.sha256()
        if digest != header["mesh_sha256"]:
            raise InputError(
                path, f"tree was built for mesh {header['mesh_sha256'][:12]}..., not this mesh ({digest[:12]}...)"
            )
        validate_mesh(mesh, path)
        topology = MeshTopology.from_mesh(mesh.vertices, mesh.faces)
        return cls(mesh, topology, nodes_f, nodes_i, perm, header["depth"], BuildParams(**header["build"]), digest)


__all__ = [
    "CovarianceTree",
    "ClosestPoint",
    "Features",
    "BuildParams",
    "FEATURE_FACE",
    "FEATURE_EDGE",
    "FEATURE_VERTEX",
]
