"""The registration settings of a map's stored clouds: in the manifest, and used for its queries.

A map is built with its sensor profile's registration range (``rpr-index build --sensor livox``:
100 m), the manifest's ``registration`` records it, and the index's queries are prepared with it.
An index built before the field existed reads as the 60 m defaults of its time; a malformed
entry is refused with IndexCorruptError when the index is opened.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from index import cli
from index.build import _init_work, _load_work, add_to_index, build_index, remove_from_index
from index.errors import IndexCorruptError, IndexMismatchError
from index.manifest import MANIFEST_FILE
from index.registration_settings import (
    CLOUD_FIELDS,
    LEGACY_SETTINGS,
    MANIFEST_KEY,
    config_from_settings,
    manifest_registration,
    registration_config_for_sensor,
    settings_of,
)
from index.store import MapIndex
from index.verification import prepare_query, verify
from model.io import read_scan, write_kitti
from model.preprocess import PrepareConfig
from model.sensors import DEFAULT_REGISTRATION_RANGE, prepare_config
from registration import RegCloud, RegistrationConfig
from registration import prepare as prepare_registration
from tests.index.helpers import HistogramEncoder

REACH_M = 115.0  # the scans' returns reach past the Livox range (100 m) and far past 60 m
LIVOX = registration_config_for_sensor("livox")


def _world(rng: np.random.Generator) -> np.ndarray:
    """Ground and boxes along a 160 m street, so that scans see structure out to ``REACH_M``."""
    gx, gy = np.meshgrid(np.arange(-130, 170, 1.5), np.arange(-120, 120, 1.5))
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    boxes = []
    for _ in range(60):
        c = np.array([rng.uniform(-110, 150), rng.choice([-1, 1]) * rng.uniform(6, 100)])
        size = rng.uniform([2, 2, 3], [8, 8, 12])
        pts = rng.uniform(-0.5, 0.5, (300, 3)) * size
        face = rng.integers(0, 2, 300)
        pts[np.arange(300), face] = np.sign(pts[np.arange(300), face]) * size[face] / 2
        boxes.append(pts + [c[0], c[1], size[2] / 2])
    return np.concatenate([ground, *boxes])


def write_far_scans(root: Path, xs: list[float], seed: int = 0) -> Path:
    """A scan folder (``poses.csv`` + KITTI ``.bin``) of sensor-frame scans taken at ``xs``
    (1.8 m up, facing +x), each holding the world's points within ``REACH_M``."""
    rng = np.random.default_rng(seed)
    world = _world(rng)
    root.mkdir(parents=True)
    rows = ["file,timestamp,x,y,z,yaw"]
    for i, x in enumerate(xs):
        local = world - [x, 0.0, 1.8]
        local = local[np.linalg.norm(local, axis=1) < REACH_M] + rng.normal(0, 0.01, (1, 3))
        write_kitti(root / f"{i:06d}.bin", local, np.zeros(len(local)))
        rows.append(f"{i:06d}.bin,{1000 + i},{x},0,1.8,0")
    (root / "poses.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="module")
def far_scans(tmp_path_factory) -> Path:
    return write_far_scans(tmp_path_factory.mktemp("far") / "scans", [0.0, 4.0, 8.0, 12.0])


@pytest.fixture(scope="module")
def livox_index(far_scans, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("livox") / "idx"
    build_index(far_scans, out, HistogramEncoder(), progress=False, workers=0,
                prepare_config=prepare_config("livox"), registration_config=LIVOX)
    return out


@pytest.fixture(scope="module")
def default_index(far_scans, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("default") / "idx"
    build_index(far_scans, out, HistogramEncoder(), progress=False, workers=0)
    return out


def _copy(index_dir: Path, to: Path) -> Path:
    shutil.copytree(index_dir, to)
    return to


def _edit_manifest(index_dir: Path, edit) -> None:
    path = index_dir / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    edit(manifest)
    path.write_text(json.dumps(manifest))


def _reach(index_dir: Path) -> list[float]:
    """Each stored cloud's farthest point, metres (stored as int16: a few mm off)."""
    with MapIndex.open(index_dir, expected_spec=None) as mi:
        return [float(np.linalg.norm(RegCloud.from_compact(mi.cloud(i).arrays).points, axis=1).max())
                for i in mi.ids()]


def test_the_settings_round_trip_through_json():
    for cfg in (RegistrationConfig(), LIVOX,
                RegistrationConfig(voxel=0.5, max_range=None, max_keypoints=500, feature_radius=2.5,
                                   level_min_tilt=5.0)):
        settings = settings_of(cfg)
        assert tuple(settings) == CLOUD_FIELDS
        again = config_from_settings(json.loads(json.dumps(settings)))
        assert settings_of(again) == settings
        # only the cloud fields travel; the rest are the defaults
        assert replace(again, **{k: getattr(RegistrationConfig(), k) for k in CLOUD_FIELDS}) == RegistrationConfig()


def test_old_indexes_mean_todays_defaults_and_the_sensor_table_agrees_with_registration():
    assert LEGACY_SETTINGS == settings_of(RegistrationConfig())
    assert DEFAULT_REGISTRATION_RANGE == RegistrationConfig().max_range == 60.0
    assert LIVOX.max_range == 100.0 and LIVOX.feature_radius == 5.0
    assert settings_of(replace(LIVOX, max_range=60.0, feature_radius=None)) == LEGACY_SETTINGS
    for name in ("hdl64e", "vlp16", "hdl32e", "os1-128", "os0-64", "os0-64:handheld", None):
        assert settings_of(registration_config_for_sensor(name)) == LEGACY_SETTINGS, name
    assert set(CLOUD_FIELDS) <= {f.name for f in fields(RegistrationConfig)}


def test_the_cloud_fields_are_exactly_what_changes_a_prepared_cloud(far_scans):
    """Each of CLOUD_FIELDS changes registration.prepare's output; no other field does (so the
    manifest records all that shapes a stored cloud, and nothing that does not)."""
    scan = read_scan(far_scans / "000001.bin", "kitti")[:, :3]
    tilted = scan @ np.array([[1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)], [0, math.sin(0.3), math.cos(0.3)]]).T

    def compact(points, cfg):
        return {k: np.asarray(v).tobytes() for k, v in prepare_registration(points, cfg).to_compact().items()}

    base = RegistrationConfig()
    changed = {"voxel": 0.8, "max_range": 40.0, "max_keypoints": 200, "feature_radius": 2.0, "level_min_tilt": 0.0}
    assert set(changed) == set(CLOUD_FIELDS)
    for name, value in changed.items():
        points = tilted if name == "level_min_tilt" else scan
        assert compact(points, replace(base, **{name: value})) != compact(points, base), name
    others = {"n_seeds": 16, "consensus": 8, "ransac_samples": 50, "fine_method": "PLANE_ICP", "fine_iterations": 3,
              "fine_min_inliers": 9, "fine_candidates": None, "early_exit_inliers": 20, "seed": 3,
              "max_matches": 100}
    assert compact(scan, replace(base, **others)) == compact(scan, base)


def test_a_livox_build_records_100_m_and_its_clouds_reach_past_60_m(livox_index):
    manifest = json.loads((livox_index / MANIFEST_FILE).read_text())
    assert manifest[MANIFEST_KEY] == settings_of(LIVOX) and manifest[MANIFEST_KEY]["max_range"] == 100.0
    assert manifest[MANIFEST_KEY]["feature_radius"] == 5.0
    assert manifest["preprocess"]["crop_radius"] == 100.0
    with MapIndex.open(livox_index, expected_spec=None) as mi:
        assert settings_of(mi.registration_config) == settings_of(LIVOX)
        assert mi.info()["registration"] == {**settings_of(LIVOX), "recorded": True}
    reach = _reach(livox_index)
    assert len(reach) == 4 and max(reach) < 100.05 and min(reach) > 90.0


def test_a_default_build_records_60_m(default_index):
    manifest = json.loads((default_index / MANIFEST_FILE).read_text())
    assert manifest[MANIFEST_KEY] == LEGACY_SETTINGS
    reach = _reach(default_index)
    assert max(reach) < 60.05 and min(reach) > 55.0


def test_an_index_built_before_the_field_keeps_working_with_the_old_defaults(default_index, far_scans, tmp_path):
    old = _copy(default_index, tmp_path / "old")
    _edit_manifest(old, lambda m: m.pop(MANIFEST_KEY))
    assert settings_of(manifest_registration(json.loads((old / MANIFEST_FILE).read_text()))) == LEGACY_SETTINGS
    query = read_scan(far_scans / "000002.bin", "kitti")
    with MapIndex.open(old, expected_spec=None) as mi, MapIndex.open(default_index, expected_spec=None) as new:
        assert settings_of(mi.registration_config) == LEGACY_SETTINGS
        assert mi.info()["registration"] == {**LEGACY_SETTINGS, "recorded": False}
        prepared = prepare_query(query, mi.registration_config)
        assert prepared.config.max_range == 60.0
        verdict = verify(mi, prepared, [0, 1, 3])
        same = verify(new, query, [0, 1, 3])  # the same clouds, recorded: the same answer
        assert [c.id for c in verdict.candidates] == [c.id for c in same.candidates]
        assert [c.inliers for c in verdict.candidates] == [c.inliers for c in same.candidates]
        assert verdict.best is not None and verdict.best.inliers > 20
    # remove (and add) write the settings out: the kept clouds were made with them
    remove_from_index(old, [3])
    assert json.loads((old / MANIFEST_FILE).read_text())[MANIFEST_KEY] == LEGACY_SETTINGS
    more = write_far_scans(tmp_path / "more", [16.0], seed=0)
    add_to_index(old, more, HistogramEncoder(), progress=False, workers=0)
    assert json.loads((old / MANIFEST_FILE).read_text())[MANIFEST_KEY] == LEGACY_SETTINGS
    assert max(_reach(old)) < 60.05


@pytest.mark.parametrize(("edit", "message"), [
    (lambda r: "60", r"expected an object of voxel, max_range.*found str '60'"),
    (lambda r: {k: v for k, v in r.items() if k != "voxel"}, r"lacks voxel; expected exactly"),
    (lambda r: {**r, "min_range": 2.0}, r"has unknown keys min_range"),
    (lambda r: {**r, "max_range": "far"}, r"max_range must be a finite number above 1 or null, found 'far'"),
    (lambda r: {**r, "max_range": 0.5}, r"max_range must be a finite number above 1 or null, found 0.5 "
                                        r"\(registration drops the nearest 1 m"),
    (lambda r: {**r, "max_range": math.nan}, r"max_range must be a finite number .* found nan"),
    (lambda r: {**r, "voxel": 0}, r"voxel must be a finite number above 0, found 0"),
    (lambda r: {**r, "voxel": None}, r"voxel must be a finite number above 0, found None"),
    (lambda r: {**r, "max_keypoints": 2.5}, r"max_keypoints must be an integer of at least 3, found 2.5"),
    (lambda r: {**r, "max_keypoints": True}, r"max_keypoints must be an integer of at least 3, found True"),
    (lambda r: {**r, "feature_radius": -1.0}, r"feature_radius must be a finite number above 0 or null"),
    (lambda r: {**r, "level_min_tilt": 270.0}, r"level_min_tilt must be a finite number at least 0 and at most 180"),
])
def test_a_malformed_entry_is_refused_when_the_index_opens(livox_index, tmp_path, edit, message):
    bad = _copy(livox_index, tmp_path / "bad")
    _edit_manifest(bad, lambda m: m.update({MANIFEST_KEY: edit(m[MANIFEST_KEY])}))
    with pytest.raises(IndexCorruptError, match=rf"manifest 'registration': {message}.*rebuild the index"):
        MapIndex.open(bad, expected_spec=None)


def test_add_and_remove_keep_a_livox_maps_settings_and_refuse_others(livox_index, tmp_path):
    idx = _copy(livox_index, tmp_path / "idx")
    more = write_far_scans(tmp_path / "more", [16.0, 20.0], seed=0)
    with pytest.raises(IndexMismatchError, match=r"prepared with .*'max_range': 100.0.*would be with "
                                                 r".*'max_range': 60.0"):
        add_to_index(idx, more, HistogramEncoder(), progress=False, workers=0,
                     registration_config=RegistrationConfig())
    assert json.loads((idx / MANIFEST_FILE).read_text())["count"] == 4  # nothing added
    s = add_to_index(idx, more, HistogramEncoder(), progress=False, workers=0, registration_config=LIVOX)
    assert s["added"] == 2
    assert json.loads((idx / MANIFEST_FILE).read_text())[MANIFEST_KEY] == settings_of(LIVOX)
    reach = _reach(idx)
    assert len(reach) == 6 and min(reach) > 90.0  # the new entries too: cropped at the map's 100 m
    remove_from_index(idx, [0])
    assert json.loads((idx / MANIFEST_FILE).read_text())[MANIFEST_KEY] == settings_of(LIVOX)


def test_a_query_prepared_otherwise_than_the_map_is_refused(livox_index, far_scans):
    query = read_scan(far_scans / "000002.bin", "kitti")
    with MapIndex.open(livox_index, expected_spec=None) as mi:
        with pytest.raises(IndexMismatchError, match=r"prepared with max_range 60.0 \(the map's: 100.0\)"):
            verify(mi, prepare_query(query, RegistrationConfig()), [0, 1])
        with pytest.raises(IndexMismatchError, match=r"max_range 60.0 \(the map's: 100.0\)"):
            verify(mi, query, [0, 1], config=RegistrationConfig())
        # by default, and with other settings of the steps after preparation, it is the map's
        assert verify(mi, query, [0, 1, 3]).best.inliers > 20
        assert verify(mi, prepare_query(query, mi.registration_config), [0, 1, 3],
                      config=replace(mi.registration_config, fine_method="PLANE_ICP")).best is not None


def test_a_resumed_build_discards_work_made_with_other_registration_settings(tmp_path):
    encoder, work = HistogramEncoder(), tmp_path / "work"
    _init_work(work, encoder, PrepareConfig(), LIVOX)
    (work / "chunk-000000.npz").write_bytes(b"")
    assert _load_work(work, encoder, PrepareConfig(), LIVOX) == {}  # same state: read (the chunk is unreadable)
    assert work.is_dir()
    assert _load_work(work, encoder, PrepareConfig(), RegistrationConfig()) == {}
    assert not work.exists()  # other settings: thrown away


def test_the_cli_builds_with_the_sensors_range_and_info_says_it(far_scans, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "load_encoder", lambda weights: HistogramEncoder())
    for sensor, want, radius in (("livox", 100.0, 5.0), ("vlp16", 60.0, None), (None, 60.0, None)):
        out = tmp_path / f"idx-{sensor}"
        argv = ["build", str(far_scans), "--out", str(out), "--no-progress", "--workers", "0"]
        assert cli.main(argv + (["--sensor", sensor] if sensor else [])) == 0
        manifest = json.loads((out / MANIFEST_FILE).read_text())
        assert manifest[MANIFEST_KEY]["max_range"] == want, sensor
        assert manifest[MANIFEST_KEY]["feature_radius"] == radius, sensor
        capsys.readouterr()
        assert cli.main(["info", str(out)]) == 0
        assert f"registration    max_range {want} m, voxel 1.0 m" in capsys.readouterr().out


def test_a_ray_worker_prepares_the_clouds_with_the_builds_settings(far_scans):
    """The Ray path's worker (index.distributed) makes the same clouds as the local build."""
    from index.build import load_entry
    from index.distributed import _EncodeWorker
    from index.sources import read_map

    items = read_map(far_scans)[1][:2]
    entries = [(it.key, it, it.path.read_bytes()) for it in items]
    for registration, reach in ((LIVOX, 100.0), (None, 60.0)):
        worker = _EncodeWorker(HistogramEncoder, prepare_config("livox"), registration)
        kept, skipped = worker._load(entries)
        assert not skipped and len(kept) == 2
        for (_, _, stored), item in zip(kept, items, strict=True):
            points = RegCloud.from_compact(stored.arrays).points
            assert reach - 10 < np.linalg.norm(points, axis=1).max() < reach + 0.05
            _, local = load_entry(item, prepare_config("livox"), registration=registration)
            assert all(np.array_equal(stored.arrays[k], local.arrays[k]) for k in local.arrays)
