"""Scan Context (Kim and Kim, IROS 2018), the hand-crafted peer, adapted to benchmark submaps.

The descriptor splits the plane around the cloud's centre into ``rings`` x ``sectors`` bins
(equal radial and angular steps) and keeps the largest height of the points in each bin,
0 for an empty bin. Retrieval has the paper's two steps: the *ring key* (the share of
occupied bins in each ring, unchanged by any rotation about z) finds candidates by nearest
neighbour search, and the column-shift distance ranks them,

    d(A, B) = min over shifts n of  mean over sectors j of (1 - cos(a_j, b_{j+n})),

where a_j is sector column j; trying every shift makes the distance invariant to yaw (exactly
so for rotations by a multiple of the sector angle, 6 degrees at 60 sectors). As in the
authors' code, only sector pairs where both columns hold points enter the mean.

Adaptation to the benchmark's submaps, which are ground-removed, shifted to zero mean and
scaled into the unit ball: the grid is centred on the cloud's centroid (the origin; the
sensor position is gone), the maximum radius is 1 instead of 80 m, and heights are measured
from z = -1, the bottom of the unit ball, instead of from the ground below the sensor
(the paper adds the sensor height so that occupied bins are positive). Every occupied bin is
then > 0, so it differs from an empty one, and heights keep their order across submaps
because every submap has the same scale. Nothing here is invariant to tilting: under full
SO(3) rotations, Scan Context is expected to fail.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class ScanContextConfig:
    """Parameters of the descriptor and its search; the paper's grid is 20 x 60."""

    rings: int = 20
    sectors: int = 60
    max_radius: float = 1.0  # benchmark submaps lie inside the unit ball
    height_offset: float = 1.0  # heights measured from z = -1, so every occupied bin is > 0
    candidates: int = 50  # ring-key neighbours re-ranked by the column-shift distance

    def to_dict(self) -> dict:
        return asdict(self)


def scan_context(points: np.ndarray, config: ScanContextConfig = ScanContextConfig()) -> np.ndarray:
    """The (rings, sectors) float32 max-height grid of one (N, 3) cloud about the origin."""
    p = np.asarray(points, dtype=np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    keep = r < config.max_radius
    p, r = p[keep], r[keep]
    theta = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2.0 * np.pi)
    ring = np.minimum((r / config.max_radius * config.rings).astype(np.int64), config.rings - 1)
    sector = np.minimum((theta / (2.0 * np.pi) * config.sectors).astype(np.int64),
                        config.sectors - 1)
    height = np.maximum(p[:, 2] + config.height_offset, 1e-6)  # > 0 marks the bin occupied
    grid = np.zeros(config.rings * config.sectors, dtype=np.float64)
    np.maximum.at(grid, ring * config.sectors + sector, height)
    return grid.reshape(config.rings, config.sectors).astype(np.float32)


def ring_key(grids: np.ndarray) -> np.ndarray:
    """Share of occupied bins per ring: (..., rings, sectors) -> (..., rings)."""
    return (np.asarray(grids) > 0).mean(axis=-1).astype(np.float32)


def _unit_columns(grids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(grids, dtype=np.float32)
    norms = np.linalg.norm(g, axis=-2, keepdims=True)  # per sector column
    valid = norms[..., 0, :] > 0
    return g / np.where(norms > 0, norms, 1.0), valid


def column_shift_distances(query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The column-shift distance from one grid to each of several, and the best shift.

    Args:
        query: (rings, sectors) grid.
        candidates: (C, rings, sectors) grids.

    Returns:
        ``(distances (C,), shifts (C,))``; distance 1.0 where no sector pair is occupied in
        both. Rolling candidate c by ``-shift[c]`` sectors aligns it with the query.
    """
    cands = np.asarray(candidates)
    if cands.ndim == 2:
        cands = cands[None]
    sectors = cands.shape[-1]
    qn, qv = _unit_columns(query)
    cn, cv = _unit_columns(cands)
    idx = (np.arange(sectors)[None, :] + np.arange(sectors)[:, None]) % sectors  # (shift, j)
    cos = np.einsum("rj,crsj->csj", qn, cn[:, :, idx])  # (C, shift, sector)
    valid = qv[None, None, :] & cv[:, idx]
    count = valid.sum(axis=-1)
    dist = np.where(count > 0, ((1.0 - cos) * valid).sum(axis=-1) / np.maximum(count, 1), 1.0)
    best = np.argmin(dist, axis=1)
    return dist[np.arange(len(cands)), best].astype(np.float64), best


class ScanContext:
    """Scan Context as an evaluator method: ``embed`` makes grids, ``retrieve`` searches them."""

    name = "scancontext"

    def __init__(self, config: ScanContextConfig = ScanContextConfig()):
        self.config = config

    def embed(self, clouds: np.ndarray) -> np.ndarray:
        """(n, N, 3) clouds -> (n, rings, sectors) float32 grids."""
        return np.stack([scan_context(c, self.config) for c in clouds])

    def retrieve(self, database: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
        """For each query, the ``k`` best database grids: ring-key candidates, then the
        column-shift distance (ties keep the ring-key order)."""
        db_keys, q_keys = ring_key(database), ring_key(queries)
        n_cand = min(max(self.config.candidates, k), len(database))
        d2 = ((q_keys[:, None, :] - db_keys[None, :, :]) ** 2).sum(axis=2)
        cand = np.argsort(d2, axis=1, kind="stable")[:, :n_cand]
        out = np.empty((len(queries), k), dtype=np.int64)
        for i, q in enumerate(queries):
            dist, _ = column_shift_distances(q, database[cand[i]])
            out[i] = cand[i][np.argsort(dist, kind="stable")[:k]]
        return out
