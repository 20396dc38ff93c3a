"""The revisit protocol and the verified evaluation, on a tiny synthetic sequence.

The toy world is a street of seeded boxes over a ground plane; a scan is every surface point
within 25 m of the sensor, in the sensor's frame (no occlusion), so two scans of one place
share their points and register well. ``run00`` drives out and back (its way back revisits its
way out facing the other way), ``run01`` drives out once.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.layout import write_json, write_scan_poses
from model.io import write_kitti
from training.evaluate import Method
from training.revisit import (
    RotationSetting,
    Scan,
    candidate_sets,
    evaluate_revisits,
    load_scans,
    pose_matrix,
    precision_recall,
    revisit_data,
    revisit_truth,
    rotated_scan,
    rotation_of,
    score_revisits,
)

SPACING = 4.0  # metres between scans
RANGE = 25.0


def _world(rng: np.random.Generator) -> np.ndarray:
    parts = []
    gx, gy = np.meshgrid(np.arange(-30, 95, 1.0), np.arange(-30, 30, 1.0))
    parts.append(np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)] + rng.normal(0, 0.01, (gx.size, 3)))
    for _ in range(45):
        c = np.array([rng.uniform(-25, 90), rng.choice([-1, 1]) * rng.uniform(5, 20)])
        size = rng.uniform([1, 1, 1], [5, 5, 7])
        n = int(size[:2].sum() * size[2] * 6)
        face = rng.integers(0, 4, n)
        u, h = rng.uniform(0, 1, n), rng.uniform(0, size[2], n)
        x = np.where(face < 2, (u - 0.5) * size[0], np.where(face == 2, -0.5, 0.5) * size[0])
        y = np.where(face >= 2, (u - 0.5) * size[1], np.where(face == 0, -0.5, 0.5) * size[1])
        parts.append(np.c_[x + c[0], y + c[1], h])
    return np.concatenate(parts)


def _scan(world: np.ndarray, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    local = local[np.linalg.norm(local, axis=1) < RANGE]
    return local + rng.normal(0, 0.01, local.shape)


def _drive(xs, yaw, t0):
    return [(t0 + int(k * 1e6), float(x), 0.0, 1.7, yaw) for k, x in enumerate(xs)]


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """A two-run dataset folder; run00 out and back, run01 out; a held-out region at x = 56."""
    rng = np.random.default_rng(0)
    world = _world(rng)
    root = tmp_path_factory.mktemp("toy")
    out = np.arange(0, 61, SPACING)
    runs = {"run00": _drive(out, 0.0, 0) + _drive(out[::-1] + 1.0, math.pi, int(len(out) * 1e6)),
            "run01": _drive(out + 1.0, 0.0, 10**9)}
    for run, rows in runs.items():
        (root / run / "velodyne").mkdir(parents=True)
        for ts, x, y, z, yaw in rows:
            write_kitti(root / run / "velodyne" / f"{ts}.bin", _scan(world, pose_matrix(x, y, z, yaw), rng))
        write_scan_poses(root / run / "scan_poses.csv", rows)
    write_json(root / "dataset.json", {"sensor": "toy64", "test_regions": [
        {"northing": 0.0, "easting": 56.0, "half_width": 6.0}]})
    return root


def _histogram_method() -> Method:
    """Rotation-invariant and cheap: the histogram of the prepared points' radii."""

    def embed(clouds):
        r = np.linalg.norm(clouds - clouds.mean(axis=1, keepdims=True), axis=2)
        h = np.stack([np.histogram(x, bins=64, range=(0, 1))[0] for x in r]).astype(float)
        return h / np.linalg.norm(h, axis=1, keepdims=True)

    return Method("hist", embed)


def _scans(positions, headings=None, runs=None, times=None, profiles=None, frames=None) -> list[Scan]:
    n = len(positions)
    headings = headings if headings is not None else [0.0] * n
    return [Scan(f"r/{i}", (runs or ["a"] * n)[i], float((times or list(range(n)))[i]),
                 pose_matrix(*positions[i], 0.0, headings[i]), None, "kitti", (profiles or ["p"] * n)[i],
                 (frames or ["f"] * n)[i]) for i in range(n)]


def test_candidates_respect_the_gap_the_frame_and_the_sensor():
    scans = _scans([(0, 0, 0)] * 6, runs=["a", "a", "a", "b", "c", "a"], times=[0, 10, 40, 5, 5, 41],
                   profiles=["p", "p", "p", "p", "p", "q"], frames=["f", "f", "f", "f", "g", "f"])
    within = candidate_sets(scans, gap=30, modes=["within"])
    assert within[2].tolist() == [0, 1] and within[1].tolist() == [] and within[5].tolist() == []
    across = candidate_sets(scans, gap=30, modes=["across"])
    assert across[0].tolist() == [3]  # run c lies in another frame, scan 5 is another sensor
    both = candidate_sets(scans, gap=30, cross_sensor=True)
    assert both[5].tolist() == [0, 1, 3]


def test_truth_flags_opposite_revisits_only_when_every_match_faces_away():
    scans = _scans([(0, 0, 0), (1, 0, 0), (3, 0, 0), (50, 0, 0)], headings=[0, math.pi, 0.1, 0])
    pos = np.array([s.position for s in scans])
    head = np.array([s.heading for s in scans])
    cands = [np.array([], int), np.array([0]), np.array([0, 1]), np.array([0, 1, 2])]
    t = revisit_truth(pos, head, cands, radius=5.0)
    assert [x.tolist() for x in t.true] == [[], [0], [0, 1], []]
    assert t.opposite.tolist() == [False, True, False, False]


def test_precision_recall_and_f1max_by_hand():
    pr = precision_recall(np.array([0.4, 0.1, np.nan, 0.3, 0.2]), np.array([1, 1, 0, 0, 1], bool), n_positive=4)
    assert pr["precision"] == pytest.approx([1, 1, 2 / 3, 3 / 4])
    assert pr["recall"] == pytest.approx([0.25, 0.5, 0.5, 0.75])
    assert pr["f1max"] == pytest.approx(0.75) and pr["threshold"] == pytest.approx(0.4)


def test_scores_count_ranks_and_opposite_queries():
    scans = _scans([(0, 0, 0), (1, 0, 0), (2, 0, 0), (40, 0, 0)], headings=[0, 0, math.pi, 0])
    pos, head = np.array([s.position for s in scans]), np.array([s.heading for s in scans])
    cands = [np.array([], int), np.array([0]), np.array([0, 1, 3]), np.array([0, 1, 2])]
    truth = revisit_truth(pos, head, cands, radius=5.0)
    found = [np.array([], int), np.array([0]), np.array([3, 1, 0]), np.array([0, 1, 2])]
    f = score_revisits(found, np.array([np.nan, 0.1, 0.2, 0.3]), truth, ks=(1, 2))
    assert f["n_queries"] == 2 and f["recall_at_1"] == 50.0 and f["recall_at_2"] == 100.0
    assert f["opposite"]["n_queries"] == 1 and f["opposite"]["recall_at_1"] == 0.0
    # top-1 answers: query 1 right (0.1), query 2 wrong (0.2), query 3 (no revisit) wrong (0.3)
    assert f["f1max"] == pytest.approx(2 * 1 * 0.5 / 1.5, abs=1e-4)


def test_loading_a_dataset_reads_poses_profiles_and_rejects_layouts_it_does_not_know(toy, tmp_path):
    scans = load_scans(toy)
    assert len(scans) == 32 + 16 and {s.profile for s in scans} == {"toy64"}
    back = [s for s in scans if s.run == "run00"][-1]
    assert back.position[0] == pytest.approx(1.0) and abs(back.heading) == pytest.approx(math.pi)
    with pytest.raises(DatasetError, match="expected"):
        load_scans(tmp_path)


def test_rotating_a_scan_about_its_sensor_keeps_its_world_points(toy):
    s = load_scans(toy)[3]
    rot = rotation_of(RotationSetting.parse("so3"), s.key)
    turned = rotated_scan(s.read(), rot)
    pose = s.pose.copy()
    pose[:3, :3] = s.pose[:3, :3] @ rot.T  # the turned scan's pose
    world = s.read() @ s.pose[:3, :3].T + s.pose[:3, 3]
    assert np.allclose(turned @ pose[:3, :3].T + pose[:3, 3], world, atol=1e-4)


def test_the_protocol_finds_revisits_within_and_across_runs(toy):
    data = revisit_data("toy", load_scans(toy), gap=5, radii=(5.0,))
    assert data.truths[5.0].opposite.sum() >= 10  # run00's way back
    res = evaluate_revisits([_histogram_method()], data, ["none", "so3"])
    rows = {r["rotation"]: r["radii"]["5"] for r in res["rows"]}
    assert set(rows) == {"none", "so3"}
    for f in rows.values():
        # fewer than 25 candidates per query: recall@25 sees every candidate, so it is 100
        assert f["n_queries"] > 30 and f["recall_at_25"] == 100.0
        assert f["recall_at_1"] <= f["recall_at_5"] <= f["recall_at_25"]
        assert 0 < f["f1max"] <= 1 and f["opposite"]["n_queries"] >= 10


def test_cli_writes_the_report_and_refuses_bad_options(toy, tmp_path, capsys):
    from training.evaluate_cli import main

    out = tmp_path / "out"
    assert main(["--protocol", "revisit", "--data", str(toy), "--model", "scancontext", "--rotation", "none",
                 "--gap", "5", "--out", str(out)]) == 0
    report = json.loads((out / "revisit.json").read_text())
    row = report["datasets"][toy.name]["rows"][0]
    assert row["model"] == "scancontext" and set(row["radii"]) == {"5", "10"}
    assert (out / "revisit.md").read_text().count("| toy64 | scancontext |") == 2
    assert (out / f"revisit-pr-{toy.name}.png").stat().st_size > 1000
    assert main(["--protocol", "revisit", "--data", str(toy), "--radius", "-1", "--out", str(out)]) == 8
    assert main(["--protocol", "revisit", "--data", str(toy), "--rerank", "3", "--rerank-more", "3",
                 "--out", str(out)]) == 8
    assert "--rerank-more takes 0 or a rank above --rerank (3), found 3" in capsys.readouterr().err
    assert main(["--verify", "--data", str(toy), "--out", str(out)]) == 2
    assert main(["--protocol", "revisit", "--data", str(tmp_path / "none"), "--out", str(out)]) == 4


def test_verified_evaluation_reranks_poses_and_holds_out_a_region(toy, tmp_path):
    from tests.index.helpers import HistogramEncoder
    from training.verified_eval import evaluate_verified, split_map

    scans = load_scans(toy)
    regions = json.loads((toy / "dataset.json").read_text())["test_regions"]
    map_idx, query_idx = split_map(scans, regions)
    assert all(scans[i].run == "run00" and abs(scans[i].position[0] - 56) > 6 for i in map_idx)
    assert all(scans[i].run == "run01" for i in query_idx)
    res = evaluate_verified(scans, HistogramEncoder(), settings=["none", "yaw:180"], regions=regions, k=3,
                            max_queries=8, calibrate_map=False, unmapped_radius=10.0, work_dir=tmp_path)
    for label, s in res["settings"].items():
        assert s["n_unmapped"] >= 1 and s["n_mapped"] >= 5 and s["unmapped_unknown"] is not None, label
        assert s["recall_at_1_after"] >= s["recall_at_1_before"] - 1e-9
        assert s["pose_error"]["n"] >= 5 and s["pose_error"]["median_m"] < 0.2 and s["pose_error"]["median_deg"] < 1
        assert s["verify_ms_p50"] > 0


def test_cli_verify_writes_the_verified_report(toy, tmp_path):
    from training.evaluate_cli import main

    out = tmp_path / "out"
    assert main(["--protocol", "revisit", "--data", str(toy), "--model", "scancontext", "--rotation", "none",
                 "--gap", "5", "--verify", "--verify-k", "2", "--verify-queries", "4", "--no-calibrate",
                 "--unmapped-radius", "10", "--out", str(out)]) == 0
    report = json.loads((out / "verified.json").read_text())["datasets"][toy.name]
    assert report["split"]["map_runs"] == ["run00"] and report["profile"] == "toy64"
    assert report["settings"]["none"]["n_queries"] == 4 and len(report["queries"]["none"]) == 4
    assert "| none |" in (out / "verified.md").read_text() and (out / "verified-pr.png").is_file()


def test_verify_groups_map_one_profile_or_each_profile_apart():
    from training.evaluate_cli import _verify_groups

    scans = _scans([(0, 0, 0)] * 4, profiles=["vlp16", "hdl64e", "hdl64e", "livox"],
                   frames=["f", "f", "g", "g"])
    assert _verify_groups(scans, ["f", "g"], None) == [("f", "hdl64e"), ("g", "hdl64e")]
    assert _verify_groups(scans, ["f", "g"], "vlp16") == [("f", "vlp16")]
    assert _verify_groups(scans, ["f", "g"], "all") == [("f", "hdl64e"), ("f", "vlp16"),
                                                        ("g", "hdl64e"), ("g", "livox")]


def _revisit_behind_far_scans(toy):
    """(scans, query q, positions, its revisit, three far scans, lists): q's list holds the
    revisit at rank 3 behind two of the far scans, the third far one at rank 4."""
    scans = load_scans(toy)
    runs = [s.run for s in scans]
    q = runs.index("run01") + 2  # run01, x = 9: run00's scans at x = 8 lie 1 m away
    pos = np.array([s.position for s in scans])
    d = np.linalg.norm(pos - pos[q], axis=1)
    near = int(np.flatnonzero((np.array(runs) == "run00") & (d < 2))[0])
    far = [int(i) for i in np.argsort(-d)[:3]]
    found = [np.zeros(0, np.int64)] * len(scans)
    found[q] = np.array([far[0], far[1], near, far[2]])
    return scans, q, pos, near, far, found


def test_the_reranked_first_is_judged_as_an_uncalibrated_map_judges_it(toy):
    """``top1_confidence`` (what the deeper pass and the unmapped bench go on) equals the
    confidence :func:`index.verification.rescore` gives the same registrations under the
    shipped default, the answer first by agreeing support in both."""
    from dataclasses import replace

    from index.records import SubmapRecord
    from index.verification import DEFAULT_CALIBRATION, VerifiedCandidate, rescore
    from registration import prepare, verify_candidates
    from training.revisit import rotated_scan, rotation_of
    from training.revisit_rerank import registration_config_for, rerank_by_registration

    scans, q, pos, near, far, found = _revisit_behind_far_scans(toy)
    setting = RotationSetting.parse("yaw:180")
    rr = rerank_by_registration(scans, setting, found, k=3)
    cands = [far[0], far[1], near]
    cfg = replace(registration_config_for(scans[q].profile), fine_order="support")
    turn = {}
    for i in (q, *cands):
        turn[i] = np.eye(4)
        turn[i][:3, :3] = rotation_of(setting, scans[i].key)
    frame = {c: scans[c].pose @ np.linalg.inv(turn[c]) for c in cands}  # each turned scan's frame in the map
    clouds = {i: prepare(rotated_scan(scans[i].read(), turn[i][:3, :3]), cfg) for i in (q, *cands)}
    results = verify_candidates(clouds[q], [clouds[c] for c in cands], cfg, poses=[frame[c] for c in cands])
    verified = [VerifiedCandidate(
        id=c, rank_before=n, transform=r.transform, pose=frame[c] @ r.transform @ turn[q], fitness=r.fitness,
        inliers=r.inliers, rmse=r.rmse, confidence=0.0, metric=True, time_ms=0.0, correspondences=r.correspondences,
        offset_m=float(np.linalg.norm(r.transform[:3, 3]))) for n, (c, r) in enumerate(zip(cands, results, strict=True))]
    records = {c: SubmapRecord(id=c, source="s", run=scans[c].run, timestamp=n, x=float(pos[c][0]), y=float(pos[c][1]),
                               z=float(pos[c][2]), qw=None, qx=None, qy=None, qz=None, yaw=None)
               for n, c in enumerate(cands)}
    verdict = rescore(verified, records, DEFAULT_CALIBRATION)
    assert verdict.best.id == rr.found[q][0] == near
    assert rr.top1_confidence[q] == pytest.approx(verdict.confidence, abs=1e-9)
    assert np.isnan(rr.top1_confidence[0])  # no candidates, no answer


def test_reranking_by_registration_reorders_only_the_top_k_and_puts_a_revisit_first(toy):
    """A list whose true match sits at rank 3 behind two far-away scans: registration puts it
    first; the ranks beyond k keep their order; a bad k is refused."""
    from training.revisit_rerank import rerank_by_registration

    scans, q, pos, near, far, found = _revisit_behind_far_scans(toy)
    setting = RotationSetting.parse("yaw:180")
    rr = rerank_by_registration(scans, setting, found, k=3)
    out, top1 = rr.found, rr.top1_distance
    assert out[q][0] == near and set(out[q][1:3].tolist()) == {far[0], far[1]} and out[q][3] == far[2]
    assert top1[q] < -10 and np.isnan(top1[0])
    assert rr.top1_inliers[q] >= -top1[q] and rr.top1_inliers[0] == 0  # support = inliers x fitness <= inliers
    # the answer's pose: the candidate's pose and the registration, both scans turned 180 deg
    assert rr.pose_error[q, 0] < 0.3 and rr.pose_error[q, 1] < 2 and rr.localised()[q]
    assert np.isnan(rr.pose_error[0]).all() and not rr.localised()[0]
    # ordered by distance from that pose: the revisit, then the far ones by distance; rank 4 stays
    dist_from_pose = np.linalg.norm(pos[rr.found_near[q][:3]] - pos[q], axis=1)
    assert rr.found_near[q][0] == near and list(dist_from_pose) == sorted(dist_from_pose)
    assert rr.found_near[q][3] == far[2] and not len(rr.found_near[0])
    with pytest.raises(ValueError, match="at least 1"):
        rerank_by_registration(scans, setting, found, k=0)


def test_a_trusted_pose_brings_the_pool_scan_nearest_it_first(toy):
    """The only candidate near the query lies 4 m on; it registers, and the pool's scans 0-1 m from
    the verified pose (not among the candidates) take the top; a list without a pool keeps it."""
    from training.revisit_rerank import rerank_by_registration

    scans = load_scans(toy)
    runs = np.array([s.run for s in scans])
    q = int(np.flatnonzero(runs == "run01")[2])
    pos = np.array([s.position for s in scans])
    d = np.linalg.norm(pos - pos[q], axis=1)
    run00 = np.flatnonzero(runs == "run00")
    ahead = int(run00[np.argmin(np.abs(d[run00] - 4.0))])
    far = [int(i) for i in np.argsort(-d)[:2]]
    found = [np.zeros(0, np.int64)] * len(scans)
    found[q] = np.array([far[0], ahead, far[1]])
    pools = [np.zeros(0, np.int64)] * len(scans)
    pools[q] = run00
    setting = RotationSetting.parse("none")
    with_pool = rerank_by_registration(scans, setting, found, k=3, pools=pools)
    assert with_pool.localised()[q]
    first = int(with_pool.found_near[q][0])
    assert first in run00 and d[first] < 1.5 and first not in found[q]
    assert sorted(with_pool.found_near[q].tolist()) == sorted([first, *found[q].tolist()])
    without = rerank_by_registration(scans, setting, found, k=3)
    assert int(without.found_near[q][0]) == ahead


def test_more_candidates_are_registered_only_where_the_first_k_leave_the_query_unknown(toy, monkeypatch):
    """The revisit at rank 3, k = 2: the first two (far scans) leave the query unknown, so with
    more_k = 4 ranks 3-4 are registered too and the revisit comes first; with the revisit at
    rank 1 the list past k keeps its order. A more_k not above k is refused."""
    from training.revisit_rerank import rerank_by_registration

    scans, q, _, near, far, found = _revisit_behind_far_scans(toy)
    setting = RotationSetting.parse("none")
    assert rerank_by_registration(scans, setting, found, k=2).found[q][2] == near  # not reached
    deeper = rerank_by_registration(scans, setting, found, k=2, more_k=4)
    assert deeper.found[q][0] == near and deeper.localised()[q]
    settled = list(found)
    settled[q] = np.array([near, far[0], far[1], far[2]])
    import registration

    registered = []
    real = registration.verify_candidates
    monkeypatch.setattr(registration, "verify_candidates",
                        lambda query, clouds, cfg, **kw: registered.append(len(clouds)) or real(query, clouds, cfg, **kw))
    kept = rerank_by_registration(scans, setting, settled, k=2, more_k=4)
    assert registered == [2] and kept.found[q][2:].tolist() == [far[1], far[2]]
    with pytest.raises(ValueError, match="above k"):
        rerank_by_registration(scans, setting, found, k=2, more_k=2)


def test_per_sensor_depth_registers_a_livox_querys_25_and_keeps_k_for_other_labels(toy, monkeypatch):
    """With ``per_sensor_k``, a query labelled ``livox`` registers its profile's 25 candidates
    (here all 4: the revisit at rank 3 comes first) where k = 2 stops short of it; a label of no
    known sensor keeps k; more_k reaches past neither depth of 25, so it adds nothing there."""
    from dataclasses import replace

    import registration
    from training.revisit_rerank import rerank_by_registration

    scans, q, _, near, far, found = _revisit_behind_far_scans(toy)
    registered = []
    real = registration.verify_candidates
    monkeypatch.setattr(registration, "verify_candidates",
                        lambda query, clouds, cfg, **kw: registered.append(len(clouds)) or real(query, clouds, cfg, **kw))
    setting = RotationSetting.parse("none")
    for label, want, first in (("livox", [4], {near}), ("kitti", [2], {far[0], far[1]}),
                               ("livox:handheld", [4], {near})):
        labelled = list(scans)
        labelled[q] = replace(scans[q], profile=label)
        registered.clear()
        rr = rerank_by_registration(labelled, setting, found, k=2, per_sensor_k=True)
        assert registered == want and int(rr.found[q][0]) in first, label
    labelled[q] = replace(scans[q], profile="livox")
    registered.clear()
    rerank_by_registration(labelled, setting, found, k=2, more_k=4, per_sensor_k=True)
    assert registered == [4]  # one pass of its 25 (4 here), no deeper pass


def test_order_near_pose_sorts_by_distance_and_keeps_ties_in_score_order():
    from training.revisit_rerank import order_near_pose

    positions = np.array([[7.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [30.0, 0, 0]])
    assert order_near_pose(positions, np.zeros(3)).tolist() == [1, 2, 0, 3]


def test_cli_rerank_adds_registration_rows(toy, tmp_path):
    from training.evaluate_cli import main

    out = tmp_path / "out"
    assert main(["--protocol", "revisit", "--data", str(toy), "--model", "scancontext", "--rotation", "none",
                 "--gap", "5", "--rerank", "3", "--rerank-baselines", "--out", str(out)]) == 0
    rows = json.loads((out / "revisit.json").read_text())["datasets"][toy.name]["rows"]
    plain, reg = ({r["model"]: r for r in rows}[m]["radii"]["5"] for m in ("scancontext", "scancontext+reg"))
    assert reg["n_queries"] == plain["n_queries"] and reg["recall_at_1"] >= plain["recall_at_1"]
    # the top 3 only change order, so the top 5 and 25 hold the same scans
    assert reg["recall_at_5"] == plain["recall_at_5"] and reg["recall_at_25"] == plain["recall_at_25"]
    assert "localised_at_1" not in plain and reg["localised_at_1"] >= 50
    near = {r["model"]: r for r in rows}["scancontext+pose"]["radii"]["5"]
    assert near["recall_at_25"] == plain["recall_at_25"] and near["localised_at_1"] == reg["localised_at_1"]
    assert "| localised |" in (out / "revisit.md").read_text()
    assert main(["--protocol", "revisit", "--data", str(toy), "--rerank", "-1", "--out", str(out)]) == 8


def test_each_sensor_profile_is_prepared_as_the_service_prepares_it():
    from model.preprocess import PrepareConfig
    from model.sensors import prepare_config
    from training.revisit import prepare_config_for

    none, so3 = RotationSetting.parse("none"), RotationSetting.parse("so3")
    assert prepare_config_for(none, "livox") == prepare_config("livox") != PrepareConfig()
    assert prepare_config_for(none, "livox").crop_radius == 100.0
    assert prepare_config_for(so3, "vlp16").gravity == "unknown"
    assert prepare_config_for(none, "vlp16:handheld").gravity == "unknown"  # the mount's own
    assert prepare_config_for(none, "kitti") == prepare_config_for(none) == PrepareConfig()
    assert prepare_config_for(so3, "toy64") == PrepareConfig(gravity="unknown")


def test_search_takes_one_candidate_set_per_scan_and_refuses_a_subset():
    from training.revisit import search_candidates

    desc = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 5.0]], np.float32)
    valid = np.ones(3, bool)
    method = Method("toy", embed=lambda c: c)
    found, top1 = search_candidates(method, desc, valid, [np.array([1, 2]), np.array([0, 2]), np.array([0, 1])])
    assert [f.tolist() for f in found] == [[1, 2], [0, 2], [0, 1]]  # each by its own descriptor
    assert top1.tolist() == pytest.approx([1.0, 1.0, 5.0])
    with pytest.raises(ValueError, match="one candidate set per scan"):  # the queries' sets alone
        search_candidates(method, desc, valid, [np.array([0, 1])])


def test_embedding_prepared_clouds_gives_a_row_per_scan_and_zeros_where_prepare_refused():
    from training.revisit import embed_prepared

    method = Method("toy", embed=lambda c: c.mean(axis=1), batch_size=2)
    clouds = [np.full((4, 3), 1.0), None, np.full((4, 3), 3.0), np.full((4, 3), 5.0)]
    desc, valid = embed_prepared(method, clouds)
    assert valid.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(desc, [[1, 1, 1], [0, 0, 0], [3, 3, 3], [5, 5, 5]])
    desc, valid = embed_prepared(method, [None, None])
    assert desc.shape[0] == 2 and not valid.any()
