"""Recorded drives from the simulator, written as ROS 1 bags, ROS 2 bags (sqlite3, MCAP) or bare MCAP.

For tests and measurements of ``rpr-index build BAG``: a car drives a loop through a seeded
town (so later scans revisit earlier places), a LiDAR scans every ``spacing`` metres, and
:func:`write_bag` records the scans as PointCloud2 (a plain x, y, z layout or an Ouster-like
organised, padded one with NaN for missing returns) with poses on an Odometry topic, on
``/tf`` only, or not at all. Writing goes through rosbags' writers (``rpr[bags]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.pointcloud2 import encode
from datasets.trajectories import Trajectory
from sim.lidar import Lidar, LidarConfig
from sim.town import Town, TownConfig
from sim.trajectory import drive

# Ouster OS-1's point layout: x, y, z, 4 bytes of padding, then its own fields; 48-byte points
OUSTER_LAYOUT = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
                 ("reflectivity", 24, 4), ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6)]
OUSTER_STEP = 48
SENSOR_HEIGHT = 1.73
LOOP = [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0), (1, 0)]  # one block round, then its first street again


@dataclass(frozen=True)
class Drive:
    """A simulated recording: scan times, the sensor's true poses, and the scans (sensor frame)."""

    truth: Trajectory  # sensor poses in the world frame at the scan times
    scans: list[np.ndarray]  # (N, 3) float32 each
    beams: list[np.ndarray]  # (N,) beam index of each point
    azimuth: list[np.ndarray]  # (N,) azimuth column of each point
    lidar: LidarConfig


def simulate_drive(*, seed: int = 0, spacing: float = 1.0, route=None, lidar: LidarConfig | None = None,
                   town: TownConfig | None = None, length: float | None = None, sway_deg: float = 0.8) -> Drive:
    """Drive ``route`` (default: a block round and its first street again) and scan every ``spacing`` m.

    The car pitches and rolls by up to ``sway_deg`` as it goes (suspension on an uneven road):
    the poses are 6-DoF, and the rings the beams draw on the ground move from scan to scan as
    they do on a real car. (With a rigidly level sensor over a smooth plane the rings stay put,
    and scan matching sticks to them: KISS-ICP then sees a fraction of the true motion.)
    """
    town_ = Town(town or TownConfig(2, 2, 70.0), seed)
    lidar = lidar or LidarConfig(beams=32, azimuth_steps=512, elevation_top=10.0, elevation_bottom=-20.0)
    rng = np.random.default_rng([seed, 7])
    traj = drive(town_, list(route or LOOP), spacing, rng, 1_700_000_000_000_000, speed=9.0)
    keep = traj.s <= (length if length is not None else traj.s[-1])
    mesh, labels = town_.scene(0)
    sensor = Lidar(mesh, labels, lidar)
    elev = np.deg2rad(np.linspace(lidar.elevation_top, lidar.elevation_bottom, lidar.beams))
    scans, beams, azimuth, poses = [], [], [], []
    phase = rng.uniform(0, 2 * np.pi, 2)
    for i in np.nonzero(keep)[0]:
        x, y = traj.xy[i]
        pos = np.array([x, y, town_.ground_height(x, y) + SENSOR_HEIGHT])
        pitch = np.deg2rad(sway_deg) * np.sin(2 * np.pi * traj.s[i] / 9.3 + phase[0])
        roll = 0.6 * np.deg2rad(sway_deg) * np.sin(2 * np.pi * traj.s[i] / 13.7 + phase[1])
        rot = _rz(float(traj.yaw[i])) @ _ry(pitch) @ _rx(roll)
        pts, _ = sensor.scan(pos, float(traj.yaw[i]), np.random.default_rng([seed, 8, int(i)]), rotation=rot)
        e = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
        beams.append(np.abs(e[:, None] - elev[None]).argmin(1))
        az = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * np.pi)
        azimuth.append(np.floor(az / (2 * np.pi) * lidar.azimuth_steps).astype(int) % lidar.azimuth_steps)
        scans.append(pts.astype(np.float32))
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = pos
        poses.append(m)
    t_ns = traj.timestamp[keep] * 1000
    return Drive(Trajectory.from_matrices(t_ns, np.array(poses)), scans, beams, azimuth, lidar)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def cloud_fields(drive_: Drive, k: int, layout: str) -> dict:
    """The PointCloud2 fields of scan ``k`` in ``layout`` "plain" or "ouster" (organised, padded, NaN holes)."""
    pts = drive_.scans[k]
    if layout == "plain":
        return encode(pts)
    if layout != "ouster":
        raise ValueError(f"layout {layout!r}: expected plain or ouster")
    rows, cols = drive_.lidar.beams, drive_.lidar.azimuth_steps
    grid = np.full((rows * cols, 3), np.nan, np.float32)
    cell = drive_.beams[k] * cols + drive_.azimuth[k]
    grid[cell] = pts
    ring = np.repeat(np.arange(rows, dtype=np.uint16), cols)
    rng = np.linalg.norm(np.nan_to_num(grid), axis=1)
    extra = {"intensity": np.where(np.isnan(grid[:, 0]), 0, 100).astype(np.float32),
             "t": np.tile(np.arange(cols, dtype=np.uint32) * 48828, rows), "reflectivity": np.full(rows * cols, 7, np.uint16),
             "ring": ring, "ambient": np.full(rows * cols, 3, np.uint16), "range": (rng * 1000).astype(np.uint32)}
    return encode(grid, extra=extra, layout=OUSTER_LAYOUT, point_step=OUSTER_STEP, height=rows)


def write_bag(path: str | Path, drive_: Drive, *, kind: str = "ros1", poses: str = "odometry",
              layout: str = "plain", topic: str = "/points", frame: str = "velodyne",
              odom_topic: str = "/odom", pose_type: str = "odometry") -> Path:
    """Record ``drive_`` as ``kind`` ("ros1", "ros2-sqlite3", "ros2-mcap" or "mcap").

    ``poses``: "odometry" (``odom_topic``, between the scans' times, plus the sensor's mount on
    ``/tf_static``), "tf" (``/tf`` odom -> base_link and the mount on ``/tf_static``) or "none".
    ``pose_type``: "odometry" (nav_msgs/Odometry) or "pose" (geometry_msgs/PoseStamped).
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    path = Path(path)
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    T = ts.types
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def header(t: int, frame_id: str):
        stamp = T["builtin_interfaces/msg/Time"](sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
        if ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def pose_msg(m: np.ndarray):
        from scipy.spatial.transform import Rotation

        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        return (T["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
                T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def transform(t: int, parent: str, child: str, m: np.ndarray):
        p, q = pose_msg(m)
        tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=p.x, y=p.y, z=p.z),
                                              rotation=q)
        return T["geometry_msgs/msg/TransformStamped"](header=header(t, parent), child_frame_id=child, transform=tr)

    mount = np.eye(4)
    mount[2, 3] = SENSOR_HEIGHT  # base_link on the ground under the sensor
    base = drive_.truth.matrices() @ np.linalg.inv(mount)
    t_scan = drive_.truth.t_ns
    messages: list[tuple[int, str, object, str]] = []
    for k, t in enumerate(t_scan.tolist()):
        f = cloud_fields(drive_, k, layout)
        fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in f["fields"]]
        msg = T["sensor_msgs/msg/PointCloud2"](
            header=header(t, frame), height=f["height"], width=f["width"], fields=fields,
            is_bigendian=f["is_bigendian"], point_step=f["point_step"], row_step=f["row_step"], data=f["data"],
            is_dense=False)
        messages.append((t + 1_000_000, topic, msg, "sensor_msgs/msg/PointCloud2"))  # recorded 1 ms after its stamp
    if poses in ("odometry", "tf"):
        t0 = int(t_scan[0])
        static = T["tf2_msgs/msg/TFMessage"](transforms=[transform(t0, "base_link", frame, mount)])
        messages.append((t0 - 1, "/tf_static", static, "tf2_msgs/msg/TFMessage"))
        # pose samples between the scans (and one before the first and after the last), so every
        # scan's pose is interpolated
        mid = np.r_[t_scan[0] - 1_000_000, (t_scan[1:] + t_scan[:-1]) // 2, t_scan[-1] + 1_000_000]
        truth_base = Trajectory.from_matrices(t_scan, base)
        sampled, _ = truth_base.at(np.clip(mid, t_scan[0], t_scan[-1]))
        for t, m in zip(mid.tolist(), sampled, strict=True):
            if poses == "tf":
                messages.append((t, "/tf", T["tf2_msgs/msg/TFMessage"](transforms=[transform(t, "odom", "base_link", m)]),
                                 "tf2_msgs/msg/TFMessage"))
            elif pose_type == "pose":  # a PoseStamped names no child frame: it is the sensor's pose
                p, q = pose_msg(m @ mount)
                messages.append((t, odom_topic, T["geometry_msgs/msg/PoseStamped"](
                    header=header(t, "odom"), pose=T["geometry_msgs/msg/Pose"](position=p, orientation=q)),
                    "geometry_msgs/msg/PoseStamped"))
            else:
                p, q = pose_msg(m)
                cov = np.zeros(36)
                twist = T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                                       angular=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)),
                    covariance=cov)
                messages.append((t, odom_topic, T["nav_msgs/msg/Odometry"](
                    header=header(t, "odom"), child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=T["geometry_msgs/msg/Pose"](position=p, orientation=q), covariance=cov),
                    twist=twist), "nav_msgs/msg/Odometry"))
    messages.sort(key=lambda m: m[0])
    _write(path, kind, ts, messages, serialize)
    return path


def _write(path: Path, kind: str, ts, messages, serialize) -> None:
    if kind == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        writer.chunk_threshold = 256 * 1024  # several chunks even in a small test bag
    elif kind in ("ros2-sqlite3", "ros2-mcap", "mcap"):
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.SQLITE3 if kind == "ros2-sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path if kind != "mcap" else path.with_suffix(".tmpdir"), version=9, storage_plugin=plugin)
    else:
        raise ValueError(f"bag kind {kind!r}: expected ros1, ros2-sqlite3, ros2-mcap or mcap")
    conns = {}
    with writer:
        for t, topic, msg, typ in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=ts)
            writer.write(conns[topic], t, serialize(msg, typ))
    if kind == "mcap":  # the bare .mcap file out of its rosbag2 folder
        folder = path.with_suffix(".tmpdir")
        (inner,) = folder.glob("*.mcap")
        inner.rename(path)
        for p in folder.iterdir():
            p.unlink()
        folder.rmdir()
