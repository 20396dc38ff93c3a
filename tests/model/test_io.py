"""Scan readers: every format round-trips, every malformed input gets its message."""

import io

import numpy as np
import pytest

from model.errors import (
    EmptyScanError,
    PointCountError,
    ScanFormatError,
    ScanValueError,
    UnknownFormatError,
)
from model.io import format_from_suffix, read_scan, write_kitti, write_oxford

RNG = np.random.default_rng(0)
POINTS = RNG.normal(size=(100, 3)).astype(np.float32).astype(np.float64)


def _pcd_ascii(points):
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA ascii\n")
    rows = "\n".join(" ".join(f"{v:.9g}" for v in (*p, 0.5)) for p in points)
    return (head + rows + "\n").encode()


def _pcd_binary(points):
    head = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(points)}\nHEIGHT 1\nPOINTS {len(points)}\nDATA binary\n")
    body = np.concatenate([points, np.ones((len(points), 1))], axis=1).astype("<f4").tobytes()
    return head.encode() + body


def _ply_binary(points):
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty float x\n"
            "property float y\nproperty float z\nproperty uchar intensity\nend_header\n")
    rec = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("i", "u1")])
    rec["x"], rec["y"], rec["z"] = points.T
    return head.encode() + rec.tobytes()


def _ply_ascii(points):
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n")
    return (head + "\n".join(" ".join(f"{v:.9g}" for v in p) for p in points) + "\n").encode()


def _npy(points):
    buf = io.BytesIO()
    np.save(buf, points)
    return buf.getvalue()


@pytest.mark.parametrize("fmt,make", [
    ("kitti", lambda p: np.concatenate([p, np.zeros((len(p), 1))], 1).astype("<f4").tobytes()),
    ("oxford", lambda p: p.astype("<f8").tobytes()),
    ("npy", _npy), ("pcd", _pcd_ascii), ("pcd", _pcd_binary), ("ply", _ply_ascii), ("ply", _ply_binary),
])
def test_formats_round_trip_from_bytes(fmt, make):
    got = read_scan(make(POINTS), fmt)
    assert got.dtype == np.float64 and got.shape == (100, 3)
    np.testing.assert_allclose(got, POINTS, rtol=1e-6, atol=1e-6)


def test_read_from_path_and_writers(tmp_path):
    write_kitti(tmp_path / "a.bin", POINTS)
    write_oxford(tmp_path / "b.bin", POINTS)
    np.testing.assert_allclose(read_scan(tmp_path / "a.bin", "kitti"), POINTS, atol=1e-6)
    np.testing.assert_array_equal(read_scan(str(tmp_path / "b.bin"), "oxford"), POINTS)
    assert format_from_suffix("x.pcd") == "pcd" and format_from_suffix("x.bin") == "kitti"


def test_unknown_format():
    with pytest.raises(UnknownFormatError, match="unknown scan format 'las'.*kitti, oxford"):
        read_scan(b"1234", "las")


def test_empty_input():
    with pytest.raises(EmptyScanError, match="empty input, expected a kitti scan"):
        read_scan(b"", "kitti")


def test_byte_count_not_whole_points_names_the_format():
    with pytest.raises(ScanFormatError, match=r"18 bytes is not a whole number of kitti points \(4 x float32 = 16"):
        read_scan(b"\0" * 18, "kitti")
    # an Oxford file read as KITTI: 24 bytes a point is not 16
    with pytest.raises(ScanFormatError, match="whole number of kitti points"):
        read_scan(np.zeros((3, 3)).tobytes(), "kitti")


def test_nan_and_inf_rejected():
    bad = POINTS.copy()
    bad[3, 1] = np.nan
    bad[7, 0] = np.inf
    with pytest.raises(ScanValueError, match="2 of 100 points have NaN or infinite"):
        read_scan(bad.astype("<f8").tobytes(), "oxford")


def test_too_many_points():
    with pytest.raises(PointCountError, match="100 points, more than the limit of 50"):
        read_scan(POINTS.astype("<f8").tobytes(), "oxford", max_points=50)


def test_missing_file(tmp_path):
    with pytest.raises(ScanFormatError, match="no such file"):
        read_scan(tmp_path / "nope.bin", "kitti")


def test_malformed_pcd_and_ply_and_npy():
    with pytest.raises(ScanFormatError, match="PCD header has no DATA line"):
        read_scan(b"VERSION 0.7\nFIELDS x y z\n", "pcd")
    with pytest.raises(ScanFormatError, match="PCD says 100 points"):
        read_scan(_pcd_binary(POINTS)[:-10], "pcd")
    with pytest.raises(ScanFormatError, match="lack x, y, z"):
        read_scan(b"FIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nPOINTS 0\nDATA ascii\n", "pcd")
    with pytest.raises(ScanFormatError, match="not a PLY file"):
        read_scan(b"hello", "ply")
    with pytest.raises(ScanFormatError, match="PLY says 100 vertices"):
        read_scan(_ply_binary(POINTS)[:-10], "ply")
    with pytest.raises(ScanFormatError, match="not a valid .npy file"):
        read_scan(b"not numpy", "npy")
    with pytest.raises(ScanFormatError, match=r"numeric \(N, 3\+\) array"):
        read_scan(_npy(np.zeros((4, 2))), "npy")
