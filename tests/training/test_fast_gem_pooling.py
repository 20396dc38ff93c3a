"""GeM's training form (GeM.forward_train, the fast path's pooling) against its autograd form,
and the float32 kernels of the gather-contraction (tests/training/test_gather_contract.py holds
the rest of the fast path to the plain one)."""

import numpy as np
import pytest
import torch

from model.network import GeM, NetworkConfig, RPRNet, _GeMFunction, gather_neighbours
from training.gather_contract import (
    GatherContract,
    _contract_backward,
    _contract_forward,
    gather_contract,
)

SMALL = dict(n_points=512, n_seeds=128, k=16)


def _gem_reference(x: torch.Tensor, p: torch.Tensor, eps: float) -> torch.Tensor:
    pc = p.clamp(min=1.0)
    return x.clamp(min=eps).pow(pc).mean(dim=1).pow(1.0 / pc)


@pytest.mark.parametrize("p_value", [3.0, 1.7, 1.0, 0.5])  # 0.5: clamped to 1, no gradient for p
def test_gem_training_form_equals_autograd_with_gradients(p_value):
    torch.manual_seed(0)
    # relu: many exact zeros, below eps, where the clamp passes no gradient
    x = torch.randn(3, 50, 7, dtype=torch.float64).relu_().requires_grad_()
    gem = GeM(p_value).double()
    w = torch.randn(3, 7, dtype=torch.float64)
    results = []
    for fn in (lambda: _gem_reference(x, gem.p, gem.eps), lambda: gem.forward_train(x)):
        x.grad = gem.p.grad = None
        out = fn()
        (out * w).sum().backward()
        results.append((out.detach(), x.grad.clone(), gem.p.grad.clone()))
    for fast, ref in zip(*results, strict=True):
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-15)
    if p_value < 1.0:
        assert results[1][2].item() == 0.0


def test_gem_function_passes_gradcheck():
    torch.manual_seed(1)
    x = (torch.rand(2, 6, 3, dtype=torch.float64) + 0.1).requires_grad_()
    p = torch.tensor(2.5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: _GeMFunction.apply(a, b, 1e-6), (x, p))


def test_gem_training_form_float32_within_rounding():
    torch.manual_seed(2)
    x = torch.randn(4, 1024, 32).relu_()
    gem = GeM()
    torch.testing.assert_close(gem.forward_train(x), gem(x), rtol=1e-5, atol=1e-7)


def test_pooling_takes_the_training_form_only_when_training_on_the_fast_path(monkeypatch):
    torch.manual_seed(3)
    net = RPRNet(NetworkConfig(**SMALL))
    calls = []
    train_form = GeM.forward_train
    monkeypatch.setattr(GeM, "forward_train", lambda self, x: calls.append(1) or train_form(self, x))
    pts = torch.from_numpy(np.random.default_rng(4).normal(size=(2, 512, 3)))
    net.gather_contract = gather_contract
    net.train()
    net(pts).sum().backward()
    assert calls == [1]
    calls.clear()
    net.eval()
    with torch.no_grad():  # inference (the Encoder) keeps GeM.forward, op for op
        net(pts)
    net.gather_contract = None
    net.train()
    net(pts).sum().backward()
    assert not calls


def test_float32_contraction_runs_float32_kernels_within_rounding():
    """The kernels compute in the arrays' dtype: a float literal in them once made a float32
    contraction run (slowly) in float64. Results stay within float32 rounding of float64."""
    torch.manual_seed(5)
    b, n, m, k, hidden, c = 2, 9, 11, 6, 5, 7
    z = torch.randn(b, n, k, hidden, requires_grad=True)
    values = torch.randn(b, m, c, requires_grad=True)
    index = torch.randint(0, m, (b, n, k))
    w_out, w_sum = torch.randn(b, n, hidden + 1, c), torch.randn(b, hidden)
    out, h_sum = GatherContract.apply(z, values, index)
    ((out * w_out).sum() + (h_sum * w_sum).sum()).backward()
    z64, v64 = z.detach().double().requires_grad_(), values.detach().double().requires_grad_()
    h = torch.relu(z64)
    f = gather_neighbours(v64, index)
    out64 = torch.cat([torch.einsum("bnkj,bnkc->bnjc", h, f), f.sum(dim=2, keepdim=True)], dim=2)
    ((out64 * w_out.double()).sum() + (h.sum(dim=(1, 2)) * w_sum.double()).sum()).backward()
    for got, ref in ((out, out64), (h_sum, h.sum(dim=(1, 2))), (z.grad, z64.grad), (values.grad, v64.grad)):
        torch.testing.assert_close(got.double(), ref.detach(), rtol=1e-5, atol=1e-5)
    for kernel in (_contract_forward, _contract_backward):
        zero_types = {str(sig[-3]) for sig in kernel.signatures}
        assert "float32" in zero_types, kernel
