"""The KITTI odometry layout: scans with their poses, and its conversion into submaps.

A sequence folder ``sequences/SS`` holds ``velodyne/NNNNNN.bin`` (float32 x, y, z, r),
``calib.txt`` (``Tr``: Velodyne to left camera) and ``times.txt``; the poses ``P[i]`` (camera 0
at frame i in the frame of camera 0 at frame 0) are in ``poses/SS.txt`` two levels up, or in
the sequence folder as ``poses.txt``. A scan's points in the (camera) world frame are
``P[i] @ Tr @ [x y z 1]``. For submaps we use the z-up frame of the Velodyne at frame 0,
``inv(Tr) @ P[i] @ Tr``, with easting = x (forward at frame 0) and northing = y (left).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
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
from model.io import read_scan, write_oxford
from model.preprocess import PrepareConfig, prepare

log = logging.getLogger(__name__)


def _matrices(path: Path, what: str) -> np.ndarray:
    """Rows of 12 numbers (3 x 4 row-major) as (n, 4, 4) matrices; errors name file and line."""
    out = []
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file, expected {what}") from None
    for k, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise DatasetError(f"{path}:{k}: expected 12 numbers, found {line[:60]!r}") from None
        if len(vals) != 12:
            raise DatasetError(f"{path}:{k}: expected 12 numbers (a 3 x 4 pose), found {len(vals)}")
        out.append(np.vstack([np.array(vals).reshape(3, 4), [0, 0, 0, 1]]))
    return np.array(out).reshape(-1, 4, 4)


def read_calib(path: str | Path) -> np.ndarray:
    """``Tr`` of a KITTI ``calib.txt`` as a 4 x 4 matrix (Velodyne to camera 0)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file, expected a KITTI calib.txt with a Tr line") from None
    for k, line in enumerate(lines, start=1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = [float(v) for v in rest.split()]
            except ValueError:
                raise DatasetError(f"{path}:{k}: Tr holds a value that is not a number") from None
            if len(vals) != 12:
                raise DatasetError(f"{path}:{k}: Tr has {len(vals)} numbers, expected 12")
            return np.vstack([np.array(vals).reshape(3, 4), [0, 0, 0, 1]])
    raise DatasetError(f"{path}: no 'Tr:' line, expected the Velodyne-to-camera transform")


class KittiSequence:
    """One KITTI odometry sequence: scans, calibration, poses and times.

    Args:
        seq_dir: the ``sequences/SS`` folder.
        poses: the poses file; default ``seq_dir/poses.txt`` or ``seq_dir/../../poses/SS.txt``.

    Raises:
        DatasetError: no scans, a missing or malformed file, fewer poses (or times) than scans.
    """

    def __init__(self, seq_dir: str | Path, poses: str | Path | None = None):
        self.seq_dir = Path(seq_dir)
        self.name = self.seq_dir.name
        self.scans = sorted((self.seq_dir / "velodyne").glob("*.bin"))
        if not self.scans:
            raise DatasetError(f"{self.seq_dir / 'velodyne'}: no .bin scans, expected a KITTI sequence folder")
        self.tr = read_calib(self.seq_dir / "calib.txt")
        if poses is None:
            local = self.seq_dir / "poses.txt"
            poses = local if local.is_file() else self.seq_dir.parent.parent / "poses" / f"{self.name}.txt"
        self.poses_path = Path(poses)
        all_poses = _matrices(self.poses_path, "KITTI poses (12 numbers a line)")
        self.frames = [int(p.stem) for p in self.scans]
        if len(all_poses) <= max(self.frames):
            raise DatasetError(f"{self.poses_path}: {len(all_poses)} poses, shorter than the scans "
                               f"(frame {max(self.frames)} in {self.seq_dir / 'velodyne'} needs "
                               f"{max(self.frames) + 1} lines)")
        self.camera_poses = all_poses[self.frames]
        times_path = self.seq_dir / "times.txt"
        if times_path.is_file():
            times = np.loadtxt(times_path, ndmin=1)
            if len(times) <= max(self.frames):
                raise DatasetError(f"{times_path}: {len(times)} times, shorter than the scans "
                                   f"(frame {max(self.frames)} needs {max(self.frames) + 1} lines)")
            self.times = times[self.frames]
        else:
            self.times = np.array(self.frames, dtype=float) * 0.1  # the sensor turns at 10 Hz

    def __len__(self) -> int:
        return len(self.scans)

    def points(self, k: int) -> np.ndarray:
        """Scan ``k`` (k-th file, not frame number) in the sensor frame, (N, 3) float64."""
        return read_scan(self.scans[k], "kitti")

    def world_pose(self, k: int) -> np.ndarray:
        """4 x 4 map from scan ``k``'s sensor frame to the camera-0 world frame: ``P @ Tr``."""
        return self.camera_poses[k] @ self.tr

    def velo_pose(self, k: int) -> np.ndarray:
        """4 x 4 map from scan ``k``'s sensor frame to the z-up frame of the first scan's sensor."""
        return np.linalg.inv(self.tr) @ self.camera_poses[k] @ self.tr

    def world_points(self, k: int, z_up: bool = False) -> np.ndarray:
        """Scan ``k`` in the world frame (camera-0 frame, or the z-up Velodyne-0 frame)."""
        pose = self.velo_pose(k) if z_up else self.world_pose(k)
        p = self.points(k)
        return p @ pose[:3, :3].T + pose[:3, 3]


def _yaw(pose: np.ndarray) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def convert_sequence(seq_dir: str | Path, out_dir: str | Path, poses: str | Path | None = None,
                     spacing: float = 10.0, window: float = 20.0, crop_radius: float = 40.0,
                     overwrite: bool = False, progress: bool = False) -> dict:
    """Write a KITTI sequence as a one-run dataset in the submap layout.

    Submap centres are ``spacing`` metres apart along the trajectory (one in the middle of a
    shorter drive); each gathers the scans within ``window / 2`` in the frame of the centre
    scan's sensor and goes through :func:`model.preprocess.prepare`. The raw scans are
    copied to ``velodyne/`` with their poses (z-up frame of the first scan) for the query path.

    Returns:
        A summary: run name, scans, submaps, trajectory length.
    """
    seq = KittiSequence(seq_dir, poses)
    run = f"kitti_{seq.name}"
    poses_z = np.array([seq.velo_pose(k) for k in range(len(seq))])
    xyz = poses_z[:, :3, 3]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1))]
    half = window / 2
    if s[-1] <= window:
        targets = [s[-1] / 2]
    else:
        targets = list(np.arange(half, s[-1] - half + 1e-9, spacing))
    centres = sorted({int(np.argmin(np.abs(s - t))) for t in targets})
    us = np.round(seq.times * 1e6).astype(np.int64)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(centres), unit="submap", desc=f"rpr-data kitti {seq.name}")
    rows = []
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        run_dir = tmp / run
        (run_dir / SUBMAP_DIR).mkdir(parents=True)
        (run_dir / SCAN_DIR).mkdir()
        for c in centres:
            near = [k for k in range(len(seq)) if abs(s[k] - s[c]) <= half + 1e-9]
            inv = np.linalg.inv(poses_z[c])
            clouds = []
            for k in near:
                rel = inv @ poses_z[k]
                clouds.append(seq.points(k) @ rel[:3, :3].T + rel[:3, 3])
            submap = prepare(np.concatenate(clouds), PrepareConfig(crop_radius=crop_radius, seed=c, sampler="random"))
            write_oxford(run_dir / SUBMAP_DIR / f"{us[c]}.bin", submap)
            rows.append((int(us[c]), float(xyz[c, 1]), float(xyz[c, 0]), _yaw(poses_z[c])))
            if bar is not None:
                bar.update(1)
        raw = []
        for k, path in enumerate(seq.scans):
            shutil.copyfile(path, run_dir / SCAN_DIR / f"{us[k]}.bin")
            raw.append((int(us[k]), *map(float, xyz[k]), _yaw(poses_z[k])))
        write_locations(run_dir / LOCATIONS_CSV, rows)
        write_scan_poses(run_dir / SCAN_POSES_CSV, raw)
        write_json(tmp / DATASET_JSON, {
            "source": "kitti", "sequence": str(seq.seq_dir), "poses": str(seq.poses_path), "runs": [run],
            "frame": "z-up frame of the first scan's Velodyne: x = easting, y = northing; yaw from x",
            "spacing": spacing, "window": window, "crop_radius": crop_radius, "test_regions": None})
    if bar is not None:
        bar.close()
    return {"dataset": str(out_dir), "run": run, "scans": len(seq), "submaps": len(rows),
            "length_m": round(float(s[-1]), 1)}
