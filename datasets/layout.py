"""The PointNetVLAD on-disk layout, read and written, plus the raw query scans beside it.

A dataset folder holds one folder per run::

    <dataset>/<run>/pointcloud_20m/<timestamp>.bin      4096 x 3 float64, benchmark form
    <dataset>/<run>/pointcloud_locations_20m.csv        timestamp,northing,easting[,heading]
    <dataset>/<run>/velodyne/<timestamp>.bin            raw scans, KITTI float32 x,y,z,r (optional)
    <dataset>/<run>/scan_poses.csv                      timestamp,x,y,z,yaw of those scans
    <dataset>/dataset.json                              what made it (optional; the benchmark lacks it)

The heading column is ours (radians, counter-clockwise from east); the benchmark's files lack
it and readers do not need it. Other folder and file names (the benchmark's training and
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


def read_scan_poses(run_dir: str | Path) -> list[ScanPose]:
    """The raw scans of a run with their poses, sorted by timestamp.

    Raises:
        DatasetError: a malformed row, a listed scan that is missing, or a pose file shorter
            than the scans in ``velodyne/``.
    """
    run_dir = Path(run_dir)
    csv_path = run_dir / SCAN_POSES_CSV
    poses = []
    for line, row in read_rows(csv_path, ("timestamp", "x", "y", "z", "yaw")):
        ts = number(csv_path, line, row, "timestamp", int)
        path = run_dir / SCAN_DIR / f"{ts}.bin"
        if not path.is_file():
            raise DatasetError(f"{csv_path}:{line}: scan file {path} is missing")
        poses.append(ScanPose(run_dir.name, ts, path, *(number(csv_path, line, row, k)
                                                        for k in ("x", "y", "z", "yaw"))))
    scans = sorted((run_dir / SCAN_DIR).glob("*.bin"))
    if len(poses) < len(scans):
        listed = {p.path.name for p in poses}
        first = next(s for s in scans if s.name not in listed)
        raise DatasetError(f"{csv_path}: {len(poses)} poses for {len(scans)} scans in {run_dir / SCAN_DIR}; "
                           f"expected one row per scan (no pose for {first.name})")
    return sorted(poses, key=lambda p: p.timestamp)


def write_locations(path: Path, rows: list[tuple[int, float, float, float | None]]) -> None:
    """Write a locations CSV: timestamp, northing, easting, heading."""
    with path.open("w", newline="") as handle:
        handle.write("timestamp,northing,easting,heading\n")
        for ts, n, e, h in rows:
            handle.write(f"{ts},{n:.6f},{e:.6f},{'' if h is None else f'{h:.6f}'}\n")


def write_scan_poses(path: Path, rows: list[tuple[int, float, float, float, float]]) -> None:
    """Write a scan-poses CSV: timestamp, x, y, z, yaw."""
    with path.open("w", newline="") as handle:
        handle.write("timestamp,x,y,z,yaw\n")
        for ts, x, y, z, yaw in rows:
            handle.write(f"{ts},{x:.6f},{y:.6f},{z:.6f},{yaw:.6f}\n")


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


