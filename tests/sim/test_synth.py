"""The simulated town: format, determinism, revisits at varied headings, atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

import sim.synth as synth
from datasets.errors import DatasetError
from datasets.layout import SUBMAP_BYTES, load_submap, read_runs, read_scan_poses
from model.io import read_scan
from model.preprocess import is_benchmark_form
from sim.lidar import to_frame, to_world
from sim.synth import synthesize
from sim.town import Town, TownConfig


def test_submaps_are_in_benchmark_form(small_dataset):
    root, summary = small_dataset
    runs = read_runs(root)
    assert len(runs) == 3 and summary["runs"] == 3
    for name, submaps in runs.items():
        assert 30 <= len(submaps) <= 80, name
        stamps = [m.timestamp for m in submaps]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert all(m.heading is not None and abs(m.heading) <= np.pi + 1e-6 for m in submaps)  # 6 decimals
        for m in submaps:
            assert m.path.stat().st_size == SUBMAP_BYTES
            pts = load_submap(m)
            assert pts.shape == (4096, 3) and pts.dtype == np.float64
            assert np.abs(pts.mean(axis=0)).max() < 1e-9
            assert np.abs(pts).max() <= 1.0
            assert is_benchmark_form(pts)
            assert len(np.unique(pts, axis=0)) > 3000  # real structure, not a few repeated points
    assert summary["submaps"] == sum(len(v) for v in runs.values())


def test_raw_scans_are_kitti_in_the_sensor_frame(small_dataset):
    root, summary = small_dataset
    total = 0
    for run in ("run00", "run01", "run02"):
        poses = read_scan_poses(root / run)
        assert len(poses) >= 3
        total += len(poses)
        pts = read_scan(poses[0].path, "kitti")
        assert 40_000 < len(pts) < 131_072  # 64 x 2048 rays, minus misses and drop-outs
        rng = np.hypot(pts[:, 0], pts[:, 1])
        assert rng.min() > 2.0 and rng.max() < 100.5
        # the sensor frame: the ground lies about 1.73 m below the sensor
        assert abs(np.percentile(pts[:, 2], 5) + 1.73) < 0.5
    assert total == summary["raw_scans"]


def test_same_seed_same_bytes(small_dataset, tmp_path):
    root, _ = small_dataset
    # a run depends only on the town and its own seeded draws, so a one-run dataset repeats run00
    again = tmp_path / "again"
    synthesize(again, size="small", runs=1, seed=0)
    a = sorted(p.relative_to(root / "run00") for p in (root / "run00").rglob("*") if p.is_file())
    b = sorted(p.relative_to(again / "run00") for p in (again / "run00").rglob("*") if p.is_file())
    assert a == b and len(a) > 40
    for rel in a:
        assert (root / "run00" / rel).read_bytes() == (again / "run00" / rel).read_bytes(), rel


def test_seed_changes_the_town():
    a, b = Town(TownConfig(), 0), Town(TownConfig(), 1)
    assert a.buildings != b.buildings
    assert Town(TownConfig(), 0).buildings == a.buildings


def test_objects_change_between_runs_but_the_town_does_not():
    town = Town(TownConfig(), 3)
    m0, _ = town.scene(0)
    m1, _ = town.scene(1)
    static = town.static.count
    assert np.array_equal(m0.vertices[:static], m1.vertices[:static])
    cars0, cars1 = town.run_parts(0), town.run_parts(1)
    assert cars0.count > 0 and cars1.count > 0
    assert cars0.count != cars1.count or not np.array_equal(np.concatenate(cars0.vertices),
                                                             np.concatenate(cars1.vertices))


def test_runs_revisit_places_at_varied_headings(small_dataset):
    root, summary = small_dataset
    runs = read_runs(root)
    names = list(runs)
    rel, matched, queries = [], 0, 0
    regions = summary["test_regions"]
    for a in names:
        for q in runs[a]:
            inside = any(abs(q.northing - r["northing"]) < r["half_width"]
                         and abs(q.easting - r["easting"]) < r["half_width"] for r in regions)
            if not inside:
                continue
            queries += 1
            best = None
            for b in names:
                if b == a:
                    continue
                for m in runs[b]:
                    d = np.hypot(q.northing - m.northing, q.easting - m.easting)
                    if d <= 25 and (best is None or d < best[0]):
                        best = (d, m)
            if best is not None:
                matched += 1
                rel.append(np.rad2deg(abs(np.angle(np.exp(1j * (q.heading - best[1].heading))))))
    assert queries >= 30
    assert matched / queries >= 0.7, (matched, queries)
    rel = np.array(rel)
    # the same street both ways and crossings: some near 0, some near 180, some in between
    assert (rel < 45).sum() >= 5 and (rel > 135).sum() >= 5 and ((rel > 45) & (rel < 135)).sum() >= 2
    assert summary["revisit_fraction"] > 0.5


def test_frames_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3))
    pos, yaw = np.array([10.0, -3.0, 1.7]), 2.1
    world = to_world(pts, pos, yaw)
    assert np.allclose(to_frame(world, pos, yaw), pts)
    # a frame turned by yaw sees the world's east axis at -yaw
    east = to_frame(np.array([pos + [1, 0, 0]]), pos, yaw)[0]
    assert np.allclose(east, [np.cos(-yaw), np.sin(-yaw), 0])


def test_a_failure_leaves_nothing_behind(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = synth.prepare

    def failing(points, config):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("boom")
        return real(points, config)

    monkeypatch.setattr(synth, "prepare", failing)
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="boom"):
        synthesize(out, size="small", runs=1, seed=0)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="not empty"):
        synthesize(tmp_path / "ds", size="small", runs=1)
    assert (tmp_path / "ds" / "keep.txt").read_text() == "x"
