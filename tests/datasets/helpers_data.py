"""Builders of tiny fake datasets in the benchmark's folder shapes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.io import write_oxford


def cloud(seed: int) -> np.ndarray:
    """A valid benchmark-form cloud (4096 x 3, zero mean, inside [-1, 1])."""
    pts = np.random.default_rng(seed).uniform(-1, 1, (4096, 3))
    pts -= pts.mean(axis=0)
    return pts / np.linalg.norm(pts, axis=1).max()


def write_run(run_dir: Path, rows: list[tuple[int, float, float]], cloud_dir: str = "pointcloud_20m",
              csv_name: str = "pointcloud_locations_20m.csv", heading: bool = False) -> None:
    """A run folder in the benchmark's shape; its CSV has no heading column unless asked."""
    (run_dir / cloud_dir).mkdir(parents=True, exist_ok=True)
    lines = ["timestamp,northing,easting" + (",heading" if heading else "")]
    for k, (ts, n, e) in enumerate(rows):
        write_oxford(run_dir / cloud_dir / f"{ts}.bin", cloud(ts % 1000 + k))
        lines.append(f"{ts},{n},{e}" + (",0.5" if heading else ""))
    (run_dir / csv_name).write_text("\n".join(lines) + "\n")
