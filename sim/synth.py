"""Simulated datasets: runs of a LiDAR car through a seeded town, in the benchmark's layout.

Each run drives its own route (see :mod:`sim.trajectory`) through the same town with
its own parked cars and clutter. A scan is cast every ``scan_spacing`` metres; a submap
gathers the scans within ``window / 2`` of its centre, expressed in the frame of the car at
the centre (so its heading is the run's heading there), and goes through
:func:`model.preprocess.prepare` (crop, ground removal, voxel grid, 4096 points, zero mean,
unit ball). A few raw scans per run are written as KITTI ``.bin`` for the query path.

Same seed, same bytes: every random draw comes from a generator seeded by (seed, run, item).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from datasets.files import atomic_dir
from datasets.layout import (
    DATASET_JSON,
    LOCATIONS_CSV,
    SCAN_DIR,
    SCAN_POSES_CSV,
    SUBMAP_DIR,
    write_json,
    write_locations,
    write_scan_poses,
)
from model.errors import ConfigError
from model.io import write_kitti, write_oxford
from model.preprocess import PrepareConfig, prepare
from sim.lidar import Lidar, LidarConfig, to_frame, to_world
from sim.town import Town, TownConfig
from sim.trajectory import Trajectory, drive, plan_route, truncate

log = logging.getLogger(__name__)

T0_US = 1_400_000_000_000_000  # first run starts 2014-05-13, like the Oxford drives
DAY_US = 86_400_000_000


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a simulated dataset (written into its ``dataset.json``)."""

    town: TownConfig
    runs: int
    anchors: tuple[tuple[int, int], ...]  # intersections every run crosses: the test regions' centres
    test_half_width: float  # metres, half side of each square test region
    min_submaps: int  # per run
    submap_spacing: float = 8.0  # metres between submap centres
    scans_per_spacing: int = 2  # scans cast per submap spacing
    window: float = 20.0  # metres of trajectory gathered into a submap
    crop_radius: float = 40.0  # metres around the submap centre (the query path's default too)
    raw_every: int = 8  # a raw scan after every n-th submap
    raw_azimuth_steps: int = 2048  # raw scans at about the real HDL-64E's resolution
    lidar: LidarConfig = LidarConfig(azimuth_steps=512)  # submap scans: voxels still outnumber 4096 x 2


SIZES = {
    # 3 x 3 blocks of ~85 m: a 255 m square; 3 runs of ~45 submaps
    "small": SynthConfig(town=TownConfig(3, 3, 85.0), runs=3, anchors=((1, 1), (2, 2)),
                         test_half_width=40.0, min_submaps=40, submap_spacing=10.0,
                         scans_per_spacing=2, raw_every=8),
    # 8 x 8 blocks of 125 m: 1 km^2; 5 runs of ~440 submaps
    "town": SynthConfig(town=TownConfig(8, 8, 125.0), runs=5, anchors=((2, 2), (6, 2), (6, 6), (2, 6)),
                        test_half_width=62.5, min_submaps=435, scans_per_spacing=3, raw_every=20),
}


def size_config(size: str, runs: int | None = None) -> SynthConfig:
    """The config of a named size, optionally with another number of runs."""
    if size not in SIZES:
        raise ConfigError(f"unknown dataset size {size!r}; expected one of {', '.join(SIZES)}")
    config = SIZES[size]
    if runs is not None:
        if runs < 1:
            raise ConfigError(f"runs must be at least 1, found {runs}")
        config = replace(config, runs=runs)
    return config


def held_out_regions(town: Town, config: SynthConfig) -> list[dict]:
    """The test regions of a simulated town: squares around the anchor intersections."""
    out = []
    for i, j in config.anchors:
        x, y = town.node_xy(i, j)
        out.append({"northing": float(y), "easting": float(x), "half_width": config.test_half_width})
    return out


def _run_name(r: int) -> str:
    return f"run{r:02d}"


def _trajectory(town: Town, config: SynthConfig, seed: int, r: int) -> Trajectory:
    rng = np.random.default_rng([seed, 200 + r])
    length = config.window + config.submap_spacing * config.min_submaps
    route, first_anchor, through_anchors = plan_route(town, list(config.anchors), length, rng)
    if r % 2:  # every other run drives its route backwards: the same streets, opposite headings
        total = sum(float(np.linalg.norm(town.node_xy(*b) - town.node_xy(*a)))
                    for a, b in zip(route[:-1], route[1:], strict=True))
        route, through_anchors = route[::-1], total - first_anchor
    spacing = config.submap_spacing / config.scans_per_spacing
    traj = drive(town, route, spacing, rng, T0_US + r * DAY_US + int(rng.integers(0, 3_600_000_000)),
                 speed=float(rng.uniform(7.0, 11.0)))
    # stop once long enough, but not before the last anchor's test region is crossed
    return truncate(traj, max(length, through_anchors + config.test_half_width + config.window))


def _sensor(town: Town, traj: Trajectory, i: int, height: float) -> np.ndarray:
    x, y = traj.xy[i]
    return np.array([x, y, town.ground_height(x, y) + height])


def _simulate_run(town: Town, config: SynthConfig, seed: int, r: int, traj: Trajectory,
                  run_dir: Path, bar) -> dict:
    """Cast a run's scans and write its submaps and raw scans; returns its counts."""
    mesh, labels = town.scene(r)
    lidar = Lidar(mesh, labels, config.lidar)
    k = config.scans_per_spacing
    half = config.window / 2
    n_scans = len(traj.s)
    centres = [c for c in range(0, n_scans, k) if traj.s[c] >= half and traj.s[c] <= traj.length - half]
    (run_dir / SUBMAP_DIR).mkdir(parents=True)
    (run_dir / SCAN_DIR).mkdir()
    cache: dict[int, np.ndarray] = {}
    order: deque[int] = deque()
    keep_radius = config.crop_radius + half + 1.0
    rows, raw_rows = [], []
    cast = 0
    for n, c in enumerate(centres):
        lo, hi = np.searchsorted(traj.s, [traj.s[c] - half - 1e-6, traj.s[c] + half + 1e-6])
        window = range(int(lo), int(hi))
        while order and order[0] < window[0]:
            cache.pop(order.popleft())
        for i in window:
            if i not in cache:
                pos = _sensor(town, traj, i, config.lidar.height)
                pts, _ = lidar.scan(pos, float(traj.yaw[i]), np.random.default_rng([seed, 300 + r, i]))
                pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < keep_radius]
                cache[i] = to_world(pts, pos, float(traj.yaw[i]))
                order.append(i)
                cast += 1
                if bar is not None:
                    bar.update(1)
        x, y = traj.xy[c]
        origin = np.array([x, y, town.ground_height(x, y)])
        cloud = np.concatenate([cache[i] for i in window])
        cloud = cloud[np.hypot(cloud[:, 0] - x, cloud[:, 1] - y) <= config.crop_radius]
        cloud = to_frame(cloud, origin, float(traj.yaw[c]))
        # the benchmark's submap recipe, as the shipped weights were trained on it (issue 11 keeps it)
        prep = PrepareConfig(crop_radius=config.crop_radius, seed=(seed * 1_000_003 + r * 10_007 + c) % 2**31,
                             sampler="random")
        submap = prepare(cloud, prep)
        ts = int(traj.timestamp[c])
        write_oxford(run_dir / SUBMAP_DIR / f"{ts}.bin", submap)
        rows.append((ts, float(y), float(x), float(traj.yaw[c])))
        q = c + k // 2
        if n % config.raw_every == config.raw_every // 2 and q < n_scans:
            # a raw query scan between two submap centres, at the real sensor's resolution
            pos = _sensor(town, traj, q, config.lidar.height)
            pts, refl = lidar.scan(pos, float(traj.yaw[q]), np.random.default_rng([seed, 400 + r, q]),
                                   azimuth_steps=config.raw_azimuth_steps)
            ts_q = int(traj.timestamp[q])
            write_kitti(run_dir / SCAN_DIR / f"{ts_q}.bin", pts, refl)
            raw_rows.append((ts_q, float(pos[0]), float(pos[1]), float(pos[2]), float(traj.yaw[q])))
    if bar is not None:
        bar.update(n_scans - cast)  # scans before the first and after the last window are never cast
    write_locations(run_dir / LOCATIONS_CSV, rows)
    write_scan_poses(run_dir / SCAN_POSES_CSV, raw_rows)
    return {"submaps": len(rows), "raw_scans": len(raw_rows), "length_m": round(traj.length, 1)}


def revisit_stats(locations: dict[str, np.ndarray], radius: float = 25.0) -> dict:
    """How often a submap has one of another run within ``radius`` m, and at what heading.

    Args:
        locations: run -> (n, 3) array of northing, easting, heading.
    """
    runs = sorted(locations)
    count, total = 0, 0
    rel = []
    for a in runs:
        others = np.concatenate([locations[b] for b in runs if b != a]) if len(runs) > 1 else np.zeros((0, 3))
        total += len(locations[a])
        if len(others) == 0:
            continue
        dist, idx = cKDTree(others[:, :2]).query(locations[a][:, :2], distance_upper_bound=radius)
        hit = np.isfinite(dist)
        count += int(hit.sum())
        d = np.abs(np.angle(np.exp(1j * (locations[a][hit, 2] - others[idx[hit], 2]))))
        rel.append(np.rad2deg(d))
    rel = np.concatenate(rel) if rel else np.zeros(0)
    bins = {"0-45": int((rel < 45).sum()), "45-135": int(((rel >= 45) & (rel < 135)).sum()),
            "135-180": int((rel >= 135).sum())}
    return {"revisits": count, "submaps": total, "revisit_fraction": round(count / max(total, 1), 3),
            "relative_heading_deg": bins}


def synthesize(out_dir: str | Path, size: str = "small", runs: int | None = None, seed: int = 0,
               plot: str | Path | None = None, overwrite: bool = False, progress: bool = False) -> dict:
    """Simulate a dataset and write it to ``out_dir`` (atomically: built aside, then renamed).

    Args:
        out_dir: the dataset folder to create (must not exist or be empty unless ``overwrite``).
        size: ``"small"`` (seconds; tests and the demo) or ``"town"`` (1 km^2, 5 runs, minutes).
        runs: number of runs instead of the size's default.
        seed: the seed of the town, the routes, the sensor noise and the changing objects.
        plot: where to write a PNG map of the town, its runs and a few submaps, if given.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar over the scans.

    Returns:
        A summary: runs, submaps per run, raw scans, revisit statistics, test regions, seconds.
    """
    config = size_config(size, runs)
    start = time.perf_counter()
    town = Town(config.town, seed)
    trajs = [_trajectory(town, config, seed, r) for r in range(config.runs)]
    regions = held_out_regions(town, config)
    out_dir = Path(out_dir)
    per_run = {}
    bar = None
    try:
        with atomic_dir(out_dir, overwrite=overwrite) as tmp:
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=sum(len(t.s) for t in trajs), unit="scan", desc=f"rpr-data synth {size}")
            for r, traj in enumerate(trajs):
                per_run[_run_name(r)] = _simulate_run(town, config, seed, r, traj, tmp / _run_name(r), bar)
                log.info("run %s: %s", _run_name(r), per_run[_run_name(r)])
            meta = {
                "source": "synth",
                "size": size,
                "seed": seed,
                "frame": "east-north-up: x = easting, y = northing; heading/yaw counter-clockwise from east, radians",
                "runs": sorted(per_run),
                "config": asdict(config),
                "test_regions": regions,
                "extent": list(town.extent),
            }
            write_json(tmp / DATASET_JSON, meta)
    finally:
        if bar is not None:
            bar.close()
    locs = {}
    for name in per_run:
        table = np.loadtxt(out_dir / name / LOCATIONS_CSV, delimiter=",", skiprows=1, ndmin=2)
        locs[name] = table[:, 1:4]
    summary = {
        "dataset": str(out_dir),
        "size": size,
        "seed": seed,
        "runs": len(per_run),
        "per_run": per_run,
        "submaps": sum(v["submaps"] for v in per_run.values()),
        "raw_scans": sum(v["raw_scans"] for v in per_run.values()),
        "test_regions": regions,
        **revisit_stats(locs),
    }
    if plot is not None:
        from sim.plot import plot_town

        plot_town(town, trajs, out_dir, plot, regions)
        summary["plot"] = str(plot)
    summary["seconds"] = round(time.perf_counter() - start, 1)
    return summary
