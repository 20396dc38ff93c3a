"""PointCloud2 decoding: any field layout, padding, byte order, organised clouds with holes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.pointcloud2 import decode, encode, sensor_profile


def _msg(fields: dict) -> SimpleNamespace:
    """A message object like rosbags' from encode()'s dict (fields as PointField-like objects)."""
    f = dict(fields)
    f["fields"] = [SimpleNamespace(name=n, offset=o, datatype=d, count=1) for n, o, d in fields["fields"]]
    return SimpleNamespace(**f)


@pytest.fixture
def xyz():
    return np.random.default_rng(0).uniform(-50, 50, (600, 3)).astype(np.float32)


def test_plain_layout_round_trips(xyz):
    cloud = decode(_msg(encode(xyz)))
    np.testing.assert_array_equal(cloud.xyz, xyz)
    assert cloud.ring is None and cloud.intensity is None and cloud.dropped == 0


@pytest.mark.parametrize("big_endian", [False, True])
def test_fields_at_any_offset_with_padding_and_either_byte_order(xyz, big_endian):
    # z first, then padding, y as float64, x last; 40-byte points; rows padded by 16 bytes
    layout = [("z", 0, 7), ("intensity", 8, 4), ("y", 16, 8), ("x", 28, 7)]
    extra = {"intensity": np.arange(len(xyz), dtype=np.uint16)}
    msg = _msg(encode(xyz, extra=extra, layout=layout, point_step=40, big_endian=big_endian, height=20,
                      row_padding=16))
    assert msg.row_step == 30 * 40 + 16
    cloud = decode(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, np.arange(len(xyz)))


def test_ouster_like_organised_cloud_drops_nan_and_zero_returns(xyz):
    rows, cols = 16, 64
    grid = np.full((rows * cols, 3), np.nan, np.float32)
    cells = np.random.default_rng(1).choice(rows * cols, len(xyz) - 100, replace=False)
    grid[cells] = xyz[: len(cells)]
    zero_cells = np.setdiff1d(np.arange(rows * cols), cells)[:50]
    grid[zero_cells] = 0.0  # some drivers write (0, 0, 0) for a missing return
    layout = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
              ("reflectivity", 24, 4), ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6)]
    ring = np.repeat(np.arange(rows, dtype=np.uint16), cols)
    msg = _msg(encode(grid, extra={"ring": ring, "t": np.zeros(rows * cols, np.uint32)}, layout=layout,
                      point_step=48, height=rows))
    cloud = decode(msg)
    order = np.sort(cells)
    np.testing.assert_array_equal(cloud.xyz, grid[order])
    np.testing.assert_array_equal(cloud.ring, ring[order])
    assert cloud.dropped == rows * cols - len(cells)
    assert cloud.organised_rows == rows
    assert len(decode(msg, keep_zeros=True).xyz) == len(cells) + 50


def test_livox_like_fields(xyz):
    layout = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("reflectivity", 12, 7), ("tag", 16, 2), ("line", 17, 2),
              ("timestamp", 18, 8)]
    line = (np.arange(len(xyz)) % 6).astype(np.uint8)
    cloud = decode(_msg(encode(xyz, extra={"line": line}, layout=layout, point_step=26)))
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.ring, line)


def test_bad_messages_name_what_they_found(xyz):
    msg = _msg(encode(xyz, layout=[("a", 0, 7), ("b", 4, 7), ("z", 8, 7)]))
    with pytest.raises(DatasetError, match="without x, y.*found fields a, b, z"):
        decode(msg)
    short = _msg(encode(xyz))
    short.data = short.data[:-5]
    with pytest.raises(DatasetError, match="expected at least"):
        decode(short)
    outside = _msg(encode(xyz))
    outside.point_step = 10
    outside.row_step = 0
    with pytest.raises(DatasetError, match="outside point_step 10"):
        decode(outside)


def test_sensor_profile_counts_beams_from_elevations():
    rng = np.random.default_rng(2)
    beams = np.deg2rad(np.linspace(2.0, -24.8, 64))
    el = beams[rng.integers(0, 64, 60_000)]
    az = rng.uniform(0, 2 * np.pi, 60_000)
    r = rng.uniform(6, 80, 60_000)
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1).astype(np.float32)
    cloud = decode(_msg(encode(xyz)))
    prof = sensor_profile([cloud])
    assert prof["beams"] == 64 and prof["beams_from"] == "elevation histogram"
    assert prof["vertical_fov_deg"][0] == pytest.approx(-24.8, abs=0.2)
    assert prof["vertical_fov_deg"][1] == pytest.approx(2.0, abs=0.2)
    assert 75 < prof["range_m"] <= 80.5
