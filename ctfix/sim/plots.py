"""Plots of a simulation: distance over time, tick-time histogram, the tip path."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ctfix.atomic import atomic_file  # noqa: E402


def _save(fig, path: Path) -> None:
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


# A set's plots draw this many fixtures (those that came nearest) one by one, and the
# rest as one aggregate: the cost and the legend stay the same for 5 fixtures or 500.
PLOTTED_FIXTURES = 8


def nearest_fixtures(clearance_mm: np.ndarray, k: int = PLOTTED_FIXTURES) -> np.ndarray:
    """Indices of the ``k`` fixtures whose smallest clearance over the run is smallest,
    nearest first (ties by index, so the choice is deterministic).

    Parameters
    ----------
    clearance_mm : numpy.ndarray
        (ticks, fixtures) clearance beyond each margin.
    """
    closest = clearance_mm.min(axis=0)
    return np.lexsort((np.arange(len(closest)), closest))[:k]


def write_plots(result, mesh, folder: Path, deadline_us: float) -> dict[str, Path]:
    """Write ``distance.png``, ``ticks.png`` and ``path.png`` into ``folder``.

    ``mesh`` is a Mesh or a sequence of them, one per fixture of a set. A fixture set's
    result (``result.clearance_mm`` set) gets one clearance line per fixture for the
    :data:`PLOTTED_FIXTURES` that came nearest (:func:`nearest_fixtures`) and one line for
    the nearest of all the others; ``path.png`` draws those fixtures' meshes.
    """
    folder = Path(folder)
    r = result.metrics["tool_radius_mm"]
    meshes = [mesh] if hasattr(mesh, "faces") else list(mesh)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    if result.clearance_mm is None:
        ax.plot(result.t, result.signed_distance_mm - r, lw=1)
        ax.axhline(0.0, color="crimson", lw=0.8, ls="--", label="surface (+ tool radius)")
        ax.set_ylabel("signed distance of tip (mm)")
        ax.set_title(f"{result.metrics['scenario']}: max penetration {result.metrics['penetration_mm']['max']:.4f} mm")
    else:
        shown = nearest_fixtures(result.clearance_mm)
        for k in shown:
            ax.plot(result.t, result.clearance_mm[:, k], lw=1, label=result.fixture_names[k])
        others = np.setdiff1d(np.arange(result.clearance_mm.shape[1]), shown)
        if len(others):
            ax.plot(
                result.t,
                result.clearance_mm[:, others].min(axis=1),
                lw=1,
                color="0.6",
                label=f"nearest of the other {len(others)}",
            )
        meshes = [meshes[k] for k in shown]
        ax.axhline(0.0, color="crimson", lw=0.8, ls="--", label="margin (+ tool radius)")
        top = max(5.0, float(np.median(result.clearance_mm.min(axis=1))) * 3)  # far structures would flatten the rest
        ax.set_ylim(min(-0.1, float(result.clearance_mm.min()) * 1.2), top)
        ax.set_ylabel("clearance beyond margin (mm)")
        ax.set_title(f"{result.metrics['scenario']}: min clearance {result.metrics['min_clearance_mm']:.4f} mm")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper right", fontsize=8)
    _save(fig, folder / "distance.png")

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(result.tick_us, bins=80, color="steelblue")
    ax.axvline(deadline_us, color="crimson", ls="--", lw=0.8, label=f"deadline {deadline_us:.0f} us")
    m = result.metrics["tick_us"]
    ax.set_title(f"tick time: median {m['median']:.0f} us, p99 {m['p99']:.0f} us")
    ax.set_xlabel("tick time (us)")
    ax.set_yscale("log")
    ax.legend(loc="upper right", fontsize=8)  # "best" searches every bar: slow, and a warning
    _save(fig, folder / "ticks.png")

    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    tip = result.tip_mm
    lo, hi = tip.min(axis=0) - 10, tip.max(axis=0) + 10
    colors = ["wheat", "lightsteelblue", "palegreen", "lightpink", "khaki", "plum", "lightsalmon"]
    for k, m in enumerate(meshes):
        tri = m.vertices[m.faces]
        near = np.all((tri.min(axis=1) <= hi) & (tri.max(axis=1) >= lo), axis=1)
        faces = m.faces[near]
        if len(faces) > 20000 // len(meshes):
            faces = faces[np.random.default_rng(0).choice(len(faces), 20000 // len(meshes), replace=False)]
        if len(faces):
            ax.plot_trisurf(
                m.vertices[:, 0],
                m.vertices[:, 1],
                m.vertices[:, 2],
                triangles=faces,
                color=colors[k % len(colors)],
                alpha=0.35,
                linewidth=0,
            )
    ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color="navy", lw=1.2)
    ax.scatter(*tip[0], color="green", s=20, label="start")
    center, half = (lo + hi) / 2, float((hi - lo).max()) / 2
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_zlim(center[2] - half, center[2] + half)
    ax.set_box_aspect((1, 1, 1))  # millimetres look like millimetres on every axis
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    if result.clearance_mm is None:
        ax.set_title("tool-tip path over the mesh (mesh frame)")
    else:
        n = result.clearance_mm.shape[1]
        nearest = "" if n <= len(meshes) else f", the {len(meshes)} nearest of {n} structures"
        ax.set_title(f"tool-tip path (structures' frame{nearest})")
    ax.legend(loc="upper left", fontsize=8)
    _save(fig, folder / "path.png")
    return {"distance": folder / "distance.png", "ticks": folder / "ticks.png", "path": folder / "path.png"}
