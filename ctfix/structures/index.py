"""The index of a ``ctfix structures`` folder (``structures.json``): its records, the
mesh file of each structure and its stored shaft proxy, checked (inside the folder, the
SHA-256 it records).

Read by fixture sets (:mod:`ctfix.runtime.virtual_fixtures.set`) and by
``ctfix register --structures``.
"""

from __future__ import annotations

import json
from pathlib import Path

from ctfix.errors import InputError
from ctfix.manifest import sha256_path
from ctfix.text import name_refusal, quoted

STRUCTURES_INDEX = "structures.json"
# A record's mesh file: the first of these keys it has ("ply" and "stl" are what ctfix structures writes).
FILE_KEYS = ("mesh", "file", "ply", "stl")


def read_structures_index(path: Path, folder: Path) -> dict[str, list[dict]]:
    """Records of a ``ctfix structures`` folder's ``structures.json`` by name (a list per
    name: a name must be one record).

    Parameters
    ----------
    path : Path
        The file that names the folder (a fixture set, a pipeline), for the error.
    folder : Path

    Raises
    ------
    InputError
        No folder, no index, or an index that is not one (naming ``path``).
    """
    index = folder / STRUCTURES_INDEX
    if not folder.is_dir():
        raise InputError(path, f"no such structures folder {folder}")
    if not index.is_file():
        raise InputError(path, f"structures folder {folder} has no {STRUCTURES_INDEX} (write it with ctfix structures)")
    try:
        records = json.loads(index.read_text(encoding="utf-8"))["structures"]
        by_name: dict[str, list[dict]] = {}
        for r in records:
            if not isinstance(r["name"], str) or not isinstance(r.get("sha256", {}), dict):
                raise TypeError(f"record {r['name']!r} has a name that is not a string or a sha256 that is no table")
            by_name.setdefault(r["name"], []).append(r)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"{index} is not a structures index ({type(exc).__name__}: {exc})") from None
    return by_name


def structure_mesh_file(path: Path, who: str, folder: Path, index: dict, structure: str) -> Path:
    """The mesh file of ``structure``: the one its record names, inside ``folder``, with the
    SHA-256 the record gives (when it gives one).

    Parameters
    ----------
    path : Path
        The file that asks (for the error).
    who : str
        What asks, to start the error (``"fixture nerve"``).
    folder : Path
    index : dict
        From :func:`read_structures_index`.
    structure : str

    Raises
    ------
    InputError
        No such structure (the message lists those there), two records of it, a file
        outside ``folder``, a SHA-256 that differs from the record's, or no mesh file.
    """
    if structure not in index:
        listed = ", ".join(sorted(quoted(n) if name_refusal(n) else n for n in index))
        raise InputError(path, f"{who}: no structure {structure!r} in {folder} (there are: {listed})")
    records = index[structure]
    named = [[(k, r[k]) for k in FILE_KEYS if isinstance(r.get(k), str)][:1] for r in records]
    if len(records) > 1:
        files = ", ".join(n[0][1] if n else "no file" for n in named)
        raise InputError(
            path,
            f"{who}: {folder / STRUCTURES_INDEX} has {len(records)} structures named {structure!r} "
            f"({files}): which one to guard is ambiguous",
        )
    # ctfix structures records its file names ("ply", "stl": names are made file-safe).
    key, name = named[0][0] if named[0] else (None, None)
    candidates = [folder / name] if name else [folder / f"{structure}{s}" for s in (".ply", ".stl")]
    root = folder.resolve()
    for candidate in candidates:
        if not candidate.resolve().is_relative_to(root):
            raise InputError(path, f"{who}: structure {structure!r} names a mesh file outside {folder}: {candidate}")
        if candidate.is_file():
            recorded = records[0].get("sha256", {}).get(key)
            if recorded is not None and sha256_path(candidate) != recorded:
                raise InputError(
                    path,
                    f"{who}: {candidate} is not the mesh {folder / STRUCTURES_INDEX} records for "
                    f"{structure!r} (its SHA-256 differs): it was replaced or edited after ctfix structures wrote it",
                )
            return candidate
    raise InputError(path, f"{who}: structure {structure!r} has no mesh file ({', '.join(c.name for c in candidates)})")


def structure_shaft_proxy(
    path: Path, who: str, folder: Path, index: dict, structure: str, tolerance_mm: float
) -> tuple[Path | None, float] | None:
    """The shaft proxy ``ctfix structures --shaft-proxy-mm`` stored for ``structure`` at
    ``tolerance_mm``: ``(file, bound_mm)``, ``(None, 0.0)`` where it found that no
    decimation holds the tolerance, or None where it stored none at that tolerance.

    Parameters
    ----------
    path, who, folder, index, structure
        As :func:`structure_mesh_file` takes them (call it first: it checks the structure's
        record and mesh).
    tolerance_mm : float
        The fixture's ``shaft_proxy_mm``.

    Raises
    ------
    InputError
        An entry that is not one, a file outside ``folder`` or missing, or one whose SHA-256
        differs from the entry's.
    """
    entry = index[structure][0].get("shaft_proxy")
    if entry is None:
        return None
    try:
        stored_mm, name, bound_mm, recorded = (entry[k] for k in ("tolerance_mm", "ply", "bound_mm", "sha256"))
        if not isinstance(stored_mm, (int, float)) or not isinstance(name, (str, type(None))):
            raise TypeError("its tolerance_mm is not a number or its ply not a file name")
        if name is not None and not (isinstance(bound_mm, (int, float)) and 0.0 <= bound_mm < float("inf")):
            raise TypeError(f"its bound_mm {bound_mm!r} is not a finite number >= 0")
    except (KeyError, TypeError) as exc:
        raise InputError(
            path, f"{who}: the shaft_proxy of {structure!r} in {folder / STRUCTURES_INDEX} is not one ({exc})"
        ) from None
    if stored_mm != tolerance_mm:
        return None
    if name is None:
        return None, 0.0
    file = folder / name
    if not file.resolve().is_relative_to(folder.resolve()):
        raise InputError(path, f"{who}: the shaft proxy of {structure!r} is a file outside {folder}: {file}")
    if not file.is_file():
        raise InputError(path, f"{who}: the shaft proxy {file} of {structure!r} is missing")
    if sha256_path(file) != recorded:
        raise InputError(
            path,
            f"{who}: {file} is not the shaft proxy {folder / STRUCTURES_INDEX} records for {structure!r} "
            "(its SHA-256 differs): it was replaced or edited after ctfix structures wrote it",
        )
    return file, float(bound_mm)
