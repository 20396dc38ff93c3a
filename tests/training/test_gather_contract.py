"""The training fast path (fused gather + contraction with a hand-written backward) against the
plain autograd path: outputs and every gradient equal, the weights' layout untouched, inference
still on the plain path."""

import numpy as np
import pytest
import torch

import model.network as network
from model.ariconv import ARIConv
from model.network import NetworkConfig, RPRNet, gather_neighbours
from training.gather_contract import GatherContract, gather_contract

SMALL = dict(n_points=512, n_seeds=128, k=16)
REL = 1e-5  # the brief's bound on relative differences; float64 meets it with ~7 orders to spare


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| relative to max |b| (0 where both are 0)."""
    scale = b.abs().max().item()
    diff = (a - b).abs().max().item()
    return diff / scale if scale > 0 else diff


def assert_grads_equal(fast: dict, ref: dict) -> None:
    """Every gradient within REL of its reference, relative to its own size. A Linear's bias
    right before BatchNorm (``post.2.bias``) has a true gradient of 0, so both paths give
    rounding noise there: those are held to 1e-9 of the largest gradient instead."""
    assert set(fast) == set(ref)
    scale = max(v.abs().max().item() for v in ref.values())
    for name in ref:
        if name.endswith("post.2.bias"):
            assert max(fast[name].abs().max().item(), ref[name].abs().max().item()) < 1e-9 * scale, name
        else:
            assert rel_err(fast[name], ref[name]) < REL, name


def contract_reference(z, values, index):
    """What GatherContract computes, in plain autograd ops."""
    h = torch.relu(z)
    f = gather_neighbours(values, index)
    g = torch.einsum("bnkj,bnkc->bnjc", h, f)
    return torch.cat([g, f.sum(dim=2, keepdim=True)], dim=2), h.sum(dim=(1, 2))


@pytest.mark.parametrize("k", [4, 7])  # 7: the kernel's remainder loop after blocks of four neighbours
def test_gather_contract_forward_and_backward_equal_autograd(k):
    torch.manual_seed(0)
    b, n, m, hidden, c = 3, 10, 12, 5, 6
    z = torch.randn(b, n, k, hidden, dtype=torch.float64, requires_grad=True)
    values = torch.randn(b, m, c, dtype=torch.float64, requires_grad=True)
    index = torch.stack([torch.stack([torch.randperm(m)[:k] for _ in range(n)]) for _ in range(b)])
    w_out, w_sum = torch.randn(b, n, hidden + 1, c, dtype=torch.float64), torch.randn(b, hidden, dtype=torch.float64)
    results = []
    for fn in (GatherContract.apply, contract_reference):
        z.grad = values.grad = None
        out, h_sum = fn(z, values, index)
        ((out * w_out).sum() + (h_sum * w_sum).sum()).backward()
        results.append((out.detach(), h_sum.detach(), z.grad.clone(), values.grad.clone()))
    for fast, ref in zip(*results, strict=True):
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)


def test_gather_contract_passes_gradcheck():
    torch.manual_seed(1)
    z = torch.randn(2, 3, 5, 2, dtype=torch.float64, requires_grad=True)
    values = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 6, (2, 3, 5))  # repeated indices too: the scatter must add them up
    assert torch.autograd.gradcheck(GatherContract.apply, (z, values, index))


def test_gather_contract_rejects_bad_inputs():
    z = torch.randn(2, 3, 4, 5)
    values = torch.randn(2, 6, 3)
    with pytest.raises(IndexError, match="out of range"):
        GatherContract.apply(z, values, torch.full((2, 3, 4), 6))
    with pytest.raises(ValueError, match="expected values"):
        GatherContract.apply(z, values, torch.zeros(2, 3, 5, dtype=torch.int64))
    with pytest.raises(ValueError, match="dtype"):
        GatherContract.apply(z.double(), values, torch.zeros(2, 3, 4, dtype=torch.int64))


def _layer(attention: bool, in_channels: int = 16) -> ARIConv:
    torch.manual_seed(3)
    layer = ARIConv(11, in_channels, 12, post_channels=20, hidden=8, attention=attention).double().train()
    layer.kernel_bias.data.normal_()
    return layer


def _grads(layer: ARIConv, run) -> tuple[torch.Tensor, dict]:
    layer.zero_grad()
    out = run()
    (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).sum().backward()
    return out.detach(), {k: p.grad.clone() for k, p in layer.named_parameters()}


@pytest.mark.parametrize("attention", [True, False])
def test_forward_indexed_equals_forward_on_gathered_features(attention):
    layer = _layer(attention)
    rifs = torch.rand(2, 40, 8, 11, dtype=torch.float64)
    values = torch.randn(2, 40, 16, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 40, (2, 40, 8))
    ref_out, ref_g = _grads(layer, lambda: layer(rifs, gather_neighbours(values, index)))
    ref_gx = values.grad.clone()
    values.grad = None
    out, g = _grads(layer, lambda: layer.forward_indexed(rifs, values, index, gather_contract))
    assert rel_err(out, ref_out) < REL
    assert rel_err(values.grad, ref_gx) < REL
    assert_grads_equal(g, ref_g)


def test_forward_train_equals_forward_for_the_stem():
    layer = _layer(True, in_channels=11)
    rifs = torch.rand(2, 40, 8, 11, dtype=torch.float64)
    ref_out, ref_g = _grads(layer, lambda: layer(rifs, rifs))
    out, g = _grads(layer, lambda: layer.forward_train(rifs, rifs))
    assert rel_err(out, ref_out) < REL
    assert_grads_equal(g, ref_g)


def _network_grads(net: RPRNet, pts: torch.Tensor, geo, fast: bool) -> tuple[torch.Tensor, dict]:
    net.gather_contract = gather_contract if fast else None
    net.zero_grad()
    out = net(pts, geo)
    (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).sum().backward()
    return out.detach(), {k: p.grad.clone() for k, p in net.named_parameters()}


@pytest.fixture()
def float64_network(monkeypatch):
    """The whole network in float64, so that differences are the two paths', not float32 noise.

    RPR-Net casts its inputs and RIFs to float32 by design; here both casts are widened.
    """
    rifs = network.rotation_invariant_features
    monkeypatch.setattr(network, "rotation_invariant_features", lambda *a: rifs(*a).double())
    monkeypatch.setattr(torch.Tensor, "float", torch.Tensor.double)
    torch.manual_seed(4)
    return RPRNet(NetworkConfig(**SMALL)).double().train()


def test_whole_network_fast_path_equals_plain_path_with_gradients(float64_network):
    net = float64_network
    clouds = np.random.default_rng(5).normal(size=(4, 512, 3)) * 0.3
    geo = net.geometry(clouds)
    pts = torch.from_numpy(clouds)
    ref_out, ref_g = _network_grads(net, pts, geo, fast=False)
    out, g = _network_grads(net, pts, geo, fast=True)
    assert rel_err(out, ref_out) < REL
    assert_grads_equal(g, ref_g)


def test_float32_fast_path_output_and_gradients_within_float32_noise():
    """In float32 the descriptors agree to 1e-5; gradients through train-mode BatchNorm carry
    ~1e-3 relative float32 noise on either path, so the fast path is held to the plain path's
    own distance from itself computed in another order (2x its gap to a float64 run)."""
    torch.manual_seed(6)
    net = RPRNet(NetworkConfig(**SMALL)).train()
    clouds = np.random.default_rng(7).normal(size=(4, 512, 3)) * 0.3
    geo = net.geometry(clouds)
    pts = torch.from_numpy(clouds)
    ref_out, ref_g = _network_grads(net, pts, geo, fast=False)
    out, g = _network_grads(net, pts, geo, fast=True)
    assert rel_err(out, ref_out) < REL
    scale = max(v.abs().max().item() for v in ref_g.values())
    worst = max((g[k] - ref_g[k]).abs().max().item() for k in ref_g)
    assert worst / scale < 1e-4


def test_inference_stays_on_the_plain_path_and_weights_keep_their_layout(monkeypatch):
    torch.manual_seed(8)
    net = RPRNet(NetworkConfig(**SMALL))
    net.gather_contract = gather_contract
    before = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    calls = []
    monkeypatch.setattr(GatherContract, "apply", lambda *a: calls.append(1) or (_ for _ in ()).throw(AssertionError))
    net.eval()
    with torch.no_grad():
        net(torch.from_numpy(np.random.default_rng(9).normal(size=(1, 512, 3))))
    assert not calls
    assert {k: tuple(v.shape) for k, v in net.state_dict().items()} == before
    # a state dict saved from a net that trained on the fast path loads into a plain one
    RPRNet(NetworkConfig(**SMALL)).load_state_dict(net.state_dict())


def test_training_a_step_uses_the_fast_path(monkeypatch):
    torch.manual_seed(10)
    net = RPRNet(NetworkConfig(**SMALL)).train()
    net.gather_contract = gather_contract
    calls = []
    apply = GatherContract.apply
    monkeypatch.setattr(GatherContract, "apply", lambda *a: calls.append(1) or apply(*a))
    net(torch.from_numpy(np.random.default_rng(11).normal(size=(2, 512, 3)))).sum().backward()
    assert len(calls) == 5  # blocks 1-4 and the head; the stem's features are its RIFs
    calls.clear()
    net.gather_contract = None  # a network built without the trainer trains on the plain path
    net(torch.from_numpy(np.random.default_rng(11).normal(size=(2, 512, 3)))).sum().backward()
    assert not calls


def test_the_trainer_builds_its_network_with_the_compiled_contraction():
    from training.train import TrainConfig, build_model

    assert build_model(TrainConfig()).gather_contract is gather_contract
