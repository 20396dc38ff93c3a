"""Verified answers: stored clouds, registration re-ranking, 6-DoF poses, status, calibration."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from index.build import add_to_index, build_index, remove_from_index
from index.calibrate import calibrate
from index.errors import IndexError_
from index.manifest import verify_checksums
from index.sources import read_map
from index.store import MapIndex
from index.verification import (
    fit_logistic,
    prepare_query,
    record_pose,
    threshold_for_precision,
    verify,
)
from model.io import read_scan
from tests.index.helpers import SHARED_DATA, HistogramEncoder, random_rotation

KITTI_00 = SHARED_DATA / "kitti-mini" / "sequences" / "00"
LIVOX = SHARED_DATA / "real" / "livox-hku1"


def _need(path):
    if not path.is_dir():
        pytest.skip(f"real LiDAR data not found at {path} (the project's ../shared/data)")


@pytest.fixture(scope="module")
def kitti_even(tmp_path_factory):
    """KITTI 00 frames 0, 2, 4, 6, 8 as a map (odd frames removed), and all frames' items."""
    _need(KITTI_00)
    out = tmp_path_factory.mktemp("verify") / "idx"
    build_index(KITTI_00, out, HistogramEncoder(), progress=False, workers=0)
    remove_from_index(out, [1, 3, 5, 7, 9])
    return out, read_map(KITTI_00)[1]


def _pose_error(estimate, truth):
    d = np.linalg.inv(truth) @ estimate
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)


def _turned(points, rot):
    return points @ rot.T, np.linalg.inv(np.block([[rot, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))


@pytest.mark.parametrize("rotation", ["none", "yaw180", "so3"])
def test_an_unmapped_frame_gets_its_6dof_pose_at_any_rotation(kitti_even, rotation):
    idx_dir, items = kitti_even
    rot = {"none": np.eye(3), "yaw180": np.diag([-1.0, -1.0, 1.0]),
           "so3": random_rotation(np.random.default_rng(5))}[rotation]
    points, undo = _turned(read_scan(items[5].path, "kitti")[:, :3], rot)
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        verdict = verify(mi, points, [0, 8, 2, 6, 4])  # the descriptor order need not be right
        truth = record_pose(read_map_record(items[5])) @ undo
    best = verdict.best
    assert best.id in (4, 6) and verdict.status == "matched" and best.metric
    metres, degrees = _pose_error(best.pose, truth)
    assert metres < 0.2 and degrees < 1.0, (metres, degrees)
    # a matched answer lists the entries nearest the verified pose first
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        recs = {r.id: r for r in mi.metadata([c.id for c in verdict.candidates])}
    dist = [np.linalg.norm(np.array([recs[c.id].x, recs[c.id].y, recs[c.id].z]) - best.pose[:3, 3])
            for c in verdict.candidates]
    assert dist == sorted(dist) and verdict.candidates[0].id in (4, 6)


def _candidate(cid, inliers, pose_x):
    from index.verification import VerifiedCandidate

    pose = np.eye(4)
    pose[0, 3] = pose_x
    return VerifiedCandidate(id=cid, rank_before=cid, transform=np.eye(4), pose=pose, fitness=0.5,
                             inliers=inliers, rmse=0.3, confidence=0.0, metric=True, time_ms=1.0,
                             correspondences=100, offset_m=1.0)


def _record(cid, x):
    from index.records import SubmapRecord

    return SubmapRecord(id=cid, source="s", run="r", timestamp=cid, x=x, y=0.0, z=0.0, qw=None, qx=None, qy=None,
                        qz=None, yaw=None)


@pytest.mark.parametrize("inliers", [40, 8, 4])
def test_the_entry_nearest_the_verified_pose_comes_first(inliers):
    """The best registration (entry 0, 7 m behind the query) places the query at x = 7; entry 1
    sits at x = 6.5 with fewer inliers: entry 1 first, the pose still entry 0's, matched (40) or
    not (8). Below the fine step's 5 inliers the pose orders nothing: the score's order stands."""
    from index.verification import LEGACY_DEFAULT_CALIBRATION, rescore

    records = {0: _record(0, 0.0), 1: _record(1, 6.5), 2: _record(2, 30.0)}
    cands = [_candidate(0, inliers, 7.0), _candidate(1, inliers // 2, 7.1), _candidate(2, 1, 7.0)]
    verdict = rescore(cands, records, LEGACY_DEFAULT_CALIBRATION)
    assert verdict.best.id == 0 and verdict.best.pose[0, 3] == 7.0
    assert verdict.status == ("matched" if inliers == 40 else "unknown")
    assert [c.id for c in verdict.candidates] == ([1, 0, 2] if inliers >= 5 else [0, 1, 2])


def test_a_trusted_pose_brings_the_maps_entry_nearest_it_first(kitti_even):
    """Frame 5 queried with candidates 0, 8 and 2 only: its pose, verified through one of them,
    lies nearest entry 4 or 6, which the map holds and the search did not propose; that entry is
    registered and answered first (rank_before -1). Without the map's poses nearby nothing is added."""
    idx_dir, items = kitti_even
    points = read_scan(items[5].path, "kitti")[:, :3]
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        verdict = verify(mi, points, [0, 8, 2])
        truth = record_pose(read_map_record(items[5]))
        assert verdict.status in ("matched", "ambiguous")
        first = verdict.candidates[0]
        assert first.id in (4, 6) and first.rank_before == -1 and first.inliers > 10
        assert {c.id for c in verdict.candidates} == {0, 8, 2, first.id}
        metres, degrees = _pose_error(verdict.best.pose, truth)
        assert metres < 0.2 and degrees < 1.0
        near = mi.within(verdict.best.pose[:3, 3], 10.0)
        assert near[0][1].id == first.id and [d for d, _ in near] == sorted(d for d, _ in near)
        assert mi.within((1e6, 1e6, 0.0), 10.0) == []


def test_an_entry_added_at_the_pose_is_listed_but_does_not_vouch_for_it():
    """Entry 0 (the search's best, 8 inliers: unknown) puts the query at x = 7; entry 5, added
    there, registers with 60 inliers. It is listed first, with its own confidence, but the status,
    confidence and pose stay entry 0's: picked for agreeing with the pose, it cannot confirm it."""
    from dataclasses import replace

    from index.verification import LEGACY_DEFAULT_CALIBRATION, rescore

    records = {0: _record(0, 0.0), 1: _record(1, 30.0), 5: _record(5, 7.2)}
    searched = [_candidate(0, 8, 7.0), _candidate(1, 2, 7.0)]
    added = replace(_candidate(5, 60, 7.0), rank_before=-1)
    alone = rescore(searched, records, LEGACY_DEFAULT_CALIBRATION)
    verdict = rescore([*searched, added], records, LEGACY_DEFAULT_CALIBRATION)
    assert (verdict.status, verdict.confidence, verdict.best.id) == (alone.status, alone.confidence, 0)
    assert verdict.status == "unknown" and [c.id for c in verdict.candidates] == [5, 0, 1]
    assert verdict.candidates[0].confidence > 0.9  # its own check is scored as any candidate's


def read_map_record(item):
    from index.build import _record

    return _record(0, item)


def test_a_query_prepared_beforehand_gives_the_same_verdict(kitti_even):
    # The service computes the query's features beside the encoder (prepare_query): the verdict
    # must be the one verify reaches from the raw points, and a scan too small to register is
    # unknown either way.
    idx_dir, items = kitti_even
    points = read_scan(items[5].path, "kitti")[:, :3]
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        direct = verify(mi, points, [0, 8, 2, 6, 4])
        prepared = prepare_query(points)
        assert prepared.cloud is not None and prepared.ms > 0
        later = verify(mi, prepared, [0, 8, 2, 6, 4])
        assert later.status == direct.status and later.confidence == direct.confidence
        assert [c.id for c in later.candidates] == [c.id for c in direct.candidates]
        assert [c.inliers for c in later.candidates] == [c.inliers for c in direct.candidates]
        np.testing.assert_array_equal(later.best.pose, direct.best.pose)
        tiny = prepare_query(points[:5])
        assert tiny.cloud is None
        assert verify(mi, tiny, [0, 2]).status == "unknown" == verify(mi, points[:5], [0, 2]).status


def test_more_candidates_are_registered_only_for_an_unknown_verdict(kitti_even):
    idx_dir, items = kitti_even
    points = read_scan(items[5].path, "kitti")[:, :3]
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        # the first candidates settle it: the next ones are not registered
        settled = verify(mi, points, [4, 6], more_ids=[0, 2])
        assert settled.status == "matched" and {c.id for c in settled.candidates} <= {4, 6, 8}
        # nothing to go on in the first list (an unrelated place's id absent, -1 padding): the next
        # ones are registered, ranked after it, and decide
        deeper = verify(mi, points, [-1], more_ids=[4, 6])
        assert deeper.status == "matched" and deeper.best.id in (4, 6)
        assert sorted(c.rank_before for c in deeper.candidates if c.rank_before >= 0)[:2] == [1, 2]


def test_a_place_the_map_lacks_is_unknown(kitti_even):
    _need(SHARED_DATA / "kitti-mini" / "sequences" / "01")
    idx_dir, _ = kitti_even
    other = read_scan(SHARED_DATA / "kitti-mini" / "sequences" / "01" / "velodyne" / "000005.bin", "kitti")
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        verdict = verify(mi, other[:, :3], [0, 2, 4, 6, 8])
    assert verdict.status == "unknown" and verdict.confidence < 0.9


def test_clouds_are_checksummed_compact_and_survive_add_and_remove(kitti_even, tmp_path):
    idx_dir, _ = kitti_even
    manifest = json.loads((idx_dir / "manifest.json").read_text())
    assert any(name.startswith("clouds.") for name in manifest["files"])
    assert not verify_checksums(idx_dir, manifest)
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        assert mi.has_clouds and mi.cloud(1) is None and mi.cloud(2) is not None
        sizes = [sum(a.nbytes for a in mi.cloud(i).arrays.values()) for i in mi.ids()]
    assert max(sizes) < 100_000, sizes
    import shutil

    copy = tmp_path / "idx"
    shutil.copytree(idx_dir, copy)
    (copy / "clouds.points_i16.npy").write_bytes(b"broken")  # checksums catch a changed cloud file
    assert verify_checksums(copy, manifest)


def test_benchmark_form_entries_are_verified_up_to_scale(small_map, tmp_path):
    map_dir, _ = small_map
    build_index(map_dir, tmp_path / "idx", HistogramEncoder(), progress=False, workers=0)
    with MapIndex.open(tmp_path / "idx", expected_spec=None) as mi:
        stored = mi.cloud(0)
        assert stored is not None and not stored.metric and stored.unit > 1
        query = np.asarray(read_scan(mi.get(0).source, "oxford")) * stored.unit
        verdict = verify(mi, query, [0, 1])
    assert verdict.candidates[0].id == 0 and verdict.candidates[0].pose is None  # no metric pose


def test_add_keeps_the_stored_clouds(kitti_even, tmp_path):
    idx_dir, _ = kitti_even
    import shutil

    copy = tmp_path / "idx"
    shutil.copytree(idx_dir, copy)
    _need(SHARED_DATA / "kitti-mini" / "sequences" / "01")
    add_to_index(copy, SHARED_DATA / "kitti-mini" / "sequences" / "01", HistogramEncoder(), progress=False, workers=0)
    with MapIndex.open(copy, expected_spec=None) as mi:
        assert len(mi) == 15 and all(mi.cloud(i) is not None for i in mi.ids())


def test_threshold_and_logistic_fit():
    scores = np.array([50, 40, 30, 20, 12, 11, 10, 3, 2, 1], float)
    correct = np.array([1, 1, 1, 1, 1, 0, 1, 0, 0, 0], bool)
    assert threshold_for_precision(scores, correct, 1.0) == 12
    assert threshold_for_precision(scores, correct, 0.85) == 10
    assert threshold_for_precision(scores, ~correct, 0.99) is None
    a, b = fit_logistic(scores, correct)
    assert a > 0 and 1 / (1 + np.exp(-(a * 40 + b))) > 0.9 > 1 / (1 + np.exp(-(a * 2 + b)))


def _livox_map(tmp_path, n=140):
    _need(LIVOX)
    tmp_path.mkdir(parents=True, exist_ok=True)
    poses = np.loadtxt(LIVOX / "poses.txt").reshape(-1, 3, 4)[:n]
    with open(tmp_path / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "x", "y", "z", "qw", "qx", "qy", "qz", "timestamp"])
        from index.records import quaternion_from_matrix

        for i, p in enumerate(poses):
            w.writerow([str(LIVOX / "scans" / f"{i:06d}.pcd"), *p[:, 3], *quaternion_from_matrix(p[:, :3]), i])
    return tmp_path


def test_calibrate_on_real_revisits_stores_a_threshold(tmp_path):
    map_dir = _livox_map(tmp_path / "map")
    build_index(map_dir, tmp_path / "idx", HistogramEncoder(), progress=False, workers=2)
    summary = calibrate(tmp_path / "idx", max_queries=40, gap=30, k=5, progress=False)
    cal = json.loads((tmp_path / "idx" / "manifest.json").read_text())["calibration"]
    assert cal["calibrated"] and 0 < cal["threshold"] <= 1 and cal == summary["calibration"]
    assert summary["queries"] >= 30
    assert summary["precision_matched"] is None or summary["precision_matched"] >= 0.9
    with MapIndex.open(tmp_path / "idx", expected_spec=None) as mi:  # checksums still hold
        assert mi.manifest["calibration"]["samples"] == summary["queries"]
        assert mi.info()["calibration"] == {"calibrated": True, "current": True, "fit_count": mi.info()["count"]}


def test_calibrate_refuses_an_index_without_clouds(small_map, tmp_path):
    map_dir, _ = small_map
    build_index(map_dir, tmp_path / "idx", HistogramEncoder(), progress=False, workers=0)
    for f in (tmp_path / "idx").glob("clouds.*"):
        f.unlink()
    manifest = json.loads((tmp_path / "idx" / "manifest.json").read_text())
    manifest["files"] = {k: v for k, v in manifest["files"].items() if not k.startswith("clouds.")}
    (tmp_path / "idx" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(IndexError_, match="no registration clouds"):
        calibrate(tmp_path / "idx", progress=False)


def test_an_uncalibrated_map_ranks_by_inliers_times_fitness_a_calibrated_one_by_confidence():
    """Entry 0: 40 inliers explaining a fifth of the scan (a flip on a symmetric street, support
    8); entry 1: 25 inliers explaining 80% (support 20). Uncalibrated, entry 1 is the answer and
    both clear the inlier bar, 30 m apart: ambiguous. A one-feature inlier calibration that was
    fitted (``calibrated``) keeps ordering by its confidence: entry 0 first."""
    from dataclasses import replace

    from index.verification import LEGACY_DEFAULT_CALIBRATION, rescore
    from registration import support

    assert support(40, 0.2) == 8.0 and support(25, 0.8) == 20.0
    records = {0: _record(0, 0.0), 1: _record(1, 30.0)}
    cands = [replace(_candidate(0, 40, 0.0), fitness=0.2), replace(_candidate(1, 25, 30.0), fitness=0.8)]
    verdict = rescore(cands, records, LEGACY_DEFAULT_CALIBRATION)
    assert verdict.best.id == 1 and verdict.status == "ambiguous"
    fitted = {**LEGACY_DEFAULT_CALIBRATION, "calibrated": True}
    assert rescore(cands, records, fitted).best.id == 0
    # the answer first by support is judged on its own inliers: 12 (below the bar of 15) is unknown,
    # though a candidate behind it has 40
    cands[1] = replace(cands[1], inliers=12, fitness=0.9)
    records[1] = _record(1, 0.5)
    verdict = rescore(cands, records, LEGACY_DEFAULT_CALIBRATION)
    assert verdict.best.id == 1 and verdict.status == "unknown"


def test_ambiguity_is_found_behind_a_candidate_that_is_not_confident():
    """The others need not come in order of confidence: a confident candidate placing the query
    40 m away, listed behind one that is not, still makes the answer ambiguous."""
    from index.verification import decide

    records = {0: _record(0, 0.0), 1: _record(1, 2.0), 2: _record(2, 40.0)}
    listed = [replace_conf(_candidate(0, 40, 0.0), 0.99), replace_conf(_candidate(1, 3, 0.0), 0.1),
              replace_conf(_candidate(2, 30, 40.0), 0.95)]
    assert decide(listed, records_by_id=records, threshold=0.9) == ("ambiguous", 0.99)
    assert decide(listed[:2], records_by_id=records, threshold=0.9) == ("matched", 0.99)


def test_confident_entries_apart_that_place_the_query_alike_are_not_ambiguous():
    """Entries 30 m apart along a street both register the query confidently: at the same pose
    (within 2 m / 10 deg) the answer is ``matched``; 3 m or 15 deg apart, ``ambiguous``. Without
    metric poses the entries' positions decide, as before."""
    from dataclasses import replace

    from index.verification import decide
    from model.rotation import yaw_matrix

    records = {0: _record(0, 0.0), 1: _record(1, 30.0)}
    first = replace_conf(_candidate(0, 40, 10.0), 0.99)
    turned = np.eye(4)
    turned[:3, :3] = yaw_matrix(np.radians(15.0))
    turned[0, 3] = 10.0
    for pose_x, pose, want in ((11.5, None, "matched"), (13.0, None, "ambiguous"), (10.0, turned, "ambiguous")):
        other = replace_conf(_candidate(1, 35, pose_x), 0.95)
        if pose is not None:
            other = replace(other, pose=pose)
        assert decide([first, other], records_by_id=records, threshold=0.9) == (want, 0.99), (pose_x, want)
    no_pose = [replace(first, pose=None), replace(replace_conf(_candidate(1, 35, 10.0), 0.95), pose=None)]
    assert decide(no_pose, records_by_id=records, threshold=0.9) == ("ambiguous", 0.99)
    records[1] = _record(1, 8.0)
    assert decide(no_pose, records_by_id=records, threshold=0.9) == ("matched", 0.99)


def replace_conf(candidate, confidence):
    from dataclasses import replace

    return replace(candidate, confidence=confidence)


def test_an_uncalibrated_map_refines_its_first_by_support_a_calibrated_one_its_most_inliers(kitti_even, monkeypatch):
    """The fine step goes to the candidate the map's order will put first: by support where
    the map was never calibrated (``fine_order="support"``), by global inliers where it was."""
    import index.verification as verification
    from index.verification import LEGACY_DEFAULT_CALIBRATION

    orders: list[str] = []
    real = verification.verify_candidates

    def spy(query, clouds, cfg, **kw):
        orders.append(cfg.fine_order)
        return real(query, clouds, cfg, **kw)

    monkeypatch.setattr(verification, "verify_candidates", spy)
    idx_dir, items = kitti_even
    points = read_scan(items[5].path, "kitti")[:, :3]
    with MapIndex.open(idx_dir, expected_spec=None) as mi:
        plain = verify(mi, points, [4, 6, 2])
        assert set(orders) == {"support"} and plain.best.id in (4, 6)
        orders.clear()
        fitted = verify(mi, points, [4, 6, 2], calibration={**LEGACY_DEFAULT_CALIBRATION, "calibrated": True})
        assert set(orders) == {"inliers"} and fitted.best.id in (4, 6)


@pytest.mark.parametrize(("verify_k", "requested", "default", "want"), [
    (10, None, 25, 25), (25, None, 25, 0), (30, None, 25, 0),  # a default no deeper than verify_k: off
    (10, 0, 25, 0), (10, 40, 25, 40), (4, None, 0, 0)])
def test_the_deeper_pass_depth_is_the_request_or_a_default_that_reaches_further(verify_k, requested, default, want):
    from index.verification import more_depth

    assert more_depth(verify_k, requested, default) == want


def test_a_requested_deeper_pass_that_is_not_deeper_is_refused():
    from index.verification import more_depth

    with pytest.raises(IndexError_, match=r"verify_more_k must be 0 \(off\) or above verify_k \(10\), got 10"):
        more_depth(10, 10, 25)


def test_an_uncalibrated_map_answers_the_place_its_candidates_agree_on():
    """The demo's one miss: entry 0 (support 13.5) registers the query alone, turned 180 deg;
    entries 1-3 (support 12.1, 6.9, 2.2) place it within 1 m and 4 deg of one another. Their
    place wins, led by its best registration (entry 1); the pose is entry 1's. A calibrated map
    keeps its confidence order."""
    from dataclasses import replace

    from index.verification import LEGACY_DEFAULT_CALIBRATION, rescore
    from model.rotation import yaw_matrix

    def pose(x, y, yaw_deg):
        p = np.eye(4)
        p[:3, :3] = yaw_matrix(np.radians(yaw_deg))
        p[:2, 3] = x, y
        return p

    cands = [replace(_candidate(0, 24, 0.0), fitness=0.561, pose=pose(208.2, 177.7, -0.5)),
             replace(_candidate(1, 16, 0.0), fitness=0.758, pose=pose(214.7, 181.2, 179.2)),
             replace(_candidate(2, 12, 0.0), fitness=0.578, pose=pose(214.9, 181.5, 178.7)),
             replace(_candidate(3, 8, 0.0), fitness=0.281, pose=pose(215.6, 181.8, -176.7))]
    records = {0: _record(0, 208.6), 1: _record(1, 215.7), 2: _record(2, 210.6), 3: _record(3, 209.7)}
    verdict = rescore(cands, records, LEGACY_DEFAULT_CALIBRATION)
    assert verdict.best.id == 1
    np.testing.assert_array_equal(verdict.best.pose, cands[1].pose)
    # alone (the others turned away from one another), entry 0 leads again
    apart = [cands[0]] + [replace(c, pose=pose(214.7 + 10 * n, 181.2, 179.2)) for n, c in enumerate(cands[1:])]
    assert rescore(apart, records, LEGACY_DEFAULT_CALIBRATION).best.id == 0
    assert rescore(cands, records, {**LEGACY_DEFAULT_CALIBRATION, "calibrated": True}).best.id == 0
