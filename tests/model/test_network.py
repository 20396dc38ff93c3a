"""RPR-Net: rotation and permutation invariance as properties, the factorised ARIConv against the
paper's materialised form, ablation switches, parameter count."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

import model.network as network
from model.ariconv import ARIConv
from model.encoder import Encoder
from model.features import rotation_invariant_features
from model.network import NetworkConfig, RPRNet, parameter_count
from model.preprocess import normalize, prepare

TOL = 1e-4  # max abs difference of unit-norm descriptors
SMALL = dict(n_points=512, n_seeds=128, k=16)


def synthetic_clouds(n, seed=0, n_points=4096):
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(n):
        centres = rng.uniform(-20, 20, size=(12, 3)) * [1, 1, 0.2]
        pts = centres[rng.integers(0, 12, n_points)] + rng.normal(size=(n_points, 3)) * [2, 2, 1]
        clouds.append(normalize(pts))
    return np.stack(clouds)


def rotations(n_so3, n_yaw, seed=0):
    rng = np.random.default_rng(seed)
    so3 = Rotation.random(n_so3, random_state=seed).as_matrix().reshape(-1, 3, 3)
    angles = rng.uniform(-np.pi, np.pi, n_yaw)
    c, s = np.cos(angles), np.sin(angles)
    yaw = np.zeros((n_yaw, 3, 3))
    yaw[:, 0, 0], yaw[:, 0, 1], yaw[:, 1, 0], yaw[:, 1, 1], yaw[:, 2, 2] = c, -s, s, c, 1.0
    return np.concatenate([so3, yaw])


def rotation_gap(encoder, clouds, rots):
    """Largest descriptor change over every cloud and rotation."""
    base = encoder.encode(clouds)
    gaps = [np.abs(encoder.encode(clouds @ r.T) - base).max() for r in rots]
    return max(gaps)


@pytest.fixture(scope="module")
def encoder():
    return Encoder.from_config(NetworkConfig(), seed=0)


def test_rotation_invariance_so3_and_yaw(encoder):
    clouds = synthetic_clouds(2)
    assert rotation_gap(encoder, clouds, rotations(6, 4)) < TOL


def test_rotation_invariance_on_real_kitti(encoder, kitti_mini):
    from model.io import read_scan

    clouds = np.stack([prepare(read_scan(kitti_mini / f"sequences/{s}/velodyne/000000.bin", "kitti"))
                       for s in ("00", "03")])
    assert rotation_gap(encoder, clouds, rotations(4, 2, seed=1)) < TOL


def test_permutation_invariance_and_determinism(encoder):
    clouds = synthetic_clouds(2, seed=1)
    perm = np.random.default_rng(2).permutation(4096)
    base = encoder.encode(clouds)
    assert np.abs(encoder.encode(clouds[:, perm]) - base).max() < TOL
    np.testing.assert_array_equal(encoder.encode(clouds), base)
    again = Encoder.from_config(NetworkConfig(), seed=0)
    np.testing.assert_array_equal(again.encode(clouds), base)
    assert again.weights_digest == encoder.weights_digest


def test_descriptors_obey_the_spec_and_differ_between_places(encoder):
    d = encoder.encode(synthetic_clouds(3, seed=5))
    encoder.spec.check(d)
    assert np.abs(d[0] - d[1]).max() > 1e-3


def test_the_invariance_test_can_fail(monkeypatch):
    """Feeding raw relative coordinates into the kernels (a plausible bug) breaks the property."""

    def leaky(seeds, neighbours, families):
        rifs = rotation_invariant_features(seeds, neighbours, families)
        raw = (neighbours - seeds.unsqueeze(2)).float()
        return torch.cat([raw, rifs[..., 3:]], dim=-1)

    monkeypatch.setattr(network, "rotation_invariant_features", leaky)
    enc = Encoder.from_config(NetworkConfig(**SMALL), seed=0)
    clouds = synthetic_clouds(1, n_points=512)
    assert rotation_gap(enc, clouds, rotations(3, 0)) > 1e-3


@pytest.mark.parametrize("attention", [True, False])
def test_factorised_ariconv_equals_materialised_reference(attention):
    torch.manual_seed(0)
    layer = ARIConv(11, 16, 12, post_channels=20, hidden=8, attention=attention).double()
    for bn in (layer.post[0], layer.post[3]):  # non-trivial normalisation statistics
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.5, 2)
    layer.kernel_bias.data.normal_()
    layer.eval()
    rifs = torch.rand(2, 64, 8, 11, dtype=torch.float64)
    feats = torch.randn(2, 64, 8, 16, dtype=torch.float64)
    with torch.no_grad():
        fast, ref = layer(rifs, feats), layer.forward_reference(rifs, feats)
    assert fast.shape == (2, 64, 20)
    torch.testing.assert_close(fast, ref, rtol=1e-9, atol=1e-9)


def test_whole_network_factorised_equals_reference():
    torch.manual_seed(1)
    net = RPRNet(NetworkConfig(**SMALL)).eval()
    pts = torch.from_numpy(synthetic_clouds(2, n_points=512))
    with torch.inference_mode():
        fast, ref = net(pts), net(pts, reference=True)
    torch.testing.assert_close(fast, ref, rtol=0, atol=2e-5)


def test_factorised_layer_gradients_match_reference():
    torch.manual_seed(2)
    layer = ARIConv(11, 8, 8, hidden=4).double().train()
    rifs = torch.rand(2, 16, 4, 11, dtype=torch.float64)
    feats = torch.randn(2, 16, 4, 8, dtype=torch.float64)
    grads = []
    for fn in (layer, layer.forward_reference):
        layer.zero_grad()
        fn(rifs, feats).pow(2).sum().backward()
        grads.append(layer.kernel_weight.grad.clone())
    torch.testing.assert_close(grads[0], grads[1])


@pytest.mark.parametrize("overrides", [
    {"families": ["individual", "group"]}, {"families": ["spherical", "group"]},
    {"families": ["spherical", "individual"]}, {"attention": False}, {"dense": False},
    {"pooling": "netvlad"},
])
def test_ablations_build_run_and_stay_invariant(overrides):
    enc = Encoder.from_config(NetworkConfig(**SMALL, **overrides), seed=0)
    clouds = synthetic_clouds(1, n_points=512, seed=4)
    d = enc.encode(clouds)
    enc.spec.check(d)
    assert rotation_gap(enc, clouds, rotations(2, 1)) < TOL


def test_parameter_count_close_to_paper():
    assert 1.0e6 < parameter_count(RPRNet()) < 1.25e6  # the paper reports 1.1M


def test_config_rejects_unknown_keys_and_bad_values():
    from model.errors import ConfigError

    with pytest.raises(ConfigError, match=r"unknown keys \['kk'\]"):
        NetworkConfig.from_dict({"kk": 3})
    with pytest.raises(ConfigError, match="pooling: expected 'gem' or 'netvlad'"):
        NetworkConfig(pooling="max")
    with pytest.raises(ConfigError, match="unknown family 'colour'"):
        NetworkConfig(families=("colour",))
    with pytest.raises(ConfigError, match="need 1 <= k <= n_seeds"):
        NetworkConfig(n_seeds=8000)
