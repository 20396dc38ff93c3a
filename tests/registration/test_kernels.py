"""The compiled feature loops equal their numpy reference, on real and on degenerate clouds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from registration.features import compute_fpfh, estimate_normals, voxel_downsample
from tests.conftest import KITTI_MINI


def _clouds():
    rng = np.random.default_rng(0)
    yield "random", rng.uniform(-20, 20, (3000, 3))
    plane = np.c_[rng.uniform(-10, 10, (1500, 2)), np.zeros(1500)]  # opposite/equal normals, ties
    yield "plane", np.concatenate([plane, plane[:5] + [0, 0, 1e-13]])
    scan = KITTI_MINI / "sequences" / "00" / "velodyne" / "000003.bin"
    if scan.is_file():
        pts = np.fromfile(scan, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        yield "kitti", voxel_downsample(pts[np.linalg.norm(pts, axis=1) < 60], 1.0)


@pytest.mark.parametrize("name,points", list(_clouds()), ids=lambda v: v if isinstance(v, str) else "")
def test_compiled_normals_and_fpfh_equal_the_numpy_reference(name, points):
    tree = cKDTree(points)
    pairs = tree.query_pairs(3.0, output_type="ndarray")
    fast = estimate_normals(points, pairs, 2.0)
    ref = estimate_normals(points, pairs, 2.0, reference=True)
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    normals = ref[0]
    rng = np.random.default_rng(1)
    query = np.sort(rng.choice(len(points), min(700, len(points)), replace=False))
    close = pairs[np.einsum("ij,ij->i", points[pairs[:, 1]] - points[pairs[:, 0]],
                            points[pairs[:, 1]] - points[pairs[:, 0]]) <= 9.0]
    got = compute_fpfh(points, normals, tree, 3.0, query=query, pairs=close)
    want = compute_fpfh(points, normals, tree, 3.0, query=query, pairs=close, reference=True)
    assert got.shape == want.shape == (len(query), 33)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    assert got.sum() > 0  # not an all-zero pass


def test_compiled_consensus_loops_equal_the_numpy_reference():
    from model.rotation import random_so3
    from registration import kernels
    from registration.global_align import _compatibility, _count_inliers

    rng = np.random.default_rng(2)
    src = rng.uniform(-30, 30, (300, 3))
    rot = random_so3(rng)
    tgt = src @ rot.T + [3.0, -1.0, 0.5]
    tgt[::3] = rng.uniform(-30, 30, (100, 3))  # a third are outliers
    want = _compatibility(src, tgt, 1.5)
    got = kernels.length_compatibility(src, tgt, 1.5)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = rot, [3.0, -1.0, 0.5]
    hyps = np.stack([truth, np.eye(4)] + [np.eye(4) + rng.normal(0, 0.01, (4, 4)) for _ in range(5)])
    counts = kernels.count_inliers(hyps, src, tgt, 1.5)
    assert np.array_equal(counts, _count_inliers(hyps, src, tgt, 1.5))
    assert counts[0] == 200  # the true motion keeps exactly the two thirds that are inliers
