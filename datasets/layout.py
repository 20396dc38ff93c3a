"""The PointNetVLAD on-disk layout, read and written, plus the raw query scans beside it.

A dataset folder holds one folder per run::

    <dataset>/<run>/pointcloud_20m/<timestamp>.bin      4096 x 3 float64, benchmark form
    <dataset>/<run>/pointcloud_locations_20m.csv        timestamp,northing,easting[,heading]
    <dataset>/<run>/velodyne/<timestamp>.bin            raw scans, KITTI float32 x,y,z,r (optional)
    <dataset>/<run>/scan_poses.csv                      timestamp,x,y,z,yaw[,roll,pitch] of those scans
    <dataset>/<run>/velodyne_<sensor>/, scan_poses_<sensor>.csv   scans of further sensors (optional)
    <dataset>/dataset.json                              what made it (optional; the benchmark lacks it)

The heading column is ours (radians, counter-clockwise from east); the benchmark's files lack
it and readers do not need it. In ``scan_poses.csv``, x, y, z is the sensor's position
(x = easting, y = northing, metres) and yaw, roll, pitch its attitude in radians: the
sensor-to-world rotation is ``Rz(yaw) Ry(pitch) Rx(roll)`` (ROS REP-103 order; sensor x
forward, y left, z up). ``roll`` and ``pitch`` (a vehicle on a slope, a handheld sensor) are
optional: files without them, written before they existed, read as level (0, 0). A run may
carry scans of several sensors: the first in ``velodyne/`` with ``scan_poses.csv``, each
further one in ``velodyne_<sensor>/`` with ``scan_poses_<sensor>.csv`` (a ``:`` in the
sensor's name written as ``_``; see :func:`sensor_files`); ``dataset.json`` names them. Other folder and file names (the benchmark's training and
in-house layouts) are read by naming them. Writers build in a temporary folder and rename.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
from datasets.tables import number, read_rows

SUBMAP_DIR = "pointcloud_20m"
LOCATIONS_CSV = "pointcloud_locations_20m.csv"
SCAN_DIR = "velodyne"
SCAN_POSES_CSV = "scan_poses.csv"
DATASET_JSON = "dataset.json"
SUBMAP_POINTS = 4096
SUBMAP_BYTES = SUBMAP_POINTS * 3 * 8


@dataclass(frozen=True)
class Submap:
    """One benchmark submap: where its file is and where it was taken."""

    run: str
    timestamp: int
    path: Path
    northing: float
    easting: float
    heading: float | None = None  # radians, counter-clockwise from east; None where unknown


@dataclass(frozen=True)
class ScanPose:
    """One raw scan (KITTI ``.bin``) and the pose of its sensor in the dataset's world frame."""

    run: str
    timestamp: int
    path: Path
    x: float  # easting
    y: float  # northing
    z: float
    yaw: float
    roll: float = 0.0  # radians; 0 in files without the column
    pitch: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """Sensor-to-world rotation ``Rz(yaw) Ry(pitch) Rx(roll)``, 3 x 3."""
        cy, sy, cp, sp = np.cos(self.yaw), np.sin(self.yaw), np.cos(self.pitch), np.sin(self.pitch)
        cr, sr = np.cos(self.roll), np.sin(self.roll)
        return (np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]]) @ np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
                @ np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]]))

    @property
    def matrix(self) -> np.ndarray:
        """Sensor-to-world pose, 4 x 4."""
        out = np.eye(4)
        out[:3, :3] = self.rotation
        out[:3, 3] = (self.x, self.y, self.z)
        return out


def read_run(run_dir: str | Path, cloud_dir: str = SUBMAP_DIR, locations: str = LOCATIONS_CSV,
             check_files: bool = True) -> list[Submap]:
    """The submaps of one run, sorted by timestamp.

    Args:
        run_dir: the run's folder.
        cloud_dir, locations: the submap folder and CSV names (the benchmark uses several).
        check_files: also check that each row's ``.bin`` exists and has 4096 x 3 float64.

    Raises:
        DatasetError: a missing file, a malformed row (file and line named), a wrong-size
            ``.bin``, a duplicate timestamp or a run with no submaps.
    """
    run_dir = Path(run_dir)
    csv_path = run_dir / locations
    submaps, seen = [], {}
    for line, row in read_rows(csv_path, ("timestamp", "northing", "easting")):
        ts = number(csv_path, line, row, "timestamp", int)
        if ts in seen:
            raise DatasetError(f"{csv_path}:{line}: timestamp {ts} already on line {seen[ts]}")
        seen[ts] = line
        heading = None
        if row.get("heading", "") != "":
            heading = number(csv_path, line, row, "heading")
        path = run_dir / cloud_dir / f"{ts}.bin"
        if check_files:
            try:
                size = path.stat().st_size
            except FileNotFoundError:
                raise DatasetError(f"{csv_path}:{line}: submap file {path} is missing") from None
            if size != SUBMAP_BYTES:
                raise DatasetError(f"{path}: {size} bytes, expected {SUBMAP_BYTES} "
                                   f"({SUBMAP_POINTS} x 3 float64), listed on {csv_path}:{line}")
        submaps.append(Submap(run_dir.name, ts, path, number(csv_path, line, row, "northing"),
                              number(csv_path, line, row, "easting"), heading))
    if not submaps:
        raise DatasetError(f"{csv_path}: run {run_dir.name} has no submaps (a header and no rows)")
    return sorted(submaps, key=lambda m: m.timestamp)


def run_dirs(dataset_dir: str | Path, locations: str = LOCATIONS_CSV) -> list[Path]:
    """The run folders of a dataset (those holding ``locations``), sorted by name."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise DatasetError(f"{dataset_dir}: no such folder, expected a dataset of run folders")
    runs = sorted(p for p in dataset_dir.iterdir() if p.is_dir() and (p / locations).is_file())
    if not runs:
        raise DatasetError(f"{dataset_dir}: no run folder holds {locations}; expected "
                           f"<dataset>/<run>/{locations}")
    return runs


def read_runs(dataset_dir: str | Path, cloud_dir: str = SUBMAP_DIR, locations: str = LOCATIONS_CSV,
              check_files: bool = True) -> dict[str, list[Submap]]:
    """Every run of a dataset: run name -> submaps sorted by timestamp, runs sorted by name.

    Reads both this project's datasets and the benchmark's (``oxford/`` and its runs).
    """
    return {p.name: read_run(p, cloud_dir, locations, check_files) for p in run_dirs(dataset_dir, locations)}


def load_submap(submap: Submap | str | Path) -> np.ndarray:
    """A submap's points, (4096, 3) float64; a file of another size is a DatasetError."""
    path = submap.path if isinstance(submap, Submap) else Path(submap)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: submap file is missing") from None
    if len(data) != SUBMAP_BYTES:
        raise DatasetError(f"{path}: {len(data)} bytes, expected {SUBMAP_BYTES} ({SUBMAP_POINTS} x 3 float64)")
    return np.frombuffer(data, dtype="<f8").reshape(SUBMAP_POINTS, 3).copy()


def sensor_files(sensor: str | None = None) -> tuple[str, str]:
    """The scan folder and pose file of a run's scans from ``sensor`` (None: the first sensor's)."""
    if not sensor:
        return SCAN_DIR, SCAN_POSES_CSV
    tag = sensor.replace(":", "_")
    return f"{SCAN_DIR}_{tag}", f"scan_poses_{tag}.csv"


def read_scan_poses(run_dir: str | Path, sensor: str | None = None) -> list[ScanPose]:
    """The raw scans of a run with their poses, sorted by timestamp.

    Args:
        run_dir: the run's folder.
        sensor: a further sensor's scans (``velodyne_<sensor>/``); None: ``velodyne/``.

    Raises:
        DatasetError: a malformed row, a listed scan that is missing, or a pose file shorter
            than the scans in ``velodyne/``.
    """
    run_dir = Path(run_dir)
    scan_dir, poses_csv = sensor_files(sensor)
    csv_path = run_dir / poses_csv
    poses = []
    for line, row in read_rows(csv_path, ("timestamp", "x", "y", "z", "yaw")):
        ts = number(csv_path, line, row, "timestamp", int)
        path = run_dir / scan_dir / f"{ts}.bin"
        if not path.is_file():
            raise DatasetError(f"{csv_path}:{line}: scan file {path} is missing")
        attitude = [number(csv_path, line, row, k) if k in row else 0.0 for k in ("roll", "pitch")]
        poses.append(ScanPose(run_dir.name, ts, path, *(number(csv_path, line, row, k)
                                                        for k in ("x", "y", "z", "yaw")), *attitude))
    scans = sorted((run_dir / scan_dir).glob("*.bin"))
    if len(poses) < len(scans):
        listed = {p.path.name for p in poses}
        first = next(s for s in scans if s.name not in listed)
        raise DatasetError(f"{csv_path}: {len(poses)} poses for {len(scans)} scans in {run_dir / scan_dir}; "
                           f"expected one row per scan (no pose for {first.name})")
    return sorted(poses, key=lambda p: p.timestamp)


def write_locations(path: Path, rows: list[tuple[int, float, float, float | None]]) -> None:
    """Write a locations CSV: timestamp, northing, easting, heading."""
    with path.open("w", newline="") as handle:
        handle.write("timestamp,northing,easting,heading\n")
        for ts, n, e, h in rows:
            handle.write(f"{ts},{n:.6f},{e:.6f},{'' if h is None else f'{h:.6f}'}\n")


def write_scan_poses(path: Path, rows: list[tuple]) -> None:
    """Write a scan-poses CSV: timestamp, x, y, z, yaw, and roll, pitch where rows carry them.

    Rows are ``(ts, x, y, z, yaw)`` or ``(ts, x, y, z, yaw, roll, pitch)``; the columns roll and
    pitch are written when any row has them (a level pose file keeps the old five columns).
    """
    tilted = any(len(r) == 7 for r in rows)
    with path.open("w", newline="") as handle:
        handle.write("timestamp,x,y,z,yaw,roll,pitch\n" if tilted else "timestamp,x,y,z,yaw\n")
        for ts, x, y, z, yaw, *rest in rows:
            if len(rest) not in (0, 2):
                raise ValueError(f"a scan pose row has 5 or 7 values, found {5 + len(rest)}")
            line = f"{ts},{x:.6f},{y:.6f},{z:.6f},{yaw:.6f}"
            if tilted:
                roll, pitch = rest or (0.0, 0.0)
                line += f",{roll:.6f},{pitch:.6f}"
            handle.write(line + "\n")


def write_json(path: Path, obj) -> None:
    """Write JSON with sorted keys, so the same content gives the same bytes."""
    path.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def read_dataset_json(dataset_dir: str | Path) -> dict | None:
    """The dataset's ``dataset.json`` or None where it has none (the benchmark's folders)."""
    path = Path(dataset_dir) / DATASET_JSON
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None


