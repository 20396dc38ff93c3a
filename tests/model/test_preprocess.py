"""Preprocessing: benchmark form out, benchmark form passes through, deterministic, errors."""

import numpy as np
import pytest

from model.errors import PointCountError, ScanValueError
from model.preprocess import PrepareConfig, fit_ground_plane, is_benchmark_form, normalize, prepare


def street_scan(seed=0, n_ground=30000, n_objects=20000, tilt=0.02):
    """A synthetic raw scan: a slightly tilted ground plane and boxes standing on it."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-50, 50, size=(n_ground, 2))
    ground = np.column_stack([xy, -1.7 + tilt * xy[:, 0] + rng.normal(0, 0.02, n_ground)])
    centres = rng.uniform(-30, 30, size=(40, 2))
    obj = centres[rng.integers(0, 40, n_objects)] + rng.uniform(-2, 2, size=(n_objects, 2))
    heights = rng.uniform(0.5, 6, n_objects)
    objects = np.column_stack([obj, -1.7 + tilt * obj[:, 0] + heights])
    return np.concatenate([ground, objects]), ground


def test_prepare_gives_benchmark_form():
    scan, _ = street_scan()
    out = prepare(scan)
    assert out.shape == (4096, 3) and out.dtype == np.float64
    assert np.abs(out.mean(axis=0)).max() < 1e-9
    assert np.abs(out).max() <= 1.0 and np.linalg.norm(out, axis=1).max() == pytest.approx(1.0)
    assert is_benchmark_form(out)


def test_ground_removed_by_plane_fit_not_fixed_height():
    scan, ground = street_scan(tilt=0.05)  # 5% slope: ground spans 5 m of height over the scan
    normal, offset = fit_ground_plane(scan, PrepareConfig())
    residual = np.abs(ground @ normal + offset)
    assert np.median(residual) < 0.05
    from model.preprocess import remove_ground

    kept = remove_ground(scan, PrepareConfig())
    kept_ground = np.abs(kept @ normal + offset) < 0.1
    assert kept_ground.mean() < 0.01  # almost no ground survives


def test_benchmark_form_passes_through_untouched():
    cloud = normalize(np.random.default_rng(1).normal(size=(4096, 3)))
    assert prepare(cloud) is not None
    np.testing.assert_array_equal(prepare(cloud), cloud)


def test_deterministic():
    scan, _ = street_scan(seed=3)
    np.testing.assert_array_equal(prepare(scan), prepare(scan.copy()))
    fps = PrepareConfig(sampler="fps")
    np.testing.assert_array_equal(prepare(scan, fps), prepare(scan, fps))


def test_sparse_scans_are_padded_and_tiny_ones_refused():
    scan, _ = street_scan(n_ground=2000, n_objects=2500)
    assert prepare(scan).shape == (4096, 3)
    tiny, _ = street_scan(n_ground=500, n_objects=300)
    with pytest.raises(PointCountError, match=r"points left after cropping to 40.0 m.*needs at least 1024"):
        prepare(tiny)


def test_bad_arrays():
    with pytest.raises(ScanValueError, match=r"expected an \(N, 3\) array"):
        prepare(np.zeros((10, 2)))
    bad = np.zeros((5000, 3))
    bad[0, 0] = np.nan
    with pytest.raises(ScanValueError, match="NaN"):
        prepare(bad)


def test_real_kitti_scan(kitti_mini):
    from model.io import read_scan

    out = prepare(read_scan(kitti_mini / "sequences/00/velodyne/000000.bin", "kitti"))
    assert is_benchmark_form(out)


# --- issue 11: configuration, old manifests, gravity modes -------------------------------------

OLD_MANIFEST_PREPROCESS = {  # what index manifests recorded before issue 11 (PrepareConfig().to_dict())
    "n_points": 4096, "min_points": 1024, "crop_radius": 40.0, "ground_threshold": 0.25,
    "ransac_iterations": 60, "voxel_size": 0.2, "sampler": "random", "seed": 0,
}


def test_old_manifest_dict_loads_and_keeps_its_rule():
    """An old manifest's dict still builds a config, and it means the legacy (pre-issue-11) rule,
    so an index built with it prepares its queries as before."""
    from model.preprocess import _legacy_prepare

    for make in (lambda d: PrepareConfig(**d), PrepareConfig.from_dict):
        config = make(OLD_MANIFEST_PREPROCESS)
        assert config.legacy and config.gravity == "known"
        scan, _ = street_scan(seed=5)
        np.testing.assert_array_equal(prepare(scan, config), _legacy_prepare(scan, config))
    assert PrepareConfig.from_dict(PrepareConfig().to_dict()) == PrepareConfig()
    assert not PrepareConfig().legacy and PrepareConfig().sampler == "hash"


def test_config_errors_are_clear():
    from model.errors import ConfigError

    with pytest.raises(ConfigError, match=r"unknown preprocessing keys \['colour'\]"):
        PrepareConfig.from_dict({**OLD_MANIFEST_PREPROCESS, "colour": 1})
    with pytest.raises(ConfigError, match="gravity must be one of known, unknown; found 'up'"):
        PrepareConfig(gravity="up")
    with pytest.raises(ConfigError, match="unknown_up must be one of ground, principal; found 'z'"):
        PrepareConfig(gravity="unknown", unknown_up="z")
    with pytest.raises(ConfigError, match="sampler must be one of"):
        PrepareConfig(sampler="grid")
    with pytest.raises(ConfigError, match="legacy sampler 'random'.*gravity='known'"):
        PrepareConfig(sampler="random", gravity="unknown")
    with pytest.raises(ConfigError, match="min_range < crop_radius"):
        PrepareConfig(min_range=50.0)


def test_crop_is_a_3d_range_shell():
    scan, _ = street_scan(seed=2)
    tall = np.array([[0.0, 0.0, 45.0], [1.0, 0.0, 0.5]])  # above the sensor beyond 40 m; at 1.1 m
    from model.preprocess import _crop_shell

    kept = _crop_shell(np.concatenate([scan, tall]), 2.0, 40.0)
    r = np.linalg.norm(kept, axis=1)
    assert r.min() >= 2.0 and r.max() <= 40.0
    assert not np.any(np.all(np.isclose(kept, tall[0]), axis=1))


def test_gravity_unknown_removes_the_ground_of_a_tilted_scan():
    from model.preprocess import fit_ground_plane, remove_ground
    from model.rotation import random_so3

    scan, ground = street_scan(tilt=0.05)
    rotation = random_so3(np.random.default_rng(4))
    config = PrepareConfig(gravity="unknown")
    normal, offset = fit_ground_plane(scan @ rotation.T, config)
    assert offset > 0  # the sensor's side is up
    assert np.median(np.abs((ground @ rotation.T) @ normal + offset)) < 0.05
    kept = remove_ground(scan @ rotation.T, config)
    assert (np.abs(kept @ normal + offset) < 0.1).mean() < 0.01


def test_gravity_unknown_keeps_a_far_or_small_plane():
    """A drone 30 m above the ground: the largest plane is not near the sensor, nothing is removed."""
    from model.preprocess import remove_ground

    scan, _ = street_scan()
    high = scan - [0.0, 0.0, 30.0]
    assert len(remove_ground(high, PrepareConfig(gravity="unknown"))) == len(high)
    assert len(remove_ground(high, PrepareConfig(gravity="unknown", ground_max_distance=40.0))) < len(high)


def test_hash_and_farthest_samplers_give_benchmark_form():
    scan, _ = street_scan(seed=6)
    for config in (PrepareConfig(), PrepareConfig(sampler="farthest"), PrepareConfig(gravity="unknown")):
        out = prepare(scan, config)
        assert is_benchmark_form(out)
        np.testing.assert_allclose(out, prepare(scan[::-1].copy(), config), atol=1e-12)  # point order: no effect
