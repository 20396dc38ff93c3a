"""The revisit protocol's in-view subset: revisits a forward-looking sensor could recognise."""

from __future__ import annotations

import math

import numpy as np

from training.revisit import (
    Scan,
    markdown,
    pose_matrix,
    revisit_data,
    revisit_truth,
    score_revisits,
    summary,
    view_deg,
)


def _scan(i: int, x: float, heading_deg: float, profile: str, run: str = "a") -> Scan:
    return Scan(f"{run}/{i}", run, float(i * 100), pose_matrix(x, 0.0, 0.0, math.radians(heading_deg)),
                None, "kitti", profile, "f")


def test_view_of_each_profile():
    assert view_deg("livox") == 70.4 and view_deg("livox:handheld") == 70.4 and view_deg(" LIVOX ") == 70.4
    assert view_deg("hdl64e") == 360.0 and view_deg("os1-128") == 360.0
    assert view_deg("some-real-sensor") == 360.0  # unknown label: no constraint


def test_the_sensor_table_agrees_with_the_simulator_on_every_view():
    """model.sensors carries the views (training may not import sim); the simulator casts them."""
    from model.sensors import SENSORS
    from sim.sensors import profile as sim_profile

    for name in SENSORS:
        prof = sim_profile(name)
        assert view_deg(name) == (float(prof.fov) if prof.pattern == "rosette" else 360.0), name


def test_a_narrow_sensor_counts_only_revisits_that_share_its_view():
    pos = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    head = np.radians([0.0, 60.0, 100.0, 180.0])
    cands = [np.array([], int), np.array([0]), np.array([0]), np.array([0])]
    narrow = revisit_truth(pos, head, cands, 5.0, views=np.full(4, 70.0))
    # query 1 turned 60 deg (shares the cone), query 2 turned 100, query 3 faces back
    assert narrow.in_view.tolist() == [False, True, False, False]
    wide = revisit_truth(pos, head, cands, 5.0, views=np.full(4, 360.0))
    assert wide.in_view.tolist() == [False, True, True, True]
    assert revisit_truth(pos, head, cands, 5.0).in_view.tolist() == wide.in_view.tolist()
    # a query with one match across and one ahead is in view
    two = revisit_truth(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.radians([0.0, 120.0, 10.0]),
                        [np.array([], int), np.array([], int), np.array([0, 1])], 5.0, views=np.full(3, 70.0))
    assert two.in_view.tolist() == [False, False, True]

    found = [np.array([], int), np.array([0]), np.array([0]), np.array([], int)]
    f = score_revisits(found, np.array([np.nan, 0.1, 0.2, np.nan]), narrow, ks=(1,))
    assert f["n_queries"] == 3 and f["recall_at_1"] == 66.67
    assert f["in_view"]["n_queries"] == 1 and f["in_view"]["recall_at_1"] == 100.0


def test_revisit_data_takes_each_sensors_view_and_the_report_shows_it():
    scans = [_scan(0, 0.0, 0.0, "livox", "a"), _scan(1, 0.0, 0.0, "hdl64e", "a"),
             _scan(2, 1.0, 110.0, "livox", "b"), _scan(3, 1.0, 110.0, "hdl64e", "b"),
             _scan(4, 2.0, 20.0, "livox", "c")]
    data = revisit_data("toy", scans)
    t = data.truths[5.0]
    # Livox 0 (heading 0) has Livox 4 at 20 deg; Livox 2 (110 deg) has only 0 and 4, 110 and 90
    # deg away; Livox 4 has 0; the spinning sensor's scans see all round.
    assert [x.tolist() for x in t.true] == [[2, 4], [3], [0, 4], [1], [0, 2]]
    assert t.in_view.tolist() == [True, True, False, True, True]
    s = summary(data)
    assert s["revisits_5m"] == 5 and s["in_view_5m"] == 4
    found = [np.array(sorted(c)) for c in t.true]
    row = {"profile": "all", "model": "m", "rotation": "none",
           "radii": {"5": score_revisits(found, np.zeros(5), t)}}
    text = markdown({"protocol": {"modes": ["across"], "gap_s": 30},
                     "datasets": {"toy": {"source": "toy", "summary": s, "rows": [row]}}})
    assert "in view n" in text and "in-view R@1" in text
