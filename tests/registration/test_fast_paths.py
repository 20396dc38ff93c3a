"""The verification fast paths equal their references: matches, Kabsch, nearest distances, crop,
and the cascade's switches (how many candidates are refined, the opt-in early exit)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from registration import (
    RegCloud,
    RegistrationConfig,
    RegistrationInputError,
    kernels,
    prepare,
    verify_candidates,
)
from registration.features import voxel_downsample
from registration.global_align import _kabsch_einsum, kabsch, mutual_matches
from registration.nearest import nearest_within
from tests.registration.conftest import apply, kitti_scan, rigid


@pytest.fixture(scope="module")
def clouds(kitti_mini):
    """A query and stored candidates (read back from their compact form) of KITTI 00 and 01."""
    q = prepare(kitti_scan(kitti_mini, "00", 0))
    cands = [RegCloud.from_compact(prepare(kitti_scan(kitti_mini, s, f)).to_compact())
             for s, f in (("00", 4), ("00", 9), ("01", 0))]
    return q, cands


def _random_cloud(n: int, seed: int) -> RegCloud:
    pts = np.random.default_rng(seed).uniform(-30, 30, (n, 3)).astype(np.float32)
    return RegCloud(pts, np.zeros_like(pts), np.arange(3, dtype=np.int32),
                    np.zeros((3, 33), np.float32), 1.0)


def test_mutual_matches_equal_the_dense_reference(clouds):
    q, cands = clouds
    for c in cands:
        for cap in (600, 120, 3):  # uncut, and cut by the ratio ranking
            got = mutual_matches(c.features, q.features, cap)
            want = mutual_matches(c.features, q.features, cap, reference=True)
            assert len(got[0]) > 2
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_mutual_matches_break_ties_as_argmin():
    # Repeated descriptors: every row has several equal minima, and one column is the only one.
    rng = np.random.default_rng(4)
    base = rng.integers(0, 4, (30, 33)).astype(np.float32)
    fa = np.concatenate([base, base[:10]])
    fb = np.concatenate([base[::-1], base[:5]])
    for cap in (100, 7):
        got = mutual_matches(fa, fb, cap)
        want = mutual_matches(fa, fb, cap, reference=True)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    got = mutual_matches(fa, fb[:1], 5)
    assert np.array_equal(got[0], mutual_matches(fa, fb[:1], 5, reference=True)[0])


@pytest.mark.parametrize("shape", [(48, 24), (100, 3), (300,), (2, 5, 4)])
def test_kabsch_equals_the_einsum_reference(shape):
    rng = np.random.default_rng(5)
    src = rng.normal(0, 10, shape + (3,))
    tgt = rng.normal(0, 10, shape + (3,))
    for w in (None, rng.random(shape)):
        got, want = kabsch(src, tgt, w), _kabsch_einsum(src, tgt, w)
        assert got.shape == shape[:-1] + (4, 4)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # and it is a rigid motion that recovers a known one exactly
    truth = rigid(np.linalg.qr(rng.normal(size=(3, 3)))[0] * [1, 1, 1], (1.0, -2.0, 3.0))
    if np.linalg.det(truth[:3, :3]) < 0:
        truth[:3, 2] *= -1
    pts = rng.normal(0, 10, (50, 3))
    np.testing.assert_allclose(kabsch(pts, apply(truth, pts)), truth, atol=1e-9)


@pytest.mark.parametrize("bound", [0.3, 1.0, 2.5])
def test_grid_nearest_equals_the_kd_tree(clouds, bound):
    q, cands = clouds
    rng = np.random.default_rng(6)
    pts = np.concatenate([
        np.asarray(cands[0].points, np.float64) + rng.normal(0, 0.5, (len(cands[0]), 3)),
        rng.uniform(-500, 500, (200, 3)),  # far off the grid on every side
        np.asarray(q.points[:50], np.float64) + [bound, 0, 0],  # exactly at the bound: not within
    ])
    got = nearest_within(q, pts, bound)
    want = cKDTree(np.asarray(q.points, np.float64)).query(pts, k=1, distance_upper_bound=bound)[0]
    assert np.isfinite(got).sum() > 100
    assert np.array_equal(got, want)
    assert np.array_equal(nearest_within(q, pts, bound, reference=True), want)


def test_grid_nearest_falls_back_to_the_tree_for_a_huge_grid():
    cloud = _random_cloud(500, 7)
    cloud.points[0] = [5000.0, 5000.0, 5000.0]  # a 10 km box at 0.5 m: far too many cells
    pts = np.random.default_rng(8).uniform(-30, 30, (300, 3))
    got = nearest_within(cloud, pts, 0.5)
    assert cloud._cache["grid:0.5"] is None  # the tree answered
    want = cKDTree(np.asarray(cloud.points, np.float64)).query(pts, k=1, distance_upper_bound=0.5)[0]
    assert np.array_equal(got, want)
    with pytest.raises(ValueError, match="bound"):
        nearest_within(cloud, pts, 0.0)


def test_crop_range_equals_the_numpy_masks():
    rng = np.random.default_rng(9)
    pts = rng.normal(0, 30, (20000, 3))
    pts[:4] = [[1.0, 0, 0], [0, 60.0, 0], [0.5, 0, 0], [0, 0, -60.0000001]]  # on and past the edges
    r2 = np.einsum("ij,ij->i", pts, pts)
    for lo, hi in ((1.0, 60.0), (0.0, np.inf), (5.0, 6.0)):
        want = pts[(r2 >= lo * lo) & (r2 <= hi * hi)]
        assert np.array_equal(kernels.crop_range(pts, lo * lo, hi * hi), want)


def test_only_fine_candidates_are_refined_and_early_exit_skips_the_rest(clouds):
    q, cands = clouds
    every = verify_candidates(q, cands, RegistrationConfig(fine_candidates=None))
    top1 = verify_candidates(q, cands, RegistrationConfig())  # the default: one refined
    assert RegistrationConfig().fine_candidates == 1
    assert sum(r.refined for r in top1) == 1 and all(r.refined for r in every[:2])
    best = max(range(len(top1)), key=lambda i: top1[i].inliers)
    assert top1[best].refined
    # the refined candidate is registered exactly as when all are refined
    np.testing.assert_array_equal(top1[best].transform, every[best].transform)
    assert (top1[best].inliers, top1[best].fitness) == (every[best].inliers, every[best].fitness)
    # the others keep their global estimate: scores close to the refined ones
    for a, b in zip(top1, every, strict=True):
        assert abs(a.inliers - b.inliers) <= max(3, 0.1 * b.inliers)
    # an early exit after the first clearly verified candidate (00/4 is 4 frames away)
    early = verify_candidates(q, cands, RegistrationConfig(early_exit_inliers=20))
    assert not early[0].skipped and early[0].inliers >= 20 and early[0].refined
    assert all(r.skipped and r.inliers == 0 and r.fitness == 0.0 for r in early[1:])
    np.testing.assert_array_equal(early[0].transform, every[0].transform)
    # a threshold nobody reaches registers everything, as without one
    none = verify_candidates(q, cands, RegistrationConfig(early_exit_inliers=10_000))
    assert [r.inliers for r in none] == [r.inliers for r in top1]


def test_support_order_refines_the_best_supported_global_estimate(clouds):
    """``fine_order="support"``: every global estimate is scored, the one with the highest
    inliers x fitness is refined exactly as when all are, the others are their unrefined scores."""
    from registration import support

    q, cands = clouds
    cands = cands[::-1]  # the best candidate last: the choice is not the list's order
    coarse = verify_candidates(q, cands, RegistrationConfig(fine_method="none"))
    every = verify_candidates(q, cands, RegistrationConfig(fine_candidates=None))
    chosen = verify_candidates(q, cands, RegistrationConfig(fine_order="support"))
    best = max(range(len(coarse)), key=lambda i: support(coarse[i].inliers, coarse[i].fitness))
    assert [r.refined for r in chosen] == [i == best for i in range(len(cands))]
    np.testing.assert_array_equal(chosen[best].transform, every[best].transform)
    assert (chosen[best].inliers, chosen[best].fitness) == (every[best].inliers, every[best].fitness)
    for i, (a, b) in enumerate(zip(chosen, coarse, strict=True)):
        if i != best:
            np.testing.assert_array_equal(a.transform, b.transform)
            assert (a.inliers, a.fitness, a.rmse) == (b.inliers, b.fitness, b.rmse)
    assert support(12, 0.5) == 6.0


@pytest.mark.parametrize("bad", [{"fine_candidates": -1}, {"early_exit_inliers": 0},
                                 {"level_min_tilt": -1.0}, {"level_min_tilt": float("nan")},
                                 {"fine_order": "fitness"}])
def test_bad_cascade_settings_are_refused(bad):
    with pytest.raises(RegistrationInputError, match=next(iter(bad))):
        RegistrationConfig(**bad)


def test_voxel_downsample_equals_small_gicp(kitti_mini):
    # The same voxels in the same order; means equal up to the order small_gicp sums them in.
    for seq, frame in (("00", 0), ("01", 7), ("05", 3)):
        xyz = kitti_scan(kitti_mini, seq, frame)
        pts = kernels.crop_range(xyz, 1.0, 3600.0)
        for voxel in (1.0, 0.4, 2.5):
            got = voxel_downsample(pts, voxel)
            want = voxel_downsample(pts, voxel, reference=True)
            assert got.shape == want.shape and len(got) > 100
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # Coordinates beyond small_gicp's 21-bit voxel range are dropped by both.
    rng = np.random.default_rng(10)
    pts = rng.uniform(-50, 50, (2000, 3))
    pts[:2] = [[20000.0, 0.0, 0.0], [0.0, -20000.0, 5.0]]  # 2e6 voxels of 1 cm away
    got = voxel_downsample(pts, 0.01)
    want = voxel_downsample(pts, 0.01, reference=True)
    assert got.shape == want.shape == (1998, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_jacobi_eigen_equals_lapack_and_is_exact_on_ties():
    rng = np.random.default_rng(11)
    n = 2000
    basis = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    spectra = rng.uniform(0, 4, (n, 3)) ** 3
    spectra[:200, 0] = 0.0  # planes
    spectra[200:400, :2] = 0.0  # lines: the two smallest tie
    spectra[400:500] = 1.0  # isotropic: all three tie
    spectra[500:550] = 0.0  # a lone point
    spectra[550:650, 1] = spectra[550:650, 0] * (1 + 1e-9)  # a near-tie
    cov = np.einsum("nij,nj,nkj->nik", basis, spectra, basis)
    mean = rng.normal(0, 3, (n, 3))
    m2 = np.stack([cov[:, a, b] + mean[:, a] * mean[:, b]
                   for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))], 1)
    # the reference decomposes the covariance as the moments give it back (their rounding)
    for k, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        cov[:, a, b] = cov[:, b, a] = m2[:, k] - mean[:, a] * mean[:, b]
    evals, vec = kernels.moments_eigh(mean, m2)
    want_vals, want_vecs = np.linalg.eigh(cov)
    scale = np.maximum(np.abs(want_vals).max(1, keepdims=True), 1e-12)
    assert np.all(np.abs(evals - want_vals) <= 1e-12 * scale + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(vec, axis=1), 1.0, atol=1e-12)
    # Each answer is an eigenvector of the smallest eigenvalue, ties included ...
    res = np.einsum("nij,nj->ni", cov, vec) - evals[:, :1] * vec
    assert np.abs(res).max() <= 1e-10 * scale.max()
    # ... and LAPACK's own (up to sign) wherever the smallest eigenvalue is apart.
    gap = (want_vals[:, 1] - want_vals[:, 0]) / scale[:, 0]
    apart = gap > 1e-6
    assert apart.sum() > 1000
    dots = np.abs(np.einsum("ni,ni->n", vec, want_vecs[:, :, 0]))
    np.testing.assert_allclose(dots[apart], 1.0, atol=1e-9)


@pytest.mark.parametrize("shape", [(1, 5), (7, 3), (5, 1), (4, 4), (13, 29)])
def test_distance_kernel_equals_numpy_on_odd_shapes_and_ties(shape):
    # Row counts around the kernel's blocks of four, and heavy ties (small integer features).
    rng = np.random.default_rng(12)
    fa = rng.integers(0, 3, (shape[0], 33)).astype(np.float32)
    fb = rng.integers(0, 3, (shape[1], 33)).astype(np.float32)
    fb[: shape[1] // 2] = fb[shape[1] // 2: 2 * (shape[1] // 2)]  # duplicated columns
    want = ((fa * fa).sum(1)[:, None] + (fb * fb).sum(1)[None, :]) - 2.0 * (fa @ fb.T)
    d = fa @ fb.T
    ba = kernels.distances_and_column_nn(d, (fa * fa).sum(1), (fb * fb).sum(1))
    assert np.array_equal(d, want)
    assert np.array_equal(ba, np.argmin(want, axis=0))
    for cap in (100, 2):
        got = mutual_matches(fa, fb, cap)
        ref = mutual_matches(fa, fb, cap, reference=True)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_compiled_consensus_equals_the_numpy_estimate(clouds):
    # The whole global step, compiled against numpy, on real pairs (a revisit and an unrelated
    # pair) and with the query turned; also with no RANSAC samples and tiny consensus sets.
    from model.rotation import random_so3
    from registration.global_align import estimate

    q, cands = clouds
    turned = RegCloud(np.asarray(q.points @ random_so3(np.random.default_rng(13)).T, np.float32),
                      q.normals, q.keypoints, q.features, q.voxel)
    kw_sets = ({}, {"ransac_samples": 0}, {"n_seeds": 5, "consensus": 3}, {"max_matches": 40})
    for tgt in (q, turned):
        for c in cands:
            for kw in kw_sets:
                args = (c.keypoint_xyz, tgt.keypoint_xyz, c.features, tgt.features)
                got = estimate(*args, inlier_threshold=1.5, **kw)
                want = estimate(*args, inlier_threshold=1.5, reference=True, **kw)
                assert got.inliers == want.inliers and got.correspondences == want.correspondences
                np.testing.assert_allclose(got.transform, want.transform, rtol=0, atol=1e-9)
    c = cands[1]  # 00/9 onto 00/0 verifies; 01/0 does not
    assert estimate(c.keypoint_xyz, q.keypoint_xyz, c.features, q.features,
                    inlier_threshold=1.5).inliers > 20
    c = cands[2]
    assert estimate(c.keypoint_xyz, q.keypoint_xyz, c.features, q.features,
                    inlier_threshold=1.5).inliers < 10


def test_fused_crop_and_voxel_means_equal_the_two_steps(kitti_mini):
    xyz = kitti_scan(kitti_mini, "00", 0)
    rng = np.random.default_rng(14)
    shuffled = xyz[rng.permutation(len(xyz))]  # no runs of equal voxels: every point probes
    far = np.concatenate([xyz[:3000], [[20000.0, 0.0, 0.0], [0.0, -20000.0, 5.0]]])
    for pts, lo, hi, voxel in ((xyz, 1.0, 60.0, 1.0), (shuffled, 1.0, 60.0, 0.3),
                               (shuffled, 0.0, np.inf, 0.05), (far, 0.0, np.inf, 0.01),
                               (xyz, 5.0, 6.0, 2.5)):
        cropped = kernels.crop_range(pts, lo * lo, hi * hi)
        got, kept = kernels.crop_voxel_means(pts, lo * lo, hi * hi, 1.0 / voxel)
        assert kept == len(cropped)
        assert np.array_equal(got, voxel_downsample(cropped, voxel))  # bit for bit, same order
    got, kept = kernels.crop_voxel_means(xyz, 1e8, 1e9, 1.0)  # nothing in range
    assert got.shape == (0, 3) and kept == 0


def _street(seed: int) -> np.ndarray:
    """A synthetic street: an exact ground plane 1.7 m below the sensor, a wall and poles (from
    0.3 m above it, so the plane fit holds the ground alone)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-40, 40, (40000, 2)), np.full(40000, -1.7)]
    wall = np.c_[rng.uniform(-40, 40, 15000), np.full(15000, 9.37), rng.uniform(-1.4, 6, 15000)]
    poles = np.concatenate([np.c_[rng.normal(x, 0.1, (400, 2)) + [0, y], rng.uniform(-1.4, 4, 400)]
                            for x, y in rng.uniform(-30, 30, (25, 2))])
    return np.concatenate([ground, wall, poles])


def test_levelled_grid_cuts_a_tilted_copy_as_the_upright_scan():
    from registration.features import ground_normal, levelling_rotation

    xyz = _street(15)
    tilt = rigid(Rotation_x(35.0))[:3, :3]  # about x: levelling undoes exactly this turn
    turned = xyz @ tilt.T
    n = ground_normal(turned, 1.0, 3600.0)
    np.testing.assert_allclose(n, tilt @ [0.0, 0.0, 1.0], atol=1e-9)  # towards the sensor
    np.testing.assert_allclose(levelling_rotation(n) @ tilt, np.eye(3), atol=1e-9)
    level = RegistrationConfig(level_min_tilt=0.0)
    up = prepare(xyz, level)
    tilted = prepare(turned, level)
    assert len(tilted) == len(up)  # the same voxels ...
    np.testing.assert_allclose(tilted.points, up.points @ tilt.T.astype(np.float32), atol=1e-4)
    np.testing.assert_array_equal(tilted.keypoints, up.keypoints)
    np.testing.assert_allclose(tilted.features, up.features, atol=1e-3)
    # ... which the axis-aligned grid does not give (the behaviour before, still selectable)
    old = prepare(turned)
    assert len(old) != len(up) and RegistrationConfig().level_min_tilt is None  # the default
    # a level cloud keeps its axis-aligned grid exactly when levelling is off or above its tilt
    same = prepare(xyz, RegistrationConfig(level_min_tilt=None))
    np.testing.assert_array_equal(same.points, prepare(xyz, RegistrationConfig(level_min_tilt=5.0)).points)
    # no plane holds a fifth of a blob: no levelling, the axis-aligned grid
    blob = np.random.default_rng(16).normal(0, 10, (20000, 3))
    assert ground_normal(blob, 1.0, 3600.0) is None
    np.testing.assert_array_equal(prepare(blob, level).points, prepare(blob).points)


def Rotation_x(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def test_two_workers_give_the_one_worker_answer(kitti_mini):
    # The second worker builds the query's small_gicp structures during its FPFH: the same
    # structures on the same points, so every result is bit for bit the single-thread one.
    raw = kitti_scan(kitti_mini, "00", 0) @ Rotation_x(25.0).T
    cands = [RegCloud.from_compact(prepare(kitti_scan(kitti_mini, s, f)).to_compact())
             for s, f in (("00", 4), ("01", 0))]
    one = verify_candidates(raw, cands, RegistrationConfig(), workers=1)
    for c in cands:
        c._cache.clear()
    two = verify_candidates(raw, cands, RegistrationConfig(), workers=2)
    assert one[0].refined and two[0].refined and one[0].inliers > 20
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a.transform, b.transform)
        assert (a.inliers, a.fitness, a.rmse, a.refined) == (b.inliers, b.fitness, b.rmse, b.refined)


def test_agreeing_support_sums_the_registrations_that_place_the_query_alike():
    from registration import agreeing_support, support_order
    from registration.verify import AGREE_DEG, AGREE_M

    def pose(x, yaw_deg):
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        p = np.eye(4)
        p[:2, :2] = [[c, -s], [s, c]]
        p[0, 3] = x
        return p

    inliers, fitness = [30, 20, 20, 10], [0.5, 0.5, 0.5, 0.5]  # own support 15, 10, 10, 5
    near = [pose(50, 180), pose(0, 0), pose(0.9 * AGREE_M, 0.9 * AGREE_DEG), None]
    np.testing.assert_allclose(agreeing_support(inliers, fitness, near), [15, 20, 20, 5])
    assert support_order(inliers, fitness, near)[:2] == [1, 2]  # the agreeing place, its best first
    assert support_order(inliers, fitness) == [0, 1, 2, 3]  # no poses: each on its own
    # just past either tolerance, or a flip, the two stand alone
    for other in (pose(1.1 * AGREE_M, 0), pose(0, 1.1 * AGREE_DEG), pose(0, 180)):
        assert support_order(inliers, fitness, [near[0], near[1], other, None]) == [0, 1, 2, 3]
    assert support_order([], [], []) == []


def test_given_the_candidates_poses_the_fine_step_goes_to_the_place_they_agree_on(clouds):
    """The second best candidate twice (two map entries of one place), both placing the query
    alike, and the best one alone far away: the fine step refines the first of the pair, exactly
    as when all are refined; without poses, the best."""
    from registration import support

    q, cands = clouds
    coarse = verify_candidates(q, cands, RegistrationConfig(fine_method="none"))
    own = [support(r.inliers, r.fitness) for r in coarse]
    best, second = sorted(range(len(cands)), key=lambda i: -own[i])[:2]
    assert 2 * own[second] > own[best]  # KITTI 00/4 and 00/9 from 00/0
    cands = [*cands, cands[second]]
    coarse.append(coarse[second])
    every = verify_candidates(q, cands, RegistrationConfig(fine_candidates=None))
    far = np.eye(4)
    far[0, 3] = 500.0
    # each candidate's pose in the map puts the query at the origin through its global estimate
    poses = [far if i == best else np.linalg.inv(coarse[i].transform) for i in range(len(cands))]
    chosen = verify_candidates(q, cands, RegistrationConfig(fine_order="support"), poses=poses)
    assert [r.refined for r in chosen] == [i == second for i in range(len(cands))]
    np.testing.assert_array_equal(chosen[second].transform, every[second].transform)
    alone = verify_candidates(q, cands, RegistrationConfig(fine_order="support"))
    assert [r.refined for r in alone] == [i == best for i in range(len(cands))]


def test_pose_agreement_equals_the_pairwise_reference():
    """The vectorised agreement against a loop over pairs (distance, then the angle of
    Ra^T Rb), on poses scattered about the tolerances, some missing."""
    from scipy.spatial.transform import Rotation

    from registration import pose_agreement

    rng = np.random.default_rng(0)
    seen = set()

    def angle_deg(a, b):
        return np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))

    for _ in range(60):
        base = Rotation.random(random_state=rng).as_matrix()
        poses = []
        for _ in range(rng.integers(1, 10)):
            if rng.random() < 0.15:
                poses.append(None)
                continue
            p = np.eye(4)
            p[:3, :3] = base @ Rotation.from_euler("xyz", rng.normal(0, 4, 3), degrees=True).as_matrix()
            p[:3, 3] = rng.normal(0, 1.0, 3)
            poses.append(p)
        want = np.array([[i == j or (a is not None and b is not None and np.linalg.norm(a[:3, 3] - b[:3, 3]) <= 1.0
                                     and angle_deg(a, b) <= 5.0) for j, b in enumerate(poses)]
                         for i, a in enumerate(poses)])
        assert np.array_equal(pose_agreement(poses, 1.0, 5.0), want)
        seen |= set(want[~np.eye(len(poses), dtype=bool)].tolist())
    assert seen == {True, False}  # the poses met both sides of the tolerances


def test_pose_error_is_the_translation_and_angle_between_two_poses():
    """A pose 3-4-0 m and 30 deg about z from the truth, both placed anywhere: 5 m and 30 deg;
    a pose 180 deg about x from the truth: 180 deg (the arccos clipped, not NaN)."""
    from registration import pose_error

    rng = np.random.default_rng(3)
    a = np.radians(30.0)
    delta = np.eye(4)
    delta[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    delta[:3, 3] = (3.0, 4.0, 0.0)
    for _ in range(5):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        truth = np.eye(4)
        truth[:3, :3] = q * np.sign(np.linalg.det(q))
        truth[:3, 3] = rng.normal(size=3) * 100
        metres, degrees = pose_error(truth @ delta, truth)
        assert metres == pytest.approx(5.0) and degrees == pytest.approx(30.0)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    assert pose_error(flip, np.eye(4)) == pytest.approx((0.0, 180.0))
