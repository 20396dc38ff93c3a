"""How many candidates a map's queries verify by default: in the sensor table, the manifest and
``rpr-index`` (issue 11: a narrow-view Livox needs 25 where a spinning sensor needs 10).

``rpr-index build --sensor livox`` records ``{"verify_k": 25}``, ``--verify-k N`` any depth;
a map without the entry verifies 10; ``add`` and ``remove`` keep it; a malformed entry is
refused when the index opens; ``rpr-index query`` verifies the map's depth unless told.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from index import cli
from index.build import add_to_index, build_index, remove_from_index
from index.errors import IndexCorruptError
from index.manifest import MANIFEST_FILE
from index.store import MapIndex
from index.verification_settings import MANIFEST_KEY, manifest_verify_k, verification_for
from model.errors import ConfigError
from model.sensors import DEFAULT_VERIFY_K, SENSORS, SensorPrep, verify_depth
from tests.index.helpers import HistogramEncoder
from tests.index.test_registration_settings import write_far_scans


@pytest.fixture(scope="module")
def far_scans(tmp_path_factory) -> Path:
    # 12 entries: more than the default 10, fewer than Livox's 25
    return write_far_scans(tmp_path_factory.mktemp("depth") / "scans", [4.0 * i for i in range(12)])


def test_the_sensor_table_gives_livox_25_and_the_spinning_sensors_10():
    assert verify_depth("livox") == 25 and verify_depth("livox:handheld") == 25
    assert DEFAULT_VERIFY_K == 10 and verify_depth(None) == 10
    assert {n: verify_depth(n) for n in SENSORS if SENSORS[n].view_deg == 360} == \
        {n: 10 for n in SENSORS if SENSORS[n].view_deg == 360}
    with pytest.raises(ConfigError, match="unknown sensor 'velodyne'"):
        verify_depth("velodyne")


@pytest.mark.parametrize("bad", [0, 51, 2.5, True, "25"])
def test_a_profile_with_an_impossible_depth_is_refused(bad):
    with pytest.raises(ConfigError, match=r"verify_k must be a whole number of candidates in 1\.\.50"):
        SensorPrep("x", min_range=1.0, crop_radius=40.0, verify_k=bad)


def test_the_manifest_entry_comes_from_the_sensor_or_an_explicit_depth():
    assert verification_for(None) is None
    assert verification_for("livox") == {"verify_k": 25}
    assert verification_for("vlp16") == {"verify_k": 10}
    assert verification_for("vlp16", 4) == {"verify_k": 4}  # explicit wins
    with pytest.raises(ConfigError, match=r"verify_k must be .* in 1\.\.50, got 0"):
        verification_for("livox", 0)


@pytest.mark.parametrize(("entry", "want"), [(None, 10), ({"verify_k": 25}, 25), ({"verify_k": 1}, 1)])
def test_the_manifest_reads_back(entry, want):
    manifest = {} if entry is None else {MANIFEST_KEY: entry}
    assert manifest_verify_k(manifest) == want


@pytest.mark.parametrize("entry", [25, {"verify_k": 0}, {"verify_k": 51}, {"verify_k": "25"},
                                   {"verify_k": 2.0}, {"verify_k": 25, "more": 1}, {}])
def test_a_malformed_entry_is_refused_when_the_index_opens(far_scans, tmp_path, entry):
    out = tmp_path / "idx"
    build_index(far_scans, out, HistogramEncoder(), progress=False, workers=0)
    path = out / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    manifest[MANIFEST_KEY] = entry
    path.write_text(json.dumps(manifest))
    with pytest.raises(IndexCorruptError, match=r"manifest 'verification' must be \{\"verify_k\": N\}.*found"):
        MapIndex.open(out, expected_spec=None)


def test_build_records_it_add_and_remove_keep_it_and_an_old_map_verifies_10(far_scans, tmp_path):
    deep, plain = tmp_path / "deep", tmp_path / "plain"
    build_index(far_scans, deep, HistogramEncoder(), progress=False, workers=0, verification={"verify_k": 25})
    build_index(far_scans, plain, HistogramEncoder(), progress=False, workers=0)
    assert MANIFEST_KEY not in json.loads((plain / MANIFEST_FILE).read_text())
    with MapIndex.open(plain, expected_spec=None) as mi:
        assert mi.verify_k == 10 and mi.info()["verify_k"] == 10
    add_to_index(deep, write_far_scans(tmp_path / "more", [16.0]), HistogramEncoder(), progress=False, workers=0)
    remove_from_index(deep, [0])
    manifest = json.loads((deep / MANIFEST_FILE).read_text())
    assert manifest["count"] == 12 and manifest[MANIFEST_KEY] == {"verify_k": 25}
    with MapIndex.open(deep, expected_spec=None) as mi:
        assert mi.verify_k == 25
    for bad in ({"verify_k": 0}, {"verify_k": 25, "x": 1}, 25):  # nothing unreadable is written
        with pytest.raises(ConfigError, match=r"verification must be \{\"verify_k\": N\} .* got"):
            build_index(far_scans, tmp_path / "bad", HistogramEncoder(), progress=False, workers=0,
                        verification=bad)
    assert not (tmp_path / "bad" / MANIFEST_FILE).exists()


def test_the_cli_records_the_sensors_depth_or_the_one_asked_and_query_uses_it(far_scans, tmp_path, capsys,
                                                                              monkeypatch):
    import index.verification as verification

    monkeypatch.setattr(cli, "load_encoder", lambda weights: HistogramEncoder())
    verified: list[int] = []
    real = verification.verify

    def spy(index, points, ids, **kw):
        verified.append(len(ids))
        return real(index, points, ids, **kw)

    monkeypatch.setattr(verification, "verify", spy)
    scan = str(far_scans / "000001.bin")
    for extra, want in ((["--sensor", "livox"], 25), (["--sensor", "vlp16"], 10), ([], 10),
                        (["--sensor", "livox", "--verify-k", "3"], 3)):
        out = tmp_path / f"idx-{len(verified)}"
        assert cli.main(["build", str(far_scans), "--out", str(out), "--no-progress", "--workers", "0", *extra]) == 0
        capsys.readouterr()
        assert cli.main(["info", str(out)]) == 0
        assert f"verify_k        {want} candidates verified by default" in capsys.readouterr().out
        assert cli.main(["query", str(out), scan, "--json"]) == 0  # the map's depth (of 12 entries)
        assert cli.main(["query", str(out), scan, "--verify-k", "2", "--json"]) == 0
        assert verified[-2:] == [min(want, 12), 2], extra
    assert cli.main(["build", str(far_scans), "--out", str(tmp_path / "x"), "--verify-k", "0"]) != 0
    assert "verify_k must be a whole number of candidates in 1..50, got 0" in capsys.readouterr().err
    shutil.rmtree(tmp_path / "x", ignore_errors=True)


def test_a_map_object_without_a_depth_verifies_the_default():
    """A stand-in index (the service's dependencies may be overridden) needs no ``verify_k``."""
    from types import SimpleNamespace

    from index.verification_settings import map_verify_k

    assert map_verify_k(SimpleNamespace()) == 10
    assert map_verify_k(SimpleNamespace(verify_k=25)) == 25
    assert map_verify_k(SimpleNamespace(verify_k="25")) == 10 and map_verify_k(SimpleNamespace(verify_k=0)) == 10
