"""``rpr-eval --protocol revisit --sensor LABEL=SENSOR``: scans whose profile label is not a
sensor name (real recordings: ``livox-hku1``) prepared and registered as a known profile's."""

from __future__ import annotations

import json
import math

import pytest

from model.errors import ConfigError
from tests.training.test_revisit import toy  # noqa: F401  (the fixture: a small town of raw scans)
from training.revisit import Scan, parse_sensor_labels, pose_matrix, relabel, revisit_data
from training.revisit_rerank import registration_config_for


def _scan(i: int, profile: str) -> Scan:
    return Scan(f"r/{i}", "r", float(i), pose_matrix(float(i), 0.0, 0.0, math.radians(0.0)), None, "kitti",
                profile, "f")


def test_labels_are_parsed_and_checked_before_any_work():
    assert parse_sensor_labels([]) == {}
    assert parse_sensor_labels(["livox-hku1=livox", " ouster = OS1-128 "]) == {"livox-hku1": "livox",
                                                                                "ouster": "os1-128"}
    assert parse_sensor_labels(["walk=os0-64:handheld"]) == {"walk": "os0-64:handheld"}
    for bad in ("livox", "=livox", "livox-hku1=", ""):
        with pytest.raises(ConfigError, match=r"--sensor takes LABEL=SENSOR"):
            parse_sensor_labels([bad])
    with pytest.raises(ConfigError, match=r"names the label 'a' twice \('livox' and 'vlp16'\)"):
        parse_sensor_labels(["a=livox", "a=vlp16"])
    with pytest.raises(ConfigError, match=r"unknown sensor 'avia'; expected one of hdl64e"):
        parse_sensor_labels(["livox-hku1=avia"])
    with pytest.raises(ConfigError, match=r"unknown mount 'drone'"):
        parse_sensor_labels(["x=livox:drone"])


def test_relabelled_scans_take_the_profiles_view_and_registration_settings():
    scans = [_scan(0, "livox-hku1"), _scan(1, "livox-hku1"), _scan(2, "other")]
    out = relabel(scans, {"livox-hku1": "livox"})
    assert [s.profile for s in out] == ["livox", "livox", "other"]
    assert [s.key for s in out] == [s.key for s in scans] and scans[0].profile == "livox-hku1"  # a copy
    assert registration_config_for(out[0].profile).feature_radius == 5.0
    assert registration_config_for(scans[0].profile).feature_radius is None  # the label alone: defaults
    assert relabel(scans, {}) == scans
    # the narrow view follows the profile: a revisit facing 100 degrees away is no longer in view
    pair = [_scan(0, "livox-hku1"), Scan("r/9", "r", 99.0, pose_matrix(1.0, 0.0, 0.0, math.radians(100.0)),
                                          None, "kitti", "livox-hku1", "f")]
    assert revisit_data("d", pair, gap=1.0, radii=[5.0]).truths[5.0].in_view.tolist() == [False, True]
    assert revisit_data("d", relabel(pair, {"livox-hku1": "livox"}), gap=1.0,
                        radii=[5.0]).truths[5.0].in_view.tolist() == [False, False]


def test_a_label_no_scan_carries_is_refused_naming_those_found():
    with pytest.raises(ConfigError, match=r"no scan has the profile label 'livox-hk1'; the labels found are "
                                          r"livox-hku1, other"):
        relabel([_scan(0, "livox-hku1"), _scan(1, "other")], {"livox-hk1": "livox"})


def test_cli_relabels_the_report_and_refuses_bad_labels(toy, tmp_path, capsys):  # noqa: F811
    from training.evaluate_cli import main

    out = tmp_path / "out"
    base = ["--protocol", "revisit", "--data", str(toy), "--model", "scancontext", "--rotation", "none",
            "--gap", "5", "--out", str(out)]
    assert main([*base, "--sensor", "toy64=vlp16"]) == 0
    rows = json.loads((out / "revisit.json").read_text())["datasets"][toy.name]["rows"]
    assert {r["profile"] for r in rows} == {"vlp16"}  # one profile: no "all" rows
    assert main([*base, "--sensor", "toy=vlp16"]) == 8
    assert "no scan has the profile label 'toy'; the labels found are toy64" in capsys.readouterr().err
    assert main([*base, "--sensor", "toy64"]) == 8
    assert "--sensor takes LABEL=SENSOR" in capsys.readouterr().err
