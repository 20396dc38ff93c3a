"""Sparse scans (issue 11, Livox): where ground removal leaves fewer than ``min_points``.

A narrow forward-looking sensor on an open stretch of road sees mostly road: ``prepare`` keeps
the highest ground points up to ``min_points`` instead of refusing the scan. The properties:
every scan that had enough points above the ground takes the old path untouched; the sparse
path keeps every point above the ground and exactly ``min_points`` in all; its output is finite,
turns with the scan (yaw with gravity known, SO(3) with gravity unknown), and so does the
shipped network's descriptor of it; bare ground and an empty range shell are still refused.
"""

from __future__ import annotations

import numpy as np
import pytest

import model.preprocess as pp
from model.errors import PointCountError
from model.preprocess import PrepareConfig, is_benchmark_form, prepare
from model.rotation import random_so3, random_yaw
from model.sensors import prepare_config

LIVOX = prepare_config("livox")  # min_range 1, crop 100 m, gravity known


def livox_scan(seed: int, n_ground: int = 11000, n_objects: int = 600, half_fov_deg: float = 35.0) -> np.ndarray:
    """A raw scan of a forward-looking 70 degree cone on an open road: a slightly tilted,
    noisy ground seen from 1.8 m up, and ``n_objects`` returns on a few boxes ahead."""
    rng = np.random.default_rng(seed)
    half = np.radians(half_fov_deg)
    rho = 4.0 + 52.0 * rng.random(n_ground) ** 1.5
    phi = rng.uniform(-half, half, n_ground)
    xy = np.column_stack([rho * np.cos(phi), rho * np.sin(phi)])
    tilt = rng.normal(0, 0.01, 2)
    ground = np.column_stack([xy, -1.8 + xy @ tilt + rng.normal(0, 0.03, n_ground)])
    centres = np.column_stack([rng.uniform(15, 50, 5), rng.uniform(-8, 8, 5)])
    sizes = rng.uniform(1, 5, size=(5, 3))
    which = rng.integers(0, 5, n_objects)
    local = (rng.random((n_objects, 3)) - [0.5, 0.5, 0.0]) * sizes[which]
    obj_xy = centres[which] + local[:, :2]
    objects = np.column_stack([obj_xy, -1.8 + obj_xy @ tilt + 0.5 + local[:, 2]])
    return np.concatenate([ground, objects])


def turn(points: np.ndarray, rotation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return (points @ rotation.T)[rng.permutation(len(points))]


def above_ground(scan: np.ndarray, config: PrepareConfig) -> int:
    shell = pp._crop_shell(np.ascontiguousarray(scan, dtype=np.float64), config.min_range, config.crop_radius)
    return len(pp._ground_split(shell, config)[0])


@pytest.fixture(scope="module")
def encoder():
    import torch

    from model.encoder import Encoder

    torch.set_num_threads(1)
    enc = Encoder.from_pretrained(workers=2)
    yield enc
    enc.close()


def test_the_synthetic_scans_are_sparse_and_not_hopeless():
    for gravity in ("known", "unknown"):
        config = PrepareConfig(min_range=1.0, crop_radius=60.0, gravity=gravity)
        n = above_ground(livox_scan(0), config)
        assert config.min_points // 4 <= n < config.min_points, (gravity, n)  # the sparse path
        assert above_ground(livox_scan(0, n_objects=6000), config) >= config.min_points


def test_sparse_scan_keeps_all_structure_and_exactly_min_points(monkeypatch):
    scan = livox_scan(1)
    shell = pp._crop_shell(np.ascontiguousarray(scan), LIVOX.min_range, LIVOX.crop_radius)
    above, cut = pp._ground_split(shell, LIVOX)
    kept, lowered = pp._lower_cut(shell, above, cut, len(scan), LIVOX)
    assert len(kept) == LIVOX.min_points
    # every point above the ground survives, the rest are the highest of the others
    assert {tuple(p) for p in above} <= {tuple(p) for p in kept}
    height = shell @ cut[:3] + cut[3]
    assert height[np.isin(shell, kept).all(axis=1)].min() >= np.sort(height)[-LIVOX.min_points]
    np.testing.assert_allclose(lowered[:3], cut[:3])
    assert np.isclose((kept @ lowered[:3] + lowered[3]).min(), 0.0)
    out = prepare(scan, LIVOX)
    assert is_benchmark_form(out) and np.isfinite(out).all()


def test_scans_that_prepared_before_take_the_old_path(monkeypatch):
    """Bit for bit: a scan with enough points above the ground never reaches the new step.
    (The town of eval/revisit-pose-small11: every scan that prepared before gives the same
    bytes, under none and so3 — checked with the committed code side by side, see the note.)"""
    from tests.model.test_preprocess import street_scan

    scans = [street_scan(seed=2)[0], livox_scan(3, n_objects=6000)]
    configs = [PrepareConfig(), LIVOX, PrepareConfig(gravity="unknown"), prepare_config("livox:handheld")]
    before = [[prepare(s, c) for c in configs] for s in scans]

    def never(*args, **kwargs):
        raise AssertionError("the sparse step ran on a scan with enough points above the ground")

    monkeypatch.setattr(pp, "_lower_cut", never)
    for s, outs in zip(scans, before, strict=True):
        for c, out in zip(configs, outs, strict=True):
            np.testing.assert_array_equal(prepare(s, c), out)


@pytest.mark.parametrize("gravity,kind", [("known", "yaw"), ("unknown", "so3")])
def test_sparse_prepared_cloud_turns_with_the_scan(gravity, kind):
    """Random rotations (yaw: gravity known; SO(3): unknown) and shuffles of sparse scans: the
    prepared cloud is the turned prepared cloud, up to rounding."""
    from scipy.spatial import cKDTree

    config = PrepareConfig(min_range=1.0, crop_radius=60.0, gravity=gravity)
    for seed in range(4):
        scan = livox_scan(10 + seed)
        assert above_ground(scan, config) < config.min_points
        a = prepare(scan, config)
        rng = np.random.default_rng(seed)
        for _ in range(3):
            rotation = random_yaw(rng) if kind == "yaw" else random_so3(rng)
            b = prepare(turn(scan, rotation, rng), config)
            dist, _ = cKDTree(b).query(a @ rotation.T)
            assert dist.max() < 1e-9, (seed, gravity)


@pytest.mark.parametrize("gravity,kind", [("known", "yaw"), ("unknown", "so3")])
def test_sparse_descriptor_is_finite_and_rotation_invariant(encoder, gravity, kind):
    """The shipped network on sparse clouds: finite unit descriptors; a turned, shuffled scan's
    descriptor moves by at most 2% of the median distance between different places."""
    config = PrepareConfig(min_range=1.0, crop_radius=60.0, gravity=gravity)
    scans = [livox_scan(20 + seed, n_objects=300 + 150 * seed) for seed in range(5)]
    ref = encoder.encode([prepare(s, config) for s in scans])
    assert np.isfinite(ref).all()
    np.testing.assert_allclose(np.linalg.norm(ref, axis=1), 1.0, atol=1e-4)
    between = np.median(np.linalg.norm(ref[:, None] - ref[None], axis=-1)[np.triu_indices(len(scans), 1)])
    rng = np.random.default_rng(5)
    turned = []
    for s in scans:
        rotation = random_yaw(rng) if kind == "yaw" else random_so3(rng)
        turned.append(prepare(turn(s, rotation, rng), config))
    moved = np.linalg.norm(encoder.encode(turned) - ref, axis=1)
    assert np.isfinite(moved).all()
    assert np.median(moved) / between <= 0.02


def test_bare_ground_and_empty_shells_are_refused():
    bare = livox_scan(4, n_objects=0)
    with pytest.raises(PointCountError, match=r"points left after cropping to 1.0-100.0 m of range and removing "
                                              r"the ground \(from 11000; \d+ with the ground\).*at least 256 of "
                                              r"them above the ground.*accumulate frames"):
        prepare(bare, LIVOX)
    few = livox_scan(4, n_ground=500, n_objects=300)
    with pytest.raises(PointCountError, match=r"800 points left after cropping to 1.0-100.0 m of range "
                                              r"\(from 800\); the encoder needs at least 1024"):
        prepare(few, LIVOX)
    far = livox_scan(4) + [100.0, 0.0, 0.0]  # everything beyond the crop (the nearest lies 103 m out)
    with pytest.raises(PointCountError, match=r"^0 points left after cropping"):
        prepare(far, LIVOX)
    with pytest.raises(PointCountError, match=r"^0 points left after cropping"):
        prepare(np.zeros((0, 3)), LIVOX)


def test_legacy_samplers_still_refuse_sparse_scans():
    """The legacy pipeline is kept bit for bit, its refusal included."""
    with pytest.raises(PointCountError, match="points left after cropping to 40.0 m and removing the ground"):
        prepare(livox_scan(7), PrepareConfig(sampler="random"))
