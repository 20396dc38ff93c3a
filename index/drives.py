"""A recorded drive becomes map entries: scans, a pose for each, keyframes, the sensor's profile.

Two kinds of drive:

- a bag or MCAP file (:mod:`datasets.bags`): the PointCloud2 topic, poses from an Odometry or
  PoseStamped topic, from ``/tf``, or computed with KISS-ICP (:mod:`index.odometry`) when the
  bag has none; each scan's pose is interpolated to its header stamp;
- a folder of PCD/PLY (or KITTI .bin, .npy) scans with a TUM or KITTI trajectory file.

A scan becomes an entry when the sensor has moved ``keyframe_m`` metres since the last one,
so a slow or stopped vehicle does not flood the map. Keyframe scans are written as ``.npy``
into a scan folder the builder gives (and removes once the index is in place); the entries'
stored names are ``<bag>/<topic>/<stamp ns>``, which stay meaningful after that.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.bags import (
    CLOUD_TYPE,
    POSE_TYPES,
    TfTree,
    bag_kind,
    check_topic,
    cloud_topics,
    describe_topics,
    open_bag,
    read_clouds,
    read_pose_topic,
)
from datasets.errors import DatasetError
from datasets.pointcloud2 import sensor_profile
from datasets.trajectories import Trajectory, read_trajectory, seconds_to_ns
from index.records import quaternion_from_matrix

log = logging.getLogger(__name__)

PROFILE_SCANS = 10  # clouds the sensor profile is measured on
MAX_POSE_GAP_NS = 1_000_000_000  # a scan between pose samples further apart than this has no pose
TRAJECTORY_NAMES = ("trajectory.txt", "poses.txt", "groundtruth.txt", "trajectory.tum", "poses.tum")
SCAN_SUFFIXES = (".pcd", ".ply", ".bin", ".npy")


@dataclass(frozen=True)
class DriveOptions:
    """How to read a drive; every field has a default that fits a typical recording."""

    topic: str | None = None  # PointCloud2 topic (default: the bag's only one)
    poses: str | None = None  # a pose topic, "tf", "kiss-icp" or None (auto: topic, then tf, then kiss-icp)
    map_frame: str | None = None  # /tf: the fixed frame (default: the tree's root)
    sensor_frame: str | None = None  # default: the clouds' header frame
    keyframe_m: float = 2.0
    trajectory: str | Path | None = None  # a folder's TUM/KITTI file (default: found by name)
    progress: bool = True


@dataclass(frozen=True)
class DriveScan:
    """One keyframe: its scan file, stored name, time and 4 x 4 sensor pose in the map frame."""

    path: Path
    name: str
    t_ns: int
    pose: np.ndarray


def _pose_fields(pose: np.ndarray) -> dict:
    qw, qx, qy, qz = quaternion_from_matrix(pose[:3, :3])
    return {"x": float(pose[0, 3]), "y": float(pose[1, 3]), "z": float(pose[2, 3]), "qw": qw, "qx": qx,
            "qy": qy, "qz": qz, "yaw": math.atan2(pose[1, 0], pose[0, 0])}


class _Keyframes:
    """Keeps a scan when the sensor has moved ``spacing`` metres since the last kept one."""

    def __init__(self, spacing: float):
        if spacing < 0:
            raise DatasetError(f"keyframe spacing must be >= 0 metres, found {spacing}")
        self.spacing = spacing
        self.last: np.ndarray | None = None
        self.path_m = 0.0
        self._prev: np.ndarray | None = None

    def take(self, pose: np.ndarray) -> bool:
        pos = pose[:3, 3]
        if self._prev is not None:
            self.path_m += float(np.linalg.norm(pos - self._prev))
        self._prev = pos.copy()
        # a millimetre of slack: a drive sampled every ``spacing`` metres keeps every sample
        if self.last is None or np.linalg.norm(pos - self.last) >= self.spacing - 1e-3:
            self.last = pos.copy()
            return True
        return False


def _bar(total: int | None, progress: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, unit="scan", desc=desc, disable=not progress, dynamic_ncols=True)


def read_bag_drive(bag_path: str | Path, scan_dir: Path, options: DriveOptions) -> tuple[list[DriveScan], dict]:
    """The keyframes of a bag and a description of what was read (for the manifest).

    Raises:
        DatasetError: no or a wrong cloud topic (the message lists the topics found), a pose
            topic or frame that is missing, no points, a bag that cannot be opened.
    """
    bag_path = Path(bag_path)
    t_start = time.perf_counter()
    with open_bag(bag_path) as bag:
        topics = bag.topics
        topic = options.topic
        if topic is None:
            found = cloud_topics(topics)
            if len(found) != 1:
                raise DatasetError(f"{bag_path}: {'no' if not found else 'several'} PointCloud2 topics; name one "
                                   f"with --topic; found {describe_topics(topics)}")
            topic = found[0]
        check_topic(bag_path, topics, topic, (CLOUD_TYPE,), "the LiDAR scans, sensor_msgs/PointCloud2")
        if topics[topic][1] == 0:
            raise DatasetError(f"{bag_path}: topic {topic!r} holds no messages: no points to map")
        tf = TfTree.read(bag) if any(t in topics for t in ("/tf", "/tf_static")) else TfTree()
        source, traj, traj_frame = _pose_source(bag_path, topics, options, bag, tf)
        scans, info = _decode_bag(bag, bag_path, topic, scan_dir, options, source, traj, traj_frame, tf,
                                  total=topics[topic][1])
        stats = bag.stats
    info.update({"format": bag_kind(bag_path), "path": str(bag_path.resolve()), "topic": topic,
                 "read": stats.summary(), "truncated": stats.truncated, "bytes_skipped": stats.bytes_skipped,
                 "undecodable": stats.undecodable, "seconds": round(time.perf_counter() - t_start, 2)})
    if stats.truncated or stats.undecodable:
        log.warning("%s: %s", bag_path, stats.summary())
    return scans, info


def _pose_source(bag_path: Path, topics: dict, options: DriveOptions, bag, tf: TfTree):
    """("topic"|"tf"|"kiss-icp", trajectory or None, the trajectory's child frame)."""
    choice = options.poses
    pose_topics = sorted(t for t, (typ, _) in topics.items() if typ in POSE_TYPES and topics[t][1])
    if choice is None:
        if len(pose_topics) > 1:
            raise DatasetError(f"{bag_path}: several pose topics ({', '.join(pose_topics)}); name one with --poses "
                               "(or --poses tf, --poses kiss-icp)")
        if pose_topics:
            choice = pose_topics[0]
        elif tf and any(isinstance(e, Trajectory) for e in tf._edges.values()):
            choice = "tf"
        else:
            choice = "kiss-icp"
            log.info("%s: no pose topic and no /tf: computing odometry with KISS-ICP", bag_path)
    if choice in ("tf", "kiss-icp"):
        if choice == "tf" and not tf:
            raise DatasetError(f"{bag_path}: --poses tf, but the bag has no /tf or /tf_static; found "
                               f"{describe_topics(topics)}")
        return choice, None, None
    check_topic(bag_path, topics, choice, tuple(POSE_TYPES), "poses")
    traj, parent, child = read_pose_topic(bag, choice)
    log.info("poses from %s: %d samples of %r in %r", choice, len(traj), child or "?", parent or "?")
    return f"topic {choice} ({topics[choice][0]})", traj, child


def _decode_bag(bag, bag_path: Path, topic: str, scan_dir: Path, options: DriveOptions, source: str,
                traj: Trajectory | None, traj_frame: str | None, tf: TfTree, total: int):
    scan_dir.mkdir(parents=True, exist_ok=True)
    keys = _Keyframes(options.keyframe_m)
    odometry = None
    mount: np.ndarray | None = None  # sensor in the pose topic's child frame
    profile_clouds: list = []
    scans: list[DriveScan] = []
    read = empty = no_pose = 0
    decode_s = 0.0
    map_frame = sensor = None
    bar = _bar(total, options.progress, f"reading {topic}")
    t0 = time.perf_counter()
    try:
        it = read_clouds(bag, topic)
        while True:
            t = time.perf_counter()
            msg = next(it, None)
            decode_s += time.perf_counter() - t
            if msg is None:
                break
            read += 1
            bar.update(1)
            if read % 10 == 0:
                bar.set_postfix_str(f"{read / (time.perf_counter() - t0):.1f} scans/s, {len(scans)} keyframes")
            if len(msg.cloud.xyz) == 0:
                empty += 1
                continue
            if len(profile_clouds) < PROFILE_SCANS:
                profile_clouds.append(msg.cloud)
            sensor = options.sensor_frame or msg.frame_id
            if source == "kiss-icp":
                if odometry is None:
                    from index.odometry import Odometry

                    prof = sensor_profile([msg.cloud])
                    odometry = Odometry(max_range=min(max(prof["range_m"] or 100.0, 20.0), 200.0))
                pose = odometry.add(msg.cloud.xyz)
            elif source == "tf":
                map_frame = options.map_frame or tf.root() or ""
                poses, ok = tf.lookup(map_frame, sensor, np.array([msg.t_ns]), MAX_POSE_GAP_NS)
                if not ok[0]:
                    no_pose += 1
                    continue
                pose = poses[0]
            else:
                if mount is None:
                    mount = _mount(bag_path, tf, traj_frame, sensor, options)
                assert traj is not None  # a pose topic was read
                poses, ok = traj.at([msg.t_ns], MAX_POSE_GAP_NS)
                if not ok[0]:
                    no_pose += 1
                    continue
                pose = poses[0] @ mount
            if keys.take(pose):
                name = f"{bag_path.resolve().as_posix()}/{topic.strip('/')}/{msg.t_ns}"
                path = scan_dir / f"{len(scans):06d}-{msg.t_ns}.npy"
                if not path.is_file():  # a resumed build reuses the scans it wrote
                    tmp = path.with_suffix(".tmp.npy")
                    np.save(tmp, msg.cloud.xyz)
                    tmp.rename(path)
                scans.append(DriveScan(path, name, msg.t_ns, pose))
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    if read == 0 or read == empty:
        raise DatasetError(f"{bag_path}: topic {topic!r}: {read} messages read, {empty} of them without a single "
                           "finite point: no points to map")
    if not scans:
        raise DatasetError(f"{bag_path}: none of the {read} scans on {topic!r} has a pose ({no_pose} fall outside "
                           f"the poses of {source}): check --poses and the frames")
    if no_pose:
        log.warning("%s: %d of %d scans have no pose (before the first or after the last pose of %s, or in a gap "
                    "over %.1f s) and were skipped", bag_path, no_pose, read, source, MAX_POSE_GAP_NS / 1e9)
    info = {
        "scans": read, "keyframes": len(scans), "keyframe_m": options.keyframe_m, "empty_scans": empty,
        "scans_without_pose": no_pose, "path_length_m": round(keys.path_m, 1),
        "poses": {"source": source, "map_frame": map_frame if source == "tf" else
                  ("first scan" if source == "kiss-icp" else None), "sensor_frame": sensor},
        "sensor": sensor_profile(profile_clouds),
        "scans_per_s": round(read / wall, 1) if wall > 0 else None,
        "decode_scans_per_s": round(read / decode_s, 1) if decode_s > 0 else None,
    }
    log.info("%s: %d scans, %d keyframes every %.1f m over %.0f m; sensor %s", bag_path, read, len(scans),
             options.keyframe_m, keys.path_m, info["sensor"])
    return scans, info


def _mount(bag_path: Path, tf: TfTree, child: str | None, sensor: str, options: DriveOptions) -> np.ndarray:
    """The sensor's pose in the pose topic's child frame: identity when they are one frame (or the
    topic names none, as PoseStamped does: its poses are taken as the sensor's), else /tf_static."""
    if not child or child == sensor:
        return np.eye(4)
    if not tf or child not in tf.frames or sensor not in tf.frames:
        raise DatasetError(
            f"{bag_path}: the poses are of frame {child!r} and the clouds are in {sensor!r}, but no /tf or "
            f"/tf_static transform joins them (frames found: {', '.join(tf.frames) or 'none'}); pass "
            f"--sensor-frame {child} if the sensor sits at {child!r}")
    m, _ = tf.lookup(child, sensor, np.zeros(1, np.int64))
    return m[0]


def find_trajectory(folder: Path) -> Path | None:
    """The trajectory file of a scan folder, by its usual names."""
    for name in TRAJECTORY_NAMES:
        if (folder / name).is_file():
            return folder / name
    return None


def _time_from_stem(stem: str) -> int | None:
    """A scan's time from its file name: seconds (1700000000.123), microseconds or nanoseconds."""
    try:
        v = float(stem)
    except ValueError:
        return None
    if stem.isdigit() and v > 1e17:
        return int(stem)
    if stem.isdigit() and v > 1e14:
        return int(stem) * 1000
    return seconds_to_ns(stem)


def read_folder_drive(folder: str | Path, options: DriveOptions) -> tuple[list[DriveScan], dict]:
    """The keyframes of a folder of scans with a TUM or KITTI trajectory.

    TUM poses are matched to scans by the time in each file's name (interpolated); KITTI poses
    are one a line, in the scans' sorted order.
    """
    folder = Path(folder)
    traj_path = Path(options.trajectory) if options.trajectory else find_trajectory(folder)
    if traj_path is None:
        raise DatasetError(f"{folder}: no trajectory file; expected one of {', '.join(TRAJECTORY_NAMES)} "
                           "or --trajectory FILE (TUM or KITTI)")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in SCAN_SUFFIXES and p.is_file())
    if not files:
        raise DatasetError(f"{folder}: no scans ({', '.join(SCAN_SUFFIXES)}) found next to {traj_path.name}")
    first = next(ln for ln in traj_path.read_text().splitlines() if ln.strip() and not ln.startswith("#"))
    fmt = "tum" if len(first.split()) == 8 else "kitti"
    traj = read_trajectory(traj_path, fmt)
    if fmt == "kitti":
        if len(traj) != len(files):
            raise DatasetError(f"{traj_path}: {len(traj)} KITTI poses for {len(files)} scans in {folder}; a KITTI "
                               "trajectory needs one pose per scan, in file-name order")
        times = traj.t_ns
        poses = traj.matrices()
        ok = np.ones(len(files), bool)
    else:
        stamps = [_time_from_stem(p.stem) for p in files]
        bad = [p.name for p, t in zip(files, stamps, strict=True) if t is None]
        if bad:
            raise DatasetError(f"{folder}: a TUM trajectory matches scans by the time in their names; "
                               f"{', '.join(bad[:3])} carry none (expected e.g. 1700000000.123456.pcd)")
        order = np.argsort(np.array(stamps, np.int64), kind="stable")
        files = [files[i] for i in order]
        times = np.array([stamps[i] for i in order], np.int64)
        poses, ok = traj.at(times, MAX_POSE_GAP_NS)
    keys = _Keyframes(options.keyframe_m)
    scans = []
    for path, t, pose, good in zip(files, times.tolist(), poses, ok, strict=True):
        if good and keys.take(pose):
            scans.append(DriveScan(path, str(path.resolve()), int(t), pose))
    if not scans:
        raise DatasetError(f"{folder}: none of the {len(files)} scans falls within the trajectory "
                           f"{traj_path.name} ({len(traj)} poses)")
    info = {"format": "scan folder", "path": str(folder.resolve()), "trajectory": str(traj_path), "trajectory_format": fmt,
            "scans": len(files), "keyframes": len(scans), "keyframe_m": options.keyframe_m,
            "scans_without_pose": int((~ok).sum()), "path_length_m": round(keys.path_m, 1),
            "poses": {"source": f"{fmt} file {traj_path.name}"}}
    return scans, info


def drive_items(scans: list[DriveScan], run: str, fmt_of) -> list[dict]:
    """The fields of the map items of a drive's keyframes (timestamps in microseconds)."""
    return [{"key": s.name, "path": s.path, "fmt": fmt_of(s.path), "run": run, "timestamp": s.t_ns // 1000,
             "source": s.name, **_pose_fields(s.pose)} for s in scans]
