"""Fuzzed scan files against the parsers and the service's scan preparation, without HTTP.

Whatever the bytes, ``read_scan`` returns finite (N, 3) points or raises one of the project's
scan errors (which the service answers with 415 or 422); it never lets a ValueError, an
IndexError or a MemoryError through. ``prepare_scan`` then gives a finite benchmark-form cloud
or, again, one of our errors.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from model.errors import RprError
from model.io import read_scan
from model.preprocess import BENCHMARK_POINTS
from service.scans import prepare_scan
from tests.service.fuzzing import FORMATS, any_scan, fuzz_settings, points, scan_bytes


def _read_or_refuse(data: bytes, fmt: str) -> np.ndarray | None:
    try:
        pts = read_scan(data, fmt, max_points=10_000)
    except RprError as exc:
        assert str(exc), "an error with no message"
        return None
    assert pts.ndim == 2 and pts.shape[1] == 3 and pts.dtype == np.float64 and len(pts) > 0
    assert np.isfinite(pts).all() and pts.flags.c_contiguous
    return pts


@pytest.mark.parametrize("fmt", FORMATS)
@fuzz_settings(60)
@given(data=st.data())
def test_every_format_reads_or_refuses_with_a_scan_error(fmt, data):
    _read_or_refuse(data.draw(scan_bytes(fmt), label="scan"), fmt)


# The cases of the report (issue 13), kept as examples so they run whatever hypothesis draws.
@fuzz_settings(40)
@given(case=any_scan)
@example(case=("pcd", b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 12))
@example(case=("pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 a 1\nPOINTS 1\nDATA ascii\n1 2 3\n"))
@example(case=("pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 0 1 1\nPOINTS 1\nDATA binary\n" + b"\0" * 12))
@example(case=("pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nPOINTS -4\nDATA binary\n"))
@example(case=("ply", b"ply\nformat ascii 1.0\nelement vertex many\nproperty float x\nend_header\n"))
@example(case=("ply", b"ply\nformat ascii 1.0\nelement\nproperty float\nend_header\n"))
@example(case=("ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header"))
def test_scans_from_the_report_and_any_format_are_refused_cleanly(case):
    fmt, data = case
    _read_or_refuse(data, fmt)


def test_a_ply_without_a_newline_after_end_header_has_an_empty_body():
    """The header's own bytes must not be read as vertices (the old reader did)."""
    data = (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n"
            b"property float y\nproperty float z\nend_header")
    with pytest.raises(RprError, match="PLY says 1 vertices"):
        read_scan(data, "ply")


@fuzz_settings(40)
@given(pts=points(1, 60), fmt=st.sampled_from(["oxford", "npy"]), scale=st.sampled_from([1e-9, 1.0, 1e6]),
       repeat=st.booleans())
def test_prepare_scan_gives_a_finite_benchmark_cloud_or_a_scan_error(pts, fmt, scale, repeat):
    """Degenerate clouds (one point, all points equal, huge or tiny) included."""
    from tests.service.fuzzing import npy_file, oxford_file

    pts = np.nan_to_num(pts, nan=0.0, posinf=1e3, neginf=-1e3) * scale
    if repeat:
        pts = np.repeat(pts[:1], len(pts), axis=0)
    data = oxford_file(pts) if fmt == "oxford" else npy_file(pts)
    try:
        prepared = prepare_scan(data, fmt, False, 10_000)
    except RprError:
        return
    assert prepared.cloud.shape == (BENCHMARK_POINTS, 3)
    assert np.isfinite(prepared.cloud).all()
    assert np.abs(prepared.cloud).max() <= 1.0 + 1e-6
