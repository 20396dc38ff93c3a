"""Seeds and neighbourhoods of a cloud: farthest-point sampling and exact k-nearest neighbours.

Both run in float64 on the CPU so that a rotated cloud selects the same seeds and the same
neighbours (float32 rounding could flip near-ties under rotation, and with it the descriptor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree


def farthest_point_sample(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` farthest-point samples, starting from the point farthest from the origin.

    Starting from an invariant point (not a random or the first one) keeps the selection
    invariant to rotations about the origin and to the order of the points.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if n > len(points):
        raise ValueError(f"cannot sample {n} seeds from {len(points)} points")
    start = int(np.argmax(np.einsum("ij,ij->i", points, points)))
    return _fps(points, n, start)


@numba.njit(cache=True, nogil=True)
def _fps(points: np.ndarray, n: int, start: int) -> np.ndarray:  # pragma: no cover - compiled
    # One fused pass per sample (update the distance to the chosen set, track the farthest):
    # 5 ms for 1024 of 4096 points, where a numpy loop takes ~100 ms and fpsample 10 ms.
    count = points.shape[0]
    out = np.empty(n, np.int64)
    dist = np.full(count, np.inf)
    current = start
    for j in range(n):
        out[j] = current
        x, y, z = points[current, 0], points[current, 1], points[current, 2]
        best, best_i = -1.0, 0
        for i in range(count):
            dx, dy, dz = points[i, 0] - x, points[i, 1] - y, points[i, 2] - z
            d = dx * dx + dy * dy + dz * dz
            if d < dist[i]:
                dist[i] = d
            if dist[i] > best:
                best, best_i = dist[i], i
        current = best_i
    return out


def knn(reference: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(len(queries), k) indices into ``reference`` of each query's k nearest points, nearest first."""
    tree = cKDTree(reference)
    _, idx = tree.query(queries, k=k)
    return idx.astype(np.int64).reshape(len(queries), k)


@dataclass(frozen=True)
class Neighbourhoods:
    """The sampling and grouping one cloud's network pass needs, shared by every layer.

    Attributes:
        seeds: (Ns,) indices of the seeds into the cloud.
        to_cloud: (Ns, K) indices into the cloud of each seed's K nearest cloud points.
        to_seeds: (Ns, K) indices into the seeds of each seed's K nearest seeds.
    """

    seeds: np.ndarray
    to_cloud: np.ndarray
    to_seeds: np.ndarray


def neighbourhoods(points: np.ndarray, n_seeds: int, k: int) -> Neighbourhoods:
    """Sample seeds and group neighbours for one (N, 3) cloud."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    seeds = farthest_point_sample(points, n_seeds)
    seed_xyz = points[seeds]
    return Neighbourhoods(seeds, knn(points, seed_xyz, k), knn(seed_xyz, seed_xyz, k))
