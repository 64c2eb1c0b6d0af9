"""Union-find over integer ids (numba), for connected components of grids and meshes."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def find_root(parent, i):
    """Root of ``i`` in a union-find forest, halving the path on the way (numba)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True)
def union(parent, a, b):
    """Join the sets of ``a`` and ``b``; the smaller root becomes the root of both (numba)."""
    ra, rb = find_root(parent, a), find_root(parent, b)
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@njit(cache=True)
def root_labels(parent):
    """Number the sets ``0 .. n - 1`` in order of their smallest member: ``(labels, n)``.

    Relies on :func:`union`'s invariant that a root is the smallest member of its set,
    so a root is always labelled before its members.
    """
    labels = np.empty(len(parent), np.int64)
    n = 0
    for i in range(len(parent)):
        root = find_root(parent, i)
        if root == i:
            labels[i] = n
            n += 1
        else:
            labels[i] = labels[root]
    return labels, n
