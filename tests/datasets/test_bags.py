"""Recorded drives as map sources: every bag kind, every pose source, and the errors users meet.

The bags are written here from the simulator (``sim.bags``): a short drive for the fast
tests; the KISS-ICP test (slow) drives a block round and its first street again.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags (rpr[bags]) reads and writes the test bags")
pytest.importorskip("trimesh", reason="the simulator (rpr[sim]) makes the test drives")

from datasets.bags import bag_topics  # noqa: E402
from datasets.errors import DatasetError  # noqa: E402
from datasets.trajectories import (  # noqa: E402
    Trajectory,
    absolute_trajectory_error,
    read_trajectory,
    write_kitti_poses,
    write_tum,
)
from index.drives import DriveOptions  # noqa: E402
from index.sources import read_source  # noqa: E402
from sim.bags import Drive, simulate_drive, write_bag  # noqa: E402

KIND_PATHS = {"ros1": "drive.bag", "ros2-sqlite3": "drive_sqlite", "ros2-mcap": "drive_mcap", "mcap": "drive.mcap"}


@pytest.fixture(scope="module")
def drive() -> Drive:
    return simulate_drive(length=30.0, spacing=1.0)


def _read(path: Path, tmp_path: Path, **options):
    options.setdefault("progress", False)
    return read_source(path, options=DriveOptions(**options), scan_dir=tmp_path / "scans")


def _check_poses(items, drive: Drive, tol_m: float = 0.05, tol_deg: float = 0.5):
    """Every item's pose is the simulator's pose at its scan time."""
    t_ns = np.array([int(it.key.rsplit("/", 1)[1]) for it in items])
    truth, ok = drive.truth.at(t_ns)
    assert ok.all()
    for it, m in zip(items, truth, strict=True):
        assert math.dist((it.x, it.y, it.z), m[:3, 3]) < tol_m
        dyaw = math.remainder(it.yaw - math.atan2(m[1, 0], m[0, 0]), 2 * math.pi)
        assert abs(math.degrees(dyaw)) < tol_deg


@pytest.mark.parametrize("kind", list(KIND_PATHS))
def test_every_bag_kind_with_odometry_becomes_keyframes_at_the_true_poses(tmp_path, drive, kind):
    path = write_bag(tmp_path / KIND_PATHS[kind], drive, kind=kind, poses="odometry",
                     layout="ouster" if kind == "ros1" else "plain")
    layout, items, info = _read(path, tmp_path)
    assert layout == "bag" and info["format"] == kind
    assert info["scans"] == len(drive.scans) and info["keyframes"] == len(items)
    # keyframes every 2 m on a drive scanned every metre
    assert len(items) == pytest.approx(len(drive.scans) / 2, abs=1)
    steps = np.diff([(it.x, it.y, it.z) for it in items], axis=0)
    assert np.linalg.norm(steps, axis=1).min() >= 2.0 - 1e-6
    _check_poses(items, drive)  # odometry is between the scans: these poses are interpolated
    assert info["poses"]["source"] == "topic /odom (nav_msgs/msg/Odometry)"
    assert info["sensor"]["beams"] == drive.lidar.beams
    assert info["sensor"]["beams_from"] == ("ring field" if kind == "ros1" else "elevation histogram")
    assert info["sensor"]["vertical_fov_deg"][0] == pytest.approx(drive.lidar.elevation_bottom, abs=0.5)
    assert info["sensor"]["vertical_fov_deg"][1] == pytest.approx(drive.lidar.elevation_top, abs=0.5)
    # the scans written for the encoder are the scans of the bag
    first = np.load(items[0].path)
    np.testing.assert_allclose(np.sort(first[:, 0]), np.sort(drive.scans[0][:, 0]), atol=1e-5)
    assert items[0].source.endswith(f"{path.name}/points/{drive.truth.t_ns[0]}")


def test_tf_only_and_pose_stamped(tmp_path, drive):
    path = write_bag(tmp_path / "tf.mcap", drive, kind="mcap", poses="tf")
    assert "/odom" not in bag_topics(path)
    _, items, info = _read(path, tmp_path)
    assert info["poses"] == {"source": "tf", "map_frame": "odom", "sensor_frame": "velodyne"}
    _check_poses(items, drive)
    stamped = write_bag(tmp_path / "stamped.bag", drive, kind="ros1", poses="odometry", pose_type="pose",
                        odom_topic="/pose")
    _, items, info = _read(stamped, tmp_path / "b", keyframe_m=0.0)
    assert info["poses"]["source"] == "topic /pose (geometry_msgs/msg/PoseStamped)"
    assert len(items) == len(drive.scans)  # keyframe spacing 0 keeps every scan
    _check_poses(items, drive)


def test_wrong_topic_lists_what_the_bag_holds(tmp_path, drive):
    path = write_bag(tmp_path / "d.bag", drive, kind="ros1")
    with pytest.raises(DatasetError) as e:
        _read(path, tmp_path, topic="/velodyne_points")
    msg = str(e.value)
    assert "no topic '/velodyne_points'" in msg
    assert f"/points (sensor_msgs/msg/PointCloud2, {len(drive.scans)})" in msg and "/odom (nav_msgs/msg/Odometry" in msg
    with pytest.raises(DatasetError, match="'/odom' is nav_msgs/msg/Odometry, expected sensor_msgs/msg/PointCloud2"):
        _read(path, tmp_path, topic="/odom")
    with pytest.raises(DatasetError, match="'/points' is sensor_msgs/msg/PointCloud2, expected nav_msgs"):
        _read(path, tmp_path, poses="/points")


def test_missing_frames_are_named(tmp_path, drive):
    path = write_bag(tmp_path / "tf", drive, kind="ros2-sqlite3", poses="tf")
    with pytest.raises(DatasetError, match="frame 'map' is not in /tf or /tf_static; frames found: base_link, odom, "
                                           "velodyne"):
        _read(path, tmp_path, map_frame="map")
    odom = write_bag(tmp_path / "odom.bag", drive, kind="ros1", poses="odometry", frame="os_sensor")
    _read(odom, tmp_path / "ok")  # the mount base_link -> os_sensor is on /tf_static
    with pytest.raises(DatasetError, match="poses are of frame 'base_link' and the clouds are in 'lidar'.*"
                                           "--sensor-frame base_link"):
        _read(odom, tmp_path / "b", sensor_frame="lidar")


def test_a_bag_without_points_says_so(tmp_path, drive):
    empty = dataclasses.replace(drive, scans=[np.zeros((0, 3), np.float32)] * len(drive.scans),
                                beams=[np.zeros(0, int)] * len(drive.scans), azimuth=[np.zeros(0, int)] * len(drive.scans))
    path = write_bag(tmp_path / "empty.bag", empty, kind="ros1")
    n = len(drive.scans)
    with pytest.raises(DatasetError, match=f"{n} messages read, {n} of them without a single finite point"):
        _read(path, tmp_path)


def test_a_bag_of_another_kind_of_file_is_refused(tmp_path):
    bad = tmp_path / "notes.bag"
    bad.write_text("not a bag\n")
    with pytest.raises(DatasetError, match="not a ROS 1 bag"):
        _read(bad, tmp_path)
    bad_mcap = tmp_path / "x.mcap"
    bad_mcap.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    with pytest.raises(DatasetError, match="not a readable mcap recording"):
        _read(bad_mcap, tmp_path)


@pytest.mark.parametrize("kind", ["ros1", "mcap", "ros2-mcap"])
def test_a_truncated_bag_builds_what_it_can_read(tmp_path, drive, kind):
    path = write_bag(tmp_path / KIND_PATHS[kind], drive, kind=kind, poses="odometry", layout="ouster")
    file = next(path.glob("*.mcap")) if path.is_dir() else path
    data = file.read_bytes()
    # a recording killed mid-write: no index (ROS 1) or summary and footer (MCAP), a torn chunk
    file.write_bytes(data[: int(len(data) * 0.6)])
    _, items, info = _read(path, tmp_path)
    assert info["truncated"] and info["bytes_skipped"] > 0
    assert "cut short" in info["read"]
    assert 0.3 * len(drive.scans) < info["scans"] < 0.7 * len(drive.scans)
    _check_poses(items, drive)


def test_trajectory_files_round_trip_and_interpolate(tmp_path, drive):
    traj = drive.truth
    write_tum(tmp_path / "t.txt", traj)
    back = read_trajectory(tmp_path / "t.txt")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-8)
    (tmp_path / "k").mkdir()
    write_kitti_poses(tmp_path / "k" / "poses.txt", traj)
    kitti = read_trajectory(tmp_path / "k" / "poses.txt")
    np.testing.assert_allclose(kitti.matrices(), traj.matrices(), atol=1e-8)
    # a quarter turn about z over one second: halfway is 45 degrees, by slerp
    quarter = Trajectory.from_samples([0, 10**9], [[0, 0, 0], [2, 0, 0]],
                                      [[0, 0, 0, 1], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]])
    m, ok = quarter.at([5 * 10**8, 2 * 10**9])
    assert ok.tolist() == [True, False]
    assert math.degrees(math.atan2(m[0, 1, 0], m[0, 0, 0])) == pytest.approx(45.0)
    np.testing.assert_allclose(m[0, :3, 3], [1, 0, 0])
    with pytest.raises(DatasetError, match="expected 8 \\(TUM"):
        (tmp_path / "bad.txt").write_text("1 2 3\n")
        read_trajectory(tmp_path / "bad.txt")


def _write_pcd(path: Path, xyz: np.ndarray) -> None:
    head = (f"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n")
    path.write_bytes(head.encode() + np.ascontiguousarray(xyz, np.float32).tobytes())


@pytest.mark.parametrize("fmt", ["tum", "kitti"])
def test_a_folder_of_pcd_files_with_a_trajectory(tmp_path, drive, fmt):
    folder = tmp_path / "scans"
    folder.mkdir()
    for t, pts in zip(drive.truth.t_ns.tolist(), drive.scans, strict=True):
        _write_pcd(folder / f"{t // 10**9}.{t % 10**9:09d}.pcd", pts)
    if fmt == "tum":
        write_tum(folder / "trajectory.txt", drive.truth)
    else:
        write_kitti_poses(folder / "poses.txt", drive.truth)
    layout, items, info = read_source(folder, options=DriveOptions(progress=False))
    assert layout == "scan folder + trajectory" and info["trajectory_format"] == fmt
    assert len(items) == pytest.approx(len(drive.scans) / 2, abs=1)
    assert all(it.fmt == "pcd" for it in items)
    truth = drive.truth.matrices()
    # TUM keeps the scans' own times; KITTI's times.txt counts from the first scan
    t_us = (drive.truth.t_ns - (0 if fmt == "tum" else drive.truth.t_ns[0])) // 1000
    for it in items:
        (k,) = np.nonzero(np.abs(t_us - it.timestamp) <= 1)[0]
        assert math.dist((it.x, it.y, it.z), truth[k, :3, 3]) < 1e-3
    with pytest.raises(DatasetError, match="nor a trajectory file"):
        (folder / ("trajectory.txt" if fmt == "tum" else "poses.txt")).unlink()
        read_source(folder, options=DriveOptions(progress=False))


@pytest.mark.slow
def test_a_drive_without_poses_maps_as_well_as_with_its_true_poses(tmp_path):
    """KISS-ICP's trajectory is within 1% of the path length of the truth (ATE), and the map built
    on it localises its own later scans as well as the map built on the true poses (R@1 within
    5 points), with the shipped encoder. Prints the figures (run with -s)."""
    pytest.importorskip("kiss_icp", reason="KISS-ICP (rpr[odometry]) computes the poses")
    import time

    from index.build import build_index
    from index.report import write_report
    from index.store import MapIndex
    from model.encoder import Encoder

    loop = simulate_drive()  # a block round and its first street again: ~70 m of revisits
    encoder = Encoder.from_pretrained()
    figures = {}
    for name, poses in (("true", "odometry"), ("kiss", "none")):
        bag = write_bag(tmp_path / f"{name}.bag", loop, kind="ros1", poses=poses)
        t0 = time.perf_counter()
        summary = build_index(bag, tmp_path / name, encoder, progress=False, drive_options=DriveOptions(progress=False))
        build_s = time.perf_counter() - t0
        report = write_report(tmp_path / name, k=5, progress=False)
        with MapIndex.open(tmp_path / name, expected_spec=None) as mi:
            records = mi.records()
        t_ns = np.array([int(r.source.rsplit("/", 1)[1]) for r in records])
        truth, _ = loop.truth.at(t_ns)
        ate = absolute_trajectory_error(np.array([(r.x, r.y, r.z) for r in records]), truth[:, :3, 3])
        figures[name] = {"poses": summary["drive"]["poses"]["source"], "entries": summary["count"],
                         "build_s": round(build_s, 1), "scans_per_s": summary["drive"]["scans_per_s"],
                         "decode_scans_per_s": summary["drive"]["decode_scans_per_s"],
                         "ate_m": round(ate, 3), "ate_pct_of_path": round(100 * ate / loop.truth.path_length(), 2),
                         "revisits": report["revisits"], "recall_at_1": report["recall_at_1"]}
    print("\nbag figures:", {"path_m": round(loop.truth.path_length(), 1), "scans": len(loop.scans), **figures})
    assert figures["true"]["ate_m"] < 0.05
    assert figures["kiss"]["ate_m"] < 0.01 * loop.truth.path_length()
    assert figures["true"]["revisits"] >= 10 and figures["kiss"]["revisits"] >= 10
    for kind in ("descriptor", "verified"):
        assert abs(figures["kiss"]["recall_at_1"][kind] - figures["true"]["recall_at_1"][kind]) <= 5.0


def test_missing_extras_are_named(tmp_path, drive, monkeypatch):
    import builtins

    path = write_bag(tmp_path / "none.bag", drive, kind="ros1", poses="none")
    real_import = builtins.__import__

    def without(prefix):
        def fake(name, *args, **kwargs):
            if name.startswith(prefix):
                raise ImportError(f"no {prefix} here")
            return real_import(name, *args, **kwargs)
        return fake

    monkeypatch.setattr(builtins, "__import__", without("kiss_icp"))
    with pytest.raises(DatasetError, match=r"no poses .* KISS-ICP, which is not installed: pip install 'rpr\[odometry\]'"):
        _read(path, tmp_path)
    monkeypatch.setattr(builtins, "__import__", without("rosbags"))
    with pytest.raises(DatasetError, match=r"needs rosbags: pip install 'rpr\[bags\]'"):
        _read(path, tmp_path)


def test_a_stopped_vehicle_does_not_flood_the_map(tmp_path, drive):
    # the car waits at the start for ten scans (same pose, new scans), then drives on
    poses = drive.truth.matrices()
    stopped = np.concatenate([np.repeat(poses[:1], 10, axis=0), poses])
    t_ns = drive.truth.t_ns[0] - 10 * 100_000_000 + np.arange(len(stopped)) * 100_000_000
    t_ns[10:] = drive.truth.t_ns + 100_000_000
    waiting = dataclasses.replace(drive, truth=Trajectory.from_matrices(t_ns, stopped),
                                  scans=[drive.scans[0]] * 10 + drive.scans, beams=[drive.beams[0]] * 10 + drive.beams,
                                  azimuth=[drive.azimuth[0]] * 10 + drive.azimuth)
    _, items, info = _read(write_bag(tmp_path / "wait.bag", waiting, kind="ros1"), tmp_path)
    _, moving, _ = _read(write_bag(tmp_path / "move.bag", drive, kind="ros1"), tmp_path / "m")
    assert info["scans"] == len(drive.scans) + 10 and len(items) == len(moving)
