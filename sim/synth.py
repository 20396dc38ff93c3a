"""Simulated datasets: runs of a LiDAR car through a seeded town, in the benchmark's layout.

Each run drives its own route (see :mod:`sim.trajectory`) through the same town with
its own parked cars and clutter; optionally (``retrace``) the last run drives an earlier
run's route the other way round instead, on the lane nearest the centreline, so that its
scans pass 3.6 m from the earlier run's wherever that one kept to its inner lane (6.4 m
where it had changed to the outer one): opposite-direction revisits all along.

A scan is cast every ``scan_spacing`` metres; a submap gathers the scans within ``window / 2``
of its centre, expressed in the frame of the car at the centre (so its heading is the run's
heading there), and goes through
:func:`model.preprocess.prepare` (crop, ground removal, voxel grid, 4096 points, zero mean,
unit ball). Raw scans are written as KITTI ``.bin`` in ``<run>/velodyne`` with
``scan_poses.csv``: by default a few per run (HDL-64E, level), or with ``scan_spacing`` one
every so many metres along the whole run, for one or more sensor profiles
(:mod:`sim.sensors`; the first in ``velodyne/``, others in ``velodyne_<sensor>/``).

Attitude (:func:`scan_pose`): ``level`` (yaw only, the submap recipe and the default
small town) or ``terrain``: a vehicle pitches and rolls with the ground under its wheels
(plus a little suspension noise); a ``:handheld`` sensor is carried at walking height and
turned smoothly through every orientation. ``terrain`` is the default wherever it changes
nothing already recorded: in towns of another kind and for dense scans. Handheld scans are
timed at walking pace along the run's route.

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
    SUBMAP_DIR,
    sensor_files,
    write_json,
    write_locations,
    write_scan_poses,
)
from model.errors import ConfigError
from model.io import write_kitti, write_oxford
from model.preprocess import PrepareConfig, prepare
from model.sensors import parse_sensor
from sim.lidar import Lidar, LidarConfig, to_frame, to_world
from sim.sensors import PROFILES, SensorProfile, matrix_rpy, rpy_matrix
from sim.town import LANE_OFFSETS, Town, TownConfig, kind_config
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
    raw_azimuth_steps: int = 2048  # raw HDL-64E scans at about the real resolution (other profiles: their own)
    lidar: LidarConfig = LidarConfig(azimuth_steps=512)  # submap scans: voxels still outnumber 4096 x 2
    sensors: tuple[str, ...] = ("hdl64e",)  # raw scans: profiles of sim.sensors, "name[:handheld]"
    scan_spacing: float | None = None  # metres between raw scans along a run; None: a few per run
    attitude: str = "level"  # "level" (yaw only) or "terrain" (pitch and roll with the ground)
    # the last run drives run ``retrace``'s route the other way round, on the inner lane; None: its own route.
    # Left out of dataset.json when None, so that datasets made without it keep their bytes.
    retrace: int | None = None


ATTITUDES = ("level", "terrain")
HANDHELD_HEIGHT = 1.5  # metres: a sensor carried at chest height
WALKING_SPEED = 1.4  # metres a second: a handheld run's clock
WHEELBASE, TRACK = 2.7, 1.6  # metres: where the wheels meet the ground


SIZES = {
    # 3 x 3 blocks of ~85 m: a 255 m square; 3 runs of ~45 submaps
    "small": SynthConfig(town=TownConfig(3, 3, 85.0), runs=3, anchors=((1, 1), (2, 2)),
                         test_half_width=40.0, min_submaps=40, submap_spacing=10.0,
                         scans_per_spacing=2, raw_every=8),
    # 8 x 8 blocks of 125 m: 1 km^2; 5 runs of ~440 submaps
    "town": SynthConfig(town=TownConfig(8, 8, 125.0), runs=5, anchors=((2, 2), (6, 2), (6, 6), (2, 6)),
                        test_half_width=62.5, min_submaps=435, scans_per_spacing=3, raw_every=20),
}


def size_config(size: str, runs: int | None = None, kind: str = "classic", sensors: tuple[str, ...] | None = None,
                scan_spacing: float | None = None, attitude: str | None = None,
                retrace: int | None = None) -> SynthConfig:
    """The config of a named size, optionally with another number of runs, kind of town,
    raw-scan sensors and spacing, attitude (None: ``terrain`` unless the town is classic
    and the scans are the default few), and an earlier run whose route the last run retraces
    the other way round."""
    if size not in SIZES:
        raise ConfigError(f"unknown dataset size {size!r}; expected one of {', '.join(SIZES)}")
    config = SIZES[size]
    if runs is not None:
        if runs < 1:
            raise ConfigError(f"runs must be at least 1, found {runs}")
        config = replace(config, runs=runs)
    if kind != config.town.kind:
        config = replace(config, town=kind_config(config.town, kind))
    if sensors is not None:
        if not sensors:
            raise ConfigError("sensors: expected at least one sensor name")
        parsed = [parse_sensor(n) for n in sensors]  # "VLP16:vehicle" -> "vlp16"
        names = tuple(name if mount == "vehicle" else f"{name}:{mount}" for name, mount in parsed)
        if len(set(names)) != len(names):
            raise ConfigError(f"sensors: each sensor once, found {', '.join(names)}")
        config = replace(config, sensors=names)
    if scan_spacing is not None:
        if not 0.1 <= scan_spacing <= 1000:
            raise ConfigError(f"scan spacing must be between 0.1 and 1000 m, found {scan_spacing}")
        config = replace(config, scan_spacing=float(scan_spacing))
    if attitude is None:
        attitude = "level" if config.town.kind == "classic" and config.scan_spacing is None else "terrain"
    if attitude not in ATTITUDES:
        raise ConfigError(f"attitude must be one of {', '.join(ATTITUDES)}, found {attitude!r}")
    if retrace is not None:
        if isinstance(retrace, bool) or not isinstance(retrace, (int, np.integer)):
            raise ConfigError(f"retrace: expected the number of an earlier run, found {retrace!r}")
        if config.runs < 2:
            raise ConfigError(f"retrace: the last run retraces an earlier one, so at least 2 runs are needed, "
                              f"found {config.runs}")
        if not 0 <= retrace < config.runs - 1:
            raise ConfigError(f"retrace: run {retrace} is not an earlier run than the last "
                              f"({_run_name(config.runs - 1)}); expected 0 to {config.runs - 2}")
        config = replace(config, retrace=int(retrace))
    return replace(config, attitude=attitude)


def held_out_regions(town: Town, config: SynthConfig) -> list[dict]:
    """The test regions of a simulated town: squares around the anchor intersections."""
    out = []
    for i, j in config.anchors:
        x, y = town.node_xy(i, j)
        out.append({"northing": float(y), "easting": float(x), "half_width": config.test_half_width})
    return out


def _run_name(r: int) -> str:
    return f"run{r:02d}"


def _route_lengths(town: Town, route: list[tuple[int, int]]) -> np.ndarray:
    """Metres along a route at each of its intersections (0 at the first)."""
    return np.r_[0.0, np.cumsum([float(np.linalg.norm(town.node_xy(*b) - town.node_xy(*a)))
                                 for a, b in zip(route[:-1], route[1:], strict=True)])]


def _plan(town: Town, config: SynthConfig, seed: int, r: int
          ) -> tuple[list[tuple[int, int]], float, np.random.Generator]:
    """Run ``r``'s own route, the metres it drives of it, and its generator (drawn up to the drive)."""
    rng = np.random.default_rng([seed, 200 + r])
    length = config.window + config.submap_spacing * config.min_submaps
    route, first_anchor, through_anchors = plan_route(town, list(config.anchors), length, rng)
    if r % 2:  # every other run drives its route backwards: the same streets, opposite headings
        total = float(_route_lengths(town, route)[-1])
        route, through_anchors = route[::-1], total - first_anchor
    # stop once long enough, but not before the last anchor's test region is crossed
    return route, max(length, through_anchors + config.test_half_width + config.window), rng


def _trajectory(town: Town, config: SynthConfig, seed: int, r: int, spacing: float | None = None) -> Trajectory:
    """Run ``r``'s drive with poses every ``spacing`` m (default: the submap scans' spacing);
    the same route, lanes and speeds whatever the spacing."""
    spacing = spacing or config.submap_spacing / config.scans_per_spacing
    if config.retrace is not None and r == config.runs - 1:
        return _retrace(town, config, seed, r, spacing)
    route, stop, rng = _plan(town, config, seed, r)
    traj = drive(town, route, spacing, rng, T0_US + r * DAY_US + int(rng.integers(0, 3_600_000_000)),
                 speed=float(rng.uniform(7.0, 11.0)))
    return truncate(traj, stop)


RETRACE_LANE = LANE_OFFSETS[0]  # the inner lane: the nearest to the other direction's cars


def _retrace(town: Town, config: SynthConfig, seed: int, r: int, spacing: float) -> Trajectory:
    """Run ``r``'s drive when it retraces run ``config.retrace``: that run's streets from where it
    stopped back to where it started, keeping right on the inner lane all the way (so 3.6 m from
    the earlier car where it kept its inner lane), at run ``r``'s own speed and hour."""
    assert config.retrace is not None
    route, stop, _ = _plan(town, config, seed, config.retrace)
    # the intersections the earlier run passed, up to the one it was driving towards when it stopped
    # (its smoothed path cuts corners, so it got a little farther along the route than ``stop``)
    along = _route_lengths(town, route)
    last = min(int(np.searchsorted(along, stop + 1e-6)), len(route) - 1)
    while last < len(route) - 1 and along[last] < stop + 2 * config.window:
        last += 1  # a margin past the stop, trimmed below
    back = route[:last + 1][::-1]

    def drive_back(step: float, start: float = 0.0) -> Trajectory:  # the same draws whatever the spacing
        rng = np.random.default_rng([seed, 200 + r])
        return drive(town, back, step, rng, T0_US + r * DAY_US + int(rng.integers(0, 3_600_000_000)),
                     speed=float(rng.uniform(7.0, 11.0)), lane=RETRACE_LANE, start=start)

    # start level with the earlier run's last pose: found on half-metre poses, so every spacing
    # starts at the same place; only the first stretch is searched (the route may cross itself)
    fine = 0.5
    end = _trajectory(town, config, seed, config.retrace, fine).xy[-1]
    probe = drive_back(fine)
    lead = probe.s <= along[last] - stop + 2 * config.window + 20.0
    start = float(probe.s[lead][int(np.argmin(np.hypot(*(probe.xy[lead] - end).T)))])
    return drive_back(spacing, start)


def vehicle_attitude(town: Town, x: float, y: float, yaw: float) -> tuple[float, float]:
    """(roll, pitch) of a car at x, y heading ``yaw``, from the ground under its wheels.

    REP-103 signs: pitch is positive nose down, roll positive left side up.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    h = town.ground_height
    rise = h(x + c * WHEELBASE / 2, y + s * WHEELBASE / 2) - h(x - c * WHEELBASE / 2, y - s * WHEELBASE / 2)
    left = h(x - s * TRACK / 2, y + c * TRACK / 2) - h(x + s * TRACK / 2, y - c * TRACK / 2)
    return float(np.arctan2(left, TRACK)), float(-np.arctan2(rise, WHEELBASE))


def _rodrigues(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


class _Carry:
    """How a handheld sensor turns along a walk: tipped from upright to upside down and back
    (tilt ``pi/2 (1 - cos)`` over 40-80 m) about a horizontal axis that turns slowly, and spun
    about the walking direction, so every orientation comes up within a few hundred metres
    while successive scans 1-2 m apart differ by a few degrees to about twenty."""

    def __init__(self, rng: np.random.Generator):
        self.wavelength = rng.uniform([40.0, 50.0, 30.0], [80.0, 120.0, 90.0])  # tilt, axis, spin
        self.sign = rng.choice([-1.0, 1.0], 2)
        self.phase = rng.uniform(0, 2 * np.pi, 3)

    def rotation(self, s: float, yaw: float) -> np.ndarray:
        u = 2 * np.pi * s / self.wavelength + self.phase
        tilt = np.pi / 2 * (1 - np.cos(u[0]))
        axis = np.array([np.cos(u[1] * self.sign[0]), np.sin(u[1] * self.sign[0]), 0.0])
        return rpy_matrix(0.0, 0.0, yaw + self.sign[1] * u[2]) @ _rodrigues(tilt * axis)


def scan_pose(town: Town, x: float, y: float, yaw: float, s: float, height: float, mount: str, attitude: str,
              rng: np.random.Generator | None = None, carry: _Carry | None = None
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """Where a sensor is and how it is turned: (position, sensor-to-world rotation or None for yaw only).

    ``mount`` "vehicle": at ``height`` over the ground, level (``attitude="level"``) or tilted
    with the ground plus suspension noise from ``rng``; "handheld": at walking height with a
    small step bob, turned by ``carry`` at arc length ``s``.
    """
    g = float(town.ground_height(x, y))
    if mount == "handheld":
        assert carry is not None, "a handheld sensor needs a carry"
        z = g + HANDHELD_HEIGHT + 0.04 * np.sin(2 * np.pi * s / 1.4)
        return np.array([x, y, z]), carry.rotation(s, yaw)
    if attitude == "level":
        return np.array([x, y, g + height]), None
    roll, pitch = vehicle_attitude(town, x, y, yaw)
    if rng is not None:
        roll, pitch = roll + rng.normal(0, np.deg2rad(0.15)), pitch + rng.normal(0, np.deg2rad(0.15))
    rot = rpy_matrix(roll, pitch, yaw)
    return np.array([x, y, g]) + rot[:, 2] * height, rot


def _write_raw_scans(town: Town, lidar: Lidar, config: SynthConfig, seed: int, r: int, traj: Trajectory,
                     indices: list[int], run_dir: Path, bar, dense: bool) -> int:
    """Cast and write the raw scans of every sensor at the given poses of ``traj``; their count."""
    for k, entry in enumerate(config.sensors):
        name, mount = parse_sensor(entry)
        prof: SensorProfile = PROFILES[name]
        caster = lidar.with_profile(prof)
        steps = config.raw_azimuth_steps if name == "hdl64e" else None
        legacy = not dense and (name, mount) == ("hdl64e", "vehicle")
        # the default few HDL-64E scans keep the seeds they always had (the same bytes as before)
        salt = [] if legacy else [list(PROFILES).index(name), 0 if mount == "vehicle" else 1]
        base = 600 if dense else 400
        carry = _Carry(np.random.default_rng([seed, 700 + r, *salt])) if mount == "handheld" else None
        scan_dir, poses_csv = sensor_files(None if k == 0 else entry)
        (run_dir / scan_dir).mkdir(exist_ok=True)
        rows: list[tuple] = []
        for i in indices:
            x, y = (float(v) for v in traj.xy[i])
            yaw, ts = float(traj.yaw[i]), int(traj.timestamp[i])
            if mount == "handheld":  # the same route on foot: the run's start, then walking pace
                ts = int(traj.timestamp[0]) + int(round(float(traj.s[i]) / WALKING_SPEED * 1e6))
            shake = np.random.default_rng([seed, 500 + r, i, *salt]) if config.attitude == "terrain" else None
            pos, rot = scan_pose(town, x, y, yaw, float(traj.s[i]), prof.height, mount, config.attitude, shake, carry)
            pts, refl = caster.scan(pos, yaw, np.random.default_rng([seed, base + r, i, *salt]),
                                    azimuth_steps=steps, rotation=rot, time=(ts - T0_US) / 1e6)
            write_kitti(run_dir / scan_dir / f"{ts}.bin", pts, refl)
            if rot is None:
                rows.append((ts, float(pos[0]), float(pos[1]), float(pos[2]), yaw))
            else:
                roll, pitch, yaw_r = matrix_rpy(rot)
                rows.append((ts, float(pos[0]), float(pos[1]), float(pos[2]), yaw_r, roll, pitch))
            if bar is not None and dense:
                bar.update(1)
        write_scan_poses(run_dir / poses_csv, rows)
    return len(indices)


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
    cache: dict[int, np.ndarray] = {}
    order: deque[int] = deque()
    keep_radius = config.crop_radius + half + 1.0
    rows, raw_at = [], []
    cast = 0
    for n, c in enumerate(centres):
        lo, hi = np.searchsorted(traj.s, [traj.s[c] - half - 1e-6, traj.s[c] + half + 1e-6])
        window = range(int(lo), int(hi))
        while order and order[0] < window[0]:
            cache.pop(order.popleft())
        for i in window:
            if i not in cache:
                x, y = traj.xy[i]
                pos, rot = scan_pose(town, float(x), float(y), float(traj.yaw[i]), float(traj.s[i]),
                                     config.lidar.height, "vehicle", config.attitude)
                pts, _ = lidar.scan(pos, float(traj.yaw[i]), np.random.default_rng([seed, 300 + r, i]), rotation=rot)
                pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < keep_radius]
                cache[i] = to_world(pts, pos, float(traj.yaw[i])) if rot is None else pts @ rot.T + pos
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
            raw_at.append(q)  # a raw query scan between two submap centres
    if bar is not None:
        bar.update(n_scans - cast)  # scans before the first and after the last window are never cast
    write_locations(run_dir / LOCATIONS_CSV, rows)
    if config.scan_spacing is None:
        raw = _write_raw_scans(town, lidar, config, seed, r, traj, raw_at, run_dir, bar, dense=False)
    else:
        dense = _trajectory(town, config, seed, r, spacing=config.scan_spacing)
        raw = _write_raw_scans(town, lidar, config, seed, r, dense, list(range(len(dense.s))), run_dir, bar,
                               dense=True)
    return {"submaps": len(rows), "raw_scans": raw, "length_m": round(traj.length, 1)}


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


def _config_json(config: SynthConfig) -> dict:
    """The config as written in dataset.json: ``retrace`` only where set (older datasets' bytes)."""
    out = asdict(config)
    if out["retrace"] is None:
        del out["retrace"]
    return out


def synthesize(out_dir: str | Path, size: str = "small", runs: int | None = None, seed: int = 0,
               plot: str | Path | None = None, overwrite: bool = False, progress: bool = False,
               kind: str = "classic", sensors: tuple[str, ...] | None = None, scan_spacing: float | None = None,
               attitude: str | None = None, retrace: int | None = None) -> dict:
    """Simulate a dataset and write it to ``out_dir`` (atomically: built aside, then renamed).

    Args:
        out_dir: the dataset folder to create (must not exist or be empty unless ``overwrite``).
        size: ``"small"`` (seconds; tests and the demo) or ``"town"`` (1 km^2, 5 runs, minutes).
        runs: number of runs instead of the size's default.
        seed: the seed of the town, the routes, the sensor noise and the changing objects.
        plot: where to write a PNG map of the town, its runs and a few submaps, if given.
        overwrite: replace an existing ``out_dir``.
        progress: show a tqdm progress bar over the scans.
        kind: the kind of town (:mod:`sim.kinds`); ``classic`` is the one the shipped weights know.
        sensors: raw-scan sensors, ``"name"`` or ``"name:handheld"`` (default ``("hdl64e",)``).
        scan_spacing: metres between raw scans along every run (default: a few per run).
        attitude: ``"level"`` or ``"terrain"`` (default: see :func:`size_config`).
        retrace: an earlier run whose route the last run drives the other way round, on the
            inner lane (opposite-direction revisits all along); None: the last run's own route.

    Returns:
        A summary: runs, submaps per run, raw scans, revisit statistics, test regions, seconds.
    """
    config = size_config(size, runs, kind, sensors, scan_spacing, attitude, retrace)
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

                raw = 0 if config.scan_spacing is None else int(sum(t.length for t in trajs) / config.scan_spacing)
                bar = tqdm(total=sum(len(t.s) for t in trajs) + raw * len(config.sensors), unit="scan",
                           desc=f"rpr-data synth {size}")
            for r, traj in enumerate(trajs):
                per_run[_run_name(r)] = _simulate_run(town, config, seed, r, traj, tmp / _run_name(r), bar)
                log.info("run %s: %s", _run_name(r), per_run[_run_name(r)])
            meta = {
                "source": "synth",
                "size": size,
                "seed": seed,
                "kind": config.town.kind,
                # the raw scans' sensor (what readers label them with) and any further ones
                "sensor": config.sensors[0],
                "extra_sensors": {name: dict(zip(("scan_dir", "poses"), sensor_files(name), strict=True))
                                  for name in config.sensors[1:]},
                "frame": "east-north-up: x = easting, y = northing; heading/yaw counter-clockwise from east, radians",
                "runs": sorted(per_run),
                "config": _config_json(config),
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
    if config.retrace is not None:
        summary["retrace"] = {"run": _run_name(config.runs - 1), "of": _run_name(config.retrace)}
    if plot is not None:
        from sim.plot import plot_town

        plot_town(town, trajs, out_dir, plot, regions)
        summary["plot"] = str(plot)
    summary["seconds"] = round(time.perf_counter() - start, 1)
    return summary
