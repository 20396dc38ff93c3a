import subprocess
import sys

import numpy as np
import pytest

from model.errors import ConfigError
from model.rotation import (
    RotationSetting,
    key_seed,
    random_so3,
    random_yaw,
    rotate_about_centroid,
)


def _proper(r: np.ndarray) -> bool:
    return np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)


@pytest.mark.parametrize("text", ["yaw:30", "yaw:180", "so3"])
def test_rotations_are_proper(text):
    setting = RotationSetting.parse(text)
    for i in range(200):
        assert _proper(setting.matrix(f"run/{i}"))


def test_seeded_per_file():
    so3 = RotationSetting.parse("so3")
    a, b = so3.matrix("run_0/1000"), so3.matrix("run_0/1000")
    assert np.array_equal(a, b)
    others = [so3.matrix(f"run_{r}/{t}") for r in range(3) for t in (1000, 1001, 2000)]
    for i, x in enumerate(others):
        for y in others[i + 1:]:
            assert not np.allclose(x, y)
    assert not np.allclose(so3.matrix("run_0/1000", seed=0), so3.matrix("run_0/1000", seed=1))


def test_seed_stable_across_processes():
    code = ("from model.rotation import RotationSetting;"
            "print(repr(RotationSetting.parse('so3').matrix('run_7/123').tolist()))")
    outs = set()
    for hashseed in ("1", "2"):
        env = {"PYTHONHASHSEED": hashseed, "PATH": ""}
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=env, check=True, cwd=str(_repo_root()))
        outs.add(out.stdout)
    assert len(outs) == 1
    assert eval(outs.pop()) == RotationSetting.parse("so3").matrix("run_7/123").tolist()


def _repo_root():
    from pathlib import Path

    return Path(__file__).resolve().parents[2]


def test_yaw_rotates_only_about_z():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    for max_deg in (10, 90, 180):
        setting = RotationSetting.parse(f"yaw:{max_deg}")
        for i in range(50):
            r = setting.matrix(f"r/{i}")
            assert np.allclose(r[2], [0, 0, 1]) and np.allclose(r[:, 2], [0, 0, 1])
            angle = np.degrees(np.arctan2(r[1, 0], r[0, 0]))
            assert abs(angle) <= max_deg + 1e-9
            out = setting.apply(pts, f"r/{i}")
            assert np.allclose(out[:, 2], pts[:, 2])


def test_yaw_sweep_turns_each_file_the_same_way_further():
    a30 = RotationSetting.parse("yaw:30").matrix("x/1")
    a90 = RotationSetting.parse("yaw:90").matrix("x/1")
    t30, t90 = np.arctan2(a30[1, 0], a30[0, 0]), np.arctan2(a90[1, 0], a90[0, 0])
    assert np.isclose(t90, 3 * t30)
    assert np.allclose(RotationSetting.parse("yaw:0").matrix("x/1"), np.eye(3))


def test_so3_is_uniform_enough():
    rng = np.random.default_rng(1)
    mats = np.stack([random_so3(rng) for _ in range(4000)])
    # Haar measure: E[R] = 0, and the rotation angle has density (1 - cos t) / pi
    assert np.abs(mats.mean(axis=0)).max() < 0.05
    angles = np.arccos(np.clip((np.trace(mats, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert abs(angles.mean() - (np.pi / 2 + 2 / np.pi)) < 0.05
    yaws = np.stack([random_yaw(rng, 180) for _ in range(2000)])
    assert np.abs(yaws[:, :2, :2].mean(axis=0)).max() < 0.06


def test_rotate_about_centroid_keeps_centroid_and_shape():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(300, 3)) + np.array([5.0, -2.0, 1.0])
    r = random_so3(rng)
    out = rotate_about_centroid(pts, r)
    assert np.allclose(out.mean(axis=0), pts.mean(axis=0))
    d0 = np.linalg.norm(pts[:50, None] - pts[None, :50], axis=2)
    d1 = np.linalg.norm(out[:50, None] - out[None, :50], axis=2)
    assert np.allclose(d0, d1)
    assert not np.allclose(out, pts)
    assert np.array_equal(RotationSetting.parse("none").apply(pts, "a/1"), pts)


@pytest.mark.parametrize("bad", ["yaw", "yaw:abc", "yaw:-5", "yaw:200", "so2", ""])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ConfigError, match="rotation"):
        RotationSetting.parse(bad)


def test_labels_round_trip():
    for text in ("none", "yaw:30", "yaw:12.5", "so3"):
        assert RotationSetting.parse(RotationSetting.parse(text).label).label == text


def test_key_seed_separates_salts():
    assert key_seed("a/1", "yaw") != key_seed("a/1", "so3")
    assert key_seed("a/1") == key_seed("a/1")
