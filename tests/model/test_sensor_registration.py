"""Each sensor profile's registration range and feature radius (issue 11), and the other
profiles left as they were.

The Livox profile reaches 100 m for both the network's input and registration, and describes
its registration clouds with 5 m FPFH; every other profile keeps the preprocessing it had
(pinned here value by value, so its prepared clouds stay byte-identical), the 60 m registration
range and registration's default feature radius.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from model.errors import ConfigError
from model.preprocess import PrepareConfig, prepare
from model.sensors import (
    DEFAULT_REGISTRATION_RANGE,
    SENSORS,
    SensorPrep,
    names_a_sensor,
    prepare_config,
    registration_feature_radius,
    registration_range,
)

# (min_range, crop_radius, handheld_min_range) of every profile but Livox before issue 11
UNCHANGED = {"hdl64e": (0.0, 40.0, 0.8), "vlp16": (1.0, 40.0, 0.8), "hdl32e": (1.0, 40.0, 0.8),
             "os1-128": (1.0, 40.0, 0.8), "os0-64": (0.5, 30.0, 0.5)}


def _street(seed: int) -> np.ndarray:
    """A raw 360 degree scan: ground and boxes out to 120 m, so every crop cuts something."""
    rng = np.random.default_rng(seed)
    rho = 2.0 + 118.0 * rng.random(20000) ** 1.5
    phi = rng.uniform(-np.pi, np.pi, 20000)
    ground = np.c_[rho * np.cos(phi), rho * np.sin(phi), rng.normal(-1.8, 0.03, 20000)]
    boxes = np.c_[rng.uniform(-110, 110, (8000, 2)), rng.uniform(-1.5, 6.0, 8000)]
    return np.concatenate([ground, boxes])


def test_livox_reaches_100_m_for_the_network_and_for_registration():
    assert SENSORS["livox"].crop_radius == 100.0 == SENSORS["livox"].registration_range
    assert prepare_config("livox").crop_radius == 100.0 == prepare_config("livox:handheld").crop_radius
    assert registration_range("livox") == 100.0 == registration_range(" LIVOX:handheld ")


def test_livox_describes_its_registration_clouds_with_5_m_features_and_the_others_keep_the_default():
    assert SENSORS["livox"].registration_feature_radius == 5.0
    assert registration_feature_radius("livox") == 5.0 == registration_feature_radius("livox:handheld")
    for name in UNCHANGED:
        assert SENSORS[name].registration_feature_radius is None, name
        assert registration_feature_radius(name) is None and registration_feature_radius(f"{name}:handheld") is None
    assert registration_feature_radius() is None and registration_feature_radius(None) is None


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "5", True])
def test_an_impossible_registration_feature_radius_is_refused(bad):
    with pytest.raises(ConfigError, match=r"registration_feature_radius must be None or a finite number of "
                                          rf"metres above 0, got {bad!r}"):
        SensorPrep("a test sensor", min_range=1.0, crop_radius=40.0, registration_feature_radius=bad)


def test_every_other_profile_is_unchanged_and_registers_at_60_m():
    assert set(SENSORS) == set(UNCHANGED) | {"livox"}
    for name, (min_range, crop, hand) in UNCHANGED.items():
        spec = SENSORS[name]
        assert (spec.min_range, spec.crop_radius, spec.handheld_min_range) == (min_range, crop, hand), name
        assert spec.registration_range == DEFAULT_REGISTRATION_RANGE == 60.0 == registration_range(name)
        assert registration_range(f"{name}:handheld") == 60.0
        # the same config, field by field, as before the profiles had a registration range
        assert prepare_config(name) == PrepareConfig(min_range=min_range, crop_radius=crop)
        assert prepare_config(f"{name}:handheld") == PrepareConfig(min_range=hand, crop_radius=crop,
                                                                   gravity="unknown")
    assert registration_range() == registration_range(None) == 60.0  # the default profile's


def test_the_other_profiles_prepared_clouds_are_byte_identical_to_their_pinned_configs():
    """prepare under each unchanged profile gives the bytes of prepare under the pinned values
    (and a Livox scan now differs from its old 60 m crop: the test can tell crops apart)."""
    scan = _street(0)

    def digest(config: PrepareConfig) -> str:
        return hashlib.sha256(np.ascontiguousarray(prepare(scan, config)).tobytes()).hexdigest()

    for name, (min_range, crop, _) in UNCHANGED.items():
        assert digest(prepare_config(name)) == digest(PrepareConfig(min_range=min_range, crop_radius=crop)), name
    assert digest(prepare_config("livox")) != digest(PrepareConfig(min_range=1.0, crop_radius=60.0))


@pytest.mark.parametrize("bad", [0.0, 1.0, -5.0, math.nan, math.inf, "100", True, None])
def test_an_impossible_registration_range_is_refused(bad):
    with pytest.raises(ConfigError, match=r"registration_range must be a finite number of metres above 1, "
                                          rf"got {bad!r}"):
        SensorPrep("a test sensor", min_range=1.0, crop_radius=40.0, registration_range=bad)


def test_an_unknown_sensor_has_no_registration_range():
    with pytest.raises(ConfigError, match=r"unknown sensor 'velodyne'; expected one of hdl64e"):
        registration_range("velodyne")
    with pytest.raises(ConfigError, match=r"unknown sensor 'velodyne'; expected one of hdl64e"):
        registration_feature_radius("velodyne")
    with pytest.raises(ConfigError, match="unknown mount 'drone'"):
        registration_range("livox:drone")


@pytest.mark.parametrize("bad", [0.0, -10.0, 361.0, math.nan, "70", True])
def test_an_impossible_view_is_refused(bad):
    with pytest.raises(ConfigError, match=rf"view_deg must be a number of degrees in \(0, 360\], got {bad!r}"):
        SensorPrep("a test sensor", min_range=1.0, crop_radius=40.0, view_deg=bad)


def test_which_labels_name_a_sensor():
    for label in ("livox", " LIVOX ", "livox:handheld", "os0-64:handheld", "hdl64e"):
        assert names_a_sensor(label), label
    for label in ("kitti", "livox-hku1", "ouster-riverside", "", None):
        assert not names_a_sensor(label), label
