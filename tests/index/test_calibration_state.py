"""A map's calibration survives ``rpr-index add`` and ``remove``, and ``info`` says whether it
was fit on the map as it is now (before: add and remove dropped it without a word, and the
map's answers fell back to the uncalibrated default)."""

from __future__ import annotations

import json

from index import cli
from index.build import add_to_index, build_index, remove_from_index
from index.calibration_state import CALIBRATION_KEY, calibration_state, describe, stamped
from index.manifest import MANIFEST_FILE
from index.store import MapIndex
from tests.index.helpers import HistogramEncoder
from tests.index.test_registration_settings import write_far_scans

FIT = {"calibrated": True, "feature": "inliers", "a": 0.3, "b": -6.0, "threshold": 0.9, "target_precision": 0.99}


def _calibrate_by_hand(index_dir) -> dict:
    """What ``rpr-index calibrate`` writes, without the revisits a fit needs."""
    path = index_dir / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    manifest[CALIBRATION_KEY] = stamped(FIT, manifest)
    path.write_text(json.dumps(manifest))
    return manifest[CALIBRATION_KEY]


def test_add_and_remove_keep_the_calibration_and_info_says_it_predates_them(tmp_path, capsys, monkeypatch):
    scans = write_far_scans(tmp_path / "scans", [4.0 * i for i in range(6)])
    idx = tmp_path / "idx"
    build_index(scans, idx, HistogramEncoder(), progress=False, workers=0)
    with MapIndex.open(idx, expected_spec=None) as mi:
        assert mi.info()["calibration"] == {"calibrated": False, "current": None, "fit_count": None}
    fit = _calibrate_by_hand(idx)
    with MapIndex.open(idx, expected_spec=None) as mi:
        assert mi.calibration == fit and mi.info()["calibration"]["current"] is True

    summary = add_to_index(idx, write_far_scans(tmp_path / "more", [30.0]), HistogramEncoder(), progress=False,
                           workers=0)
    assert summary["calibration_kept"] and summary["added"] == 1
    with MapIndex.open(idx, expected_spec=None) as mi:
        assert mi.calibration == fit  # the very fit, stamp included
        assert mi.info()["calibration"] == {"calibrated": True, "current": False, "fit_count": 6}
    assert remove_from_index(idx, [0, 1])["calibration_kept"]
    with MapIndex.open(idx, expected_spec=None) as mi:
        assert mi.calibration == fit and mi.info()["count"] == 5

    monkeypatch.setattr(cli, "load_encoder", lambda weights: HistogramEncoder())
    capsys.readouterr()
    assert cli.main(["info", str(idx)]) == 0
    assert ("calibration     fit on an earlier version of this map (6 entries, now 5); rpr-index calibrate "
            "refits it") in capsys.readouterr().out
    assert cli.main(["remove", str(idx), "2"]) == 0
    assert f"kept the map's calibration, fit before this change; `rpr-index calibrate {idx}` refits it" \
        in capsys.readouterr().out


def test_a_map_never_calibrated_says_so_and_add_keeps_it_uncalibrated(tmp_path, capsys):
    scans = write_far_scans(tmp_path / "scans", [0.0, 8.0, 16.0])
    idx = tmp_path / "idx"
    build_index(scans, idx, HistogramEncoder(), progress=False, workers=0)
    assert not remove_from_index(idx, [0])["calibration_kept"]
    assert CALIBRATION_KEY not in json.loads((idx / MANIFEST_FILE).read_text())
    capsys.readouterr()
    assert cli.main(["remove", str(idx), "1"]) == 0
    assert "calibration" not in capsys.readouterr().out
    assert cli.main(["info", str(idx)]) == 0
    assert "calibration     none (uncalibrated default; rpr-index calibrate fits it)" in capsys.readouterr().out


def test_a_calibration_from_before_the_stamp_is_fit_but_of_unknown_version():
    state = calibration_state({"index_id": "abc", CALIBRATION_KEY: dict(FIT)})
    assert state == {"calibrated": True, "current": None, "fit_count": None}
    assert describe(state, 4) == "fit (on which version of the map is not recorded)"
    default = {"calibrated": False, "a": 1.0, "b": 0.0, "threshold": 0.5}
    assert calibration_state({"index_id": "abc", CALIBRATION_KEY: default})["calibrated"] is False
