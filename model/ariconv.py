"""Attentive rotation-invariant convolution (ARIConv), factorised, with the paper's form as reference.

For seed n and neighbour k the paper generates a kernel from the RIFs,

    h = MLP(RIF(n, k))                       (H channels, shared MLP)
    k_hat(n, k) = W h + b                    (C_in x C_out numbers)
    a = sigmoid(fc(mean_{n,k} k_hat))        (one C_in x C_out attention vector per cloud)
    f_out(n, o) = sum_k sum_i a(i, o) k_hat(n, k, i, o) f(n, k, i)

followed by a shared MLP. Because the last kernel step is linear, the kernels never need to
exist: ``mean k_hat = W mean h + b`` and the contraction regroups as

    G(n, h, i) = sum_k h(n, k, h) f(n, k, i)
    f_out(n, o) = sum_{i,h} a(i, o) W(i, o, h) G(n, h, i) + sum_i a(i, o) b(i, o) sum_k f(n, k, i)

(``shared/docs/ariconv-factorized.md``). :meth:`ARIConv.forward` computes that;
:meth:`ARIConv.forward_reference` materialises the (B, Ns, K, C_in, C_out) kernels as the paper
does and exists so that tests prove the two equal.

Training uses :meth:`ARIConv.forward_indexed` (and :meth:`ARIConv.forward_train` for the stem):
the same function, computed so that its backward pass is cheap on a CPU. A profile of a batch-8
training step showed a quarter of it copying and zero-filling tensors that autograd made for
views, in-place ReLUs on 4-D views and the (B, Ns, K, C) neighbour features; the fast path
gathers the neighbours inside one contraction it is given (the compiled
``training.gather_contract.gather_contract``: this package stays torch-only), never
materialises those features or their gradient, and folds the bias term into the same
contraction.

``fc`` is a bottleneck (C_in*C_out -> r -> C_in*C_out, as in squeeze-and-excitation): a single
square layer would hold (C_in*C_out)^2 = 16.7 M weights for 64 x 64 kernels, 15 times the
paper's whole model.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

# (z, values, index) -> (g, h_sum): see ARIConv.forward_indexed
GatherContraction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class ARIConv(nn.Module):
    """One ARIConv layer: RIF-generated kernels, channel attention, convolution, shared MLP.

    Args:
        rif_channels: number of RIF channels (11 with every family).
        in_channels: C_in, channels of the neighbour features.
        out_channels: C_out of the convolution.
        post_channels: channels after the shared MLP (defaults to ``out_channels``).
        hidden: H, width of the kernel generator's last hidden layer.
        rif_hidden: width of the kernel generator's first hidden layer.
        attention: apply the channel attention (the paper's "w/o attention" ablation turns it off).
        attention_reduction: bottleneck width r of the attention's fc.
    """

    def __init__(self, rif_channels: int, in_channels: int, out_channels: int,
                 post_channels: int | None = None, hidden: int = 16, rif_hidden: int = 32,
                 attention: bool = True, attention_reduction: int = 8):
        super().__init__()
        self.in_channels, self.out_channels, self.hidden = in_channels, out_channels, hidden
        self.kernel_mlp = nn.Sequential(
            nn.Linear(rif_channels, rif_hidden), nn.ReLU(inplace=True),
            nn.Linear(rif_hidden, hidden), nn.ReLU(inplace=True),
        )
        n_kernel = in_channels * out_channels
        # W is laid out (C_in, C_out, H) so that k_hat = W h + b reshapes to (C_in, C_out)
        self.kernel_weight = nn.Parameter(torch.empty(in_channels, out_channels, hidden))
        self.kernel_bias = nn.Parameter(torch.zeros(in_channels, out_channels))
        nn.init.normal_(self.kernel_weight, std=(2.0 / (hidden * in_channels)) ** 0.5)
        self.attention = (
            nn.Sequential(nn.Linear(n_kernel, attention_reduction), nn.ReLU(inplace=True),
                          nn.Linear(attention_reduction, n_kernel))
            if attention else None
        )
        post = post_channels or out_channels
        self.post = nn.Sequential(
            nn.BatchNorm1d(out_channels), nn.ReLU(inplace=True),
            nn.Linear(out_channels, post), nn.BatchNorm1d(post), nn.ReLU(inplace=True),
        )

    def _attention(self, h: torch.Tensor) -> torch.Tensor:
        """(B, C_in, C_out) attention from h (B, Ns, K, H), using mean k_hat = W mean h + b."""
        b = h.shape[0]
        if self.attention is None:
            return h.new_ones(b, self.in_channels, self.out_channels)
        mean_h = h.mean(dim=(1, 2))  # (B, H)
        mean_k = torch.einsum("ioh,bh->bio", self.kernel_weight, mean_h) + self.kernel_bias
        return torch.sigmoid(self.attention(mean_k.reshape(b, -1))).reshape_as(mean_k)

    def _post(self, conv: torch.Tensor) -> torch.Tensor:
        b, n, c = conv.shape
        x = self.post[0](conv.reshape(b * n, c))
        x = self.post[1](x)
        x = self.post[2](x)
        x = self.post[3](x)
        return self.post[4](x).reshape(b, n, -1)

    def forward(self, rifs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Factorised ARIConv.

        Args:
            rifs: (B, Ns, K, F) rotation-invariant features of each neighbourhood.
            features: (B, Ns, K, C_in) the neighbours' input features.

        Returns:
            (B, Ns, post_channels) output features of the seeds.
        """
        b, n, k, c_in = features.shape
        h = self.kernel_mlp(rifs)  # (B, Ns, K, H)
        a = self._attention(h)  # (B, C_in, C_out)
        # G(n, h, i) = sum_k h(n,k,h) f(n,k,i): one batched matmul over B*Ns neighbourhoods
        # (torch.matmul on the transposed view is ~8x faster on CPU than torch.bmm here)
        g = torch.matmul(h.reshape(b * n, k, -1).transpose(1, 2), features.reshape(b * n, k, c_in))
        g = g.reshape(b, n, self.hidden * c_in)  # ordered (h, i)
        w_eff = (a.unsqueeze(-1) * self.kernel_weight).permute(0, 3, 1, 2)  # (B, H, C_in, C_out)
        conv = torch.bmm(g, w_eff.reshape(b, self.hidden * c_in, self.out_channels))
        conv = conv + torch.bmm(features.sum(dim=2), a * self.kernel_bias)
        return self._post(conv)

    # ------------------------------------------------------------------ training fast path

    def _kernels_h(self, rifs: torch.Tensor, last_relu: bool = True) -> torch.Tensor:
        """``self.kernel_mlp(rifs)`` on 2-D tensors, equal up to rounding (without its last ReLU
        when ``last_relu`` is False: the gather-contraction applies it).

        On 2-D tensors that addmm writes afresh, the in-place ReLUs cost no copy-on-write of a
        4-D view in backward (the CopySlices nodes took ~25% of a step). The weights go in as
        contiguous (in, out) matrices so that addmm computes their gradients as
        ``input^T @ grad``, 7x faster for the 11-wide RIFs than the ``grad^T @ input`` that a
        transposed view gets (46 -> 7 ms for 262k rows, measured).
        """
        first, second = self.kernel_mlp[0], self.kernel_mlp[2]
        r = rifs.reshape(-1, rifs.shape[-1])
        h1 = torch.addmm(first.bias, r, first.weight.t().contiguous()).relu_()
        h = torch.addmm(second.bias, h1, second.weight.t().contiguous())
        return (h.relu_() if last_relu else h).view(*rifs.shape[:-1], self.hidden)

    def _attention_of_mean(self, mean_h: torch.Tensor) -> torch.Tensor:
        """(B, C_in, C_out) attention from mean h (B, H), as :meth:`_attention`."""
        b = mean_h.shape[0]
        if self.attention is None:
            return mean_h.new_ones(b, self.in_channels, self.out_channels)
        mean_k = torch.einsum("ioh,bh->bio", self.kernel_weight, mean_h) + self.kernel_bias
        return torch.sigmoid(self.attention(mean_k.reshape(b, -1))).reshape_as(mean_k)

    def _conv_augmented(self, g: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """conv from g (B, Ns, H + 1, C_in), whose last row is sum_k f: the bias term rides
        along as one more block of the effective weight, so it is one bmm."""
        b, n = g.shape[:2]
        w_eff = (a.unsqueeze(-1) * self.kernel_weight).permute(0, 3, 1, 2).reshape(
            b, self.hidden * self.in_channels, self.out_channels)
        w_aug = torch.cat([w_eff, a * self.kernel_bias], dim=1)
        return torch.bmm(g.reshape(b, n, (self.hidden + 1) * self.in_channels), w_aug)

    def forward_indexed(self, rifs: torch.Tensor, values: torch.Tensor, index: torch.Tensor,
                        contract: GatherContraction) -> torch.Tensor:
        """``forward(rifs, gather_neighbours(values, index))`` with a cheap backward (training, CPU).

        Args:
            rifs: (B, Ns, K, F) rotation-invariant features of each neighbourhood.
            values: (B, M, C_in) features of the points that ``index`` picks from.
            index: (B, Ns, K) int64 indices into ``values`` of each seed's neighbours.
            contract: ``(z, values, index) -> (g, h_sum)`` with ``h = relu(z)``:
                ``g[b, n, :H] = sum_k h[b, n, k]^T values[b, index[b, n, k]]``, ``g[b, n, H] =
                sum_k values[b, index[b, n, k]]``, ``h_sum[b] = sum_{n,k} h[b, n, k]``, with its
                gradients (``training.gather_contract.gather_contract``).

        Returns:
            (B, Ns, post_channels), equal to :meth:`forward` on the gathered features within
            float rounding, gradients included (tests/model/test_train_fast_path.py).
        """
        z = self._kernels_h(rifs, last_relu=False)
        g, h_sum = contract(z, values, index)
        a = self._attention_of_mean(h_sum / (index.shape[1] * index.shape[2]))
        return self._post(self._conv_augmented(g, a))

    def forward_train(self, rifs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` with the training path's cheaper backward, for features that are
        already per neighbourhood (the stem, whose input features are the RIFs themselves)."""
        b, n, k, c_in = features.shape
        h = self._kernels_h(rifs)
        a = self._attention_of_mean(h.mean(dim=(1, 2)))
        f = features.reshape(b * n, k, c_in)
        g = torch.cat([torch.matmul(h.reshape(b * n, k, -1).transpose(1, 2), f), f.sum(dim=1, keepdim=True)], dim=1)
        return self._post(self._conv_augmented(g.reshape(b, n, self.hidden + 1, c_in), a))

    def forward_reference(self, rifs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The paper's form: materialise every kernel, attend, contract with einsum (tests only)."""
        h = self.kernel_mlp(rifs)
        k_hat = torch.einsum("ioh,bnkh->bnkio", self.kernel_weight, h) + self.kernel_bias
        if self.attention is not None:
            b = k_hat.shape[0]
            pooled = k_hat.mean(dim=(1, 2)).reshape(b, -1)
            att = torch.sigmoid(self.attention(pooled)).reshape(b, 1, 1, self.in_channels, -1)
            k_hat = k_hat * att
        conv = torch.einsum("bnkio,bnki->bno", k_hat, features)
        return self._post(conv)
