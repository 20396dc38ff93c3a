"""Reading the PointNetVLAD layout, and every malformed input as a clear DatasetError."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.files import atomic_dir
from datasets.layout import (
    load_submap,
    read_run,
    read_runs,
    read_scan_poses,
    write_scan_poses,
)
from model.io import write_kitti
from tests.datasets.helpers_data import cloud, write_run


def test_reads_the_benchmark_layout_without_heading(tmp_path):
    oxford = tmp_path / "oxford"
    write_run(oxford / "2014-05-19-13-20-57", [(1400505893134088, 5735900.5, 620100.25),
                                               (1400505892000000, 5735880.0, 620101.0)])
    write_run(oxford / "2014-06-23-15-41-25", [(1403534000000000, 5735000.0, 620000.0)])
    runs = read_runs(oxford)
    assert list(runs) == ["2014-05-19-13-20-57", "2014-06-23-15-41-25"]
    first = runs["2014-05-19-13-20-57"]
    assert [m.timestamp for m in first] == [1400505892000000, 1400505893134088]  # sorted
    assert first[1].northing == 5735900.5 and first[1].easting == 620100.25 and first[1].heading is None
    assert np.array_equal(load_submap(first[0]), cloud(1400505892000000 % 1000 + 1))


def test_reads_a_heading_column(tmp_path):
    write_run(tmp_path / "r", [(5, 1.0, 2.0)], heading=True)
    assert read_run(tmp_path / "r")[0].heading == 0.5


def _bad_csv(tmp_path, body: str):
    write_run(tmp_path / "r", [(1, 0.0, 0.0), (2, 10.0, 0.0)])
    (tmp_path / "r" / "pointcloud_locations_20m.csv").write_text(body)
    return tmp_path / "r"


@pytest.mark.parametrize("body, match", [
    ("timestamp,northing,easting\n1,0.0,0.0\n2,abc,0.0\n", r"pointcloud_locations_20m.csv:3: column northing is 'abc'"),
    ("timestamp,northing,easting\n1,0.0,0.0\n2,10.0\n", r"pointcloud_locations_20m.csv:3: 2 values, expected 3"),
    ("timestamp,northing\n1,0.0\n", r"pointcloud_locations_20m.csv:1: header .* lacks column\(s\) easting"),
    ("timestamp,northing,easting\n1,0.0,0.0\n1,1.0,0.0\n", r":3: timestamp 1 already on line 2"),
    ("timestamp,northing,easting\n1,0.0,0.0\n3,1.0,0.0\n", r":3: submap file .*3.bin is missing"),
    ("timestamp,northing,easting\n", r"has no submaps"),
    ("timestamp,northing,easting\n1,nan,0.0\n", r":2: column northing is 'nan', expected a finite number"),
])
def test_malformed_csv_rows_name_file_and_line(tmp_path, body, match):
    run = _bad_csv(tmp_path, body)
    with pytest.raises(DatasetError, match=match):
        read_run(run)


def test_wrong_size_bin(tmp_path):
    write_run(tmp_path / "r", [(1, 0.0, 0.0)])
    (tmp_path / "r" / "pointcloud_20m" / "1.bin").write_bytes(b"\0" * 1000)
    with pytest.raises(DatasetError, match=r"1.bin: 1000 bytes, expected 98304 .*csv:2"):
        read_run(tmp_path / "r")
    with pytest.raises(DatasetError, match="1000 bytes, expected 98304"):
        load_submap(tmp_path / "r" / "pointcloud_20m" / "1.bin")


def test_empty_dataset_folder(tmp_path):
    with pytest.raises(DatasetError, match="no run folder holds pointcloud_locations_20m.csv"):
        read_runs(tmp_path)
    with pytest.raises(DatasetError, match="no such folder"):
        read_runs(tmp_path / "absent")


def test_pose_file_shorter_than_the_scans(tmp_path):
    run = tmp_path / "r"
    (run / "velodyne").mkdir(parents=True)
    pts = np.zeros((10, 3))
    for ts in (1, 2, 3):
        write_kitti(run / "velodyne" / f"{ts}.bin", pts)
    write_scan_poses(run / "scan_poses.csv", [(1, 0, 0, 0, 0), (2, 1, 0, 0, 0)])
    with pytest.raises(DatasetError, match=r"2 poses for 3 scans .*no pose for 3.bin"):
        read_scan_poses(run)
    write_scan_poses(run / "scan_poses.csv", [(1, 0, 0, 0, 0), (2, 1, 0, 0, 0), (3, 2, 0, 0, 0)])
    assert [p.x for p in read_scan_poses(run)] == [0, 1, 2]
    (run / "scan_poses.csv").write_text("timestamp,x,y,z,yaw\n1,0,0,0,0\n2,1,0,0\n")
    with pytest.raises(DatasetError, match=r"scan_poses.csv:3: 4 values, expected 5"):
        read_scan_poses(run)


def test_atomic_dir_keeps_the_old_folder_on_failure(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("first")
    with pytest.raises(ValueError), atomic_dir(target, overwrite=True) as tmp:
        (tmp / "a.txt").write_text("second")
        raise ValueError
    assert (target / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with atomic_dir(target, overwrite=True) as tmp:
        (tmp / "b.txt").write_text("third")
    assert sorted(p.name for p in target.iterdir()) == ["b.txt"]


def test_scan_poses_with_attitude_round_trip_and_old_files_read_level(tmp_path):
    run = tmp_path / "r"
    (run / "velodyne").mkdir(parents=True)
    for ts in (1, 2):
        write_kitti(run / "velodyne" / f"{ts}.bin", np.zeros((10, 3)))
    write_scan_poses(run / "scan_poses.csv", [(1, 0.5, 1.5, 2.0, 0.3, 0.02, -0.05), (2, 1, 0, 0, 0)])
    text = (run / "scan_poses.csv").read_text().splitlines()
    assert text[0] == "timestamp,x,y,z,yaw,roll,pitch" and text[2].endswith(",0.000000,0.000000")
    a, b = read_scan_poses(run)
    assert (a.x, a.y, a.z, a.yaw, a.roll, a.pitch) == (0.5, 1.5, 2.0, 0.3, 0.02, -0.05)
    assert (b.roll, b.pitch) == (0.0, 0.0)
    # a file written before attitudes existed: five columns, read as level
    (run / "scan_poses.csv").write_text("timestamp,x,y,z,yaw\n1,0,0,0,0.5\n2,1,0,0,0\n")
    old = read_scan_poses(run)
    assert [(p.roll, p.pitch) for p in old] == [(0.0, 0.0), (0.0, 0.0)]
    c, s = np.cos(0.5), np.sin(0.5)
    assert np.allclose(old[0].rotation, [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    # level rows alone keep the five-column header
    write_scan_poses(run / "scan_poses.csv", [(1, 0, 0, 0, 0), (2, 1, 0, 0, 0)])
    assert (run / "scan_poses.csv").read_text().startswith("timestamp,x,y,z,yaw\n")
    with pytest.raises(ValueError, match="5 or 7 values"):
        write_scan_poses(run / "scan_poses.csv", [(1, 0, 0, 0, 0, 0)])


def test_scan_pose_rotation_is_yaw_pitch_roll():
    from datasets.layout import ScanPose

    nose_down = ScanPose("r", 1, Path("x"), 0, 0, 0, yaw=0.0, roll=0.0, pitch=np.pi / 2)
    assert np.allclose(nose_down.rotation @ [1, 0, 0], [0, 0, -1])  # REP-103: positive pitch, nose down
    left_up = ScanPose("r", 1, Path("x"), 0, 0, 0, yaw=np.pi / 2, roll=np.pi / 2, pitch=0.0)
    assert np.allclose(left_up.rotation @ [0, 1, 0], [0, 0, 1])  # positive roll lifts the left side
    assert np.allclose(left_up.rotation @ [1, 0, 0], [0, 1, 0])  # yaw turns forward to north
    pose = ScanPose("r", 1, Path("x"), 1, 2, 3, yaw=0.4, roll=-0.2, pitch=0.1)
    r = pose.rotation
    assert np.allclose(r @ r.T, np.eye(3)) and np.allclose(pose.matrix[:3, 3], [1, 2, 3])
    assert np.allclose(pose.matrix[:3, :3], r)


def test_scans_of_a_further_sensor(tmp_path):
    from datasets.layout import sensor_files

    assert sensor_files(None) == ("velodyne", "scan_poses.csv")
    assert sensor_files("vlp16:handheld") == ("velodyne_vlp16_handheld", "scan_poses_vlp16_handheld.csv")
    run = tmp_path / "r"
    (run / "velodyne_livox").mkdir(parents=True)
    write_kitti(run / "velodyne_livox" / "5.bin", np.zeros((10, 3)))
    write_scan_poses(run / "scan_poses_livox.csv", [(5, 1, 2, 3, 0.1, 0.0, 0.2)])
    (p,) = read_scan_poses(run, "livox")
    assert p.path == run / "velodyne_livox" / "5.bin" and p.pitch == 0.2
    with pytest.raises(DatasetError, match="scan_poses_vlp16.csv: no such file"):
        read_scan_poses(run, "vlp16")
