"""The grid's radius pairs are scipy's, and a query prepared on two threads is the one-thread cloud."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.spatial import cKDTree

from registration import RegistrationConfig, kernels, prepare, verify_candidates
from registration.features import compute_fpfh, estimate_normals, voxel_downsample
from registration.grid import radius_pairs
from tests.conftest import KITTI_MINI

KITTI_SCAN = KITTI_MINI / "sequences" / "00" / "velodyne" / "000003.bin"


def _kitti() -> np.ndarray:
    if not KITTI_SCAN.is_file():
        pytest.skip(f"real KITTI scans not found at {KITTI_SCAN} (../shared absent)")
    return np.fromfile(KITTI_SCAN, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def _as_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    return set(map(tuple, np.sort(pairs, axis=1).tolist()))


def _clouds():
    rng = np.random.default_rng(5)
    yield "uniform", rng.uniform(-40, 40, (4000, 3)), 3.0
    yield "dense", rng.uniform(-3, 3, (3000, 3)), 1.5  # ~100 pairs a point: the retry path
    # points on a lattice of the radius: many pairs exactly at the radius, and cell borders
    lattice = np.stack(np.meshgrid(*[np.arange(8.0)] * 3), -1).reshape(-1, 3) * 2.0
    yield "lattice", lattice, 2.0
    yield "duplicates", np.repeat(rng.uniform(-5, 5, (50, 3)), 3, axis=0), 1.0
    yield "flat", np.c_[rng.uniform(-30, 30, (2000, 2)), np.zeros(2000)], 3.0


@pytest.mark.parametrize("name,points,radius", list(_clouds()),
                         ids=lambda v: v if isinstance(v, str) else "")
def test_radius_pairs_are_the_kdtree_pairs(name, points, radius):
    got = radius_pairs(points, radius)
    want = cKDTree(points).query_pairs(radius, output_type="ndarray")
    assert got.dtype == np.int64 and got.shape[1:] == (2,)
    assert np.all(got[:, 0] < got[:, 1])
    assert len(got) == len(_as_set(got))  # each pair once
    assert _as_set(got) == _as_set(want) and len(want) > 0


def test_radius_pairs_on_a_real_scan_in_any_thread_split():
    down = voxel_downsample(_kitti(), 1.0)
    want = cKDTree(down).query_pairs(3.0, output_type="ndarray")
    serial = radius_pairs(down, 3.0)
    with ThreadPoolExecutor(2) as pool:
        threaded = radius_pairs(down, 3.0, parallel_map=lambda f, xs: list(pool.map(f, xs)))
    assert np.array_equal(serial, threaded)  # the same rows in the same order
    assert _as_set(serial) == _as_set(want)


def test_radius_pairs_of_tiny_and_huge_clouds():
    assert radius_pairs(np.zeros((0, 3)), 1.0).shape == (0, 2)
    assert radius_pairs(np.zeros((1, 3)), 1.0).shape == (0, 2)
    assert _as_set(radius_pairs(np.array([[0.0, 0, 0], [0.5, 0, 0]]), 1.0)) == {(0, 1)}
    # too wide for a dense grid at this radius: the k-d tree answers
    far = np.array([[0.0, 0, 0], [0.1, 0, 0], [1e5, 1e5, 1e4], [1e5, 1e5, 1e4 + 0.05]])
    assert _as_set(radius_pairs(far, 0.2)) == {(0, 1), (2, 3)}


def test_split_kernels_give_the_bits_of_one_pass():
    down = voxel_downsample(_kitti(), 1.0)
    pairs = radius_pairs(down, 3.0)
    with ThreadPoolExecutor(2) as pool:
        two = lambda f, xs: list(pool.map(f, xs))  # noqa: E731
        for a, b in zip(estimate_normals(down, pairs, 2.0),
                        estimate_normals(down, pairs, 2.0, parallel_map=two), strict=True):
            assert np.array_equal(a, b)
        normals = estimate_normals(down, pairs, 2.0)[0]
        kp = np.arange(0, len(down), 3)
        one = compute_fpfh(down, normals, None, 3.0, query=kp, pairs=pairs)
        assert np.array_equal(one, compute_fpfh(down, normals, None, 3.0, query=kp, pairs=pairs,
                                                parallel_map=two))
    # the serial SPFH of the kernels module is the same composition
    table = kernels.spfh(down, normals, pairs)
    bins = np.empty((len(pairs), 3), np.int8)
    kernels.pair_bins(down, normals, pairs, 0, len(pairs), bins)
    out = np.zeros_like(table)
    n = len(down)
    for lo, hi in ((n // 3, n), (0, n // 3)):  # row ranges in either order
        kernels.spfh_scatter(pairs, bins, kernels.pair_counts(pairs, n), lo, hi, out)
    assert np.array_equal(out, table)
    np.testing.assert_allclose(table.reshape(n, 3, 11).sum(2)[kernels.pair_counts(pairs, n) > 0],
                               100.0, rtol=1e-9)


def test_query_prepared_on_two_threads_verifies_as_on_one():
    raw = _kitti()
    cfg = RegistrationConfig()
    serial = prepare(raw, cfg)
    with ThreadPoolExecutor(2) as pool:
        threaded = prepare(raw, cfg, parallel_map=lambda f, xs: list(pool.map(f, xs)))
    for field in ("points", "normals", "keypoints", "features"):
        assert np.array_equal(getattr(serial, field), getattr(threaded, field)), field
    turned = raw @ np.diag([-1.0, -1.0, 1.0])
    cands = [prepare(raw[::2], cfg), prepare(raw[1::2], cfg)]
    one = verify_candidates(turned, cands, cfg, workers=1)
    two = verify_candidates(turned, cands, cfg, workers=2)
    for a, b in zip(one, two, strict=True):
        assert a.inliers == b.inliers and a.fitness == b.fitness
        assert np.array_equal(a.transform, b.transform)
    assert max(r.inliers for r in one) > 20
