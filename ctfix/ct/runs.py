"""Connected components of a 3D bool grid, on its run-length encoding.

Labelling a CT-sized mask voxel by voxel (``scipy.ndimage.label``) needs an int32 image
twice the size of the int16 volume. Components are unions of runs (maximal stretches of
equal voxels along x), so labelling the runs with a union-find over the runs of the
previous row and the previous plane gives the same components (6-connectivity) in
memory proportional to the number of runs, a few per row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ctfix.union_find import root_labels, union


@dataclass(frozen=True)
class RunComponents:
    """Components of the voxels equal to one value, as runs along the last axis.

    Attributes
    ----------
    row_start : numpy.ndarray
        (nz * ny + 1,) index of the first run of each row ``z * ny + y``.
    starts, ends : numpy.ndarray
        (R,) half-open x range of each run.
    labels : numpy.ndarray
        (R,) component of each run, ``0 .. n - 1``.
    sizes : numpy.ndarray
        (n,) voxels per component.
    touches_border : numpy.ndarray
        (n,) whether the component reaches a face of the grid.
    """

    row_start: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    labels: np.ndarray
    sizes: np.ndarray
    touches_border: np.ndarray

    @property
    def n(self) -> int:
        """Number of components."""
        return len(self.sizes)


@njit(cache=True)
def _encode(grid, value):
    nz, ny, nx = grid.shape
    row_start = np.zeros(nz * ny + 1, np.int64)
    for z in range(nz):
        for y in range(ny):
            count, prev = 0, False
            for x in range(nx):
                cur = grid[z, y, x] == value
                if cur and not prev:
                    count += 1
                prev = cur
            row_start[z * ny + y + 1] = count
    for r in range(nz * ny):
        row_start[r + 1] += row_start[r]
    starts = np.empty(row_start[-1], np.int32)
    ends = np.empty(row_start[-1], np.int32)
    for z in range(nz):
        for y in range(ny):
            k, inside = row_start[z * ny + y], False
            for x in range(nx):
                cur = grid[z, y, x] == value
                if cur and not inside:
                    starts[k] = x
                elif inside and not cur:
                    ends[k] = x
                    k += 1
                inside = cur
            if inside:
                ends[k] = nx
    return row_start, starts, ends


@njit(cache=True)
def _union_rows(parent, starts, ends, a0, a1, b0, b1):
    # Runs of two adjacent rows overlap (share a face) when their x ranges intersect.
    i, j = a0, b0
    while i < a1 and j < b1:
        if starts[i] < ends[j] and starts[j] < ends[i]:
            union(parent, i, j)
        if ends[i] < ends[j]:
            i += 1
        else:
            j += 1


@njit(cache=True)
def _label(row_start, starts, ends, nz, ny, nx):
    n_runs = len(starts)
    parent = np.arange(n_runs)
    for z in range(nz):
        for y in range(ny):
            r = z * ny + y
            if y > 0:
                _union_rows(parent, starts, ends, row_start[r], row_start[r + 1], row_start[r - 1], row_start[r])
            if z > 0:
                _union_rows(
                    parent, starts, ends, row_start[r], row_start[r + 1], row_start[r - ny], row_start[r - ny + 1]
                )
    labels, n = root_labels(parent)
    sizes = np.zeros(n, np.int64)
    border = np.zeros(n, np.bool_)
    for z in range(nz):
        for y in range(ny):
            r = z * ny + y
            edge_row = z == 0 or z == nz - 1 or y == 0 or y == ny - 1
            for k in range(row_start[r], row_start[r + 1]):
                c = labels[k]
                sizes[c] += ends[k] - starts[k]
                if edge_row or starts[k] == 0 or ends[k] == nx:
                    border[c] = True
    return labels, sizes, border


def label_runs(grid: np.ndarray, value: bool = True) -> RunComponents:
    """Face-connected (6-connected) components of the voxels of ``grid`` equal to ``value``.

    Parameters
    ----------
    grid : numpy.ndarray
        3D bool array, ``[z, y, x]``; a strided view is fine.
    value : bool
        Label the True voxels (foreground) or the False ones (background).

    Returns
    -------
    RunComponents
        The same components as ``scipy.ndimage.label`` with its default structure,
        numbered in order of their first voxel.
    """
    if grid.ndim != 3 or grid.dtype != np.bool_:
        raise ValueError(f"expected a 3D bool array, got {grid.ndim}D {grid.dtype}")
    nz, ny, nx = grid.shape
    row_start, starts, ends = _encode(grid, bool(value))
    labels, sizes, border = _label(row_start, starts, ends, nz, ny, nx)
    return RunComponents(row_start, starts, ends, labels, sizes, border)


@njit(cache=True)
def _paint(grid, row_start, starts, ends, labels, selected, value):
    nz, ny = grid.shape[0], grid.shape[1]
    for z in range(nz):
        for y in range(ny):
            r = z * ny + y
            for k in range(row_start[r], row_start[r + 1]):
                if selected[labels[k]]:
                    for x in range(starts[k], ends[k]):
                        grid[z, y, x] = value


def paint_components(grid: np.ndarray, components: RunComponents, selected: np.ndarray, value: bool) -> None:
    """Set every voxel of the selected components to ``value``, in place.

    Parameters
    ----------
    grid : numpy.ndarray
        The bool array the components were labelled on (a writable view is fine).
    components : RunComponents
    selected : numpy.ndarray
        (n,) bool, which components to paint.
    value : bool
    """
    _paint(
        grid,
        components.row_start,
        components.starts,
        components.ends,
        components.labels,
        np.asarray(selected, np.bool_),
        bool(value),
    )
