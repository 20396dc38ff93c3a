"""The gather-contraction of ARIConv's training path, compiled: forward and hand-written backward.

:meth:`model.ariconv.ARIConv.forward_indexed` takes the contraction as an argument so that the
model package stays torch and numpy only; the trainer passes :func:`gather_contract` (through
``RPRNet.gather_contract``). With ``h = relu(z)``, for each cloud b and seed n,

    g[b, n, :H, :] = sum_k h[b, n, k, :]^T values[b, index[b, n, k], :]
    g[b, n, H, :]  = sum_k values[b, index[b, n, k], :]
    h_sum[b]       = sum_{n,k} h[b, n, k]

computed without materialising the (B, Ns, K, C) gathered features, whose copy and
scatter-add gradient dominated a training step's backward pass.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import torch

from training.allocator import retain_once

# reassociation lets LLVM vectorise the kernels' dot products; results stay within float32
# rounding of the unfused form (tests/model/test_train_fast_path.py holds them to 1e-5)
_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _contract_forward(z, x, index, out, h_sum, zero, b0, b1):  # pragma: no cover - compiled
    # With h = relu(z) (the kernel MLP's last ReLU, applied here rather than in a pass of its own):
    # out[b, n, :H, :] = sum_k h[b, n, k, :]^T x[b, index[b, n, k], :];  out[b, n, H, :] = sum_k x[...];
    # h_sum[b] = sum_{n,k} h[b, n, k] (the attention's mean, without another pass over h).
    # Four neighbours a pass: each load and store of the accumulator row then carries four
    # multiply-adds (1.7x faster than one neighbour a pass, measured). ``zero`` has the arrays'
    # dtype: with a float literal (0.0 is a float64) numba computes a float32 kernel in float64,
    # converting every operand, and cannot vectorise it (1.55x slower for the forward, measured).
    n_seeds, k_count, hidden = z.shape[1], z.shape[2], z.shape[3]
    channels = x.shape[2]
    acc = np.empty((hidden + 1, channels), x.dtype)
    for b in range(b0, b1):
        xb = x[b]
        hs = h_sum[b]
        hs[:] = 0.0
        for n in range(n_seeds):
            acc[:] = 0.0
            zn = z[b, n]
            ind = index[b, n]
            k = 0
            while k + 4 <= k_count:
                r0, r1, r2, r3 = xb[ind[k]], xb[ind[k + 1]], xb[ind[k + 2]], xb[ind[k + 3]]
                for j in range(hidden):
                    s0, s1 = max(zn[k, j], zero), max(zn[k + 1, j], zero)
                    s2, s3 = max(zn[k + 2, j], zero), max(zn[k + 3, j], zero)
                    hs[j] += s0 + s1 + s2 + s3
                    a = acc[j]
                    for c in range(channels):
                        a[c] += s0 * r0[c] + s1 * r1[c] + s2 * r2[c] + s3 * r3[c]
                a = acc[hidden]
                for c in range(channels):
                    a[c] += r0[c] + r1[c] + r2[c] + r3[c]
                k += 4
            while k < k_count:
                r0 = xb[ind[k]]
                for j in range(hidden):
                    s0 = max(zn[k, j], zero)
                    hs[j] += s0
                    a = acc[j]
                    for c in range(channels):
                        a[c] += s0 * r0[c]
                a = acc[hidden]
                for c in range(channels):
                    a[c] += r0[c]
                k += 1
            out[b, n] = acc


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _contract_backward(z, x, index, grad_out, grad_sum, grad_z, grad_x, zero, b0, b1):  # pragma: no cover - compiled
    # With h = relu(z): grad_x[b, index] += sum_j h[b, n, k, j] grad_out[b, n, j] + grad_out[b, n, H];
    # grad_z[b, n, k, j] = (<grad_out[b, n, j], x[b, index]> + grad_sum[b, j]) * (z > 0).
    # Clouds are independent (indices are per cloud), so threads that split the batch never
    # write the same row of grad_x. Two passes a seed, each blocked by four so that every load
    # of a row feeds four multiply-adds: the scatter sums four hidden channels a pass into a
    # row buffer, the dot products take four neighbours a pass (10-15% faster than one loop
    # doing both a (k, j) at a time, measured).
    n_seeds, k_count, hidden = z.shape[1], z.shape[2], z.shape[3]
    channels = x.shape[2]
    t = np.empty(channels, x.dtype)
    for b in range(b0, b1):
        gx = grad_x[b]
        xb = x[b]
        gs = grad_sum[b]
        for n in range(n_seeds):
            g = grad_out[b, n]
            zn = z[b, n]
            gzn = grad_z[b, n]
            ind = index[b, n]
            g_last = g[hidden]
            for k in range(k_count):
                zk = zn[k]
                for c in range(channels):
                    t[c] = g_last[c]
                j = 0
                while j + 4 <= hidden:
                    s0, s1 = max(zk[j], zero), max(zk[j + 1], zero)
                    s2, s3 = max(zk[j + 2], zero), max(zk[j + 3], zero)
                    g0, g1, g2, g3 = g[j], g[j + 1], g[j + 2], g[j + 3]
                    for c in range(channels):
                        t[c] += s0 * g0[c] + s1 * g1[c] + s2 * g2[c] + s3 * g3[c]
                    j += 4
                while j < hidden:
                    s0 = max(zk[j], zero)
                    g0 = g[j]
                    for c in range(channels):
                        t[c] += s0 * g0[c]
                    j += 1
                target = gx[ind[k]]
                for c in range(channels):
                    target[c] += t[c]
            k = 0
            while k + 4 <= k_count:
                r0, r1, r2, r3 = xb[ind[k]], xb[ind[k + 1]], xb[ind[k + 2]], xb[ind[k + 3]]
                for j in range(hidden):
                    gj = g[j]
                    a0 = zero  # a float literal would make the dot products float64 (see above)
                    a1 = zero
                    a2 = zero
                    a3 = zero
                    for c in range(channels):
                        q = gj[c]
                        a0 += r0[c] * q
                        a1 += r1[c] * q
                        a2 += r2[c] * q
                        a3 += r3[c] * q
                    gsj = gs[j]
                    gzn[k, j] = a0 + gsj if zn[k, j] > zero else zero
                    gzn[k + 1, j] = a1 + gsj if zn[k + 1, j] > zero else zero
                    gzn[k + 2, j] = a2 + gsj if zn[k + 2, j] > zero else zero
                    gzn[k + 3, j] = a3 + gsj if zn[k + 3, j] > zero else zero
                k += 4
            while k < k_count:
                r0 = xb[ind[k]]
                for j in range(hidden):
                    gj = g[j]
                    a0 = zero
                    for c in range(channels):
                        a0 += r0[c] * gj[c]
                    gzn[k, j] = a0 + gs[j] if zn[k, j] > zero else zero
                k += 1


_POOL_LOCK = threading.Lock()
_POOL: ThreadPoolExecutor | None = None


def _split_batch(kernel, batch: int, *args) -> None:
    """Run a nogil kernel over clouds [0, batch), split across torch's intra-op thread count."""
    global _POOL
    workers = max(1, min(batch, torch.get_num_threads()))
    if workers == 1:
        kernel(*args, 0, batch)
        return
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < workers:
            _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ariconv")
        pool = _POOL
    bounds = np.linspace(0, batch, workers + 1).astype(int)
    futures = [pool.submit(kernel, *args, int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
    for f in futures:
        f.result()


class GatherContract(torch.autograd.Function):
    """Neighbour gather and ARIConv contraction in one step, with a hand-written backward.

    ``GatherContract.apply(z, values, index)`` returns ``(out, h_sum)``: with ``h = relu(z)``
    (the kernel MLP's last activation, folded in to save a pass over memory each way) and
    ``f = values[index]``, per neighbourhood ``out = torch.cat([h^T f, f.sum(k)])`` and, per
    cloud, ``h_sum = h.sum((n, k))``:

        out[b, n, j, c] = sum_k h[b, n, k, j] values[b, index[b, n, k], c]   (j < H)
        out[b, n, H, c] = sum_k values[b, index[b, n, k], c]
        h_sum[b, j]     = sum_{n, k} h[b, n, k, j]

    Shapes: z (B, Ns, K, H), values (B, M, C), index (B, Ns, K) int64 -> (B, Ns, H + 1, C), (B, H).
    CPU only; float32 or float64. The gathered (B, Ns, K, C) features never exist: in autograd
    they would be written once, read by the matmul, and their gradient written, summed with the
    bias term's and scattered back (index_select's backward), about a third of a training step.
    """

    @staticmethod
    def forward(ctx, z: torch.Tensor, values: torch.Tensor, index: torch.Tensor):  # type: ignore[override]
        if z.device.type != "cpu" or values.device.type != "cpu":
            raise ValueError("GatherContract runs on the CPU; use ARIConv.forward on other devices")
        if z.dtype != values.dtype or z.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"z and values must share a dtype, float32 or float64; found {z.dtype} and {values.dtype}")
        b, n, k, hidden = z.shape
        if values.dim() != 3 or values.shape[0] != b or tuple(index.shape) != (b, n, k):
            raise ValueError(f"expected values (B, M, C) and index (B, Ns, K) for z {tuple(z.shape)}, found "
                             f"{tuple(values.shape)} and {tuple(index.shape)}")
        z_c = z.detach().contiguous()
        v_c = values.detach().contiguous()
        idx = index.detach().to(torch.int64).contiguous()
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= values.shape[1]):
            raise IndexError(f"index out of range for {values.shape[1]} values")  # the kernel does not check
        out = torch.empty(b, n, hidden + 1, values.shape[2], dtype=values.dtype)
        h_sum = torch.empty(b, hidden, dtype=values.dtype)
        zero = z_c.numpy().dtype.type(0)  # the kernels' arithmetic type (see _contract_forward)
        _split_batch(_contract_forward, b, z_c.numpy(), v_c.numpy(), idx.numpy(), out.numpy(), h_sum.numpy(), zero)
        ctx.save_for_backward(z_c, v_c, idx)
        return out, h_sum

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor, grad_sum: torch.Tensor):  # type: ignore[override]
        z, values, index = ctx.saved_tensors
        grad_z = torch.empty_like(z)
        grad_x = torch.zeros_like(values)
        # autograd materialises the gradient of an unused output as zeros (the default)
        _split_batch(_contract_backward, z.shape[0], z.numpy(), values.numpy(), index.numpy(),
                     grad_out.contiguous().numpy(), grad_sum.contiguous().numpy(), grad_z.numpy(), grad_x.numpy(),
                     z.numpy().dtype.type(0))
        return grad_z, grad_x, None


def gather_contract(z: torch.Tensor, values: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``GatherContract.apply(z, values, index)``: the contraction ``RPRNet.gather_contract`` takes.

    Being the training fast path's entry, it also makes the process keep freed memory for the
    next step, once (:func:`training.allocator.retain_once`; ``RPR_RETAIN_HEAP=0`` opts out):
    without that, page faults on the step's ~1 GB of large temporaries cost a third of it.
    """
    retain_once()
    return GatherContract.apply(z, values, index)
