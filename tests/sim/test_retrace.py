"""``retrace``: a last run that drives an earlier run's route the other way round, on the inner lane.

Issue 11 measures recall on opposite-direction revisits within 5 m; runs on their own routes
rarely give any (cars keep right, so opposite cars are 3.6-9.2 m apart, and only where two
routes share a street). These tests check the geometry of the retrace (on the trajectories,
no ray casting: fast), that a dataset made with it is what it says, that the option leaves
every dataset made without it unchanged, and its errors.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from scipy.spatial import cKDTree

from datasets.layout import read_dataset_json, read_runs
from model.errors import ConfigError
from sim.cli import main
from sim.synth import _trajectory, size_config, synthesize
from sim.town import LANE_OFFSETS, Town

# sha256 of dataset.json and every run's pose tables of ``synthesize(size="small", seed=0)``,
# recorded before ``retrace`` existed: the default must keep every existing seed's bytes
SMALL_SEED0_DIGESTS = {
    "dataset.json": "b5d21e82ba148158612eb68c8f71ff8da3c7f606bc73b77cec3daf20cd2a5cc2",
    "run00/pointcloud_locations_20m.csv": "c5a102045920f2b113964028cd48f1dcb519c458c57066093ab0214299e620fa",
    "run00/scan_poses.csv": "7bffb6f1fe4a0ac339843c86a4e6939dc32e2c4eafc2a9a86d0f5a753eb6ead6",
    "run01/pointcloud_locations_20m.csv": "1ddaf64fbf3a0285f00384cdac9c48274d20fc8578938854671f371f562cc7fd",
    "run01/scan_poses.csv": "069e29160dd00b4489a08c784400f3ad44f0d8cd8dab8a604e47bb113e8bc8aa",
    "run02/pointcloud_locations_20m.csv": "0fd0bbe81acdbff07c659df395f189666c7446623201e019be9c8abd59493450",
    "run02/scan_poses.csv": "d1cc1db04aad116ab6c635a1843347850c7efef4555f82ed87d7bed934a9bbc7",
}


def _heading_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


def test_the_default_keeps_the_small_towns_bytes(small_dataset):
    root, summary = small_dataset
    found = {rel: hashlib.sha256((root / rel).read_bytes()).hexdigest() for rel in SMALL_SEED0_DIGESTS}
    assert found == SMALL_SEED0_DIGESTS
    assert "retrace" not in read_dataset_json(root)["config"] and "retrace" not in summary


@pytest.mark.parametrize("seed, runs, earlier", [(0, 3, 0), (7, 3, 1)])
def test_the_retrace_drives_the_earlier_route_the_other_way_on_the_inner_lane(seed, runs, earlier):
    config = size_config("small", runs=runs, retrace=earlier)
    plain = size_config("small", runs=runs)
    town = Town(config.town, seed)
    for r in range(runs - 1):  # the other runs: exactly as without the option
        a, b = _trajectory(town, config, seed, r, 2.0), _trajectory(town, plain, seed, r, 2.0)
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("s", "xy", "yaw", "timestamp"))
    them = _trajectory(town, config, seed, earlier, 2.0)
    back = _trajectory(town, config, seed, runs - 1, 2.0)
    assert not np.array_equal(back.xy, _trajectory(town, plain, seed, runs - 1, 2.0).xy)
    assert np.all(np.diff(back.timestamp) > 0) and back.s[0] == 0.0
    assert abs(back.length - them.length) < 0.1 * them.length  # the same streets, all of them
    # it starts where the earlier run stopped and ends where it started (across the street)
    assert np.hypot(*(back.xy[0] - them.xy[-1])) < 7.0 and np.hypot(*(back.xy[-1] - them.xy[0])) < 7.0
    dist, idx = cKDTree(them.xy).query(back.xy)
    turn = _heading_deg(back.yaw, them.yaw[idx])
    assert np.median(turn) > 178 and (turn > 135).mean() > 0.95  # opposite, but for the corners
    # keeping right on the inner lane: 1.8 + 1.8 m from the earlier car on its inner lane,
    # 1.8 + 4.6 m where it had changed lanes; never farther
    inner, outer = LANE_OFFSETS[0] * 2, LANE_OFFSETS[0] + LANE_OFFSETS[1]
    assert dist.max() < outer + 0.3 and np.median(dist) == pytest.approx(inner, abs=0.3)
    assert ((dist <= 5.0) & (turn > 135)).mean() > 0.9  # these seeds' earlier runs mostly kept inside


def test_the_retrace_starts_at_the_same_place_whatever_the_spacing():
    config = size_config("small", runs=2, retrace=0)
    town = Town(config.town, 0)
    coarse, fine = _trajectory(town, config, 0, 1, 5.0), _trajectory(town, config, 0, 1, 1.0)
    assert np.hypot(*(coarse.xy[0] - fine.xy[0])) < 1.0
    assert coarse.timestamp[0] == pytest.approx(fine.timestamp[0], abs=0.2e6)


def test_a_retrace_dataset(small_dataset, tmp_path):
    root, _ = small_dataset
    out = tmp_path / "retrace"
    summary = synthesize(out, size="small", runs=2, seed=0, retrace=0)
    assert summary["retrace"] == {"run": "run01", "of": "run00"}
    assert read_dataset_json(out)["config"]["retrace"] == 0
    # run00 is byte for byte the plain town's
    files = sorted(p.relative_to(root / "run00") for p in (root / "run00").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(out / "run00") for p in (out / "run00").rglob("*") if p.is_file())
    assert all((root / "run00" / f).read_bytes() == (out / "run00" / f).read_bytes() for f in files)
    runs = read_runs(out)
    there = np.array([(m.easting, m.northing, m.heading) for m in runs["run00"]])
    back = np.array([(m.easting, m.northing, m.heading) for m in runs["run01"]])
    dist, idx = cKDTree(there[:, :2]).query(back[:, :2])
    turn = _heading_deg(back[:, 2], there[idx, 2])
    # submaps 10 m apart: the nearest of the other run within 3.6 m across and 5 m along
    assert (dist < 7.0).all() and np.median(turn) > 175
    assert summary["relative_heading_deg"]["135-180"] > 0.8 * summary["submaps"]


def test_retrace_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match="run 2 is not an earlier run than the last"):
        size_config("small", retrace=2)  # 3 runs: run02 is the last, it cannot retrace itself
    with pytest.raises(ConfigError, match="expected 0 to 1"):
        size_config("small", retrace=-1)
    with pytest.raises(ConfigError, match="at least 2 runs"):
        size_config("small", runs=1, retrace=0)
    with pytest.raises(ConfigError, match="the number of an earlier run"):
        size_config("small", retrace=True)  # type: ignore[arg-type]
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    assert "--retrace RUN" in capsys.readouterr().out
    assert main(["synth", "--out", str(tmp_path / "a"), "--runs", "2", "--retrace", "1"]) == 8
    assert "retrace: run 1 is not an earlier run than the last (run01); expected 0 to 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "a"), "--retrace", "first"])
    assert exc.value.code == 2
    assert not (tmp_path / "a").exists()
