"""The run report's 3D view in a real browser, the batch index, and the 3D Slicer files."""

import base64
import fcntl
import json
import os
import re
import select
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

MAX_PAGE_BYTES = 15_000_000


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


class DevTools:
    """A DevTools Protocol session with Chromium over ``--remote-debugging-pipe`` (fds 3 and 4).

    The pipe needs no port, so nothing listens on the network; every event is kept, for
    the request log and the console.
    """

    def __init__(self, exe: str, profile: Path, width: int = 1280, height: int = 900):
        to_child_r, self._w = os.pipe()
        self._r, from_child_w = os.pipe()

        def wire():  # in the child: Chromium reads commands on fd 3 and answers on fd 4
            # Lift both ends above 4 first: either may itself be fd 3 or 4.
            high_r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)
            high_w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(high_r, 3)  # dup2 makes them inheritable; every other pipe end is close-on-exec
            os.dup2(high_w, 4)

        args = [
            exe,
            "--headless",
            "--no-sandbox",
            "--remote-debugging-pipe",
            # WebGL in headless Chromium without a GPU: ANGLE on SwiftShader (CPU).
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            f"--window-size={width},{height}",
            f"--user-data-dir={profile}",
            "about:blank",
        ]
        self.proc = subprocess.Popen(
            args, close_fds=False, preexec_fn=wire, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.call(f"{domain}.enable", session=True)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            session=True,
        )

    def _read(self, timeout: float) -> dict | None:
        deadline = time.monotonic() + timeout
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._r], [], [], left)[0]:
                return None
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError("Chromium closed the DevTools pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method: str, params: dict | None = None, session: bool = False, timeout: float = 60.0) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            reply = self._read(deadline - time.monotonic())
            if reply is None:
                break
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)
        raise TimeoutError(method)

    def evaluate(self, expression: str):
        result = self.call(
            "Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True}, session=True
        )
        if "exceptionDetails" in result:
            raise RuntimeError(result["exceptionDetails"])
        return result["result"].get("value")

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


def open_in_chromium(page: Path, profile: Path, screenshot: Path, timeout_s: float = 60.0) -> dict:
    """Open ``page`` and wait for the 3D view's first render; return what the browser saw.

    Returns
    -------
    dict
        ``view3d_ms`` (the page's own time from navigation start to plotly's first
        render), ``wall_s`` (navigate to seen by the test), ``layers`` (declared),
        ``legend`` (legend texts), ``webgl`` (the scene draws through a WebGL context),
        ``toggle`` (clicking the first legend entry hides its layer), ``images_ok``,
        ``requests`` (every URL requested), ``console`` (errors, exceptions, failed loads).
    """
    exe = _chromium()
    cdp = DevTools(exe, profile)
    try:
        t0 = time.monotonic()
        cdp.call("Page.navigate", {"url": page.as_uri()}, session=True)
        state = None
        while time.monotonic() - t0 < timeout_s:
            state = cdp.evaluate(
                "document.body ? [document.body.getAttribute('data-view3d-ms'),"
                " document.body.getAttribute('data-view3d-error')] : null"
            )
            if state and (state[0] or state[1]):
                break
            time.sleep(0.05)
        wall_s = time.monotonic() - t0
        assert state and state[0], f"the 3D view never rendered: {state}"
        out = {"view3d_ms": float(state[0]), "wall_s": wall_s}
        out["layers"] = json.loads(cdp.evaluate("document.getElementById('view3d').dataset.layers"))
        out["legend"] = cdp.evaluate(
            "Array.from(document.querySelectorAll('#view3d .legendtext')).map(function(e){return e.textContent;})"
        )
        out["webgl"] = cdp.evaluate(
            "(function(){var s=document.getElementById('view3d')._fullLayout.scene._scene;"
            "var gl=s&&s.glplot&&s.glplot.gl;"
            "return !!gl&&(gl instanceof WebGLRenderingContext||"
            "(typeof WebGL2RenderingContext!=='undefined'&&gl instanceof WebGL2RenderingContext))"
            "&&document.querySelectorAll('#view3d canvas').length>0;})()"
        )
        # Set on the load event, which may come after the first render on a loaded machine.
        while (images_ok := cdp.evaluate("document.body.getAttribute('data-images-ok')")) is None:
            assert time.monotonic() - t0 < timeout_s, "the page's load event never came"
            time.sleep(0.05)
        out["images_ok"] = images_ok
        # Where the time goes: HTML parsed (plotly.js and the figure evaluated in it), page loaded.
        out["start_ms"] = float(cdp.evaluate("document.body.getAttribute('data-view3d-start-ms')"))
        out["dom_ms"], out["load_ms"] = cdp.evaluate(
            "(function(){var n=performance.getEntriesByType('navigation')[0];"
            "return [Math.round(n.domContentLoadedEventEnd), Math.round(n.loadEventEnd)];})()"
        )
        time.sleep(0.5)  # let the first frames settle before the picture
        shot = cdp.call("Page.captureScreenshot", {"format": "png"}, session=True)
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        # A click on a legend entry hides that layer (plotly's legend toggle).
        out["toggle"] = cdp.evaluate(
            "(function(){var el=document.getElementById('view3d');"
            "var t=el.querySelector('.legendtoggle');"
            "t.dispatchEvent(new MouseEvent('mousedown',{bubbles:true}));"
            "t.dispatchEvent(new MouseEvent('mouseup',{bubbles:true}));"
            "return new Promise(function(r){setTimeout(function(){r(String(el.data[0].visible));},600);});})()"
        )
    finally:
        cdp.close()
    events = cdp.events
    out["requests"] = [e["params"]["request"]["url"] for e in events if e.get("method") == "Network.requestWillBeSent"]
    console = []
    for e in events:
        m, p = e.get("method"), e.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        elif m == "Runtime.exceptionThrown":
            console.append(str(p.get("exceptionDetails", {}).get("exception", {}).get("description")))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            console.append(p["entry"].get("text", ""))
        elif m == "Network.loadingFailed":
            console.append(f"failed load: {p.get('errorText')}")
    out["console"] = console
    return out


def test_report_3d_view_renders_offline_in_headless_chromium(mastoid_run, tmp_path, record_property):
    page = mastoid_run[0] / "report.html"
    text = page.read_text()
    size = page.stat().st_size
    assert size < MAX_PAGE_BYTES, size
    # Self-contained: no URL of any kind in the page, so nothing can be fetched.
    assert not re.search(r"https?://|//cdn|<script[^>]+src=|<link[^>]+href=", text, re.I)
    # Every existing figure stays (data URIs), after the 3D view.
    assert text.count("data:image/png;base64,") >= 8 and text.index("id='view3d'") < text.index("<h2>CT to bone")
    if _chromium() is None:
        pytest.skip("Debian's chromium is not installed (scripts/bootstrap.sh installs it as root)")
    shot = tmp_path / "view3d.png"
    seen = open_in_chromium(page.resolve(), tmp_path / "profile", shot)
    record_property("view3d_ms", seen["view3d_ms"])
    # Measured, not asserted: the page's own clock from navigation start to the first render.
    print(
        f"\n3D view interactive after {seen['view3d_ms']:.0f} ms (plotly.js loaded at {seen['start_ms']:.0f} ms, "
        f"HTML parsed {seen['dom_ms']} ms, "
        f"loaded {seen['load_ms']} ms; {seen['wall_s']:.1f} s seen by the test); page {size / 1e6:.2f} MB"
    )
    assert not seen["console"], seen["console"]
    assert seen["webgl"], "the scene has no WebGL context"
    layers = seen["layers"]
    for want in ("bone", "facial_nerve", "facial_nerve margin", "registered points", "tip path", "closest approach"):
        assert any(name.startswith(want) for name in layers), (want, layers)
    assert seen["legend"] == layers  # one legend toggle per layer
    assert seen["toggle"] == "legendonly"  # and a click hides its layer
    assert seen["images_ok"] and seen["images_ok"].split("/")[0] == seen["images_ok"].split("/")[1]
    offline = [u for u in seen["requests"] if not u.startswith(("file:", "data:", "blob:", "about:"))]
    assert not offline, offline[:5]
    # The screenshot shows something: many distinct shades inside the 3D view's box.
    from PIL import Image

    with Image.open(shot) as im:
        pixels = np.asarray(im.convert("L"), float)
    assert pixels.shape[0] >= 600 and pixels[150:800, 300:1000].std() > 10, pixels.std()


def _fake_run(folder: Path, colour: str) -> None:
    """A run folder with a report and a mesh rendering (what write_index reads)."""
    from PIL import Image

    (folder / "segment").mkdir(parents=True)
    Image.new("RGB", (600, 600), colour).save(folder / "segment" / "mesh.png")
    (folder / "report.html").write_text("<html></html>")


def test_batch_index_has_thumbnails_links_and_sorts(tmp_path):
    from ctfix.pipeline.report import write_index

    records = []
    for name, rms, colour in (("b_scan", 0.3, "red"), ("a_scan", 0.05, "blue"), ("c_scan", 0.12, "green")):
        _fake_run(tmp_path / name, colour)
        records.append(
            {
                "scan": f"/data/{name}.nii.gz",
                "status": "ok",
                "error": "",
                "seconds": 10 * rms,
                "outdir": str(tmp_path / name),
                "faces": int(1e5 * rms),
                "registration_rms_mm": rms,
                "penetration_max_mm": 0.01,
                "tick_p99_us": 100.0,
            }
        )
    records.append(
        {
            "scan": "/data/d_bad.nii.gz",
            "status": "failed",
            "error": "no bone",
            "seconds": 0.2,
            "outdir": str(tmp_path / "d"),
        }
    )
    index = write_index(tmp_path, records)
    text = index.read_text()
    assert not re.search(r"https?://", text)
    for name in ("a_scan", "b_scan", "c_scan"):
        assert f"href='{name}/report.html'" in text
    assert text.count("<img class='thumb'") == 3
    for col in ("registration_rms_mm", "penetration_max_mm", "tick_p99_us", "faces", "status"):
        assert f"<th>{col}</th>" in text
    import io as _io

    from PIL import Image

    uri = re.search(r"<img class='thumb'[^>]*src='data:image/png;base64,([^']+)'", text).group(1)
    with Image.open(_io.BytesIO(base64.b64decode(uri))) as im:
        assert max(im.size) <= 160
    if _chromium() is None:
        pytest.skip("Debian's chromium is not installed")
    cdp = DevTools(_chromium(), tmp_path / "profile")
    try:
        cdp.call("Page.navigate", {"url": index.resolve().as_uri()}, session=True)
        for _ in range(100):
            if cdp.evaluate("document.readyState") == "complete":
                break
            time.sleep(0.05)
        col = ["scan", "view", "status", "s", "faces"].index("s")
        order = "Array.from(document.querySelectorAll('tbody tr')).map(function(r){return r.cells[0].textContent;})"
        click = "document.querySelectorAll('th')[{}].click()"
        cdp.evaluate(click.format(col))
        ascending = cdp.evaluate(order)
        cdp.evaluate(click.format(col))
        descending = cdp.evaluate(order)
        rms_col = cdp.evaluate(
            "Array.from(document.querySelectorAll('th'))"
            ".findIndex(function(h){return h.textContent==='registration_rms_mm';})"
        )
        cdp.evaluate(click.format(rms_col))
        by_rms = cdp.evaluate(order)
        links = cdp.evaluate("Array.from(document.querySelectorAll('td a')).map(function(a){return a.href;})")
        thumbs = cdp.evaluate(
            "Array.from(document.querySelectorAll('img.thumb')).map(function(i){return i.naturalWidth;})"
        )
    finally:
        cdp.close()
    assert ascending == ["d_bad.nii.gz", "a_scan.nii.gz", "c_scan.nii.gz", "b_scan.nii.gz"]
    assert descending == ascending[::-1]
    # Rows without a figure sort after the numbers.
    assert by_rms == ["a_scan.nii.gz", "c_scan.nii.gz", "b_scan.nii.gz", "d_bad.nii.gz"]
    assert all(u.startswith("file:") and u.endswith("/report.html") for u in links) and len(links) == 6
    assert thumbs == [160, 160, 160]


# The parts of Slicer's markups schema (markups-schema-v1.0.3) these files use, written out
# here: the schema is published in the Slicer repository, not installed with any package.
MARKUPS_SCHEMA = {
    "type": "object",
    "required": ["@schema", "markups"],
    "properties": {
        "@schema": {"type": "string", "pattern": "markups-schema-v1\\.0\\.3\\.json#$"},
        "markups": {
            "type": "array",
            "minItems": 1,
            "items": {
                "type": "object",
                "required": ["type", "coordinateSystem", "controlPoints"],
                "properties": {
                    "type": {"enum": ["Fiducial", "Line", "Angle", "Curve", "ClosedCurve", "Plane", "ROI"]},
                    "name": {"type": "string"},
                    "coordinateSystem": {"enum": ["LPS", "RAS"]},
                    "coordinateUnits": {"enum": ["mm", "um"]},
                    "locked": {"type": "boolean"},
                    "labelFormat": {"type": "string"},
                    "controlPoints": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "required": ["id", "label", "position", "positionStatus"],
                            "additionalProperties": False,
                            "properties": {
                                "id": {"type": "string"},
                                "label": {"type": "string"},
                                "description": {"type": "string"},
                                "position": {
                                    "type": "array",
                                    "items": {"type": "number"},
                                    "minItems": 3,
                                    "maxItems": 3,
                                },
                                "positionStatus": {"enum": ["undefined", "preview", "defined"]},
                                "selected": {"type": "boolean"},
                                "locked": {"type": "boolean"},
                                "visibility": {"type": "boolean"},
                            },
                        },
                    },
                },
            },
        },
    },
}


def _check_markups(path: Path) -> dict:
    import jsonschema

    doc = json.loads(path.read_text())
    jsonschema.validate(doc, MARKUPS_SCHEMA)
    assert doc["@schema"].startswith("https://raw.githubusercontent.com/slicer/slicer/")
    (markup,) = doc["markups"]
    assert markup["type"] == "Fiducial" and markup["coordinateSystem"] == "LPS" and markup["coordinateUnits"] == "mm"
    ids = [cp["id"] for cp in markup["controlPoints"]]
    assert len(set(ids)) == len(ids)
    return doc


def test_register_writes_slicer_markups_that_round_trip(mastoid_run):
    from ctfix.register.io import read_fiducials, read_points

    reg = mastoid_run[0] / "register"
    doc = _check_markups(reg / "registered_points.mrk.json")
    back = read_fiducials(reg / "registered_points.mrk.json")  # labels -> LPS points, as Slicer wrote them
    ply = read_points(reg / "registered_points.ply").points
    assert len(back) == len(ply) and np.allclose(np.array(list(back.values())), ply, atol=1e-9)
    assert all(
        re.fullmatch(r"residual [-+]\d+\.\d+ mm", cp["description"]) for cp in doc["markups"][0]["controlPoints"]
    )
    raw = read_points(reg / "scan" / "points.ply").points
    _check_markups(reg / "digitizer_points.mrk.json")
    assert np.allclose(np.array(list(read_fiducials(reg / "digitizer_points.mrk.json").values())), raw, atol=1e-9)
    manifest = json.loads((reg / "manifest.json").read_text())
    assert manifest["outputs"]["markups"]["registered_points"] == "registered_points.mrk.json"


def test_markups_match_slicerio_reading_of_the_same_points_as_fcsv(tmp_path):
    import slicerio.markups

    from ctfix.register.io import read_fiducials
    from ctfix.register.markups import write_markups

    fiducials = {"nasion": np.array([1.5, -20.25, 30.0]), "tragus_L": np.array([70.0, 5.0, -2.125])}
    path = write_markups(fiducials, tmp_path / "f.mrk.json", name="fiducials_mesh")
    ours = _check_markups(path)["markups"][0]
    fcsv = tmp_path / "f.fcsv"
    fcsv.write_text(
        "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        + "".join(f"{i + 1},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,1,{k},,\n" for i, (k, p) in enumerate(fiducials.items()))
    )
    theirs = slicerio.markups.read_markups_fcsv(fcsv)["markups"][0]
    assert ours["type"] == theirs["type"] and ours["coordinateSystem"] == theirs["coordinateSystem"]
    for a, b in zip(ours["controlPoints"], theirs["controlPoints"], strict=True):
        assert set(b) <= set(a) | {"orientation"}, set(b) - set(a)
        assert (a["id"], a["label"], a["position"], a["locked"]) == (b["id"], b["label"], b["position"], b["locked"])
    back = read_fiducials(path)
    assert back.keys() == fiducials.keys() and all(np.array_equal(back[k], fiducials[k]) for k in fiducials)


def test_register_with_fiducials_writes_them_as_markups(mastoid_run, tmp_path):
    from ctfix.mesh import load_mesh
    from ctfix.register.io import read_fiducials, write_fiducials_csv
    from ctfix.register.stage import run_register

    reg = mastoid_run[0] / "register"
    truth = json.loads((reg / "scan" / "points.truth.json").read_text())
    T = np.array(truth["T_points_from_mesh"])
    mesh = load_mesh(mastoid_run[0] / "segment" / "bone.ply")
    picks = mesh.vertices[np.linspace(0, len(mesh.vertices) - 1, 5).astype(int)]
    fm = {f"F-{i + 1}": p for i, p in enumerate(picks)}
    fp = {k: T[:3, :3] @ p + T[:3, 3] for k, p in fm.items()}
    write_fiducials_csv(fm, tmp_path / "fm.csv")
    write_fiducials_csv(fp, tmp_path / "fp.csv")
    out = tmp_path / "reg"
    run_register(
        mastoid_run[0] / "segment" / "bone.ply",
        reg / "scan" / "points.ply",
        out,
        fiducials_mesh=tmp_path / "fm.csv",
        fiducials_points=tmp_path / "fp.csv",
    )
    for name, want in (("fiducials_mesh", fm), ("fiducials_points", fp)):
        _check_markups(out / f"{name}.mrk.json")
        back = read_fiducials(out / f"{name}.mrk.json")
        assert back.keys() == want.keys() and all(np.allclose(back[k], want[k], atol=1e-5) for k in want)
    _check_markups(out / "registered_points.mrk.json")


def test_structures_from_a_label_map_are_written_as_seg_nrrd(tmp_path):
    from ctfix.structures.readers import read_segmentation
    from ctfix.structures.slicer import read_seg_nrrd
    from ctfix.structures.stage import run_structures

    label_map = ROOT / "data" / "phantom_head_structures.nii.gz"
    select = ["facial_nerve", "ear_canal"]
    record = run_structures(label_map, tmp_path / "s", select)
    assert record["manifest"]["outputs"]["seg_nrrd"] == "structures.seg.nrrd"
    source = read_segmentation(label_map, select)
    back = read_seg_nrrd(tmp_path / "s" / "structures.seg.nrrd")
    assert back.names == select and np.allclose(back.affine, source.affine)
    for name in select:
        a, b = source.get(name), back.get(name)
        assert a.offset_ijk == b.offset_ijk and np.array_equal(a.mask, b.mask), name
    # A .seg.nrrd input is what Slicer opens already: no copy of it.
    run_structures(ROOT / "data" / "phantom_head_structures.seg.nrrd", tmp_path / "t", ["facial_nerve"])
    assert not (tmp_path / "t" / "structures.seg.nrrd").exists()
