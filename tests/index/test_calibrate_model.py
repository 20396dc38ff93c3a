"""The confidence model of verified answers: features, fit, threshold, and old calibrations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from index.calibrate import best_of, fit_calibration
from index.confidence import (
    FEATURES,
    Scored,
    candidate_features,
    confidence,
    fit_logistic_model,
    out_of_fold,
)
from index.errors import IndexError_
from index.verification import (
    LEGACY_DEFAULT_CALIBRATION,
    confidence_of,
    fit_logistic,
    threshold_for_precision,
)

F = {name: i for i, name in enumerate(FEATURES)}


def _trials(n: int, seed: int, k: int = 10) -> list[dict]:
    """Synthetic calibration trials that an inlier count alone cannot sort out.

    Half the trials hold their place (one right candidate among ``k``); half are held-out
    places (all wrong). A quarter of the wrong answers at a held-out place are "repeated
    facades": as many inliers as a right answer, but a low inlier ratio, a runner-up at
    another place nearly as good, no agreeing neighbour and a large registered offset.
    """
    rng = np.random.default_rng(seed)
    trials = []
    for q in range(n):
        mapped = q % 2 == 0
        x = np.zeros((k, len(FEATURES)))
        right = np.zeros(k, bool)
        for i in range(k):
            x[i, F["log_inliers"]] = rng.normal(1.6, 0.5)
            x[i, F["inlier_ratio"]] = abs(rng.normal(0.05, 0.03))
            x[i, F["fitness"]] = rng.uniform(0.05, 0.4)
            x[i, F["rmse"]] = rng.uniform(0.4, 0.7)
            x[i, F["runner_up"]] = rng.normal(0.0, 0.3)
            x[i, F["support"]] = rng.poisson(0.2)
            x[i, F["offset_m"]] = rng.uniform(0, 40)
        if mapped:
            x[0, :F["rival"]] = (rng.normal(3.6, 0.5), abs(rng.normal(0.3, 0.08)), rng.uniform(0.4, 0.9),
                                 rng.uniform(0.2, 0.45), rng.normal(-1.8, 0.5), rng.poisson(2.5), rng.uniform(0, 5))
            right[0] = True
        elif rng.random() < 0.5:  # a repeated facade: inliers of a right answer, nothing else of one
            x[0, F["log_inliers"]] = rng.normal(3.6, 0.5)
            x[0, F["inlier_ratio"]] = abs(rng.normal(0.1, 0.04))
            x[0, F["runner_up"]] = rng.normal(-0.3, 0.3)
            x[0, F["offset_m"]] = rng.uniform(8, 40)
        x[:, F["rival"]] = x[:, F["runner_up"]]  # no candidate here places the query alike from afar
        order = rng.permutation(k)
        x, right = x[order], right[order]
        trials.append({"query": q, "kind": "revisit" if mapped else "held_out", "features": x, "right": right,
                       "inliers": np.round(np.expm1(np.clip(x[:, F["log_inliers"]], 0, None))).astype(np.int64),
                       "fitness": x[:, F["fitness"]], "mapped": mapped})
    return trials


def _answers(trials: list[dict], cal: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    conf, right, mapped = [], [], []
    for t in trials:
        c = confidence(t["features"], cal, inliers=t["inliers"], fitness=t["fitness"])
        b = best_of(c, t["inliers"])
        conf.append(c[b])
        right.append(t["right"][b])
        mapped.append(t["mapped"])
    return np.array(conf), np.array(right, bool), np.array(mapped, bool)


def test_a_fit_on_synthetic_trials_reaches_its_target_precision_on_held_out_ones():
    cal, summary = fit_calibration(_trials(1500, seed=1), 0.99)
    assert cal["model"] == "logistic" and cal["reached_target"] and cal["features"] == list(FEATURES)
    conf, right, mapped = _answers(_trials(3000, seed=2), cal)
    matched = conf >= cal["threshold"]
    precision = right[matched].mean()
    recall = (matched & right)[mapped].mean()
    unknown = (~matched)[~mapped].mean()
    # the held-out figures are what the fit promised (out of fold), within sampling noise
    assert precision >= 0.985, precision
    assert recall >= 0.8 and unknown >= 0.95, (recall, unknown)
    assert summary["precision_matched"] >= 0.99 and summary["unmapped_unknown"] >= 0.95


def test_a_floor_raises_a_threshold_the_trials_set_too_low_and_says_so():
    trials = _trials(600, seed=3)
    cal, _ = fit_calibration(trials, 0.9)
    fitted = cal["threshold"]
    assert cal["threshold_fitted"] == fitted and cal["threshold_floor"] == 0.0 and fitted < 0.95
    floored, summary = fit_calibration(trials, 0.9, floor=0.95)
    assert floored["threshold"] == 0.95 and floored["threshold_fitted"] == pytest.approx(fitted)
    assert floored["weights"] == cal["weights"]  # the model is the same; only its bar moved
    high, _ = fit_calibration(trials, 0.9, floor=fitted / 2)
    assert high["threshold"] == pytest.approx(fitted)  # a floor below the fitted cut changes nothing


def test_the_inlier_count_alone_cannot_reach_that_precision_on_the_same_trials():
    """What the model is for: on the same trials a threshold on inliers is far less precise or recalls little."""
    train, test = _trials(1500, seed=1), _trials(3000, seed=2)
    s, c, _ = _answers(train, {"a": 1.0, "b": 0.0, "feature": "inliers", "threshold": 0.0})
    scores = np.array([t["inliers"][best_of(np.zeros(len(t["inliers"])), t["inliers"])] for t in train], float)
    cut = threshold_for_precision(scores, c, 0.99)
    test_scores = np.array([t["inliers"].max() for t in test], float)
    test_right = np.array([t["right"][int(np.argmax(t["inliers"]))] for t in test], bool)
    test_mapped = np.array([t["mapped"] for t in test], bool)
    matched = test_scores >= (cut if cut is not None else np.inf)
    recall = (matched & test_right)[test_mapped].mean()
    model_cal, _ = fit_calibration(train, 0.99)
    conf, right, mapped = _answers(test, model_cal)
    model_recall = ((conf >= model_cal["threshold"]) & right)[mapped].mean()
    assert model_recall > recall + 0.2, (model_recall, recall)


def test_the_threshold_is_chosen_out_of_fold():
    """Scored on its own rows a flexible fit looks better than it is; out of fold it does not."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, len(FEATURES)))
    y = rng.random(60) < 0.5  # labels unrelated to the features
    oof = out_of_fold(x, y, np.arange(60), l2=1e-3)
    own = confidence(x, fit_logistic_model(x, y, l2=1e-3))
    auc = lambda s: (s[y][:, None] > s[~y][None, :]).mean()  # noqa: E731
    assert auc(own) > auc(oof) + 0.15 and abs(auc(oof) - 0.5) < 0.2, (auc(own), auc(oof))


def test_candidate_features_follow_their_definitions():
    pose = np.eye(4)
    near = pose.copy()
    near[:3, 3] = (0.3, 0, 0)
    far = pose.copy()
    far[:3, 3] = (40, 0, 0)
    c = [Scored(63, 200, 0.7, 0.3, 2.0, (0, 0, 0), pose),
         Scored(31, 150, 0.6, 0.35, 3.0, (1.5, 0, 0), near),  # a neighbour: agrees, same place
         Scored(7, 100, 0.1, math.inf, 70.0, (50, 0, 0), far)]  # another place
    x = candidate_features(c)
    assert x[0, F["log_inliers"]] == pytest.approx(math.log(64))
    assert x[0, F["inlier_ratio"]] == pytest.approx(63 / 200)
    assert x[0, F["support"]] == 1 and x[1, F["support"]] == 1 and x[2, F["support"]] == 0
    assert x[0, F["runner_up"]] == pytest.approx(math.log(8) - math.log(64))  # best elsewhere: the 7
    assert x[2, F["runner_up"]] == pytest.approx(math.log(64) - math.log(8))
    assert x[2, F["rmse"]] == 2.0 and x[2, F["offset_m"]] == 50.0  # capped
    assert candidate_features([]).shape == (0, len(FEATURES))
    # rival: the best candidate placing the query elsewhere, wherever its entry lies. An entry 30 m
    # on that puts the query at the first one's pose (1.5 m, within 2 m) is no rival of it, though
    # runner_up counts it; the pose 40 m off is everyone's rival; without poses, runner_up's rule
    along = Scored(40, 150, 0.5, 0.4, 30.0, (30, 0, 0), near @ _x(1.2))
    x = candidate_features([c[0], along, c[2]])
    assert x[0, F["runner_up"]] == pytest.approx(math.log(41) - math.log(64))
    assert x[0, F["rival"]] == pytest.approx(math.log(8) - math.log(64))
    assert x[1, F["rival"]] == pytest.approx(math.log(8) - math.log(41))
    assert x[2, F["rival"]] == pytest.approx(math.log(64) - math.log(8))
    no_pose = [Scored(s.inliers, s.correspondences, s.fitness, s.rmse, s.offset_m, s.position, None)
               for s in (c[0], along, c[2])]
    x = candidate_features(no_pose)
    np.testing.assert_array_equal(x[:, F["rival"]], x[:, F["runner_up"]])


def _x(metres):
    """4x4: a shift along x."""
    m = np.eye(4)
    m[0, 3] = metres
    return m


def test_an_old_calibration_means_what_it_meant():
    old = {"a": 0.31, "b": -6.2, "feature": "inliers", "threshold": 0.7, "calibrated": True, "inlier_threshold": 23}
    inliers = [0, 5, 20, 23, 40]
    feats = np.zeros((5, len(FEATURES)))
    got = confidence(feats, old, inliers=inliers, fitness=[0.0] * 5)
    assert got == pytest.approx([confidence_of(i, 0.0, old) for i in inliers])
    feats[:, F["log_inliers"]] = np.log1p(inliers)  # without the raw counts: from the features
    assert confidence(feats, old) == pytest.approx(got)
    assert confidence(feats, LEGACY_DEFAULT_CALIBRATION, inliers=inliers) == pytest.approx(
        [confidence_of(i, 0.0, LEGACY_DEFAULT_CALIBRATION) for i in inliers])
    fit_old = {"a": 4.0, "b": -2.0, "feature": "fitness", "threshold": 0.5}
    assert confidence(feats, fit_old, fitness=[0.5] * 5) == pytest.approx([0.5] * 5)


def test_a_calibration_naming_an_unknown_feature_is_refused():
    cal = {"model": "logistic", "features": ["log_inliers", "colour"], "mean": [0, 0], "scale": [1, 1],
           "weights": [1, 1], "bias": 0, "threshold": 0.5}
    with pytest.raises(ValueError, match="colour"):
        confidence(np.zeros((1, len(FEATURES))), cal)


def test_fit_calibration_needs_right_and_wrong_candidates():
    trials = _trials(20, seed=3)
    for t in trials:
        t["right"][:] = False
    with pytest.raises(IndexError_, match="right and wrong"):
        fit_calibration(trials, 0.99)


def test_the_model_round_trips_through_json():
    cal, _ = fit_calibration(_trials(300, seed=4), 0.95)
    again = json.loads(json.dumps(cal))
    x = _trials(5, seed=5)[0]["features"]
    assert confidence(x, again) == pytest.approx(confidence(x, cal))


def test_fit_logistic_still_fits_one_feature():
    x = np.r_[np.zeros(50), np.full(50, 10.0)]
    a, b = fit_logistic(x, x > 5)
    assert a > 0 and 1 / (1 + math.exp(-(a * 10 + b))) > 0.9


@pytest.fixture(scope="module")
def livox_index(tmp_path_factory):
    from index.build import build_index
    from tests.index.helpers import HistogramEncoder
    from tests.index.test_verification import _livox_map

    root = tmp_path_factory.mktemp("calibrate_model")
    build_index(_livox_map(root / "map"), root / "idx", HistogramEncoder(), progress=False, workers=2)
    return root / "idx"


@pytest.mark.parametrize("method", ["inliers", "logistic"])
def test_calibrate_writes_a_calibration_verify_applies(livox_index, tmp_path, method):
    """Both methods' manifests load, and verify's confidences are the calibration's own."""
    import shutil

    from index.calibrate import calibrate
    from index.store import MapIndex
    from index.verification import rescore, verify
    from model.io import read_scan

    idx = tmp_path / "idx"
    shutil.copytree(livox_index, idx)
    summary = calibrate(idx, max_queries=30, gap=30, k=5, progress=False, method=method)
    cal = json.loads((idx / "manifest.json").read_text())["calibration"]
    assert cal == summary["calibration"] and cal["calibrated"] and 0 <= cal["threshold"] <= 1
    assert ("model" in cal) == (method == "logistic") and ("inlier_threshold" in cal) == (method == "inliers")
    if method == "logistic":  # a map's own fit never sets its bar below the model's 90%
        assert cal["threshold"] >= 0.9 and cal["threshold_floor"] == 0.9
    with MapIndex.open(idx, expected_spec=None) as mi:
        rec = mi.get(70)
        points = read_scan(rec.source, "pcd")
        verdict = verify(mi, points, [60, 30, 100, 10, 69], calibration=mi.calibration)
        records = {r.id: r for r in mi.records()}
        again = rescore(list(reversed(verdict.candidates)), records, mi.calibration)
        plain = rescore(verdict.candidates, records, mi.calibration, near_min_inliers=10**9)
    assert [c.id for c in again.candidates] == [c.id for c in verdict.candidates]
    assert (again.status, again.confidence) == (verdict.status, pytest.approx(verdict.confidence))
    confs = [c.confidence for c in verdict.candidates]
    searched = [c.confidence for c in verdict.candidates if c.rank_before >= 0]  # -1: added at the pose
    assert verdict.best.confidence == max(searched) and all(0 <= c <= 1 for c in confs)
    plain_confs = [c.confidence for c in plain.candidates if c.rank_before >= 0]  # by score, not by the pose
    assert plain_confs == sorted(plain_confs, reverse=True) and plain.best.id == verdict.best.id
    if method == "inliers":
        assert confs == pytest.approx([confidence_of(c.inliers, c.fitness, cal) for c in verdict.candidates])
    assert verdict.status == ("unknown" if verdict.confidence < cal["threshold"] else verdict.status)


def test_calibrate_refuses_an_unknown_method(livox_index):
    from index.calibrate import calibrate

    with pytest.raises(IndexError_, match="method"):
        calibrate(livox_index, method="forest", progress=False)


def test_trials_say_whose_registered_pose_of_the_query_is_right(livox_index):
    """Real Livox keyframes: some revisit candidates put the query within 1 m and 5 deg of its true
    pose (``pose_right``). A query said to be turned by 90 deg whose points were not turned has
    the same registrations but a true pose 90 deg away: none of them is right then."""
    from index.calibrate import place_trials
    from index.store import MapIndex
    from registration import RegCloud

    with MapIndex.open(livox_index, expected_spec=None) as mi:
        plain = place_trials(mi, k=5, max_queries=12, gap=30, progress=False)
        same = place_trials(mi, k=5, max_queries=12, gap=30, progress=False,
                            query_cloud=lambda r: (RegCloud.from_compact(mi.cloud(r.id).arrays), np.eye(4)))
        quarter = np.eye(4)
        quarter[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        lied = place_trials(mi, k=5, max_queries=12, gap=30, progress=False,
                            query_cloud=lambda r: (RegCloud.from_compact(mi.cloud(r.id).arrays), quarter))
    assert all(len(t["pose_right"]) == len(t["right"]) for t in plain)
    assert sum(int(t["pose_right"].sum()) for t in plain if t["kind"] == "revisit") > 0
    assert [t["pose_right"].tolist() for t in same] == [t["pose_right"].tolist() for t in plain]
    assert not any(t["pose_right"].any() for t in lied)


def test_calibrate_labels_by_pose_unless_told_otherwise(livox_index, tmp_path):
    """The default fit judges a candidate by the query's registered pose and says so; ``place``
    keeps the earlier labels; an unknown label is refused before anything is registered."""
    import shutil

    from index.calibrate import calibrate

    idx = tmp_path / "idx"
    shutil.copytree(livox_index, idx)
    pose = calibrate(idx, max_queries=20, gap=30, k=5, progress=False)
    assert pose["label"] == pose["calibration"]["label"] == "pose" and "label_note" not in pose
    place = calibrate(idx, max_queries=20, gap=30, k=5, progress=False, label="place")
    assert place["calibration"]["label"] == "place"
    assert json.loads((idx / "manifest.json").read_text())["calibration"]["label"] == "place"
    with pytest.raises(IndexError_, match="label must be one of pose, place"):
        calibrate(idx, label="entry", progress=False)


def test_a_map_without_metric_clouds_is_calibrated_by_place_and_says_why(small_map, tmp_path):
    """Benchmark-form submaps (normalised, no scale) give no metric pose to judge a registration
    by: the fit falls back to place labels for every trial and the summary names the reason."""
    from index.build import build_index
    from index.calibrate import calibrate
    from tests.index.helpers import HistogramEncoder

    map_dir, _ = small_map
    build_index(map_dir, tmp_path / "idx", HistogramEncoder(), progress=False, workers=0)
    summary = calibrate(tmp_path / "idx", max_queries=20, k=5, progress=False)
    assert summary["label"] == summary["calibration"]["label"] == "place"
    assert "have no pose to judge" in summary["label_note"]


def test_rpr_index_calibrate_says_what_it_judged_by(livox_index, tmp_path, capsys):
    import shutil

    from index.cli import main

    idx = tmp_path / "idx"
    shutil.copytree(livox_index, idx)
    assert main(["calibrate", str(idx), "--queries", "20", "-k", "5", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "matched answers (pose within 1 m and 5 deg): precision" in out
    assert "matched needs at least 15 inliers" in out
    assert main(["calibrate", str(idx), "--queries", "20", "-k", "5", "--no-progress", "--label", "place"]) == 0
    assert "matched answers (entry within 5 m): precision" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", str(idx), "--label", "entry"])
    assert exc.value.code == 2 and "invalid choice: 'entry'" in capsys.readouterr().err


def test_a_calibrated_answer_is_refined_also_when_it_is_not_the_most_inliers(livox_index):
    """Registration refines the candidate with the most global inliers; a calibrated map answers
    with the most confident (the shipped model weighs fitness and support above inliers). Real
    Livox keyframes: every answer with enough inliers for the fine step comes back refined, and
    some of them are not the candidate with the most inliers."""
    from index.store import MapIndex
    from index.verification import DEFAULT_CALIBRATION, verify
    from model.io import read_scan

    cal = {**DEFAULT_CALIBRATION, "calibrated": True, "threshold": 0.0}
    answered_other = 0
    with MapIndex.open(livox_index, expected_spec=None) as mi:
        for qid in (5, 40, 70, 100, 130):
            points = read_scan(mi.get(qid).source, "pcd")
            others = [i for i in range(0, 140, 7) if abs(i - qid) > 20][:10]
            verdict = verify(mi, points, others, calibration=cal)
            best = verdict.best
            assert best is not None
            if best.inliers >= 5:
                assert best.refined, qid
            searched = [c for c in verdict.candidates if c.rank_before >= 0]
            answered_other += best.inliers < max(c.inliers for c in searched)
    assert answered_other >= 1


def test_a_confident_answer_on_too_few_inliers_is_not_matched(livox_index, tmp_path):
    """A map's own fit keeps MIN_MATCHED_INLIERS in its manifest; ``rescore`` then answers
    ``unknown`` where the most confident candidate rests on fewer inliers, whatever its
    confidence, and the same registrations under a bar of 0 are ``matched``."""
    import shutil

    from index.calibrate import MIN_MATCHED_INLIERS, calibrate
    from index.store import MapIndex
    from index.verification import rescore, verify
    from model.io import read_scan

    idx = tmp_path / "idx"
    shutil.copytree(livox_index, idx)
    calibrate(idx, max_queries=20, gap=30, k=5, progress=False)
    with MapIndex.open(idx, expected_spec=None) as mi:
        cal = mi.calibration
        assert cal["min_inliers"] == MIN_MATCHED_INLIERS == 15
        records = {r.id: r for r in mi.records()}
        verdict = verify(mi, read_scan(mi.get(70).source, "pcd"), [60, 30, 100, 10, 69], calibration=cal)
        # the bar at the answer's own confidence: only the inlier count decides
        lenient = {**cal, "threshold": verdict.best.confidence, "min_inliers": 0}
        assert rescore(verdict.candidates, records, lenient).status == "matched"
        few = verdict.best.inliers + 1
        again = rescore(verdict.candidates, records, {**lenient, "min_inliers": few})
        assert again.status == "unknown" and again.best.id == verdict.best.id
        assert rescore(verdict.candidates, records, {**lenient, "min_inliers": few - 1}).status == "matched"


def test_the_fit_never_passes_an_answer_on_too_few_inliers():
    trials = _trials(600, seed=4)
    _, plain = fit_calibration(trials, 0.9)
    _, barred = fit_calibration(trials, 0.9, min_inliers=10**6)
    assert plain["precision_matched"] is not None and barred["precision_matched"] is None
    assert barred["unmapped_unknown"] == 1.0 and barred["recall_matched"] == 0.0
