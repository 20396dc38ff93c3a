"""Nearest-point distances within a bound, for the fitness of a registration.

Scoring a candidate asks, for each of its few thousand voxel points moved by the estimate, how
far the nearest query point is, up to one voxel. A scipy k-d tree answers in ~2.5 ms a
candidate here (ten candidates a query: a quarter of the verification budget); a dense grid of
cells two bounds wide answers the same question by looking at 8 cells at most (compiled,
:func:`kernels.grid_nearest`), several times faster. Both are exact; the tests hold them equal.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from registration import kernels
from registration.features import RegCloud
from registration.grid import cell_grid


def grid_for(cloud: RegCloud, bound: float):
    """The cloud's cell grid for ``bound`` (cached on it): ``(points float64, order, start,
    origin, cell, dims)`` of :func:`kernels.grid_index`, or None where it would be too big."""
    key = f"grid:{float(bound)!r}"
    if key in cloud._cache:
        return cloud._cache[key]
    pts = np.ascontiguousarray(cloud.points, dtype=np.float64)
    # Cells a hair wider than twice the bound (see kernels.grid_nearest): the margin keeps a
    # point just inside the bound in a visited cell however the divisions round.
    cell = 2.0 * float(bound) * (1.0 + 1e-6)
    cells = cell_grid(pts, cell)
    grid = None if cells is None else (pts, cells[0], cells[1], cells[2], cell, cells[3])
    cloud._cache[key] = grid
    return grid


def _tree(cloud: RegCloud) -> cKDTree:
    tree = cloud._cache.get("kdtree")
    if tree is None:
        tree = cKDTree(np.asarray(cloud.points, dtype=np.float64))
        cloud._cache["kdtree"] = tree
    return tree


def prepare_nearest(cloud: RegCloud, bound: float) -> None:
    """Build ``cloud``'s search structure for ``bound`` now (before threads share it)."""
    if grid_for(cloud, bound) is None:
        _tree(cloud)


def nearest_within(
    cloud: RegCloud, queries: np.ndarray, bound: float, *, reference: bool = False
) -> np.ndarray:
    """Distance from each of ``queries`` (Q, 3) to the nearest point of ``cloud``.

    Args:
        cloud: the cloud searched; its structure is built once per ``bound`` and cached on it.
        queries: (Q, 3) coordinates in the cloud's frame.
        bound: metres, positive; distances not below it are reported as ``inf``.
        reference: use scipy's k-d tree (``cKDTree.query(k=1, distance_upper_bound=bound)``),
            the answer the grid is tested against.

    Returns:
        (Q,) float64 distances, ``inf`` where no point is closer than ``bound``.
    """
    if not bound > 0:
        raise ValueError(f"bound must be positive, got {bound}")
    q = np.ascontiguousarray(queries, dtype=np.float64)
    grid = None if reference else grid_for(cloud, bound)
    if grid is None:
        d, _ = _tree(cloud).query(q, k=1, distance_upper_bound=bound)
        return np.asarray(d, dtype=np.float64)
    pts, order, start, lo, cell, dims = grid
    return kernels.grid_nearest(pts, order, start, lo, cell, dims, q, float(bound))
