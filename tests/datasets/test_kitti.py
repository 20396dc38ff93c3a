"""The KITTI odometry reader on the real shared scans, and its conversion into the layout."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from scipy.spatial import cKDTree

from datasets.errors import DatasetError
from datasets.kitti import KittiSequence, convert_sequence, read_calib
from datasets.layout import load_submap, read_runs, read_scan_poses
from model.preprocess import is_benchmark_form


@pytest.mark.parametrize("seq", ["00", "03"])
def test_frames_0_and_9_overlap_in_the_world_frame(kitti_root, seq):
    s = KittiSequence(kitti_root / "sequences" / seq)
    assert len(s) == 10
    a, b = s.world_points(0), s.world_points(9)
    d, _ = cKDTree(a).query(b)
    assert np.median(d) < 0.3
    # without the poses the frames do not overlap: the test can fail
    d_raw, _ = cKDTree(s.points(0)).query(s.points(9))
    assert np.median(d_raw) > np.median(d) * 1.5
    # the z-up frame is the same rigid motion seen from the Velodyne
    za, zb = s.world_points(0, z_up=True), s.world_points(9, z_up=True)
    assert abs(np.median(cKDTree(za).query(zb)[0]) - np.median(d)) < 1e-3


def _copy_sequence(kitti_root, tmp_path, poses_lines: int | None = None):
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(kitti_root / "sequences" / "00", seq)
    (tmp_path / "poses").mkdir()
    lines = (kitti_root / "poses" / "00.txt").read_text().splitlines()
    (tmp_path / "poses" / "00.txt").write_text("\n".join(lines[:poses_lines] if poses_lines else lines) + "\n")
    return seq


def test_pose_file_shorter_than_the_scans(kitti_root, tmp_path):
    seq = _copy_sequence(kitti_root, tmp_path, poses_lines=7)
    with pytest.raises(DatasetError, match=r"00.txt: 7 poses, shorter than the scans \(frame 9"):
        KittiSequence(seq)


def test_malformed_pose_line_and_calib(kitti_root, tmp_path):
    seq = _copy_sequence(kitti_root, tmp_path)
    lines = (tmp_path / "poses" / "00.txt").read_text().splitlines()
    lines[3] = "1 0 0"
    (tmp_path / "poses" / "00.txt").write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"00.txt:4: expected 12 numbers"):
        KittiSequence(seq)
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DatasetError, match="no 'Tr:' line"):
        read_calib(seq / "calib.txt")


def test_convert_sequence(kitti_root, tmp_path):
    out = tmp_path / "k00"
    summary = convert_sequence(kitti_root / "sequences" / "00", out)
    assert summary["scans"] == 10 and summary["submaps"] == 1
    runs = read_runs(out)
    (m,) = runs["kitti_00"]
    assert is_benchmark_form(load_submap(m))
    poses = read_scan_poses(out / "kitti_00")
    assert len(poses) == 10 and poses[0].x == 0.0
    assert 5.0 < poses[-1].x < 8.0  # sequence 00 drives forward ~6.7 m in its first 10 frames
