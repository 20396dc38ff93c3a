"""End-to-end invariance (issue 11): a raw scan turned about the sensor gives the same descriptor.

The property: turn the raw scan (random yaw with gravity known, random SO(3) with gravity
unknown), shuffle its points (a sensor that faces elsewhere starts its sweep elsewhere),
``prepare``, encode with the shipped weights; the median distance to the unturned scan's
descriptor, divided by the median distance between descriptors of different places, is at most
0.02. The legacy rule (axis-aligned voxels, sorted seeded random choice) fails the same test.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.preprocess import PrepareConfig, cloud_frame, prepare
from model.rotation import random_so3, random_yaw

BOUND = 0.02


@pytest.fixture(scope="module")
def encoder():
    import torch

    from model.encoder import Encoder

    torch.set_num_threads(1)
    enc = Encoder.from_pretrained(workers=2)
    yield enc
    enc.close()


def lidar_scan(seed: int, n_ground: int = 40000, n_objects: int = 40000) -> np.ndarray:
    """A synthetic raw scan in the sensor frame (sensor 1.7 m above a slightly tilted ground),
    denser near the sensor like a spinning LiDAR, with boxes standing on the ground."""
    rng = np.random.default_rng(seed)
    rho = 3.0 + 45.0 * rng.random(n_ground) ** 2
    phi = rng.uniform(0, 2 * np.pi, n_ground)
    xy = np.column_stack([rho * np.cos(phi), rho * np.sin(phi)])
    tilt = rng.normal(0, 0.02, 2)
    ground = np.column_stack([xy, -1.7 + xy @ tilt + rng.normal(0, 0.02, n_ground)])
    centres = rng.uniform(-30, 30, size=(30, 2))
    sizes = rng.uniform(1, 6, size=(30, 3))
    which = rng.integers(0, 30, n_objects)
    local = (rng.random((n_objects, 3)) - [0.5, 0.5, 0.0]) * sizes[which]
    obj_xy = centres[which] + local[:, :2]
    objects = np.column_stack([obj_xy, -1.7 + obj_xy @ tilt + local[:, 2]])
    return np.concatenate([ground, objects])


def turn(points: np.ndarray, kind: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rotation = random_yaw(rng) if kind == "yaw" else random_so3(rng)
    return (points @ rotation.T)[rng.permutation(len(points))]


def ratio(encoder, scans: list[np.ndarray], places: list[str], config: PrepareConfig, kind: str,
          turns: int = 1) -> float:
    """Median |d(turned) - d(unturned)| / median |d_i - d_j| over scans of different places."""
    ref = encoder.encode([prepare(s, config) for s in scans])
    labels = np.array(places)
    different = np.triu(labels[:, None] != labels[None, :], 1)
    between = np.median(np.linalg.norm(ref[:, None] - ref[None], axis=-1)[different])
    clouds = [prepare(turn(s, kind, 100 * i + t), config) for i, s in enumerate(scans) for t in range(turns)]
    moved = np.linalg.norm(encoder.encode(clouds) - np.repeat(ref, turns, axis=0), axis=1)
    return float(np.median(moved) / between)


@pytest.fixture(scope="module")
def kitti_scans(kitti_mini):
    from model.io import read_scan

    seqs = sorted(p for p in (kitti_mini / "sequences").iterdir() if (p / "velodyne").is_dir())
    files = [(s.name, s / "velodyne" / name) for s in seqs for name in ("000000.bin", "000005.bin")]
    files = [(s, f) for s, f in files if f.is_file()]
    if len({s for s, _ in files}) < 2:
        pytest.skip(f"fewer than two KITTI sequences with scans under {kitti_mini}")
    return [read_scan(f, "kitti") for _, f in files], [s for s, _ in files]


def test_kitti_yaw_gravity_known(encoder, kitti_scans):
    scans, places = kitti_scans
    assert ratio(encoder, scans, places, PrepareConfig(), "yaw", turns=2) <= BOUND


def test_kitti_so3_gravity_unknown(encoder, kitti_scans):
    scans, places = kitti_scans
    assert ratio(encoder, scans, places, PrepareConfig(gravity="unknown"), "so3", turns=2) <= BOUND


def test_kitti_negative_control_legacy_rule_fails(encoder, kitti_scans):
    """The rule before issue 11 (axis-aligned voxels, sorted random choice) exceeds the bound
    under yaw alone: the test can tell an axis-dependent rule."""
    scans, places = kitti_scans
    assert ratio(encoder, scans, places, PrepareConfig(sampler="random"), "yaw") > 5 * BOUND


def test_synthetic_yaw_and_so3(encoder):
    scans = [lidar_scan(seed) for seed in range(6)]
    places = [str(seed) for seed in range(6)]
    assert ratio(encoder, scans, places, PrepareConfig(), "yaw") <= BOUND
    assert ratio(encoder, scans, places, PrepareConfig(gravity="unknown"), "so3") <= BOUND


def test_synthetic_negative_control_axis_frame(encoder, monkeypatch):
    """A voxel grid on the sensor's axes (the frame replaced by the identity) breaks the property."""
    import model.preprocess as pp

    scans = [lidar_scan(seed) for seed in range(6)]
    places = [str(seed) for seed in range(6)]
    monkeypatch.setattr(pp, "cloud_frame", lambda points, gravity="known", weights=None, up=None: np.eye(3))
    assert ratio(encoder, scans, places, PrepareConfig(), "yaw") > 5 * BOUND


def test_prepared_cloud_turns_with_the_scan():
    """Stronger than the descriptor: the prepared cloud of a turned, shuffled scan is the turned
    prepared cloud (same points, up to rounding), for yaw (gravity known) and SO(3) (unknown)."""
    from scipy.spatial import cKDTree

    scan = lidar_scan(7)
    for gravity, kind, up in (("known", "yaw", "ground"), ("unknown", "so3", "ground"), ("unknown", "so3", "principal")):
        config = PrepareConfig(gravity=gravity, unknown_up=up)
        rng = np.random.default_rng(3)
        rotation = random_yaw(rng) if kind == "yaw" else random_so3(rng)
        a = prepare(scan, config)
        b = prepare((scan @ rotation.T)[rng.permutation(len(scan))], config)
        dist, _ = cKDTree(b).query(a @ rotation.T)
        assert dist.max() < 1e-9, (gravity, up)


def test_gravity_unknown_survives_a_tilt_that_empties_the_z_crop():
    """Turned upside down, the legacy z-based steps lose the scan; gravity unknown does not."""
    scan = lidar_scan(2)
    flipped = scan @ np.diag([1.0, -1.0, -1.0])
    out = prepare(flipped, PrepareConfig(gravity="unknown"))
    assert out.shape == (4096, 3)


def test_frame_is_covariant():
    scan = lidar_scan(4)
    rotation = random_so3(np.random.default_rng(9))
    f = cloud_frame(scan, "unknown")
    np.testing.assert_allclose(rotation @ f, cloud_frame(scan @ rotation.T, "unknown"), atol=1e-9)
    assert np.isclose(np.linalg.det(f), 1.0)
    yaw = random_yaw(np.random.default_rng(9))
    g = cloud_frame(scan, "known")
    np.testing.assert_allclose(yaw @ g, cloud_frame(scan @ yaw.T, "known"), atol=1e-9)
    np.testing.assert_array_equal(g[:, 2], [0.0, 0.0, 1.0])


def test_frame_about_a_given_up_axis_is_covariant_and_is_the_known_frame_for_z():
    scan = lidar_scan(4)
    up = np.array([0.05, -0.02, 1.0])
    f = cloud_frame(scan, "unknown", up=up)
    np.testing.assert_allclose(f[:, 2], up / np.linalg.norm(up), atol=1e-12)
    np.testing.assert_allclose(f.T @ f, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(f), 1.0)
    rotation = random_so3(np.random.default_rng(5))
    np.testing.assert_allclose(rotation @ f, cloud_frame(scan @ rotation.T, "unknown", up=rotation @ up), atol=1e-9)
    np.testing.assert_allclose(cloud_frame(scan, "unknown", up=[0.0, 0.0, 1.0]), cloud_frame(scan, "known"),
                               atol=1e-12)


def test_gravity_unknown_lays_its_grid_on_the_removed_grounds_normal(monkeypatch):
    """With a ground plane removed, the grid's up axis is that plane's normal (as stable from
    scan to scan as z is with gravity known; the principal axes of a street swap and flip);
    without one, or with ``unknown_up="principal"`` (what a manifest from before the option
    means), the principal axes."""
    import model.preprocess as pp
    from model.preprocess import fit_ground_plane

    seen = []
    real = pp.cloud_frame
    monkeypatch.setattr(pp, "cloud_frame", lambda *a, **kw: seen.append(kw.get("up")) or real(*a, **kw))
    rotation = random_so3(np.random.default_rng(8))
    scan = lidar_scan(3) @ rotation.T
    config = PrepareConfig(gravity="unknown")
    normal, _ = fit_ground_plane(pp._crop_shell(scan, 0.0, config.crop_radius), config)
    prepare(scan, config)
    np.testing.assert_allclose(seen[-1], normal, atol=1e-9)
    assert np.dot(seen[-1], rotation @ [0.0, 0.0, 1.0]) > 0.99  # the ground's normal is the scan's up
    prepare(scan, PrepareConfig(gravity="unknown", unknown_up="principal"))
    prepare(scan - rotation @ [0.0, 0.0, 30.0], config)  # 30 m above the ground: no plane removed
    prepare(scan, PrepareConfig())  # gravity known: z, as always
    assert seen[-3:] == [None, None, None]
    old = {**PrepareConfig(gravity="unknown").to_dict()}
    del old["unknown_up"]
    assert PrepareConfig.from_dict(old).unknown_up == "principal"
    assert PrepareConfig.from_dict(PrepareConfig(gravity="unknown").to_dict()).unknown_up == "ground"
