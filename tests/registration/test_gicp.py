"""registration/gicp.py: the compiled GICP against small_gicp, its search against a k-d tree,
its small linear-algebra pieces against numpy / scipy, and its edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from registration import RegCloud, RegistrationConfig, RegistrationInputError, prepare
from registration import gicp as G
from registration.fine_align import fine_align
from registration.verify import _global
from tests.registration.conftest import kitti_relative, kitti_scan, pose_errors, rigid


def _cloud(points: np.ndarray, normals: np.ndarray) -> RegCloud:
    return RegCloud(points.astype(np.float32), normals.astype(np.float32),
                    np.arange(0, dtype=np.int32), np.zeros((0, 33), np.float32), 1.0)


def _box_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points on a floor and three walls of a 30 m room (normals known), 1 m apart at most."""
    pts, nrm = [], []
    for axis, offset in ((2, -2.0), (0, -15.0), (1, 15.0), (0, 12.0)):
        p = rng.uniform(-15, 15, size=(1500, 3))
        p[:, 2] = rng.uniform(-2, 6, size=1500) if axis != 2 else p[:, 2]
        p[:, axis] = offset + rng.normal(0, 0.01, 1500)
        n = np.zeros((1500, 3))
        n[:, axis] = 1.0
        pts.append(p)
        nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


def test_nearest_equals_kdtree_within_bound():
    # The two-ring cell search is exact: the same neighbour as a k-d tree wherever one is
    # within the bound, none elsewhere (queries off the grid included).
    rng = np.random.default_rng(3)
    cloud = _cloud(rng.uniform(-20, 20, size=(3000, 3)) * [1, 1, 0.2], np.tile([0.0, 0.0, 1.0], (3000, 1)))
    tgt = cloud.points.astype(np.float64)
    bound = 2.0
    pts, _, order, start, lo, cell, dims = G._target_grid(cloud, bound)
    queries = rng.uniform(-30, 30, size=(4000, 3)) * [1, 1, 0.3]
    d_ref, i_ref = cKDTree(tgt).query(queries, distance_upper_bound=bound)
    lo3, hi3 = np.empty(3, np.int64), np.empty(3, np.int64)
    for q, dr, ir in zip(queries, d_ref, i_ref, strict=True):
        j = G._nearest(pts, start, lo, cell, dims, q[0], q[1], q[2], bound * bound, lo3, hi3)
        if np.isfinite(dr):
            assert j >= 0 and np.linalg.norm(pts[j] - q) == pytest.approx(dr, abs=1e-9)
            assert order[j] == ir or np.linalg.norm(tgt[order[j]] - q) == pytest.approx(dr)
        else:
            assert j == -1


def test_solve_damped_and_se3_exp_equal_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    h = a @ a.T + 0.1 * np.eye(6)
    g = rng.normal(size=6)
    out = np.zeros(6)
    assert G._solve_damped(h, g, 1e-2, out)
    np.testing.assert_allclose(out, np.linalg.solve(h + 1e-2 * np.diag(np.diag(h)), -g), rtol=1e-10)
    assert not G._solve_damped(-np.eye(6), g, 0.0, out)  # not positive definite: refused
    for delta in (rng.normal(size=6), np.r_[1e-12, 0, 0, 0.3, -0.2, 0.1], np.r_[2.5, -1.0, 0.3, 1, 2, 3]):
        twist = np.zeros((4, 4))
        w = delta[:3]
        twist[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
        twist[:3, 3] = delta[3:]
        np.testing.assert_allclose(G.se3_exp(delta), scipy.linalg.expm(twist), atol=1e-10)


def test_recovers_a_known_motion_from_a_rough_start():
    rng = np.random.default_rng(1)
    pts, nrm = _box_scene(rng)
    truth = rigid(Rotation.from_euler("zyx", [2.0, 0.5, -0.7], degrees=True).as_matrix(), (0.4, -0.3, 0.1))
    src = _cloud(pts, nrm)
    tgt = _cloud(pts @ truth[:3, :3].T + truth[:3, 3], nrm @ truth[:3, :3].T)
    res = G.gicp(src, tgt, np.eye(4), max_correspondence_distance=2.0)
    rot, trans = pose_errors(res.transform, truth)
    assert res.converged and rot < 0.02 and trans < 0.01
    assert res.correspondences > 0.9 * len(pts)
    # the target's grid is cached on it: a second call reads it, same answer
    again = G.gicp(src, tgt, np.eye(4), max_correspondence_distance=2.0)
    np.testing.assert_array_equal(again.transform, res.transform)


def test_no_correspondence_keeps_init_and_bad_bound_is_refused():
    rng = np.random.default_rng(2)
    pts, nrm = _box_scene(rng)
    src, tgt = _cloud(pts, nrm), _cloud(pts + [500.0, 0, 0], nrm)
    init = rigid(np.eye(3), (1.0, 2.0, 3.0))
    res = G.gicp(src, tgt, init, max_correspondence_distance=2.0)
    assert not res.converged and res.iterations == 0 and res.correspondences == 0
    np.testing.assert_array_equal(res.transform, init)
    with pytest.raises(ValueError, match="positive"):
        G.gicp(src, tgt, init, max_correspondence_distance=0.0)
    with pytest.raises(ValueError, match="backend"):
        fine_align(src, tgt, init, backend="open3d")
    with pytest.raises(RegistrationInputError, match="fine_backend"):
        RegistrationConfig(fine_backend="open3d")


def test_a_target_too_wide_for_a_grid_falls_back_to_small_gicp(monkeypatch):
    rng = np.random.default_rng(4)
    pts, nrm = _box_scene(rng)
    src, tgt = _cloud(pts, nrm), _cloud(pts, nrm)
    monkeypatch.setattr(G, "_MAX_CELLS", 1)
    assert G.gicp(src, tgt, np.eye(4), max_correspondence_distance=2.0) is None
    res = fine_align(src, tgt, np.eye(4), max_correspondence_distance=2.0)  # small_gicp's answer
    assert pose_errors(res.transform, np.eye(4))[1] < 0.01


@pytest.mark.parametrize("seq", ["00", "02", "05"])
def test_kitti_pairs_as_accurate_as_small_gicp(kitti_mini, seq):
    # From the same global estimate, both backends land within a few cm of each other and of
    # the ground truth, under a 180-degree turn of the source too.
    cfg = RegistrationConfig()
    for a, b in ((0, 5), (3, 9)):
        turn = rigid(Rotation.from_euler("z", 180, degrees=True).as_matrix())
        truth = kitti_relative(kitti_mini, seq, a, b) @ np.linalg.inv(turn)
        src = RegCloud.from_compact(prepare(kitti_scan(kitti_mini, seq, a) @ turn[:3, :3].T, cfg).to_compact())
        tgt = prepare(kitti_scan(kitti_mini, seq, b), cfg)
        glob, _ = _global(src, tgt, cfg)
        ours = fine_align(src, tgt, glob.transform, max_correspondence_distance=2.0)
        ref = fine_align(src, tgt, glob.transform, max_correspondence_distance=2.0, backend="small_gicp")
        e_ours, e_ref = pose_errors(ours.transform, truth), pose_errors(ref.transform, truth)
        assert e_ours[0] < 0.5 and e_ours[1] < 0.2, (seq, a, b, e_ours)
        assert e_ours[1] < e_ref[1] + 0.05 and e_ours[0] < e_ref[0] + 0.25, (e_ours, e_ref)
        between = pose_errors(ours.transform, ref.transform)
        assert between[0] < 0.3 and between[1] < 0.2
