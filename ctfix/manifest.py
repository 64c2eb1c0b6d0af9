"""Run manifests: what a stage read, with which parameters, what it measured."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.errors import refuse_special_file

_PACKAGES = (
    "ctfix",
    "numpy",
    "scipy",
    "SimpleITK",
    "pydicom",
    "scikit-image",
    "trimesh",
    "manifold3d",
    "fast-simplification",
    "numba",
    "open3d-cpu",
    "open3d",
)


def sha256_path(path: str | os.PathLike) -> str:
    """SHA-256 of a file, or of a folder's files in sorted relative-path order."""
    path = Path(path)
    refuse_special_file(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def read_manifest(folder: str | os.PathLike) -> dict:
    """The ``manifest.json`` in ``folder`` as a dict, or ``{}`` when it is missing or unreadable."""
    try:
        return json.loads((Path(folder) / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


def jsonable(value):
    """Convert numpy values, paths and non-finite floats to plain JSON types."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


@dataclass
class Manifest:
    """Collects a stage's record; :meth:`write` saves it as ``manifest.json``.

    Attributes
    ----------
    stage : str
        Stage name, e.g. ``"segment"``.
    """

    stage: str
    inputs: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    frame: dict = field(default_factory=lambda: {"coordinates": "LPS", "units": "mm"})

    @classmethod
    def from_dict(cls, record: dict) -> "Manifest":
        """The manifest a :meth:`to_dict` record (or a ``manifest.json``) describes."""
        names = ("inputs", "parameters", "outputs", "timings_s", "metrics", "warnings", "frame")
        return cls(stage=record["stage"], **{k: record[k] for k in names if k in record})

    def add_input(self, name: str, path: str | os.PathLike) -> None:
        self.inputs[name] = {"path": str(path), "sha256": sha256_path(path)}

    def timer(self, name: str) -> "_Timer":
        """Context manager adding the block's wall time to ``timings_s[name]``."""
        return _Timer(self.timings_s, name)

    def to_dict(self) -> dict:
        return jsonable(
            {
                "stage": self.stage,
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "frame": self.frame,
                "inputs": self.inputs,
                "parameters": self.parameters,
                "outputs": self.outputs,
                "timings_s": self.timings_s,
                "metrics": self.metrics,
                "warnings": self.warnings,
                "versions": package_versions(),
            }
        )

    def write(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        with atomic_file(path) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")
        return path


class _Timer:
    def __init__(self, sink: dict, name: str):
        self.sink, self.name = sink, name

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.sink[self.name] = self.sink.get(self.name, 0.0) + time.perf_counter() - self.t0
        return False
