"""The demo's table: how a query's direction is told and what its summary lines count."""

from __future__ import annotations

import math

from service.demo import direction, print_table


def test_direction_from_the_headings_of_the_mapped_scans_nearby():
    assert direction(0.0, [math.pi, -3.0]) == "opposite"  # only the other way round
    assert direction(0.0, [math.pi, 0.3]) == "same"  # also the same way: the easier case
    assert direction(math.pi - 0.1, [-math.pi + 0.1]) == "same"  # headings wrap at +-180 deg
    assert direction(0.0, [math.pi / 2, math.pi]) == "cross"
    assert direction(0.0, [None]) == "?" and direction(0.0, []) == "-"


def _row(scan: str, rank, desc, direction: str, nearest: float = 3.6) -> dict:
    return {"scan": scan, "true": (0.0, 0.0), "answer": (1.0, 0.0), "error_m": 1.0, "rank": rank,
            "desc_rank": desc, "candidates": 25, "nearest_m": nearest, "heading_deg": 180.0,
            "direction": direction, "status": "matched", "pose_error": (0.1, 0.5), "ms": 200.0}


def test_the_summary_counts_opposite_and_same_and_tells_search_from_registration_misses(capsys):
    rows = [_row("a", 1, 1, "opposite"), _row("b", 2, 1, "opposite"), _row("c", 3, 4, "opposite"),
            _row("d", None, None, "opposite"), _row("e", 1, 2, "same"), _row("f", None, None, "-", nearest=30.0),
            {"scan": "g", "error": "scan_format"}]
    print_table(rows, "title")
    out = capsys.readouterr().out
    assert "g refused: scan_format" in out
    assert "6 raw scans; 5 have a mapped scan within 5 m: 4 of them mapped only the other way round" in out
    assert "verified answer: 2 of 5 overall, 1 of 4 opposite, 1 of 1 same direction; within the top 25: 4 of 5" in out
    assert "descriptor search alone: 2 of 5 overall, 2 of 4 opposite, 0 of 1 same direction" in out
    assert "of the 3 not at rank 1: 1 were first by descriptor" in out and "1 were lower" in out
    assert "1 not among the candidates at all; 3 of the 3 answered with an entry within 10 m" in out
    assert "verified pose within 1 m and 2 deg of the truth: 6 of 6 scans, 4 of the 4 opposite" in out
