"""Sensor profiles, attitudes, dense raw scans and kinds of town."""

from __future__ import annotations

import time

import numpy as np
import pytest

from datasets.layout import read_dataset_json, read_scan_poses
from model.errors import ConfigError, PointCountError
from model.io import read_scan
from model.preprocess import prepare
from model.sensors import SENSORS, prepare_config
from sim.kinds import KINDS
from sim.lidar import Lidar, LidarConfig
from sim.sensors import PROFILES, SensorProfile, matrix_rpy, profile, rpy_matrix
from sim.synth import _Carry, scan_pose, synthesize, vehicle_attitude
from sim.town import BUILDING, CAR, VEGETATION, Town, TownConfig, kind_config

# (rays hit at least this share of rays x (1 - dropout)) from a street of the small town
MIN_HIT_SHARE = {"hdl64e": 0.85, "vlp16": 0.75, "hdl32e": 0.8, "os1-128": 0.7, "os0-64": 0.55, "livox": 0.6}


@pytest.fixture(scope="module")
def street():
    town = Town(TownConfig(3, 3, 85.0), 0)
    mesh, labels = town.scene(0)
    x, y = float(town.xs[1] + 3), float(town.ys[1] + 40)
    return town, Lidar(mesh, labels), np.array([x, y, float(town.ground_height(x, y)) + 1.73])


def _elevation(points):
    return np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))


def test_profiles_are_named_as_in_prepare():
    assert set(PROFILES) == set(SENSORS)
    assert profile("OS1-128:handheld") is PROFILES["os1-128"]
    with pytest.raises(ConfigError, match="unknown sensor 'hdl99'.*vlp16"):
        profile("hdl99")
    with pytest.raises(ConfigError, match="rosette needs"):
        SensorProfile("bad", pattern="rosette", fov=200, rate=10)


@pytest.mark.parametrize("name", [n for n, p in PROFILES.items() if p.pattern == "spinning"])
def test_spinning_scan_has_its_beams_and_vertical_view(street, name):
    town, lidar, pos = street
    p = PROFILES[name]
    pts, refl = lidar.with_profile(p).scan(pos, 0.4, np.random.default_rng(0))
    # a return lies on its ray: its elevation is exactly one of the beams'
    el = _elevation(pts)
    beams = np.asarray(p.elevations)
    nearest = np.abs(el[:, None] - beams[None]).min(axis=1)
    assert nearest.max() < 1e-6
    hit_beams = len(np.unique(np.abs(el[:, None] - beams[None]).argmin(axis=1)))
    assert hit_beams >= 0.85 * p.beams, (hit_beams, p.beams)
    lo, hi = p.vertical_fov
    assert el.min() >= lo - 1e-6 and el.max() <= hi + 1e-6
    assert hi - lo == pytest.approx({"hdl64e": 26.8, "vlp16": 30, "hdl32e": 41.34, "os1-128": 45,
                                     "os0-64": 90}[name])
    rays = p.beams * p.azimuth_steps
    assert MIN_HIT_SHARE[name] * rays * (1 - p.dropout) < len(pts) <= rays * (1 - p.dropout) * 1.02
    r = np.linalg.norm(pts, axis=1)
    assert r.min() > p.min_range - 0.2 and r.max() < p.max_range + 0.2
    assert refl.min() >= 0 and refl.max() <= 1


def test_hdl64e_profile_is_the_old_lidar(street):
    town, lidar, pos = street
    old = Lidar(lidar.mesh, lidar.labels, LidarConfig())  # the model every earlier dataset used
    a = old.scan(pos, 0.4, np.random.default_rng(3), azimuth_steps=2048)
    b = lidar.with_profile(PROFILES["hdl64e"]).scan(pos, 0.4, np.random.default_rng(3))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_a_yaw_rotation_is_the_yaw(street):
    town, lidar, pos = street
    a, _ = lidar.scan(pos, 1.1, np.random.default_rng(5))
    b, _ = lidar.scan(pos, 0.0, np.random.default_rng(5), rotation=rpy_matrix(0, 0, 1.1))
    assert len(a) == len(b) and np.allclose(a, b, atol=1e-9)


def test_livox_covers_its_cone_and_never_repeats(street):
    town, lidar, pos = street
    p = PROFILES["livox"]
    pts, _ = lidar.with_profile(p).scan(pos, 0.4, np.random.default_rng(0), time=3.0)
    off = np.degrees(np.arccos(pts[:, 0] / np.linalg.norm(pts, axis=1)))
    assert off.max() <= p.fov / 2 + 1e-6 and off.max() > p.fov / 2 - 1  # a 70 degree cone ahead
    assert 0.6 * p.rays_per_scan < len(pts) <= p.rays_per_scan

    def cells(t0, seconds):
        d = np.concatenate([p.directions(None, t0 + k * p.period) for k in range(int(round(seconds / p.period)))])
        a = np.degrees(np.arccos(np.clip(d[:, 0], -1, 1)))
        phi = np.arctan2(d[:, 2], d[:, 1])
        return set(zip(np.floor(a * np.cos(phi) / 0.5).astype(int), np.floor(a * np.sin(phi) / 0.5).astype(int), strict=True))

    cone = len(cells(100.0, 5.0))  # half-degree cells of the whole cone
    one, ten = len(cells(0.0, 0.1)) / cone, len(cells(0.0, 1.0)) / cone
    assert one < 0.8 and ten > 0.98, (one, ten)  # one scan leaves gaps that later scans fill
    # successive scans fall between each other's rays: no direction comes back
    d0, d1 = p.directions(None, 0.0), p.directions(None, p.period)
    assert np.abs(d0 - d1).max(axis=1).mean() > 0.05
    assert not np.allclose(p.directions(None, 7.0), p.directions(None, 7.0 + 60 * p.period), atol=1e-3)


def test_each_profile_prepares_on_a_vehicle_and_handheld(street):
    town, lidar, pos = street
    for name, p in PROFILES.items():
        for mount in ("vehicle", "handheld"):
            # a handheld Livox pointed at the floor sees nothing but floor (prepare rightly refuses
            # that): of several carried poses most must prepare; every other sensor, every pose
            ok = 0
            poses = (3.0, 20.0, 41.0, 77.0) if mount == "handheld" else (3.0,)
            for s in poses:
                where, rot = scan_pose(town, pos[0], pos[1], 0.4, s, p.height, mount, "terrain", None,
                                       _Carry(np.random.default_rng(2)))
                pts, _ = lidar.with_profile(p).scan(where, 0.4, np.random.default_rng(0), rotation=rot)
                try:
                    ok += prepare(pts, prepare_config(name, mount)).shape == (4096, 3)
                except PointCountError:
                    pass
            assert ok == len(poses) if (p.pattern == "spinning" or mount == "vehicle") else ok >= len(poses) / 2, \
                (name, mount, ok)


class _Slope:
    """A ground rising 5 % to the east."""

    @staticmethod
    def ground_height(x, y):
        return 0.05 * np.asarray(x, dtype=float)


def test_vehicle_attitude_follows_the_slope():
    roll, pitch = vehicle_attitude(_Slope(), 10.0, 0.0, 0.0)  # driving east, uphill: nose up
    assert roll == pytest.approx(0, abs=1e-12) and pitch == pytest.approx(-np.arctan(0.05))
    roll, pitch = vehicle_attitude(_Slope(), 10.0, 0.0, np.pi / 2)  # north: the left (west) side is low
    assert roll == pytest.approx(-np.arctan(0.05)) and pitch == pytest.approx(0, abs=1e-12)
    pos, rot = scan_pose(_Slope(), 10.0, 0.0, 0.0, 0.0, 1.73, "vehicle", "terrain")
    assert np.allclose(rot @ [0, 0, 1], [-np.sin(np.arctan(0.05)), 0, np.cos(np.arctan(0.05))])
    assert np.allclose(pos, [10.0, 0.0, 0.5] + rot[:, 2] * 1.73)
    pos, rot = scan_pose(_Slope(), 10.0, 0.0, 0.3, 0.0, 1.73, "vehicle", "level")
    assert rot is None and np.allclose(pos, [10, 0, 0.5 + 1.73])


def test_rpy_round_trips():
    rng = np.random.default_rng(0)
    for roll, pitch, yaw in rng.uniform([-np.pi, -np.pi / 2 + 0.01, -np.pi], [np.pi, np.pi / 2 - 0.01, np.pi], (50, 3)):
        r = rpy_matrix(roll, pitch, yaw)
        assert np.allclose(r @ r.T, np.eye(3)) and np.linalg.det(r) == pytest.approx(1)
        assert np.allclose(matrix_rpy(r), (roll, pitch, yaw))
    assert np.allclose(rpy_matrix(*matrix_rpy(rpy_matrix(0.3, np.pi / 2, 1.0))), rpy_matrix(0.3, np.pi / 2, 1.0))


def test_handheld_turns_through_every_orientation():
    carry = _Carry(np.random.default_rng(4))
    ups = np.array([carry.rotation(s, 0.0)[:, 2] for s in np.arange(0, 400, 1.5)])
    tilt = np.degrees(np.arccos(np.clip(ups[:, 2], -1, 1)))
    assert (tilt > 30).mean() > 0.5 and tilt.max() > 150  # mostly far from upright, upside down at times
    assert np.percentile(np.abs(np.diff(ups, axis=0)).max(axis=1), 90) < 0.5  # smooth along the walk


def test_dense_scans_for_several_sensors(tmp_path):
    """Raw scans every 30 m (so the test stays short) for two sensors, one of them handheld."""
    out = tmp_path / "ds"
    summary = synthesize(out, size="small", runs=1, seed=2, kind="suburb",
                         sensors=("os0-64", "vlp16:handheld"), scan_spacing=30.0)
    meta = read_dataset_json(out)
    assert meta["sensor"] == "os0-64" and meta["kind"] == "suburb" and meta["config"]["attitude"] == "terrain"
    assert meta["extra_sensors"] == {"vlp16:handheld": {"scan_dir": "velodyne_vlp16_handheld",
                                                        "poses": "scan_poses_vlp16_handheld.csv"}}
    town = Town(kind_config(TownConfig(3, 3, 85.0), "suburb"), 2)
    length = summary["per_run"]["run00"]["length_m"]
    for sensor in (None, "vlp16:handheld"):
        poses = read_scan_poses(out / "run00", sensor)
        assert len(poses) == summary["raw_scans"] == int(length // 30) + 1
        gaps = [np.hypot(b.x - a.x, b.y - a.y) for a, b in zip(poses[:-1], poses[1:], strict=True)]
        assert 25 < np.median(gaps) <= 30.5
        ups = []
        for p in poses:
            pts = read_scan(p.path, "kitti")
            world = pts @ p.rotation.T + [p.x, p.y, p.z]
            # the pose puts the scan where the town is: its lowest returns lie on the ground
            low = world[world[:, 2] < np.percentile(world[:, 2], 3)]
            assert np.median(np.abs(low[:, 2] - town.ground_height(low[:, 0], low[:, 1]))) < 0.15
            ups.append(p.rotation[:, 2])
        tilt = np.degrees(np.arccos(np.clip(np.array(ups)[:, 2], -1, 1)))
        if sensor is None:  # a car on suburban hills: tilted a little, never much
            assert 0.05 < tilt.max() < 8
        else:  # handheld: anything
            assert tilt.max() > 45
    header = (out / "run00" / "scan_poses.csv").read_text().splitlines()[0]
    assert header == "timestamp,x,y,z,yaw,roll,pitch"


def test_each_kind_builds_in_seconds():
    counts = {}
    for kind in KINDS:
        start = time.perf_counter()
        town = Town(kind_config(TownConfig(3, 3, 85.0), kind), 0)
        mesh, labels = town.scene(0)
        assert time.perf_counter() - start < 5.0, kind
        counts[kind] = np.bincount(labels, minlength=7)
        assert len(mesh.faces) > 20_000 and mesh.vertices[mesh.faces].shape[0] == len(labels)
    classic = counts["classic"]
    assert counts["downtown"][BUILDING] > 20 * classic[BUILDING]  # facade ledges, ribs, balconies
    assert counts["suburb"][VEGETATION] > 2 * classic[VEGETATION]  # gardens, clusters, hedges
    assert counts["campus"][VEGETATION] > 2 * classic[VEGETATION]
    assert counts["industrial"][CAR] > classic[CAR]  # trucks in the yards
    suburb = Town(kind_config(TownConfig(3, 3, 85.0), "suburb"), 0)
    assert suburb._roofs and suburb.config.ground_amplitude == KINDS["suburb"].ground_amplitude
    with pytest.raises(ConfigError, match="unknown town kind 'harbour'"):
        Town(TownConfig(kind="harbour"))


def test_the_classic_kind_is_the_old_town():
    a, b = Town(TownConfig(3, 3, 85.0), 0), Town(kind_config(TownConfig(3, 3, 85.0), "classic"), 0)
    ma, _ = a.scene(1)
    mb, _ = b.scene(1)
    assert np.array_equal(ma.vertices, mb.vertices) and not a._free and not a._bushes and not a.truck_slots


def test_bad_synth_options(tmp_path):
    with pytest.raises(ConfigError, match="unknown sensor"):
        synthesize(tmp_path / "a", runs=1, sensors=("vlp17",))
    with pytest.raises(ConfigError, match="unknown mount 'drone'"):
        synthesize(tmp_path / "a", runs=1, sensors=("vlp16:drone",))
    with pytest.raises(ConfigError, match="scan spacing"):
        synthesize(tmp_path / "a", runs=1, scan_spacing=0.0)
    with pytest.raises(ConfigError, match="each sensor once"):
        synthesize(tmp_path / "a", runs=1, sensors=("vlp16", "VLP16:vehicle"))
    assert not (tmp_path / "a").exists()


def test_handheld_scans_keep_walking_pace(tmp_path):
    out = tmp_path / "ds"
    synthesize(out, size="small", runs=1, seed=0, sensors=("livox:handheld",), scan_spacing=60.0)
    poses = read_scan_poses(out / "run00")
    s = np.cumsum([0] + [np.hypot(b.x - a.x, b.y - a.y) for a, b in zip(poses[:-1], poses[1:], strict=True)])
    speed = np.diff(s) / (np.diff([p.timestamp for p in poses]) / 1e6)
    assert np.allclose(np.diff([p.timestamp for p in poses]) / 1e6, 60.0 / 1.4, atol=1e-5)  # 60 m of route
    assert speed.max() < 1.41  # chords: never faster than the walk along the route
    assert read_dataset_json(out)["config"]["attitude"] == "terrain"  # dense scans: terrain by default
