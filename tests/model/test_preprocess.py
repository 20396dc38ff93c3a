"""Preprocessing: benchmark form out, benchmark form passes through, deterministic, errors."""

import numpy as np
import pytest

from model.errors import PointCountError, ScanValueError
from model.preprocess import PrepareConfig, fit_ground_plane, is_benchmark_form, normalize, prepare


def street_scan(seed=0, n_ground=30000, n_objects=20000, tilt=0.02):
    """A synthetic raw scan: a slightly tilted ground plane and boxes standing on it."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-50, 50, size=(n_ground, 2))
    ground = np.column_stack([xy, -1.7 + tilt * xy[:, 0] + rng.normal(0, 0.02, n_ground)])
    centres = rng.uniform(-30, 30, size=(40, 2))
    obj = centres[rng.integers(0, 40, n_objects)] + rng.uniform(-2, 2, size=(n_objects, 2))
    heights = rng.uniform(0.5, 6, n_objects)
    objects = np.column_stack([obj, -1.7 + tilt * obj[:, 0] + heights])
    return np.concatenate([ground, objects]), ground


def test_prepare_gives_benchmark_form():
    scan, _ = street_scan()
    out = prepare(scan)
    assert out.shape == (4096, 3) and out.dtype == np.float64
    assert np.abs(out.mean(axis=0)).max() < 1e-9
    assert np.abs(out).max() <= 1.0 and np.linalg.norm(out, axis=1).max() == pytest.approx(1.0)
    assert is_benchmark_form(out)


def test_ground_removed_by_plane_fit_not_fixed_height():
    scan, ground = street_scan(tilt=0.05)  # 5% slope: ground spans 5 m of height over the scan
    normal, offset = fit_ground_plane(scan, PrepareConfig())
    residual = np.abs(ground @ normal + offset)
    assert np.median(residual) < 0.05
    from model.preprocess import remove_ground

    kept = remove_ground(scan, PrepareConfig())
    kept_ground = np.abs(kept @ normal + offset) < 0.1
    assert kept_ground.mean() < 0.01  # almost no ground survives


def test_benchmark_form_passes_through_untouched():
    cloud = normalize(np.random.default_rng(1).normal(size=(4096, 3)))
    assert prepare(cloud) is not None
    np.testing.assert_array_equal(prepare(cloud), cloud)


def test_deterministic():
    scan, _ = street_scan(seed=3)
    np.testing.assert_array_equal(prepare(scan), prepare(scan.copy()))
    fps = PrepareConfig(sampler="fps")
    np.testing.assert_array_equal(prepare(scan, fps), prepare(scan, fps))


def test_sparse_scans_are_padded_and_tiny_ones_refused():
    scan, _ = street_scan(n_ground=2000, n_objects=2500)
    assert prepare(scan).shape == (4096, 3)
    tiny, _ = street_scan(n_ground=500, n_objects=300)
    with pytest.raises(PointCountError, match=r"points left after cropping to 40.0 m.*needs at least 1024"):
        prepare(tiny)


def test_bad_arrays():
    with pytest.raises(ScanValueError, match=r"expected an \(N, 3\) array"):
        prepare(np.zeros((10, 2)))
    bad = np.zeros((5000, 3))
    bad[0, 0] = np.nan
    with pytest.raises(ScanValueError, match="NaN"):
        prepare(bad)


def test_real_kitti_scan(kitti_mini):
    from model.io import read_scan

    out = prepare(read_scan(kitti_mini / "sequences/00/velodyne/000000.bin", "kitti"))
    assert is_benchmark_form(out)
