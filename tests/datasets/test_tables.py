"""The one CSV reader and number parser that every layout uses (datasets.tables)."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.tables import number, read_rows
from index.sources import read_map
from model.io import write_kitti


def test_nanosecond_timestamps_keep_every_digit(tmp_path):
    write_kitti(tmp_path / "s.bin", np.zeros((10, 3)))
    (tmp_path / "poses.csv").write_text("file,x,y,z,yaw,timestamp\ns.bin,1,2,3,0,1317067470123456789\n")
    _, items = read_map(tmp_path)
    assert items[0].timestamp == 1317067470123456789  # int(float(text)) gives ...456768


@pytest.mark.parametrize("text, value", [("42", 42), ("1.5e3", 1500), ("-7", -7), ("1e18", 10**18)])
def test_integers_parse_exactly(text, value):
    assert number("t.csv", 2, {"ts": text}, "ts", int) == value


@pytest.mark.parametrize("text", ["1.5", "nan", "inf", "", "12abc"])
def test_non_integers_are_refused_with_file_and_line(text):
    with pytest.raises(DatasetError, match=r"t.csv:7: column ts is .*expected an integer"):
        number("t.csv", 7, {"ts": text}, "ts", int)


def test_an_over_long_poses_row_is_a_dataset_error(tmp_path):
    write_kitti(tmp_path / "s.bin", np.zeros((10, 3)))
    (tmp_path / "poses.csv").write_text("file,x,y,z,yaw\ns.bin,1,2,3,0,99\n")
    with pytest.raises(DatasetError, match=r"poses.csv:2: 6 values, expected 5"):
        read_map(tmp_path)


def test_line_numbers_count_blank_lines(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("a,b\n1,2\n\n3\n")
    with pytest.raises(DatasetError, match=r"t.csv:4: 1 values, expected 2"):
        list(read_rows(path, ("a", "b")))


def test_unreadable_bytes_are_a_dataset_error(tmp_path):
    path = tmp_path / "t.csv"
    path.write_bytes(b"a,b\n\xff\xfe,\x00\n")
    with pytest.raises(DatasetError, match=r"t.csv"):
        list(read_rows(path, ("a", "b")))
