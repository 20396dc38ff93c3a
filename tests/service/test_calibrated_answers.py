"""The calibrated status over HTTP: below the manifest's threshold the answer is ``unknown``;
manifests calibrated before the feature model still serve with their one-feature confidence."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from index.confidence import FEATURES
from model.io import read_scan
from tests.conftest import KITTI_MINI
from tests.service.conftest import kitti_bytes

OCTET = {"content-type": "application/octet-stream"}
KITTI_00 = KITTI_MINI / "sequences" / "00"
KITTI_01 = KITTI_MINI / "sequences" / "01"

# a model calibration as `rpr-index calibrate` writes it: only the inlier count weighs here, so
# what each test expects is plain (60 inliers: z = 3 * (log 61 - 2) = 6.3, confidence 0.998)
MODEL = {"model": "logistic", "features": list(FEATURES), "mean": [2.0] + [0.0] * (len(FEATURES) - 1),
         "scale": [1.0] * len(FEATURES), "weights": [3.0] + [0.0] * (len(FEATURES) - 1), "bias": 0.0,
         "calibrated": True, "target_precision": 0.99, "samples": 40}
OLD = {"a": 0.5, "b": -5.0, "feature": "inliers", "threshold": 0.9, "calibrated": True, "target_precision": 0.99,
       "inlier_threshold": 15, "samples": 40, "radius_m": 5.0, "k": 10}


@pytest.fixture(scope="module")
def kitti_index(tmp_path_factory, encoder):
    if not KITTI_00.is_dir():
        pytest.skip(f"real KITTI scans not found at {KITTI_00} (the project's ../shared/data)")
    from index.build import build_index, remove_from_index
    from index.sources import read_map

    out = tmp_path_factory.mktemp("calibrated") / "idx"
    build_index(KITTI_00, out, encoder, progress=False, workers=0)
    remove_from_index(out, [1, 3, 5, 7, 9])
    return out, read_map(KITTI_00)[1]


def _client_with(kitti_index, tmp_path, calibration, encoder, make_settings):
    from fastapi.testclient import TestClient

    from service.app import create_app

    idx = tmp_path / "idx"
    shutil.copytree(kitti_index[0], idx)
    manifest = json.loads((idx / "manifest.json").read_text())
    manifest["calibration"] = calibration
    (idx / "manifest.json").write_text(json.dumps(manifest))
    return TestClient(create_app(make_settings(index_dir=idx), encoder=encoder))


def _localize(client, points):
    r = client.post("/localize", params={"format": "kitti", "top_k": 3}, content=kitti_bytes(points), headers=OCTET)
    assert r.status_code == 200, r.text
    return r.json()["answer"]


def test_below_the_threshold_the_answer_is_unknown(kitti_index, tmp_path, encoder, make_settings):
    points = read_scan(kitti_index[1][5].path, "kitti")[:, :3]  # a frame between two map entries
    answers = {}
    for name, threshold in (("open", 0.5), ("shut", 1.0)):
        with _client_with(kitti_index, tmp_path / name, {**MODEL, "threshold": threshold}, encoder,
                          make_settings) as c:
            answers[name] = _localize(c, points)
    open_, shut = answers["open"], answers["shut"]
    assert open_["status"] == "matched" and open_["pose"] is not None
    assert shut["status"] == "unknown" and shut["pose"] is None
    # the same registration and model: only the threshold differs
    assert shut["confidence"] == pytest.approx(open_["confidence"]) and 0.5 <= shut["confidence"] < 1.0
    assert shut["confidence"] == pytest.approx(1 / (1 + math.exp(-3.0 * (math.log1p(shut["inliers"]) - 2.0))),
                                               rel=1e-6)


def test_a_place_the_map_lacks_is_unknown_under_a_model_calibration(kitti_index, tmp_path, encoder, make_settings):
    if not KITTI_01.is_dir():
        pytest.skip(f"{KITTI_01} not found")
    other = read_scan(KITTI_01 / "velodyne" / "000005.bin", "kitti")[:, :3]
    with _client_with(kitti_index, tmp_path, {**MODEL, "threshold": 0.9}, encoder, make_settings) as c:
        answer = _localize(c, other)
    assert answer["status"] == "unknown" and answer["pose"] is None and answer["confidence"] < 0.9


def test_a_manifest_calibrated_before_the_model_still_serves(kitti_index, tmp_path, encoder, make_settings):
    points = read_scan(kitti_index[1][5].path, "kitti")[:, :3]
    with _client_with(kitti_index, tmp_path, OLD, encoder, make_settings) as c:
        answer = _localize(c, points)
        body = c.get("/index").json()
    assert answer["status"] == "matched"
    assert answer["confidence"] == pytest.approx(1 / (1 + math.exp(-(0.5 * answer["inliers"] - 5.0))), rel=1e-6)
    assert np.isfinite(answer["fitness"]) and body  # the map's description still renders


def test_a_manifest_with_a_broken_model_is_refused_with_a_clear_error(kitti_index, tmp_path, encoder, make_settings):
    """A calibration naming a feature this version does not compute cannot be applied."""
    from index.store import MapIndex
    from index.verification import verify

    bad = {**MODEL, "features": ["log_inliers", "colour"], "mean": [0, 0], "scale": [1, 1], "weights": [1, 1],
           "threshold": 0.5}
    points = read_scan(kitti_index[1][5].path, "kitti")[:, :3]
    with MapIndex.open(kitti_index[0], expected_spec=None) as mi, pytest.raises(ValueError, match="colour"):
        verify(mi, points, [0, 2, 4], calibration=bad)


def test_the_index_route_says_whether_the_map_is_calibrated_and_on_which_version(index_dirs, tmp_path, encoder,
                                                                                 make_settings):
    from fastapi.testclient import TestClient

    from index.build import remove_from_index
    from index.calibration_state import stamped
    from service.app import create_app

    def served(idx):
        with TestClient(create_app(make_settings(index_dir=idx), encoder=encoder)) as client:
            body = client.get("/index").json()
        return body["calibrated"], body["calibration_current"]

    idx = tmp_path / "idx"
    shutil.copytree(index_dirs[0], idx)
    assert served(idx) == (False, None)
    manifest = json.loads((idx / "manifest.json").read_text())
    manifest["calibration"] = stamped(OLD, manifest)  # as `rpr-index calibrate` writes it
    (idx / "manifest.json").write_text(json.dumps(manifest))
    assert served(idx) == (True, True)
    remove_from_index(idx, [0])
    assert served(idx) == (True, False)
