"""Synthetic map indexes for the map API and the page: many entries in seconds, no scans encoded.

The entries drive a grid of streets (100 m blocks), several runs each on its own random route,
with random unit descriptors; they go through the store's own writer (``write_index_dir``), so
the service opens them as any built index (no registration clouds).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

BLOCK_M = 100.0


def street_drive(n: int, rng: np.random.Generator, blocks: tuple[int, int] = (30, 20),
                 step_m: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, yaw) of ``n`` entries ``step_m`` apart on a random walk along the street grid."""
    per_block = int(BLOCK_M / step_m)
    segments = n // per_block + 1
    node = np.array([rng.integers(0, blocks[0] + 1), rng.integers(0, blocks[1] + 1)])
    xs, ys, yaws = [], [], []
    moves = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # counter-clockwise: h+1 turns left
    heading = 0
    for _ in range(segments):
        # keep going mostly straight; turn at some crossings; stay inside the grid
        options = [heading] * 3 + [(heading + 1) % 4, (heading + 3) % 4]
        rng.shuffle(options)
        for h in options:
            nxt = node + moves[h]
            if 0 <= nxt[0] <= blocks[0] and 0 <= nxt[1] <= blocks[1]:
                break
        else:  # a corner facing out: turn back
            h = (heading + 2) % 4
            nxt = node + moves[h]
        heading = h
        t = np.arange(per_block) / per_block
        start, end = node * BLOCK_M, nxt * BLOCK_M
        xs.append(start[0] + (end[0] - start[0]) * t)
        ys.append(start[1] + (end[1] - start[1]) * t)
        yaws.append(np.full(per_block, np.arctan2(*(end - start)[::-1])))
        node = nxt
    return np.concatenate(xs)[:n], np.concatenate(ys)[:n], np.concatenate(yaws)[:n]


def synthetic_index(out: Path, encoder, n: int, runs: int = 4, seed: int = 0) -> Path:
    """Write an index of ``n`` street entries in ``runs`` runs at ``out``, for ``encoder``'s spec and weights."""
    from index import kinds
    from index.records import SubmapRecord, quaternion_from_yaw
    from index.store import write_index_dir

    rng = np.random.default_rng(seed)
    per_run = np.full(runs, n // runs)
    per_run[: n % runs] += 1
    records = []
    for r, count in enumerate(per_run):
        x, y, yaw = street_drive(int(count), rng)
        lane = 1.5 * (r - (runs - 1) / 2)  # each run in its own lane, so runs stay apart when zoomed in
        x = x + lane * np.sin(yaw) + rng.normal(0, 0.3, len(x))
        y = y - lane * np.cos(yaw) + rng.normal(0, 0.3, len(y))
        for i in range(int(count)):
            qw, qx, qy, qz = quaternion_from_yaw(float(yaw[i]))
            records.append(SubmapRecord(len(records), f"synthetic/run{r:02d}/{i:06d}.bin", f"run{r:02d}",
                                        1_500_000_000 + i, round(float(x[i]), 3), round(float(y[i]), 3),
                                        0.0, qw, qx, qy, qz, float(yaw[i])))
    vectors = rng.standard_normal((n, encoder.spec.dim), dtype=np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    index, params = kinds.make_index("flat", encoder.spec.dim)
    index.add_with_ids(vectors, np.arange(n, dtype=np.int64))
    write_index_dir(out, index, records, spec=encoder.spec, encoder_config=encoder.config,
                    weights_digest=encoder.weights_digest, kind="flat", params=params, next_id=n,
                    sources=["synthetic"], preprocess={})
    return out
