"""Helpers of the index tests: a tiny rotation-invariant encoder and seeded maps.

The test encoder stands in for ``model.encoder.Encoder`` (same attributes, same output
contract) so that index tests cost milliseconds: its descriptor is a smoothed histogram of
each point's distance to the centroid, which any rotation and any permutation of the
points leaves unchanged.
"""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np

from model.spec import DESCRIPTOR_SPEC

REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO.parent / "shared" / "data"


class HistogramEncoder:
    """A seeded, rotation-invariant stand-in for the RPR-Net encoder (256-d, unit norm)."""

    def __init__(self, seed: int = 0, bins: int = 256):
        self.spec = DESCRIPTOR_SPEC
        self.config = {"name": "histogram-test-encoder", "bins": bins, "seed": seed}
        self.weights_digest = hashlib.sha256(repr(self.config).encode()).hexdigest()
        self.calls = 0
        self.encoded = 0
        self._edges = np.linspace(0.0, 1.0, bins + 1)

    def encode(self, clouds) -> np.ndarray:
        clouds = np.asarray(clouds, dtype=np.float64)
        self.calls += 1
        self.encoded += len(clouds)
        out = np.empty((len(clouds), self.spec.dim), np.float32)
        for i, c in enumerate(clouds):
            r = np.linalg.norm(c - c.mean(axis=0), axis=1)
            h, _ = np.histogram(r, bins=self._edges)
            h = np.convolve(h.astype(np.float64), [0.25, 0.5, 0.25], mode="same")
            h = np.sqrt(h)  # damp the dominant bins so that shape differences show
            h -= h.mean()
            out[i] = h / (np.linalg.norm(h) + 1e-12)
        return out

    def encode_one(self, cloud) -> np.ndarray:
        return self.encode(np.asarray(cloud)[None])[0]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def benchmark_cloud(rng: np.random.Generator, n: int = 4096) -> np.ndarray:
    """A random scene of a few blobs in benchmark form (zero mean, inside the unit ball)."""
    parts = []
    k = int(rng.integers(3, 8))
    sizes = rng.multinomial(n, rng.dirichlet(np.ones(k)))
    for size in sizes:
        centre = rng.uniform(-1, 1, 3)
        scale = rng.uniform(0.02, 0.4, 3)
        parts.append(centre + rng.standard_normal((size, 3)) * scale)
    pts = np.concatenate(parts)
    pts -= pts.mean(axis=0)
    # inside the unit ball, so that a rotated copy is still in benchmark form
    return pts / (np.linalg.norm(pts, axis=1).max() * 1.0001)


def write_submap_map(root: Path, runs: int = 2, per_run: int = 8, seed: int = 0) -> dict:
    """A PointNetVLAD-layout map of seeded benchmark-form clouds; returns {key: cloud}."""
    rng = np.random.default_rng(seed)
    clouds = {}
    for r in range(runs):
        run = root / f"run_{r:02d}"
        (run / "pointcloud_20m").mkdir(parents=True)
        with open(run / "pointcloud_locations_20m.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["timestamp", "northing", "easting", "heading"])
            for i in range(per_run):
                ts = 1_000_000 + 1000 * i + 7 * r
                cloud = benchmark_cloud(rng)
                cloud.astype(np.float64).tofile(run / "pointcloud_20m" / f"{ts}.bin")
                w.writerow([ts, 100.0 + 10 * i, 50.0 - 3 * r, 0.1 * i])
                clouds[f"run_{r:02d}/pointcloud_20m/{ts}.bin"] = cloud
    return clouds


def write_scan_folder(root: Path, points_per_scan: list[int], seed: int = 0, spacing: float = 10.0) -> Path:
    """A plain scan folder (``poses.csv`` + KITTI ``.bin`` files ``000000.bin``, ...) of random
    street-like scans, one per entry of ``points_per_scan``, ``spacing`` metres apart along x."""
    from model.io import write_kitti

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True)
    rows = ["file,timestamp,x,y,z,yaw"]
    for i, n in enumerate(points_per_scan):
        pts = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-1.5, 8, n)]
        write_kitti(root / f"{i:06d}.bin", pts, np.zeros(n))
        rows.append(f"{i:06d}.bin,{1000 + i},{spacing * i},0,0,0")
    (root / "poses.csv").write_text("\n".join(rows) + "\n")
    return root
