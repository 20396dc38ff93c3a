"""Preprocessing presets per sensor: by name, with a mount, the default unchanged."""

from __future__ import annotations

import pytest

from model.errors import ConfigError
from model.preprocess import PrepareConfig
from model.sensors import DEFAULT_SENSOR, SENSORS, parse_sensor, prepare_config


def test_the_default_sensor_is_the_shipped_preprocessing():
    assert DEFAULT_SENSOR == "hdl64e"
    assert prepare_config() == PrepareConfig() == prepare_config("hdl64e:vehicle")


def test_every_sensor_and_mount_gives_a_valid_config():
    for name, spec in SENSORS.items():
        car = prepare_config(name)
        assert car.gravity == "known" and car.min_range == spec.min_range and car.crop_radius == spec.crop_radius
        hand = prepare_config(f"{name}:handheld")
        assert hand.gravity == "unknown" and hand.min_range == spec.handheld_min_range
        assert hand == prepare_config(name, mount="handheld")
        assert PrepareConfig.from_dict(hand.to_dict()) == hand  # what an index manifest stores
    assert prepare_config("livox").crop_radius > PrepareConfig().crop_radius  # narrow view: reach further
    assert prepare_config("os0-64").crop_radius < PrepareConfig().crop_radius  # short range


def test_names_and_overrides():
    assert parse_sensor(" OS0-64:Handheld ") == ("os0-64", "handheld")
    assert parse_sensor("vlp16") == ("vlp16", "vehicle")
    assert prepare_config("vlp16", crop_radius=30.0).crop_radius == 30.0
    with pytest.raises(ConfigError, match=r"unknown sensor 'velodyne'; expected one of hdl64e, vlp16"):
        prepare_config("velodyne")
    with pytest.raises(ConfigError, match="unknown mount 'drone'"):
        prepare_config("vlp16:drone")
    with pytest.raises(ConfigError, match="unknown mount 'tripod'"):
        prepare_config("vlp16", mount="tripod")
    with pytest.raises(ConfigError, match=r"unknown preprocessing keys \['radius'\]"):
        prepare_config("vlp16", radius=3)
    with pytest.raises(ConfigError, match="min_range < crop_radius"):
        prepare_config("vlp16", crop_radius=0.5)
