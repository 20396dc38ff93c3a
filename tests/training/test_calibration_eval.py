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
