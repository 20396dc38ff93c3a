"""Registration of real scans for any relative rotation, its scores, determinism and errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.io import read_scan
from registration import (
    RegCloud,
    RegistrationConfig,
    RegistrationInputError,
    prepare,
    prepare_for_registration,
    register,
    verify_candidates,
)
from registration.features import compute_fpfh, estimate_normals
from tests.registration.conftest import apply, kitti_relative, kitti_scan, pose_errors, rigid

YAW180 = Rotation.from_euler("z", 180, degrees=True).as_matrix()


def test_known_so3_rotation_and_translation_is_recovered(kitti_mini):
    xyz = kitti_scan(kitti_mini, "00", 0)
    truth = rigid(Rotation.random(random_state=7).as_matrix(), (3.0, -2.0, 1.5))
    res = register(xyz, apply(truth, xyz))
    rot, trans = pose_errors(res.transform, truth)
    assert rot < 1.0 and trans < 0.1, (rot, trans, res)
    assert res.fitness > 0.9 and res.inliers >= 10


@pytest.mark.parametrize(
    "seq,rotation",
    [("00", YAW180), ("05", YAW180), ("02", Rotation.random(random_state=2).as_matrix())],
)
def test_two_real_frames_with_a_turn_give_the_ground_truth_pose(kitti_mini, seq, rotation):
    # Frames 0 and 9 are ~5-10 m apart; the source is also turned (180 degrees yaw, or a
    # random SO(3) tilt) about its sensor, as a query driving the other way would be.
    src = kitti_scan(kitti_mini, seq, 0)
    tgt = kitti_scan(kitti_mini, seq, 9)
    turn = rigid(rotation)
    truth = kitti_relative(kitti_mini, seq, 0, 9) @ np.linalg.inv(turn)
    res = register(apply(turn, src), tgt)
    rot, trans = pose_errors(res.transform, truth)
    assert rot < 1.0 and trans < 0.2, (seq, rot, trans, res)


def test_unrelated_places_score_below_revisits(kitti_mini):
    # KITTI's sequences are different places: the same-place pairs must all score above every
    # different-place pair, so one fitness threshold separates them.
    cfg = RegistrationConfig()
    clouds = {
        (s, f): prepare(kitti_scan(kitti_mini, s, f), cfg)
        for s in ("00", "03", "05")
        for f in (0, 9)
    }
    same = [register(clouds[(s, 0)], clouds[(s, 9)], cfg) for s in ("00", "03", "05")]
    other = [
        register(clouds[(a, 0)], clouds[(b, 9)], cfg)
        for a, b in (("00", "03"), ("03", "05"), ("05", "00"))
    ]
    assert min(r.fitness for r in same) > 0.6
    assert max(r.fitness for r in other) < 0.45
    assert min(r.fitness for r in same) > max(r.fitness for r in other) + 0.15
    assert min(r.inliers for r in same) > max(r.inliers for r in other)


def test_same_seed_same_result_and_verify_candidates_agrees(kitti_mini):
    src = kitti_scan(kitti_mini, "03", 0)
    tgt = prepare(kitti_scan(kitti_mini, "03", 9))
    cfg = RegistrationConfig(seed=3)
    a = register(apply(rigid(YAW180), src), tgt, cfg)
    b = register(apply(rigid(YAW180), src), tgt, cfg)
    assert np.array_equal(a.transform, b.transform)
    assert (a.fitness, a.inliers, a.rmse) == (b.fitness, b.inliers, b.rmse)
    # verify_candidates registers the other way round (candidate onto the query) and inverts.
    (v,) = verify_candidates(apply(rigid(YAW180), src), [tgt], cfg)
    rot, trans = pose_errors(v.transform, a.transform)
    assert rot < 0.5 and trans < 0.1


def test_fpfh_is_exactly_rotation_invariant(kitti_mini):
    from scipy.spatial import cKDTree as Tree

    pts = prepare(kitti_scan(kitti_mini, "01", 0)).points.astype(np.float64)
    rot = Rotation.random(random_state=11).as_matrix()
    feats = []
    for p in (pts, pts @ rot.T):
        tree = Tree(p)
        pairs = tree.query_pairs(3.0, output_type="ndarray")
        normals, _, _ = estimate_normals(p, pairs, 2.0)
        feats.append(compute_fpfh(p, normals, tree, 3.0, pairs=pairs))
    assert np.abs(feats[0] - feats[1]).max() < 1e-3


def test_compact_form_is_small_and_registers_the_same(kitti_mini, tmp_path):
    src = prepare(kitti_scan(kitti_mini, "05", 0))
    tgt = prepare(kitti_scan(kitti_mini, "05", 9))
    arrays = tgt.to_compact()
    assert sum(a.nbytes for a in arrays.values()) < 100_000
    np.savez(tmp_path / "entry.npz", **arrays)
    with np.load(tmp_path / "entry.npz", mmap_mode="r") as z:
        back = RegCloud.from_compact({k: z[k] for k in z.files})
    assert np.abs(back.points - tgt.points).max() <= 0.006
    for backend, max_trans in (("small_gicp", 0.005), ("rpr", 0.05)):
        # small_gicp recomputes covariances from the points (moved <= 5 mm); the default GICP
        # takes them from the int8 normals (~0.5 degree steps), which weigh a plane's residual
        # 1000x: measured 1-2.3 cm on three KITTI pairs, a tenth of the pose-error target.
        cfg = RegistrationConfig(fine_backend=backend)
        full = register(src, RegCloud(tgt.points, tgt.normals, tgt.keypoints, tgt.features, tgt.voxel), cfg)
        compact = register(src, RegCloud.from_compact(arrays), cfg)
        rot, trans = pose_errors(compact.transform, full.transform)
        assert rot < 0.1 and trans < max_trans, backend
        assert abs(compact.fitness - full.fitness) < 0.02


def test_livox_revisits_are_recovered(livox):
    # Another sensor (Livox Avia, 70 degree field of view, 3-7k points, a 15 x 15 m area):
    # keyframes that revisit a place >= 30 keyframes later, the query turned 180 degrees.
    # The poses are SLAM estimates (a few decimetres), hence the looser bound.
    poses = np.loadtxt(livox / "poses.txt").reshape(-1, 3, 4)
    cfg = RegistrationConfig(voxel=0.4, max_range=None)

    def pose(i):
        m = np.eye(4)
        m[:3] = poses[i]
        return m

    good = 0
    pairs = [(65, 98), (115, 149), (112, 161), (187, 232)]
    for old, new in pairs:
        q = read_scan(livox / "scans" / f"{new:06d}.pcd", "pcd")
        m = read_scan(livox / "scans" / f"{old:06d}.pcd", "pcd")
        truth = np.linalg.inv(pose(old)) @ pose(new) @ np.linalg.inv(rigid(YAW180))
        res = register(apply(rigid(YAW180), q), m, cfg)
        rot, trans = pose_errors(res.transform, truth)
        good += rot < 2.0 and trans < 0.5
    assert good >= 3, good


def _few_points() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(5, 3)) * 10


@pytest.mark.parametrize(
    "bad,match",
    [
        (_few_points(), "at least"),
        (np.array([[1.0, 2.0, np.nan]] * 50 + [[3.0, 1.0, 0.0]] * 50), "NaN"),
        (np.zeros((100, 2)), "shape"),
        (np.zeros((0, 3)), "at least"),
    ],
)
def test_bad_input_raises_a_value_error(bad, match):
    good = np.random.default_rng(1).uniform(-20, 20, size=(5000, 3))
    with pytest.raises(RegistrationInputError, match=match) as err:
        register(bad, good)
    assert isinstance(err.value, ValueError)
    assert err.value.code == "registration_input"
    with pytest.raises(RegistrationInputError):
        prepare_for_registration(bad, 1.0)


def test_random_clouds_do_not_crash_and_score_low():
    # Structureless noise: the estimator must answer (low scores), not raise.
    rng = np.random.default_rng(2)
    a = rng.uniform(-30, 30, size=(20000, 3))
    b = rng.uniform(-30, 30, size=(20000, 3))
    res = register(a, b)
    assert res.transform.shape == (4, 4) and np.isfinite(res.transform).all()
    assert res.inliers < 10
    tree = cKDTree(b)
    assert tree.n == len(b)
