"""Reading MAP_DIR: which scans make up a map, how to read them, and where each one was.

Three layouts are recognised, in this order:

1. The PointNetVLAD submap layout: ``<map>/<run>/pointcloud_locations_20m.csv`` (columns
   timestamp, northing, easting[, heading]) next to ``<map>/<run>/pointcloud_20m/<ts>.bin``
   (4096 x 3 float64, benchmark form), read by ``datasets.layout.read_runs``. Stored as
   x = easting, y = northing, z = 0, yaw = heading (counter-clockwise from east), as the
   data layer's scan poses are.
2. A plain folder of scans with ``poses.csv``: a header row, then one row per scan with
   ``file`` (or ``id``: a file name, relative path or stem), ``x``, ``y``, ``z`` and either
   ``qw, qx, qy, qz`` or ``yaw`` (radians); optional ``timestamp`` (integer) and ``run``.
   Scan formats follow the file suffix (``.bin`` = KITTI) unless a format is named.
3. KITTI odometry: a sequence folder (``velodyne/*.bin`` with ``calib.txt`` and poses in
   ``poses.txt`` there or ``../../poses/<seq>.txt``), or a dataset root holding
   ``sequences/<seq>/`` (every sequence with poses becomes a run). Poses are converted to the
   Velodyne frame of the first scan (x forward, y left, z up); timestamps are microseconds.
4. A recorded drive (``index.drives``): a ROS 1 bag, a ROS 2 bag folder (sqlite3 or MCAP), a
   bare ``.mcap`` file, or a folder of PCD/PLY scans with a TUM or KITTI trajectory file;
   keyframes every ``DriveOptions.keyframe_m`` metres become the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
from datasets.layout import read_runs
from datasets.tables import number, read_rows
from index.records import quaternion_from_matrix, quaternion_from_yaw, yaw_from_quaternion
from model.io import SCAN_FORMATS, format_from_suffix

LOCATIONS_CSV = "pointcloud_locations_20m.csv"
SUBMAP_FOLDER = "pointcloud_20m"
POSES_CSV = "poses.csv"
SCAN_SUFFIXES = {".bin", ".npy", ".pcd", ".ply"}


@dataclass(frozen=True)
class MapItem:
    """One scan of a map, before encoding: where to read it and the pose to store with it."""

    key: str  # stable name within the map (relative path), used to resume builds
    path: Path
    fmt: str
    run: str
    timestamp: int
    x: float
    y: float
    z: float
    qw: float | None = None
    qx: float | None = None
    qy: float | None = None
    qz: float | None = None
    yaw: float | None = None
    source: str | None = None  # the name stored in the index (default: the resolved path)

    @property
    def source_name(self) -> str:
        return self.source or str(Path(self.path).resolve())


def detect_layout(map_dir: Path) -> str:
    """'submaps', 'poses_csv' or 'kitti' for a MAP_DIR; DatasetError when none fits."""
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        raise DatasetError(f"{map_dir}: no such directory, expected a map folder")
    if any((d / LOCATIONS_CSV).is_file() for d in map_dir.iterdir() if d.is_dir()):
        return "submaps"
    if (map_dir / POSES_CSV).is_file():
        return "poses_csv"
    if (map_dir / "velodyne").is_dir() or (map_dir / "sequences").is_dir():
        return "kitti"
    raise DatasetError(
        f"{map_dir}: expected <run>/{LOCATIONS_CSV} (submap layout), a {POSES_CSV} (plain folder) "
        "or velodyne/ or sequences/ (KITTI), found none of them"
    )


def read_map(map_dir: str | Path, fmt: str | None = None, options=None,
             scan_dir: Path | None = None) -> tuple[str, list[MapItem]]:
    """The layout name and the scans of a map (see :func:`read_source`)."""
    layout, items, _ = read_source(map_dir, fmt, options, scan_dir)
    return layout, items


def read_source(map_dir: str | Path, fmt: str | None = None, options=None,
                scan_dir: Path | None = None) -> tuple[str, list[MapItem], dict | None]:
    """The layout name and the scans of a map, in a deterministic order (run, then timestamp),
    and for a recorded drive a description of it (sensor, poses, keyframes) for the manifest.

    Args:
        map_dir: the map folder.
        fmt: scan format for a plain folder (default: from each file's suffix).
        options: ``index.drives.DriveOptions`` for a recorded drive (topic, poses, keyframes).
        scan_dir: where a bag's keyframe scans are written (required for a bag).

    Raises:
        DatasetError: unknown layout, missing files, malformed pose rows.
    """
    map_dir = Path(map_dir)
    drive = _read_drive(map_dir, fmt, options, scan_dir)
    if drive is not None:
        return drive
    layout = detect_layout(map_dir)
    if layout == "submaps":
        items = _read_submaps(map_dir)
    elif layout == "poses_csv":
        items = _read_poses_csv(map_dir, fmt)
    else:
        items = _read_kitti(map_dir)
    if not items:
        raise DatasetError(f"{map_dir}: the {layout} layout lists no scans")
    keys = [it.key for it in items]
    if len(set(keys)) != len(keys):
        raise DatasetError(f"{map_dir}: the same scan is listed more than once")
    return layout, items, None


def _read_drive(map_dir: Path, fmt: str | None, options, scan_dir: Path | None):
    """A bag, an MCAP file or a scan folder with a trajectory as (layout, items, info); None otherwise."""
    from datasets.bags import is_bag
    from index import drives

    options = options or drives.DriveOptions()
    if not map_dir.exists() and map_dir.suffix not in (".bag", ".mcap", ".db3"):
        return None  # detect_layout says what is missing
    if is_bag(map_dir) or (map_dir.is_file() and not map_dir.suffix):
        if scan_dir is None:
            raise DatasetError(f"{map_dir}: reading a bag needs a folder for its keyframe scans (scan_dir)")
        scans, info = drives.read_bag_drive(map_dir, Path(scan_dir), options)
        fields = drives.drive_items(scans, map_dir.name.split(".")[0] or map_dir.name, lambda p: "npy")
        return "bag", [MapItem(**f) for f in fields], info
    if map_dir.is_file():
        raise DatasetError(f"{map_dir}: a file that is not a recording; expected a .bag, .mcap or .db3 file, "
                           "a ROS 2 bag folder or a map folder")
    if options.trajectory is None:
        try:
            detect_layout(map_dir)
            return None
        except DatasetError as e:
            if drives.find_trajectory(map_dir) is None:
                raise DatasetError(f"{e}; nor a trajectory file ({', '.join(drives.TRAJECTORY_NAMES)}) for a "
                                   "folder of scans (or --trajectory FILE)") from None
    scans, info = drives.read_folder_drive(map_dir, options)
    fields = drives.drive_items(scans, map_dir.name, lambda p: fmt or format_from_suffix(p))
    for f in fields:
        f["key"] = _rel(f["path"], map_dir)
        f["source"] = None
    return "scan folder + trajectory", [MapItem(**f) for f in fields], info


def _read_submaps(map_dir: Path) -> list[MapItem]:
    items = []
    for run, submaps in read_runs(map_dir).items():
        for s in submaps:
            heading = None if s.heading is None or math.isnan(s.heading) else float(s.heading)
            q = quaternion_from_yaw(heading) if heading is not None else (None,) * 4
            items.append(MapItem(
                key=_rel(s.path, map_dir), path=Path(s.path), fmt="oxford", run=str(run),
                timestamp=int(s.timestamp), x=float(s.easting), y=float(s.northing), z=0.0,
                qw=q[0], qx=q[1], qy=q[2], qz=q[3], yaw=heading,
            ))
    return items


def _read_poses_csv(map_dir: Path, fmt: str | None) -> list[MapItem]:
    csv_path = map_dir / POSES_CSV
    rows = read_rows(csv_path, required=("x", "y", "z"))
    stems: dict[str, Path] | None = None
    items = []
    for line, row in rows:
        name = (row.get("file") or row.get("id") or "").strip()
        if not name:
            raise DatasetError(f"{csv_path}:{line}: expected a 'file' or 'id' column naming the scan, found none")
        path = map_dir / name
        if not path.is_file():
            if stems is None:
                scans = [p for p in sorted(map_dir.rglob("*")) if p.suffix.lower() in SCAN_SUFFIXES]
                stems = {**{p.stem: p for p in scans}, **{p.name: p for p in scans}}
            if name not in stems:
                raise DatasetError(f"{csv_path}:{line}: scan {name!r} not found in {map_dir}")
            path = stems[name]
        scan_fmt = fmt or format_from_suffix(path)
        if scan_fmt not in SCAN_FORMATS:
            raise DatasetError(f"{path}: cannot tell the scan format from the suffix; expected one of {', '.join(SCAN_FORMATS)}")
        if all(row.get(c) not in (None, "") for c in ("qw", "qx", "qy", "qz")):
            q = np.array([number(csv_path, line, row, c, float) for c in ("qw", "qx", "qy", "qz")])
            if not 0.9 < np.linalg.norm(q) < 1.1:
                raise DatasetError(f"{csv_path}:{line}: quaternion norm expected ~1, found {np.linalg.norm(q):.3f}")
            q = q / np.linalg.norm(q)
            qw, qx, qy, qz = (float(v) for v in q)
            yaw = yaw_from_quaternion(qw, qx, qy, qz)
        elif row.get("yaw") not in (None, ""):
            yaw = number(csv_path, line, row, "yaw", float)
            qw, qx, qy, qz = quaternion_from_yaw(yaw)
        else:
            raise DatasetError(f"{csv_path}:{line}: expected a rotation as qw,qx,qy,qz or yaw, found neither")
        ts = number(csv_path, line, row, "timestamp", int) if row.get("timestamp") not in (None, "") else line - 2
        items.append(MapItem(
            key=_rel(path, map_dir), path=path, fmt=scan_fmt, run=(row.get("run") or "").strip() or map_dir.name,
            timestamp=ts, x=number(csv_path, line, row, "x", float), y=number(csv_path, line, row, "y", float),
            z=number(csv_path, line, row, "z", float), qw=qw, qx=qx, qy=qy, qz=qz, yaw=yaw,
        ))
    return sorted(items, key=lambda it: (it.run, it.timestamp, it.key))


def _read_kitti(map_dir: Path) -> list[MapItem]:
    from datasets.kitti import KittiSequence

    if (map_dir / "velodyne").is_dir():
        sequences = [map_dir]
    else:
        sequences = sorted(d for d in (map_dir / "sequences").iterdir() if (d / "velodyne").is_dir())
    items = []
    for seq_dir in sequences:
        try:
            seq = KittiSequence(seq_dir)
        except DatasetError:
            if len(sequences) == 1:
                raise
            continue  # a root may hold sequences without ground truth (11-21): skip those
        for k, scan in enumerate(seq.scans):
            pose = seq.velo_pose(k)  # z-up frame of the sequence's first scan
            qw, qx, qy, qz = quaternion_from_matrix(pose[:3, :3])
            items.append(MapItem(
                key=_rel(scan, map_dir), path=scan, fmt="kitti", run=seq.name,
                timestamp=int(round(seq.times[k] * 1e6)),
                x=float(pose[0, 3]), y=float(pose[1, 3]), z=float(pose[2, 3]),
                qw=qw, qx=qx, qy=qy, qz=qz, yaw=math.atan2(pose[1, 0], pose[0, 0]),
            ))
    return items


def _rel(path: Path, root: Path) -> str:
    try:
        return Path(path).resolve().relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(path)
