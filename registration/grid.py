"""Dense cell grids over a cloud's points, and the radius pairs the features are built on.

One grid layout (:func:`kernels.grid_index`: points sorted by cell, each cell's start) serves
every search of the package: the fitness's nearest point (:mod:`registration.nearest`), the
GICP's correspondences and source order (:mod:`registration.gicp`) and, here, the unordered
pairs within a radius that normals, SPFH and FPFH are accumulated over.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from registration import kernels

# A dense grid over a 120 m x 120 m x 30 m scan at 2 m cells is ~54 k cells (0.4 MB of starts);
# past this many cells (a huge or unbounded cloud at a fine cell) the caller falls back to a
# k-d tree.
MAX_CELLS = 4_000_000

ParallelMap = Callable[[Callable[[Any], Any], list], list]
"""``parallel_map(fn, items) -> [fn(x) for x in items]``, possibly on several threads."""


def serial_map(fn: Callable[[Any], Any], items: list) -> list:
    """The one-thread :data:`ParallelMap`."""
    return [fn(x) for x in items]


def cell_grid(points: np.ndarray, cell: float, max_cells: int = MAX_CELLS):
    """A dense grid of ``cell``-wide cells over (N, 3) float64 ``points``: ``(order, start,
    origin, dims)`` of :func:`kernels.grid_index`, or None past ``max_cells`` cells (a huge or
    unbounded cloud at a fine cell: the caller's fallback)."""
    lo = points.min(axis=0)
    dims = np.floor((points.max(axis=0) - lo) / cell).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) > max_cells:
        return None
    order, start = kernels.grid_index(points, lo, cell, dims)
    return order, start, lo, dims


def radius_pairs(points: np.ndarray, radius: float, *, reference: bool = False,
                 parallel_map: ParallelMap = serial_map) -> np.ndarray:
    """Every unordered pair of ``points`` (N, 3) float64 at most ``radius`` apart, (P, 2) int64.

    A grid of radius-wide cells and one compiled pass over each pair of neighbouring cells
    (:func:`kernels.grid_pairs`), taken as two halves of the grid's x range through
    ``parallel_map``: the rows come in the same order however many threads run them. A cloud
    too wide for a grid, or ``reference=True``, takes scipy's ``cKDTree.query_pairs``, the
    answer the grid is tested against (the same set of pairs; the order differs).
    """
    if len(points) < 2:
        return np.zeros((0, 2), np.int64)
    cells = None if reference else cell_grid(points, float(radius) * (1.0 + 1e-6))
    if cells is None:
        return cKDTree(points).query_pairs(float(radius), output_type="ndarray").astype(np.int64)
    order, start, _, dims = cells
    sorted_points = np.ascontiguousarray(points[order])
    # Split the x slabs where half the points lie before (a scan is densest near its sensor,
    # so half the slabs would leave one thread most of the work).
    slab = int(dims[1] * dims[2])
    half = int(np.searchsorted(start[::slab], len(points) // 2))
    half = min(max(half, 0), int(dims[0]))
    chunks = parallel_map(
        lambda xs: _pairs_of_slabs(sorted_points, order, start, dims, float(radius), *xs),
        [(0, half), (half, int(dims[0]))],
    )
    return np.concatenate(chunks)


# Rows reserved per point of a slab range before a pass; a voxel-thinned scan has ~14 pairs a
# point within 3 voxels, so the retry with the exact count is for unusually dense clouds.
_PAIRS_PER_POINT = 24


def _pairs_of_slabs(sorted_points: np.ndarray, order: np.ndarray, start: np.ndarray,
                    dims: np.ndarray, radius: float, x0: int, x1: int) -> np.ndarray:
    slab = int(dims[1] * dims[2])
    n = int(start[x1 * slab] - start[x0 * slab])
    out = np.empty((_PAIRS_PER_POINT * n + 64, 2), np.int64)
    m = kernels.grid_pairs(sorted_points, order, start, dims, radius, x0, x1, out)
    if m > len(out):
        out = np.empty((m, 2), np.int64)
        kernels.grid_pairs(sorted_points, order, start, dims, radius, x0, x1, out)
    return out[:m]
