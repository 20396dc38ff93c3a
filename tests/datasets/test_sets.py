"""Training tuples and test sets: the protocol's thresholds, run indices and test regions."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.errors import DatasetError
from datasets.sets import (
    OXFORD_REGIONS,
    OXFORD_TEST_RUNS,
    Region,
    benchmark_sets,
    read_sets,
    write_sets,
)
from tests.datasets.helpers_data import write_run


def _dist(a: dict, b: dict) -> float:
    return float(np.hypot(a["northing"] - b["northing"], a["easting"] - b["easting"]))


def test_simulated_sets_obey_the_thresholds(small_dataset, tmp_path):
    root, summary = small_dataset
    written = write_sets(root, tmp_path / "sets")
    test = read_sets(written["test"]["file"])
    train = read_sets(written["training"]["file"])
    regions = [Region(r["northing"], r["easting"], r["half_width"]) for r in summary["test_regions"]]
    assert test["runs"] == ["run00", "run01", "run02"]
    assert [len(d) for d in test["database"]] == [summary["per_run"][r]["submaps"] for r in test["runs"]]
    n_queries = 0
    for j, queries in enumerate(test["queries"]):
        for q in queries:
            n_queries += 1
            assert any(r.contains(np.array(q["northing"]), np.array(q["easting"])) for r in regions)
            assert q["true_matches"][j] == []
            for i, db in enumerate(test["database"]):
                if i == j:
                    continue
                hits = set(q["true_matches"][i])
                for k, m in enumerate(db):
                    assert (k in hits) == (_dist(q, m) <= 25.0)
    assert n_queries == written["test"]["queries"] > 20
    assert written["test"]["queries_with_true_match"] / n_queries >= 0.7
    tuples = train["tuples"]
    assert {t["run"] for t in tuples} == {"run00", "run01"}  # all runs but the last
    assert len(tuples) > 30
    for i, t in enumerate(tuples):
        assert not any(r.contains(np.array(t["northing"]), np.array(t["easting"])) for r in regions)
        pos, near = set(t["positives"]), set(t["non_negatives"])
        assert i not in pos and i in near
        for k, u in enumerate(tuples):
            d = _dist(t, u)
            assert (k in pos) == (k != i and d <= 10.0)
            assert (k in near) == (d <= 50.0)  # everything else is a negative: beyond 50 m
    assert sum(1 for t in tuples if t["positives"]) > len(tuples) / 2


def test_region_edges_are_strict():
    reg = Region(100.0, 200.0, 150.0)
    assert reg.contains(np.array([249.99]), np.array([200.0]))[0]
    assert not reg.contains(np.array([250.0]), np.array([200.0]))[0]
    assert not reg.contains(np.array([100.0]), np.array([50.0]))[0]


def _fake_benchmark(root, inhouse: bool = True):
    """45 Oxford runs and 15 in-house runs of two submaps each (one inside, one outside a region)."""
    inside_n, inside_e = OXFORD_REGIONS[0].northing + 10, OXFORD_REGIONS[0].easting
    for k in range(45):
        run = root / "oxford" / f"2014-{k:02d}"
        rows = [(1000 * k + 1, inside_n + k * 0.1, inside_e), (1000 * k + 2, inside_n + 400, inside_e)]
        write_run(run, rows)
        write_run(run, rows, "pointcloud_20m_10overlap", "pointcloud_locations_20m_10overlap.csv")
    if inhouse:
        from datasets.sets import RESIDENTIAL_REGIONS, UNIVERSITY_REGIONS

        centres = [(5000.0, 5000.0)] * 5 + [(r.northing, r.easting) for r in RESIDENTIAL_REGIONS[:1]] * 5 \
            + [(r.northing, r.easting) for r in UNIVERSITY_REGIONS[:1]] * 5
        for k, (n, e) in enumerate(centres):
            run = root / "inhouse_datasets" / f"{['business', 'residential', 'university'][k // 5]}_{k:02d}"
            rows = [(k * 10 + 1, n + 1.0, e), (k * 10 + 2, n + 300.0, e)]
            write_run(run, rows, "pointcloud_25m_25", "pointcloud_centroids_25.csv")
            write_run(run, rows, "pointcloud_25m_10", "pointcloud_centroids_10.csv")


def test_real_benchmark_runs_and_regions(tmp_path):
    _fake_benchmark(tmp_path)
    sets = benchmark_sets(tmp_path)
    assert set(sets) == {"test_oxford", "training_baseline", "test_business", "test_residential",
                         "test_university", "training_refined"}
    ox = sets["test_oxford"]
    assert ox["runs"] == [f"2014-{k:02d}" for k in OXFORD_TEST_RUNS] and len(ox["runs"]) == 23
    assert all(len(d) == 2 for d in ox["database"])
    assert all(len(q) == 1 for q in ox["queries"])  # only the submap inside the region is a query
    q = ox["queries"][0][0]
    assert q["file"] == "oxford/2014-05/pointcloud_20m/5001.bin"
    assert all(m == [0] for i, m in enumerate(q["true_matches"]) if i != 0)
    base = sets["training_baseline"]["tuples"]
    assert len(base) == 44  # runs 0..43 (all but the last), outside the regions only
    assert all(t["file"].startswith("oxford/") and "10overlap" in t["file"] for t in base)
    assert all(len(t["positives"]) == 43 for t in base)  # the same spot in every other run
    assert [len(s) for s in sets["test_business"]["queries"]] == [2] * 5  # business: all are queries
    assert [len(s) for s in sets["test_residential"]["queries"]] == [1] * 5
    refined = sets["training_refined"]
    assert refined["positive_radius"] == 12.5
    inhouse = [t for t in refined["tuples"] if t["file"].startswith("inhouse_datasets/")]
    assert len(inhouse) == 10 and not any("business" in t["file"] for t in inhouse)


def test_real_benchmark_needs_enough_runs(tmp_path):
    for k in range(10):
        write_run(tmp_path / "oxford" / f"r{k}", [(k + 1, 0.0, 0.0)])
    with pytest.raises(DatasetError, match="10 run folders, the protocol picks run index 44"):
        benchmark_sets(tmp_path)


def test_benchmark_without_inhouse_and_written_files(tmp_path):
    _fake_benchmark(tmp_path / "bench", inhouse=False)
    summary = write_sets(tmp_path / "bench", tmp_path / "out")
    assert set(summary) == {"test_oxford", "training_baseline"}
    assert summary["test_oxford"]["queries"] == 23 and summary["test_oxford"]["queries_with_true_match"] == 23
    assert read_sets(tmp_path / "out" / "test_oxford.json")["runs"][0] == "2014-05"
