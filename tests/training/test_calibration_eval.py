"""The issue-12 evaluation preset: how its query set is drawn."""

from __future__ import annotations

import pytest

from tests.training.test_revisit import _scans
from training.verified_eval import balanced


def test_balanced_queries_take_as_many_mapped_as_unmapped_places_evenly_spread():
    # the map: x = 0..9 m; queries along x = 0..99 m, one a metre
    scans = _scans([(float(x), 0.0, 0.0) for x in range(10)] + [(float(x), 0.0, 0.0) for x in range(100)])
    map_idx, query_idx = list(range(10)), list(range(10, 110))
    picked = balanced(scans, map_idx, query_idx, 5, radius=5.0, unmapped_radius=25.0)
    xs = [scans[i].position[0] for i in picked]
    mapped = [x for x in xs if x <= 14]  # within 5 m of x = 9
    unmapped = [x for x in xs if x > 34]
    assert len(mapped) == 5 and len(unmapped) == 5 and len(xs) == 10  # none from between 5 and 25 m
    assert min(unmapped) == 35 and max(unmapped) == 99 and min(mapped) == 0 and max(mapped) == 14
    assert picked == sorted(picked)


def test_balanced_keeps_every_query_when_there_are_few():
    scans = _scans([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (60.0, 0.0, 0.0)])
    assert balanced(scans, [0], [1, 2], 10, radius=5.0, unmapped_radius=25.0) == [1, 2]


def test_the_preset_needs_an_output_folder(capsys):
    from training.calibration_eval import main

    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 2 and "--out" in capsys.readouterr().err


def test_a_missing_town_names_the_command_that_makes_it(tmp_path, capsys):
    from training.calibration_eval import main

    assert main(["--data", str(tmp_path / "absent"), "--out", str(tmp_path / "out")]) == 4
    assert "rpr-data synth --size small --seed 21" in capsys.readouterr().err


def _records(mapped_right, mapped_wrong, mapped_unknown, unmapped_unknown, unmapped_matched):
    q = []
    for _ in range(mapped_right):
        q.append({"mapped": True, "unmapped": False, "status": "matched", "matched_right": True,
                  "right_after": True, "right_before_25": True})
    for _ in range(mapped_wrong):
        q.append({"mapped": True, "unmapped": False, "status": "matched", "matched_right": False,
                  "right_after": False, "right_before_25": True})
    for _ in range(mapped_unknown):
        q.append({"mapped": True, "unmapped": False, "status": "unknown", "matched_right": False,
                  "right_after": False, "right_before_25": False})
    q += [{"mapped": False, "unmapped": True, "status": "unknown", "matched_right": False,
           "right_after": False, "right_before_25": False}] * unmapped_unknown
    q += [{"mapped": False, "unmapped": True, "status": "matched", "matched_right": False,
           "right_after": False, "right_before_25": False}] * unmapped_matched
    return q


def _write(folder, name, records):
    import json

    folder.mkdir(parents=True)
    (folder / "calibration.json").write_text(json.dumps({"datasets": {name: {"queries": {"none": records}}}}))


def test_the_precision_bound_is_clopper_pearson():
    from scipy.stats import beta

    from training.calibration_pool import precision_lower_bound

    assert precision_lower_bound(299, 299) == pytest.approx(0.05 ** (1 / 299)) and precision_lower_bound(299, 299) > 0.99
    assert precision_lower_bound(298, 298) < 0.99  # one answer short of proving 99%
    assert precision_lower_bound(95, 100) == pytest.approx(beta.ppf(0.05, 95, 6))
    assert precision_lower_bound(0, 5) == 0.0 and precision_lower_bound(0, 0) is None
    with pytest.raises(ValueError, match="right must lie"):
        precision_lower_bound(6, 5)


def test_pooling_adds_towns_up_and_a_wrong_answer_counts(tmp_path, capsys):
    from training.calibration_eval import main

    _write(tmp_path / "a", "town a", _records(100, 0, 20, 50, 0))
    _write(tmp_path / "b", "town b", _records(199, 1, 10, 40, 1))
    assert main(["--pool", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "p")]) == 0
    import json

    pooled = json.loads((tmp_path / "p" / "pooled.json").read_text())
    total = pooled["pooled"]
    # the unmapped query answered matched is a wrong matched answer too
    assert (total["matched"], total["matched_right"], total["mapped"], total["unmapped"]) == (301, 299, 330, 91)
    assert total["precision"] == pytest.approx(299 / 301) and total["unknown_rate"] == pytest.approx(90 / 91)
    assert pooled["towns"]["a: town a"]["precision_lower_bound"] == pytest.approx(0.05 ** (1 / 100))
    assert "| **pooled** | 330 | 91 | 301 | 299 |" in capsys.readouterr().out


def test_pooling_a_folder_without_results_is_an_error(tmp_path, capsys):
    from training.calibration_eval import main

    assert main(["--pool", str(tmp_path / "none"), "--out", str(tmp_path / "p")]) == 4
    assert "calibration.json: missing" in capsys.readouterr().err


def test_matched_answers_are_also_judged_by_their_pose():
    """A `matched` answer at a right place whose pose is 3 m off counts right by place and wrong
    by pose; a right pose through an entry 8 m on counts the other way round."""
    from training.verified_eval import summarise

    def rec(mapped, status, right_after, err_m, err_deg):
        return {"mapped": mapped, "unmapped": not mapped, "status": status, "right_after": right_after,
                "matched_right": status == "matched" and right_after, "right_before_1": right_after,
                "right_before_k": right_after, "right_before_25": right_after, "unknown": status == "unknown",
                "not_matched": status != "matched", "opposite": False, "best_inliers": 30, "best_fitness": 0.5,
                "verify_ms": 10.0, "pose_error_m": err_m, "pose_error_deg": err_deg}

    rows = [rec(True, "matched", True, 0.1, 0.5), rec(True, "matched", True, 3.0, 1.0),
            rec(True, "matched", False, 0.4, 2.0), rec(True, "matched", True, 0.2, 8.0),
            rec(True, "unknown", True, 0.1, 0.1), rec(False, "matched", False, 30.0, 90.0),
            rec(False, "unknown", False, None, None)]
    s = summarise(rows, 3)
    assert s["matched"] == 5 and s["matched_precision"] == 60.0  # 3 of 5 at the right place
    assert s["matched_pose_precision"] == 40.0  # 0.1 m / 0.5 deg and 0.4 m / 2 deg
    assert s["matched_recall"] == 60.0 and s["matched_pose_recall"] == 40.0  # of 5 mapped
