"""Point clouds and fiducial files: PLY, PCD, XYZ/CSV; CSV, Slicer .fcsv and .mrk.json."""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.bounds import coordinate_refusal
from ctfix.errors import InputError
from ctfix.process import open3d

POINT_SUFFIXES = (".ply", ".pcd", ".xyz", ".csv", ".txt", ".pts")


@dataclass
class PointCloud:
    """Attributes: ``points`` (N, 3) mm, ``normals`` (N, 3) or None."""

    points: np.ndarray
    normals: np.ndarray | None = None


def _parse_table(path: Path, text: str) -> np.ndarray:
    rows = []
    for line_no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p for p in line.replace(",", " ").replace(";", " ").split() if p]
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            if rows:
                raise InputError(path, f"line {line_no} is not numeric: {line[:60]!r}") from None
            continue  # a header row
    if not rows:
        raise InputError(path, "no points found")
    width = len(rows[0])
    if width < 3 or any(len(r) != width for r in rows):
        raise InputError(path, "each row needs the same number of values, at least x y z")
    return np.asarray(rows, float)


def read_points(path: str | os.PathLike) -> PointCloud:
    """Read points in mm: PLY or PCD (Open3D), or text with x y z [nx ny nz] per line.

    Raises
    ------
    InputError
        Missing file, unknown suffix, unreadable content, no points, non-finite values or
        ones beyond :data:`ctfix.bounds.MAX_COORDINATE_MM`.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise InputError(path, f"not a point cloud file (expected one of {', '.join(POINT_SUFFIXES)})")
    normals = None
    if suffix in (".ply", ".pcd"):
        o3d = open3d()

        cloud = o3d.io.read_point_cloud(str(path))
        points = np.asarray(cloud.points, float)
        if cloud.has_normals():
            normals = np.asarray(cloud.normals, float)
        if len(points) == 0:
            raise InputError(path, "no points found (empty or unreadable point cloud)")
    else:
        table = _parse_table(path, path.read_text(errors="replace"))
        points = table[:, :3]
        if table.shape[1] >= 6:
            normals = table[:, 3:6]
    if not np.isfinite(points).all():
        raise InputError(
            path, f"{int((~np.isfinite(points).all(axis=1)).sum())} points have NaN or infinite coordinates"
        )
    refusal = coordinate_refusal(points, "points")
    if refusal:
        raise InputError(path, refusal)
    return PointCloud(points, normals)


def write_ply(points: np.ndarray, path: str | os.PathLike, normals: np.ndarray | None = None) -> None:
    """Write an ASCII PLY point cloud atomically (float64 precision kept)."""
    header = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(points)}",
        "property double x",
        "property double y",
        "property double z",
    ]
    cols = [np.asarray(points, float)]
    if normals is not None:
        header += ["property double nx", "property double ny", "property double nz"]
        cols.append(np.asarray(normals, float))
    header.append("end_header")
    buf = io.StringIO()
    buf.write("\n".join(header) + "\n")
    np.savetxt(buf, np.hstack(cols), fmt="%.17g")
    with atomic_file(path) as tmp:
        Path(tmp).write_text(buf.getvalue())


def read_fiducials(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Labelled fiducials in LPS mm from CSV (label,x,y,z), Slicer ``.fcsv`` or ``.mrk.json``.

    Slicer files in RAS are converted to LPS.

    Raises
    ------
    InputError
        Unreadable file, duplicate labels, non-finite coordinates or ones beyond
        :data:`ctfix.bounds.MAX_COORDINATE_MM`, no fiducials.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    name = path.name.lower()
    out: dict[str, np.ndarray] = {}

    def add(label, xyz, ras=False):
        label = str(label).strip()
        p = np.asarray([float(v) for v in xyz], float)
        if ras:
            p = p * np.array([-1.0, -1.0, 1.0])
        if not np.isfinite(p).all():
            raise InputError(path, f"fiducial {label!r} has non-finite coordinates")
        if label in out:
            raise InputError(path, f"fiducial label {label!r} appears twice")
        out[label] = p

    try:
        if name.endswith(".mrk.json") or name.endswith(".json"):
            data = json.loads(path.read_text())
            for markup in data.get("markups", []):
                ras = markup.get("coordinateSystem", "LPS").upper() == "RAS"
                for cp in markup.get("controlPoints", []):
                    add(cp.get("label") or cp.get("id"), cp["position"], ras)
        elif name.endswith(".fcsv"):
            text = path.read_text()
            ras = "CoordinateSystem = LPS" not in text and "CoordinateSystem = 1" not in text
            columns = None
            for row in csv.reader(line for line in text.splitlines() if line.strip()):
                if row[0].startswith("#"):
                    if row[0].startswith("# columns"):
                        columns = [c.strip() for c in ",".join(row).split("=", 1)[1].split(",")]
                    continue
                cols = columns or ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock", "label"]
                rec = dict(zip(cols, row))
                add(rec.get("label") or rec.get("id"), (rec["x"], rec["y"], rec["z"]), ras)
        else:
            for row in csv.reader(line for line in path.read_text().splitlines() if line.strip()):
                if len(row) < 4 or row[0].startswith("#"):
                    continue
                try:
                    add(row[0], row[1:4])
                except ValueError:
                    if out:
                        raise
    except (ValueError, KeyError, IndexError, json.JSONDecodeError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, f"cannot read fiducials ({type(exc).__name__}: {exc})") from None
    if not out:
        raise InputError(path, "no fiducials found")
    refusal = coordinate_refusal(list(out.values()), "fiducials")
    if refusal:
        raise InputError(path, refusal)
    return out


def write_fiducials_csv(fiducials: dict[str, np.ndarray], path: str | os.PathLike) -> None:
    lines = ["label,x,y,z"] + [f"{k},{v[0]:.6f},{v[1]:.6f},{v[2]:.6f}" for k, v in fiducials.items()]
    with atomic_file(path) as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
