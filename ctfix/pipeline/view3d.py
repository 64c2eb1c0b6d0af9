"""The report's interactive 3D view: bone, structures and margins, points, tool path.

The view is a plotly figure with plotly.js inlined into the page, so the report stays one
file that works from disk with no network. Its layers, each toggled by a click on its
legend entry:

- the bone mesh (a decimated display copy; the fixture uses the full mesh);
- each critical structure in its colour, and beside it its margin as a translucent
  surface offset along the vertex normals by margin + burr radius (display only: the
  runtime's margin is the exact Minkowski sum, never an offset mesh), which is the surface
  the burr centre must stay outside (inside for a keep-in region); when the fixture set
  carries a ``[registration]``, each guarded structure is coloured instead by its local
  margin inflation ``k sigma_n`` at each displayed vertex (one colour bar in mm, shared by
  all structures) and its margin surface is offset by margin + burr + ``k sigma_n``;
- the registered digitizer points coloured by their signed residual;
- the simulated tip path coloured by its clearance (with a fixture set, the smallest over
  the fixtures), and the closest approach marked.

A small script sets ``data-view3d-ms`` on ``<body>`` (milliseconds from navigation start)
once plotly's first render has finished, and ``data-view3d-start-ms`` when plotly.js has
loaded and the figure starts, which the tests read back.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ctfix.mesh import load_mesh
from ctfix.register.transform import covariance_refusal
from ctfix.register.uncertainty import normal_sigma_mm

# Faces kept in the page over every mesh layer: WebGL stays responsive and the page small.
MAX_BONE_FACES = 150_000
MAX_STRUCTURE_FACES = 50_000
MAX_PATH_POINTS = 6_000
DIV_ID = "view3d"
# Anatomical colours as 3D Slicer's generic anatomy table gives them; others from a cycle.
STRUCTURE_COLOURS = {
    "facial_nerve": "#f4d03f",
    "sigmoid_sinus": "#2e5fa8",
    "ear_canal": "#e6a0a0",
    "mastoid_cavity": "#3cb371",
    "cochlea": "#c070e0",
}
# The margin inflation's name in the view: the coverage factor times sigma along the normal.
SIGMA = "k\u00b7\u03c3\u2099"
CYCLE = ("#e377c2", "#17becf", "#bcbd22", "#ff7f0e", "#9467bd", "#8c564b")
# JavaScript strings may write "/" as "\/": the page then holds no literal URL (plotly.js
# carries namespace URIs and map-tile defaults this view never requests).
_URL = re.compile(r"(https?):(//)")


def _no_literal_urls(js: str) -> str:
    return _URL.sub(lambda m: m.group(1) + r":\/\/", js)


def plotly_js() -> str:
    """plotly.js from the installed plotly package (offline bundle), with no literal URL."""
    from plotly.offline import get_plotlyjs

    return _no_literal_urls(get_plotlyjs())


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A display copy with at most about ``max_faces`` faces (fast-simplification)."""
    if len(faces) <= max_faces:
        return vertices, faces
    import fast_simplification

    v, f = fast_simplification.simplify(
        np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.int64), 1.0 - max_faces / len(faces)
    )
    return np.asarray(v, float), np.asarray(f, np.int64)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (outward for outward-wound faces)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(length > 0, length, 1.0)


def _mesh_trace(v, f, name, colour, opacity=1.0, group=None, hover=None, intensity=None):
    """A mesh3d layer in one ``colour``, or coloured per vertex by ``intensity`` (a dict
    of plotly's ``intensity``, ``colorscale``, ``cmin``, ``cmax``, ``showscale``, ``colorbar``)."""
    trace = {
        "type": "mesh3d",
        "name": name,
        "legendgroup": group or name,
        "showlegend": True,
        "x": v[:, 0].astype(np.float32),
        "y": v[:, 1].astype(np.float32),
        "z": v[:, 2].astype(np.float32),
        "i": f[:, 0].astype(np.int32),
        "j": f[:, 1].astype(np.int32),
        "k": f[:, 2].astype(np.int32),
        "color": colour,
        "opacity": opacity,
        "flatshading": False,
        "lighting": {"ambient": 0.45, "diffuse": 0.8, "specular": 0.15, "roughness": 0.6},
        "hoverinfo": "name" if hover is None else "text",
        "hovertext": hover,
    }
    if intensity is not None:
        del trace["color"]
        trace.update(intensity)
    return trace


def _manifest(folder: Path) -> dict:
    path = folder / "manifest.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _fixtures(outdir: Path) -> tuple[dict, float]:
    """Fixture name -> record (role, margin_mm), and the burr radius, from the evaluate manifest."""
    metrics = _manifest(outdir / "evaluate").get("metrics", {})
    fixtures = {f["name"]: f for f in metrics.get("fixtures", []) if isinstance(f, dict) and "name" in f}
    return fixtures, float(metrics.get("tool_radius_mm") or 0.0)


def _registration(outdir: Path) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The fixture set's registration covariance, its centre and ``k`` as the evaluate
    stage recorded them, or None (no ``[registration]``, or no usable covariance record)."""
    reg = _manifest(outdir / "evaluate").get("metrics", {}).get("registration")
    if not isinstance(reg, dict) or covariance_refusal(reg.get("covariance")) is not None:
        return None
    record = reg["covariance"]
    return np.asarray(record["matrix"], float), np.asarray(record["about_mm"], float), float(reg["k"])


def _residuals(markups_path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points and their signed residuals from the register stage's ``registered_points.mrk.json``."""
    cps = json.loads(markups_path.read_text())["markups"][0]["controlPoints"]
    points = np.array([cp["position"] for cp in cps], float).reshape(-1, 3)
    found = [re.search(r"residual ([-+0-9.eE]+) mm", cp.get("description", "")) for cp in cps]
    residuals = np.array([float(m.group(1)) for m in found]) if all(found) and found else None
    return points, residuals


def build_figure(outdir: str | Path) -> tuple[dict | None, list[str]]:
    """The 3D view's figure (plotly JSON-able dict) for a ``ctfix run`` folder.

    Parameters
    ----------
    outdir : str or pathlib.Path
        The run folder (stage subfolders ``segment``, ``structures``, ``register``,
        ``evaluate``; any may be missing).

    Returns
    -------
    figure : dict or None
        ``{"data": [...], "layout": {...}}``, or None when the run has nothing to show.
    layers : list of str
        The legend names of the layers, in order.
    """
    outdir = Path(outdir)
    traces: list[dict] = []
    bone = outdir / "segment" / "bone.ply"
    if bone.is_file():
        mesh = load_mesh(bone)
        v, f = decimate(mesh.vertices, mesh.faces, MAX_BONE_FACES)
        traces.append(_mesh_trace(v, f, f"bone ({len(f):,} of {mesh.n_faces:,} faces)", "#e8dcc0", 0.35, "bone"))
    fixtures, burr_mm = _fixtures(outdir)
    records_path = outdir / "structures" / "structures.json"
    records = json.loads(records_path.read_text())["structures"] if records_path.is_file() else []
    total_faces = sum(int(r.get("faces", 0)) for r in records) or 1
    registration = _registration(outdir)
    shown = []
    for k, rec in enumerate(records):
        name = rec["name"]
        mesh = load_mesh(outdir / "structures" / rec["ply"])
        budget = max(500, int(MAX_STRUCTURE_FACES * mesh.n_faces / total_faces))
        v, f = decimate(mesh.vertices, mesh.faces, budget)
        normals = vertex_normals(v, f)
        local = None  # k sigma_n at each displayed vertex, mm
        if registration is not None and name in fixtures:
            S, about, coverage = registration
            local = coverage * normal_sigma_mm(S, about, v, normals)
        shown.append((name, STRUCTURE_COLOURS.get(name, CYCLE[k % len(CYCLE)]), v, f, normals, local))
    inflated = [s[-1] for s in shown if s[-1] is not None]
    scale = None if not inflated else (min(x.min() for x in inflated), max(x.max() for x in inflated))
    for name, colour, v, f, normals, local in shown:
        if local is None:
            traces.append(_mesh_trace(v, f, name, colour, 1.0, name))
        else:
            intensity = {
                "intensity": local.astype(np.float32),
                "colorscale": "Viridis",
                "cmin": scale[0],
                "cmax": max(scale[1], scale[0] + 1e-6),
                # One colour bar for all: they share the scale.
                "showscale": local is inflated[0],
                "colorbar": {"title": {"text": f"{SIGMA} mm", "side": "right"}, "x": 1.0, "len": 0.6, "y": 0.5},
            }
            hover = [f"{name}: {SIGMA} {x:.3f} mm" for x in local]
            traces.append(_mesh_trace(v, f, name, colour, 1.0, name, hover, intensity))
        fixture = fixtures.get(name)
        if fixture is not None:
            offset = float(fixture.get("margin_mm", 0.0)) + burr_mm
            inward = fixture.get("role") == "keep_in"
            grow = offset if local is None else offset + local
            if np.max(grow) > 0:
                shell = v + (-1.0 if inward else 1.0) * np.reshape(grow, (-1, 1)) * normals
                side = "inside" if inward else "outside"
                grown = "" if local is None else f" + {local.min():.2f}..{local.max():.2f}"
                label = f"{name} margin + burr{'' if local is None else ' + ' + SIGMA} ({offset:g}{grown} mm, {side})"
                traces.append(_mesh_trace(shell, f, label, colour, 0.2, name + "_margin"))
    reg = outdir / "register" / "registered_points.mrk.json"
    ply = outdir / "register" / "registered_points.ply"
    if reg.is_file() or ply.is_file():
        if reg.is_file():
            points, residuals = _residuals(reg)
        else:  # a run from before the markups file: the points, without their residuals
            from ctfix.register.io import read_points

            points, residuals = read_points(ply).points, None
        colour = residuals if residuals is not None else "#1f77b4"
        # Scale to the bulk of the points: a few outliers (tens of mm) would wash out the rest;
        # they show at the scale's ends.
        lim = float(max(2.0 * np.percentile(np.abs(residuals), 90), 0.05)) if residuals is not None else 1.0
        traces.append(
            {
                "type": "scatter3d",
                "mode": "markers",
                "name": "registered points (residual mm)",
                "x": points[:, 0],
                "y": points[:, 1],
                "z": points[:, 2],
                "marker": {
                    "size": 3,
                    "color": colour,
                    "colorscale": "RdBu",
                    "cmin": -lim,
                    "cmax": lim,
                    "colorbar": {"title": {"text": "residual mm"}, "x": 0.92, "len": 0.45, "y": 0.77},
                },
                "hovertext": None if residuals is None else [f"residual {r:+.3f} mm" for r in residuals],
                "hoverinfo": "text" if residuals is not None else "x+y+z",
            }
        )
    traj = outdir / "evaluate" / "trajectory.npz"
    if traj.is_file():
        with np.load(traj) as data:
            tip = np.asarray(data["tip_mm"], float)
            if "clearance_mm" in data.files:
                per_fixture = np.asarray(data["clearance_mm"], float).reshape(len(tip), -1)
                names = [str(n) for n in data["fixture_names"]]
                clearance = per_fixture.min(axis=1)
                nearest = [names[i] for i in per_fixture.argmin(axis=1)]
                what = "clearance mm (smallest over fixtures)"
            else:
                clearance = np.asarray(data["signed_distance_mm"], float) - burr_mm
                nearest = None
                what = "clearance mm"
        step = max(1, len(tip) // MAX_PATH_POINTS)
        idx = np.arange(0, len(tip), step)
        worst = int(np.argmin(clearance))
        c = clearance[idx]
        traces.append(
            {
                "type": "scatter3d",
                "mode": "lines",
                "name": "tip path (clearance mm)",
                "x": tip[idx, 0],
                "y": tip[idx, 1],
                "z": tip[idx, 2],
                "line": {
                    "width": 5,
                    "color": c,
                    "colorscale": "Turbo",
                    "reversescale": True,
                    "cmin": float(min(c.min(), 0.0)),
                    "cmax": float(max(c.max(), 1e-3)),
                    "colorbar": {"title": {"text": what, "side": "right"}, "x": 0.92, "len": 0.45, "y": 0.25},
                },
                "hovertext": [f"clearance {x:.3f} mm" for x in c],
                "hoverinfo": "text",
            }
        )
        label = f"closest approach: {clearance[worst]:.3f} mm" + (f" ({nearest[worst]})" if nearest else "")
        traces.append(
            {
                "type": "scatter3d",
                "mode": "markers+text",
                "name": label,
                "x": [float(tip[worst, 0])],
                "y": [float(tip[worst, 1])],
                "z": [float(tip[worst, 2])],
                "text": [f"{clearance[worst]:.3f} mm"],
                "marker": {"size": 7, "color": "#d62728", "symbol": "diamond", "line": {"width": 1, "color": "#000"}},
                "hoverinfo": "text",
                "hovertext": [label],
            }
        )
    if not traces:
        return None, []
    for t in traces:
        t["showlegend"] = True
    layout = {
        "height": 680,
        "margin": {"l": 0, "r": 0, "t": 30, "b": 0},
        "title": {"text": "LPS mm; click a legend entry to hide or show its layer", "font": {"size": 13}},
        # Legend on the left, clear of the scene; colour bars on the right.
        "legend": {"x": 0.0, "y": 1.0, "bgcolor": "rgba(255,255,255,0.7)", "itemclick": "toggle"},
        "scene": {
            "domain": {"x": [0.22, 0.9], "y": [0.0, 1.0]},
            "aspectmode": "data",
            "xaxis": {"title": {"text": "L (mm)"}},
            "yaxis": {"title": {"text": "P (mm)"}},
            "zaxis": {"title": {"text": "S (mm)"}},
            # Looking from the patient's right and front, as a surgeon at a lateral approach.
            "camera": {"eye": {"x": -1.4, "y": -1.4, "z": 0.7}},
        },
        "paper_bgcolor": "#ffffff",
    }
    return {"data": traces, "layout": layout}, [t["name"] for t in traces]


def view3d_html(outdir: str | Path) -> str:
    """The 3D view's HTML (a ``<div>`` and two inline scripts), or "" when there is nothing to show."""
    import plotly.io

    figure, layers = build_figure(outdir)
    if figure is None:
        return ""
    import plotly.graph_objects as go

    # plotly encodes numpy arrays as base64 typed arrays: a mesh costs about 1.3x its binary size.
    fig_json = plotly.io.to_json(go.Figure(figure), validate=False, engine="json")
    fig_json = _no_literal_urls(fig_json).replace("</", "<\\/")
    boot = (
        "(function(){document.body.setAttribute('data-view3d-start-ms',Math.round(performance.now()));"
        "var fig=" + fig_json + ";"
        "var el=document.getElementById('" + DIV_ID + "');"
        "Plotly.newPlot(el,fig.data,fig.layout,{displaylogo:false,responsive:true}).then(function(){"
        "requestAnimationFrame(function(){document.body.setAttribute('data-view3d-ms',"
        "Math.round(performance.now()));});"
        "}).catch(function(e){document.body.setAttribute('data-view3d-error',String(e));console.error(e);});})();"
    )
    names = html_escape(json.dumps(layers))
    return (
        f"<h2>3D view</h2><div id='{DIV_ID}' data-layers='{names}' style='width:100%;height:680px'></div>"
        f"<script>{plotly_js()}</script><script>{boot}</script>"
    )


def html_escape(text: str) -> str:
    import html

    return html.escape(text, quote=True)
