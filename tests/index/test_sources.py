"""Reading MAP_DIR layouts: submaps, a folder with poses.csv, KITTI (real scans where present)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datasets.errors import DatasetError
from index.build import build_index
from index.sources import detect_layout, read_map
from index.store import MapIndex
from model.io import write_kitti
from tests.index.helpers import SHARED_DATA, benchmark_cloud

KITTI = SHARED_DATA / "kitti-mini"
needs_kitti = pytest.mark.skipif(not (KITTI / "sequences").is_dir(), reason=f"real KITTI scans not found at {KITTI}")


def test_submap_layout_positions(small_map):
    map_dir, clouds = small_map
    layout, items = read_map(map_dir)
    assert layout == "submaps" and len(items) == 16
    assert [it.key for it in items] == list(clouds)
    it = items[9]  # run_01, second submap
    assert (it.run, it.x, it.y, it.fmt) == ("run_01", 47.0, 110.0, "oxford")
    assert math.isclose(it.yaw, 0.1) and math.isclose(it.qz, math.sin(0.05))


def _raw_scan(rng, n=20_000):
    ground = np.c_[rng.uniform(-30, 30, (n // 2, 2)), rng.normal(-1.7, 0.02, n // 2)]
    walls = np.c_[rng.uniform(-30, 30, (n // 2, 2)), rng.uniform(-1.7, 3.0, n // 2)]
    walls[: n // 4, 0] = rng.choice([-12.0, 9.0], n // 4)
    return np.concatenate([ground, walls])


def test_poses_csv_folder_with_raw_scans(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "scans").mkdir()
    for i in range(3):
        write_kitti(tmp_path / "scans" / f"s{i}.bin", _raw_scan(rng))
    np.save(tmp_path / "scans" / "b.npy", benchmark_cloud(rng))
    (tmp_path / "poses.csv").write_text(
        "file,x,y,z,qw,qx,qy,qz,yaw,timestamp\n"
        f"scans/s0.bin,1,2,3,{math.cos(0.25)},0,0,{math.sin(0.25)},,10\n"
        "s1,4,5,6,,,,,1.5,20\n"  # a stem and a yaw
        "scans/s2.bin,7,8,9,1,0,0,0,,30\n"
        "b.npy,0,0,0,,,,,0,40\n"
    )
    layout, items = read_map(tmp_path)
    assert layout == "poses_csv" and [it.timestamp for it in items] == [10, 20, 30, 40]
    assert math.isclose(items[0].yaw, 0.5) and math.isclose(items[1].qz, math.sin(0.75))
    assert items[1].path.name == "s1.bin" and items[3].fmt == "npy"
    from tests.index.helpers import HistogramEncoder

    summary = build_index(tmp_path, tmp_path / "idx", HistogramEncoder(), progress=False, workers=2)
    assert summary["count"] == 4 and summary["layout"] == "poses_csv"
    assert MapIndex.open(tmp_path / "idx").get(1).x == 4.0


@pytest.mark.parametrize("text, message", [
    ("file,x,y\na.bin,1,2\n", r"poses.csv:1: header file,x,y lacks column\(s\) z"),
    ("file,x,y,z\na.bin,1,2,3\n", r"scan 'a.bin' not found"),
    ("file,x,y,z,yaw\ns.bin,1,2,3,\n", "expected a rotation as qw,qx,qy,qz or yaw, found neither"),
    ("file,x,y,z,yaw\ns.bin,1,two,3,0\n", r"poses.csv:2: column y is 'two', expected a number"),
    ("file,x,y,z,qw,qx,qy,qz\ns.bin,1,2,3,2,0,0,0\n", "quaternion norm expected ~1, found 2.000"),
])
def test_poses_csv_errors_name_file_and_line(tmp_path, text, message):
    write_kitti(tmp_path / "s.bin", np.zeros((10, 3)))
    (tmp_path / "poses.csv").write_text(text)
    with pytest.raises(DatasetError, match=message):
        read_map(tmp_path)


def test_unknown_layout_is_refused(tmp_path):
    with pytest.raises(DatasetError, match="expected <run>/pointcloud_locations_20m.csv .* found none"):
        detect_layout(tmp_path)
    with pytest.raises(DatasetError, match="no such directory"):
        detect_layout(tmp_path / "missing")


@needs_kitti
def test_kitti_root_and_sequence_poses():
    layout, items = read_map(KITTI)
    assert layout == "kitti" and len(items) == 60
    assert sorted({it.run for it in items}) == ["00", "01", "02", "03", "04", "05"]
    seq00 = [it for it in items if it.run == "00"]
    # the car drives forward: in the first scan's Velodyne frame x grows, y and z stay small
    assert abs(seq00[0].x) < 1e-6 and 5.0 < seq00[9].x < 8.0 and abs(seq00[9].y) < 1.0 and abs(seq00[9].z) < 0.5
    assert seq00[1].timestamp == 103736
    _, one = read_map(KITTI / "sequences" / "00")
    assert [it.key for it in one][0] == "velodyne/000000.bin" and one[9].x == seq00[9].x


@needs_kitti
def test_kitti_sequence_builds_and_finds_its_scans(tmp_path):
    from tests.index.helpers import HistogramEncoder

    encoder = HistogramEncoder()
    summary = build_index(KITTI / "sequences" / "00", tmp_path / "idx", encoder, workers=2, progress=False)
    assert summary["count"] == 10
    idx = MapIndex.open(tmp_path / "idx")
    from index.build import load_cloud
    from model.preprocess import PrepareConfig

    _, items = read_map(KITTI / "sequences" / "00")
    query = encoder.encode([load_cloud(items[4], PrepareConfig())])
    _, ids = idx.search(query, 1)
    assert idx.get(int(ids[0, 0])).source.endswith("000004.bin")
