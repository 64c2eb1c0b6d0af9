"""Self-contained HTML reports: one page per run, an index page per batch.

Images are embedded as data URIs and the styling is inline, so a page opens from disk in
any browser with no server and no network. The run report opens with an interactive 3D
view (:mod:`ctfix.pipeline.view3d`, plotly.js inlined). A small inline script marks, once the page
has loaded, how many of its images decoded (``<body data-images-ok="N/M">``), which the
tests read back from headless Chromium.
"""

from __future__ import annotations

import base64
import html
import io
import os
from pathlib import Path

import numpy as np

from ctfix.atomic import atomic_file
from ctfix.manifest import read_manifest

STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:left;
font-size:.9em}th{background:#f4f4f4}img{max-width:100%;border:1px solid #ddd;margin:4px 0}
.ok{color:#176f2c;font-weight:600}.failed{color:#b00020;font-weight:600}.grid{display:flex;flex-wrap:wrap;gap:8px}
.grid img{max-width:32%}img.thumb{width:auto;max-width:160px;margin:0}"""
SCRIPT = """window.addEventListener('load',function(){var im=document.images,n=0;
for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0){n++;}}
document.body.setAttribute('data-images-ok',n+'/'+im.length);});"""


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _table(record: dict) -> str:
    rows = []
    for key, value in record.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items() if not isinstance(v, (dict, list)))
        elif isinstance(value, list):
            continue
        rows.append(f"<tr><th>{html.escape(str(key))}</th><td>{html.escape(_fmt(value))}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def render_mesh_png(mesh_path: Path, png_path: Path, max_faces: int = 20000) -> None:
    """A shaded view of the mesh (matplotlib, a face subset for large meshes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ctfix.mesh import load_mesh

    mesh = load_mesh(mesh_path)
    faces = mesh.faces
    if len(faces) > max_faces:
        faces = faces[np.random.default_rng(0).choice(len(faces), max_faces, replace=False)]
    v = mesh.vertices
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=faces, color="wheat", linewidth=0, shade=True)
    lo, hi = v.min(axis=0), v.max(axis=0)
    c, r = (lo + hi) / 2, float((hi - lo).max()) / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title(f"{mesh_path.name}: {mesh.n_faces:,} faces (LPS mm)")
    with atomic_file(png_path) as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight", format="png")
    plt.close(fig)


def _is_records(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _records_table(title: str, records: list[dict]) -> str:
    """A list of records (e.g. one per fixture) as a table with a row per record."""
    columns = list(dict.fromkeys(k for v in records for k, x in v.items() if not isinstance(x, (dict, list))))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    rows = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(v.get(c, '')))}</td>" for c in columns) + "</tr>" for v in records
    )
    return f"<h3>{html.escape(title)}</h3><table><tr>{head}</tr>{rows}</table>"


def _metrics_tables(metrics: dict) -> str:
    """Top-level figures in one table, each group of figures (a dict) in its own, and each
    list of records, at the top or in a group (a fixture set's registration: margin and
    inflation per structure), as a table with a row per record."""
    scalars = {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}
    parts = [_table(scalars)] if scalars else []
    for key, value in metrics.items():
        if isinstance(value, dict) and value:
            parts.append(f"<h3>{html.escape(str(key))}</h3>" + _table(value))
            parts.extend(_records_table(f"{key}: {k}", v) for k, v in value.items() if _is_records(v))
        elif _is_records(value):
            parts.append(_records_table(str(key), value))
    return "".join(parts)


def _section(stage, folder: Path) -> str:
    record = read_manifest(folder)
    metrics = record.get("metrics", {})
    verdict = ""
    if "passed" in metrics:
        verdict = (
            f" <span class='{'ok' if metrics['passed'] else 'failed'}'>{'PASS' if metrics['passed'] else 'FAIL'}</span>"
        )
    parts = [f"<h2>{html.escape(stage.title)}{verdict}</h2>"]
    images = [_img(p, p.stem) for pattern in stage.figures for p in sorted(folder.glob(pattern))]
    if "mesh" in stage.outputs and (folder / stage.outputs["mesh"]).exists():
        render_mesh_png(folder / stage.outputs["mesh"], folder / "mesh.png")
        images.append(_img(folder / "mesh.png", "mesh rendering"))
    if images:
        parts.append("<div class='grid'>" + "".join(images) + "</div>")
    parts.append(_metrics_tables(metrics))
    if record.get("timings_s"):
        parts.append("<h3>timings (s)</h3>" + _table(record["timings_s"]))
    if record.get("warnings"):
        parts.append("<p>Warnings: " + html.escape("; ".join(record["warnings"])) + "</p>")
    return "".join(parts)


def write_report(outdir: str | os.PathLike, title: str) -> Path:
    """Write ``outdir/report.html`` for a ``ctfix run`` folder: one section per stage
    that has finished, in the registry's order."""
    from ctfix.pipeline.stages import STAGES
    from ctfix.pipeline.view3d import view3d_html

    outdir = Path(outdir)
    parts = [f"<h1>{html.escape(title)}</h1>"]
    # The view first: it is what a reader explores; the figures and tables follow.
    parts.append(view3d_html(outdir))
    for name, stage in STAGES.items():
        if (outdir / name / "manifest.json").exists():
            parts.append(_section(stage, outdir / name))
    return _write_page(outdir / "report.html", title, "".join(parts))


THUMB_PX = 160
# Click a column header to sort by it (numbers as numbers; a second click reverses).
SORT_SCRIPT = """document.querySelectorAll('table.sortable th').forEach(function(th,col){
th.style.cursor='pointer';th.addEventListener('click',function(){
var tb=th.closest('table').tBodies[0],rows=Array.from(tb.rows),dir=th.dataset.dir==='asc'?-1:1;
th.closest('tr').querySelectorAll('th').forEach(function(h){delete h.dataset.dir;});
th.dataset.dir=dir===1?'asc':'desc';
function key(r){var c=r.cells[col],v=c.dataset.sort!==undefined?c.dataset.sort:c.textContent;
var n=parseFloat(v);return v!==''&&!isNaN(n)&&isFinite(v)?n:v.toLowerCase();}
rows.sort(function(a,b){var x=key(a),y=key(b);
if(typeof x!==typeof y){return (typeof x==='number'?-1:1)*dir;}return (x<y?-1:x>y?1:0)*dir;});
rows.forEach(function(r){tb.appendChild(r);});});});"""


def thumbnail_uri(run_dir: Path, width: int = THUMB_PX) -> str | None:
    """A small PNG (data URI) of a run's mesh rendering, or None when the run has none."""
    from PIL import Image

    renders = sorted(Path(run_dir).glob("*/mesh.png"))
    if not renders:
        return None
    with Image.open(renders[0]) as im:
        im = im.convert("RGB")
        im.thumbnail((width, width))
        buf = io.BytesIO()
        im.save(buf, format="PNG", optimize=True)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _cell(value) -> str:
    """A table cell whose sort key is the raw number (the text is rounded)."""
    if isinstance(value, bool) or value is None:
        return f"<td>{'' if value is None else value}</td>"
    if isinstance(value, (int, float)):
        return f"<td data-sort='{value!r}'>{html.escape(_fmt(value))}</td>"
    return f"<td>{html.escape(str(value))}</td>"


def write_index(outdir: str | os.PathLike, records: list[dict]) -> Path:
    """Write ``outdir/index.html`` for a batch: one row per scan with a thumbnail, its
    status and the registry's summary columns, sortable by any column, linking its report."""
    from ctfix.pipeline.stages import STAGES

    outdir = Path(outdir)
    columns = [c for stage in STAGES.values() for c in stage.summary]
    head = ["scan", "view", "status", "s", *columns, "error"]
    rows = []
    for r in records:
        link = Path(r["outdir"]) / "report.html"
        name = html.escape(Path(r["scan"]).name)
        href = html.escape(os.path.relpath(link, outdir)) if link.exists() else None
        cell = f"<a href='{href}'>{name}</a>" if href else name
        thumb = thumbnail_uri(Path(r["outdir"])) if Path(r["outdir"]).is_dir() else None
        image = f"<img class='thumb' alt='{name}' src='{thumb}'>" if thumb else ""
        if image and href:
            image = f"<a href='{href}'>{image}</a>"
        rows.append(
            f"<tr><td data-sort='{name.lower()}'>{cell}</td><td data-sort=''>{image}</td>"
            f"<td class='{html.escape(str(r['status']))}'>{html.escape(str(r['status']))}</td>"
            + _cell(r.get("seconds"))
            + "".join(_cell(r.get(c)) for c in columns)
            + f"<td>{html.escape(r.get('error') or '')}</td></tr>"
        )
    body = (
        "<h1>ctfix batch</h1><p>Click a column header to sort.</p><table class='sortable'><thead><tr>"
        + "".join(f"<th>{html.escape(h)}</th>" for h in head)
        + "</tr></thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
    )
    return _write_page(outdir / "index.html", "ctfix batch", body, SORT_SCRIPT)


def _write_page(path: Path, title: str, body: str, script: str = "") -> Path:
    page = (
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{STYLE}</style></head><body>{body}<script>{SCRIPT}{script}</script></body></html>\n"
    )
    with atomic_file(path) as tmp:
        tmp.write_text(page)
    return path
