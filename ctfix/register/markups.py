"""3D Slicer markups JSON (``.mrk.json``) files: point lists Slicer opens by drag and drop.

Slicer reads point lists in LPS or RAS; these files say LPS, the frame every ctfix
artefact is in, so no coordinate is flipped on the way out (Slicer converts on load).
:func:`ctfix.register.io.read_fiducials` reads them back.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file

# The schema version Slicer 5 writes; Slicer checks the version in this string on load.
MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)


def markups_document(
    points: np.ndarray | dict,
    name: str = "F",
    descriptions: list[str] | None = None,
    locked: bool = True,
) -> dict:
    """A markups document holding one point list (``Fiducial`` markup) in LPS mm.

    Parameters
    ----------
    points : numpy.ndarray or dict
        (N, 3) points, labelled ``<name>-1`` ... ``<name>-N``; or label -> (3,) point.
    name : str
        The point list's name in Slicer, and the label prefix for unlabelled points.
    descriptions : list of str, optional
        One text per point (Slicer shows it in the control point table).
    locked : bool
        Lock the list, so a click in Slicer does not move a measured point by accident.

    Returns
    -------
    dict
        ``{"@schema": ..., "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", ...}]}``.
    """
    if isinstance(points, dict):
        labels = [str(k) for k in points]
        xyz = np.asarray([np.asarray(v, float).reshape(3) for v in points.values()], float).reshape(-1, 3)
    else:
        xyz = np.asarray(points, float).reshape(-1, 3)
        labels = [f"{name}-{i + 1}" for i in range(len(xyz))]
    if not np.isfinite(xyz).all():
        raise ValueError("markups points must be finite")
    control_points = []
    for i, (label, p) in enumerate(zip(labels, xyz)):
        cp = {
            "id": str(i + 1),
            "label": label,
            "position": [float(c) for c in p],
            "positionStatus": "defined",
            "locked": bool(locked),
            "selected": True,
            "visibility": True,
        }
        if descriptions is not None:
            cp["description"] = str(descriptions[i])
        control_points.append(cp)
    return {
        "@schema": MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "name": name,
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": bool(locked),
                "labelFormat": "%N-%d",
                "controlPoints": control_points,
            }
        ],
    }


def write_markups(
    points: np.ndarray | dict,
    path: str | os.PathLike,
    name: str = "F",
    descriptions: list[str] | None = None,
) -> Path:
    """Write a point list as a Slicer ``.mrk.json`` (atomically), LPS mm.

    Parameters
    ----------
    points : numpy.ndarray or dict
        See :func:`markups_document`.
    path : str or os.PathLike
        Output file; name it ``*.mrk.json`` so Slicer recognises it.
    name : str
        The point list's name in Slicer.
    descriptions : list of str, optional
        One text per point.

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    text = json.dumps(markups_document(points, name, descriptions), indent=2, allow_nan=False) + "\n"
    with atomic_file(path) as tmp:
        Path(tmp).write_text(text)
    return path
