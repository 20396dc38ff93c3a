"""The shipped default calibration: what a map nobody calibrated judges its answers by."""

from __future__ import annotations

import json

import numpy as np
import pytest

from index.build import build_index, remove_from_index
from index.confidence import FEATURES
from index.sources import read_map
from index.store import MapIndex
from index.verification import (
    DEFAULT_CALIBRATION,
    DEFAULT_CALIBRATION_FILE,
    is_uncalibrated,
    shipped_default_calibration,
    verify,
)
from model.io import read_scan
from tests.index.helpers import SHARED_DATA, HistogramEncoder

KITTI = SHARED_DATA / "kitti-mini" / "sequences"
HELD_OUT_SEEDS = (11, 12)  # the towns the figures are measured on


def test_the_shipped_default_is_an_uncalibrated_model_fitted_on_a_training_town():
    cal = shipped_default_calibration()
    assert cal == DEFAULT_CALIBRATION and is_uncalibrated(cal)
    assert cal["model"] == "logistic" and set(cal["features"]) <= set(FEATURES)
    for key in ("mean", "scale", "weights"):
        assert len(cal[key]) == len(cal["features"]) and np.isfinite(cal[key]).all()
    assert 0.0 < cal["threshold"] < 1.0 and np.isfinite(cal["bias"])
    fitted = cal["fitted_on"]
    assert fitted["seed"] not in HELD_OUT_SEEDS and set(fitted["profiles"]) >= {"hdl64e", "vlp16", "os1-128", "livox"}
    assert cal["command"].startswith("python -m training.default_calibration")


@pytest.mark.parametrize("change", [{"calibrated": True}, {"model": None}])
def test_a_default_file_that_is_not_an_uncalibrated_model_is_refused(tmp_path, change):
    bad = tmp_path / "default.json"
    bad.write_text(json.dumps({**json.loads(DEFAULT_CALIBRATION_FILE.read_text()), **change}))
    with pytest.raises(ValueError, match="not an uncalibrated default"):
        shipped_default_calibration(bad)


def _need(path):
    if not path.exists():
        pytest.skip(f"{path} is absent (../shared holds the real KITTI scans)")


@pytest.fixture(scope="module")
def kitti_00_even(tmp_path_factory):
    """KITTI 00 frames 0, 2, 4, 6, 8 as a map."""
    _need(KITTI / "00")
    out = tmp_path_factory.mktemp("default-cal") / "idx"
    build_index(KITTI / "00", out, HistogramEncoder(), progress=False, workers=0)
    remove_from_index(out, [1, 3, 5, 7, 9])
    return out


def test_a_real_scan_of_the_map_is_matched_and_scans_of_other_drives_are_unknown(kitti_00_even):
    """Real LiDAR, uncalibrated map: frame 5 of the drive the map holds is ``matched``; the
    first frames of five other KITTI drives (places the map lacks) are all ``unknown``."""
    _, items = read_map(KITTI / "00")
    with MapIndex.open(kitti_00_even, expected_spec=None) as mi:
        assert verify(mi, read_scan(items[5].path, "kitti")[:, :3], [0, 2, 4, 6, 8]).status == "matched"
        for seq in ("01", "02", "03", "04", "05"):
            _need(KITTI / seq)
            points = read_scan(KITTI / seq / "velodyne" / "000000.bin", "kitti")[:, :3]
            shipped = verify(mi, points, [0, 2, 4, 6, 8])
            assert shipped.status == "unknown", (seq, shipped.confidence, [c.inliers for c in shipped.candidates])


def test_the_default_is_package_data_of_the_index():
    """An installed wheel (the image's) holds the file every uncalibrated map answers with."""
    import fnmatch
    import tomllib

    config = tomllib.loads((DEFAULT_CALIBRATION_FILE.parents[1] / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["index"]
    assert any(fnmatch.fnmatch(DEFAULT_CALIBRATION_FILE.name, g) for g in globs), globs
