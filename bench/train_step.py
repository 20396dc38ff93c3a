"""Training-step throughput: the submap recipe's step against the scan-cache step, in one run.

All train the paper's network (4096 points, 1024 seeds, K = 32) with the triplet loss on the
same clouds and batch (forward, backward, RAdam step). They differ in what a step recomputes
and in the network's training path:

- ``recipe``: augmentation (jitter, shift, point removal, erasing) and then seeds and
  neighbourhoods (FPS, two k-NN searches) at every step, as ``data.kind: submaps`` does,
  through the plain autograd path (``RPRNet.gather_contract = None``): the step as it was before
  the fast path, the baseline of every ratio;
- ``cached``: the scan set's cached neighbourhoods of a chosen variant, jitter and shift only
  (``data.kind: scans``), plain autograd path;
- ``+fast``: the training fast path (``ARIConv.forward_indexed``: fused neighbour gather and
  contraction with a hand-written backward, and ``GeM.forward_train``; what training runs);
- ``+fast0``: the fast path as it was before (its contraction kept at the end of this file,
  GeM through autograd), to time before and after in one run;
- ``+heap``: the process keeps freed memory for the next step
  (``training.allocator.retain_freed_memory``, which the fast path applies in training). These
  run in a child process forked at the start; the others run in the bench's own process,
  whose allocator is never touched (glibc's defaults, as every step ran before).

``cached+fast+heap`` is what ``data.kind: scans`` now trains with, ``cached+fast0`` what it
trained with before; ``recipe`` is the baseline of every ratio. Each configuration is timed at every ``--threads`` count, steps interleaved so
that load changes hit all alike. Prints clouds per second (wall, median over steps), CPU
seconds per cloud (process time, which load from other sessions does not inflate), minor page
faults per step, and the ratios to the first configuration by wall and by CPU time.

    .venv/bin/python bench/train_step.py --scanset /tmp/scantrain/train --steps 4
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.network import NetworkConfig, RPRNet  # noqa: E402
from training.allocator import retain_freed_memory  # noqa: E402
from training.gather_contract import _split_batch, gather_contract  # noqa: E402
from training.scanset import ScanTrainingSet  # noqa: E402
from training.train import AugmentConfig, augment, batch_hard_triplet_loss, batch_masks  # noqa: E402

DEFAULT_KINDS = ("recipe", "cached", "cached+heap", "recipe+fast0", "cached+fast0", "cached+fast", "recipe+fast+heap",
                 "cached+fast+heap")


def _valid_kind(kind: str) -> bool:
    base, *mods = kind.split("+")
    return (base in ("recipe", "cached") and len(set(mods)) == len(mods) and set(mods) <= {"fast", "fast0", "heap"}
            and not {"fast", "fast0"} <= set(mods))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scanset", required=True, help="a scan set folder (rpr-train scanset)")
    ap.add_argument("--batch", type=int, default=8, help="clouds a step (pairs x 2; default 8)")
    ap.add_argument("--steps", type=int, default=4, help="timed steps per configuration (default 4)")
    ap.add_argument("--threads", default="2,1", help="intra-op thread counts to time (default 2,1)")
    ap.add_argument("--kinds", default=",".join(DEFAULT_KINDS),
                    help="configurations to time: recipe or cached, then +fast or +fast0, and/or +heap "
                         f"(default {','.join(DEFAULT_KINDS)})")
    args = ap.parse_args(argv)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = sorted(k for k in kinds if not _valid_kind(k))
    if bad or not kinds:
        ap.error(f"--kinds: unknown {bad}; expected recipe or cached, each optionally followed by +fast or "
                 "+fast0, and/or +heap")
    try:
        threads = [int(t) for t in args.threads.split(",")]
    except ValueError:
        ap.error(f"--threads: expected comma-separated integers, found {args.threads!r}")
    if not threads or min(threads) < 1:
        ap.error("--threads: expected positive thread counts")

    configs = [(k, t) for t in threads for k in kinds]
    # +heap configurations run in a child forked before anything is allocated, which keeps freed
    # memory; the others run here, where glibc's allocator stays untouched, as in every process
    # before training.allocator existed (so "today" is measured as it was, not emulated)
    os.environ["RPR_RETAIN_HEAP"] = "0"  # the fast path must not change this process on its own
    child = None
    if any("heap" in k.split("+") for k in kinds):
        ctx = multiprocessing.get_context("fork")
        conn, child_conn = ctx.Pipe()
        child = ctx.Process(target=_heap_worker, args=(child_conn, args.scanset, args.batch), daemon=True)
        child.start()
    local = _Stepper(args.scanset, args.batch)

    def timed(c: tuple[str, int]) -> tuple[float, float, int]:
        if "heap" in c[0].split("+"):
            assert child is not None
            conn.send(c)
            return conn.recv()
        return local.timed_step(*c)

    wall: dict = {c: [] for c in configs}
    cpu: dict = {c: [] for c in configs}
    faults: dict = {c: [] for c in configs}
    for c in configs:  # warm-up: first-call allocations and numba compilation
        timed(c)
    for _ in range(args.steps):
        for c in configs:
            w, u, n_faults = timed(c)
            wall[c].append(w)
            cpu[c].append(u)
            faults[c].append(n_faults)
    if child is not None:
        conn.send(None)
        child.join(timeout=60)
    ref = (kinds[0], threads[0])
    base_wall, base_cpu = statistics.median(wall[ref]), statistics.median(cpu[ref])
    with open("/proc/loadavg") as f:
        load = " ".join(f.read().split()[:3])
    print(f"batch {args.batch}, {args.steps} steps each, interleaved; load average {load} (1, 5, 15 min) at the end")
    print(f"| step | threads | clouds/s (median) | CPU s per cloud | page faults per step | "
          f"speed vs {ref[0]} @{ref[1]} (wall) | (CPU) |")
    print("|---|---|---|---|---|---|---|")
    for c in configs:
        w, u = statistics.median(wall[c]), statistics.median(cpu[c])
        print(f"| {c[0]} | {c[1]} | {args.batch / w:.2f} | {u / args.batch:.3f} | {statistics.median(faults[c]):.0f} | "
              f"{base_wall / w:.2f}x | {base_cpu / u:.2f}x |")
    return 0



class _Stepper:
    """One training setup (scan set, batch, network, RAdam) and its timed steps."""

    def __init__(self, scanset: str, batch_size: int):
        self.ts = ScanTrainingSet.open(scanset)
        self.rng = np.random.default_rng(0)
        self.batch = self.ts.batches(batch_size, 1, self.rng)[0]
        torch.manual_seed(0)
        self.model = RPRNet(NetworkConfig())
        self.model.train()
        self.opt = torch.optim.RAdam(self.model.parameters(), lr=1e-4)
        self.pos, self.neg = batch_masks(self.ts, self.batch)
        self.recipe_aug = AugmentConfig()

    def configure(self, kind: str, threads: int) -> None:
        """Set the network's training path and the thread count (outside the timing)."""
        mods = kind.split("+")[1:]
        model = self.model
        model.gather_contract = (gather_contract if "fast" in mods
                                 else _PreviousGatherContract.apply if "fast0" in mods else None)
        # +fast0 pools with GeM's autograd form, as the fast path did before GeM.forward_train
        if "fast0" in mods:
            model.pool.forward_train = model.pool.forward  # type: ignore[method-assign]
        elif "forward_train" in vars(model.pool):
            del model.pool.forward_train
        torch.set_num_threads(threads)

    def step(self, kind: str) -> None:
        if kind.startswith("recipe"):
            clouds, _ = self.ts.inputs(self.batch, self.rng)
            clouds = np.stack([augment(c, self.rng, self.recipe_aug) for c in clouds])
            geometry = self.model.geometry(clouds)
        else:
            clouds, geometry = self.ts.inputs(self.batch, self.rng, 0.001, 0.002, 0.01)
        desc = self.model(torch.from_numpy(clouds), geometry)
        loss, _ = batch_hard_triplet_loss(desc, self.pos, self.neg, 0.2)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()

    def timed_step(self, kind: str, threads: int) -> tuple[float, float, int]:
        """(wall s, CPU s, minor page faults) of one step."""
        self.configure(kind, threads)
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0, c0 = time.perf_counter(), time.process_time()
        self.step(kind)
        return (time.perf_counter() - t0, time.process_time() - c0,
                resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)


def _heap_worker(conn, scanset: str, batch_size: int) -> None:
    """The child that times the +heap configurations: freed memory kept from the start."""
    if not retain_freed_memory():
        print("note: retain_freed_memory had no effect here (not glibc); +heap equals its base", file=sys.stderr)
    stepper = _Stepper(scanset, batch_size)
    while (c := conn.recv()) is not None:
        conn.send(stepper.timed_step(*c))


# ---------------------------------------------------------------------------------------------
# ``+fast0``: the training fast path as it was before the float32-typed kernels, the fused GeM
# and the retained heap (commit a2f0197's training/gather_contract.py, kept here verbatim apart
# from names so that before and after run side by side in one process). Its kernels compute a
# float32 contraction in float64 (a 0.0 literal types numba's arithmetic), which the current
# ones do not.

_PREV_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


@numba.njit(cache=False, nogil=True, fastmath=_PREV_FASTMATH)
def _prev_forward(z, x, index, out, h_sum, b0, b1):  # pragma: no cover - compiled
    # With h = relu(z) (the kernel MLP's last ReLU, applied here rather than in a pass of its own):
    # out[b, n, :H, :] = sum_k h[b, n, k, :]^T x[b, index[b, n, k], :];  out[b, n, H, :] = sum_k x[...];
    # h_sum[b] = sum_{n,k} h[b, n, k] (the attention's mean, without another pass over h).
    # Four neighbours a pass: each load and store of the accumulator row then carries four
    # multiply-adds (1.7x faster than one neighbour a pass, measured).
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
                    s0, s1 = max(zn[k, j], 0.0), max(zn[k + 1, j], 0.0)
                    s2, s3 = max(zn[k + 2, j], 0.0), max(zn[k + 3, j], 0.0)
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
                    s0 = max(zn[k, j], 0.0)
                    hs[j] += s0
                    a = acc[j]
                    for c in range(channels):
                        a[c] += s0 * r0[c]
                a = acc[hidden]
                for c in range(channels):
                    a[c] += r0[c]
                k += 1
            out[b, n] = acc


@numba.njit(cache=False, nogil=True, fastmath=_PREV_FASTMATH)
def _prev_backward(z, x, index, grad_out, grad_sum, grad_z, grad_x, b0, b1):  # pragma: no cover - compiled
    # With h = relu(z): grad_z[b, n, k, j] = (<grad_out[b, n, j], x[b, index]> + grad_sum[b, j]) * (z > 0);
    # grad_x[b, index] += sum_j h[b, n, k, j] grad_out[b, n, j] + grad_out[b, n, H].
    # Clouds are independent (indices are per cloud), so threads that split the batch never
    # write the same row of grad_x.
    n_seeds, k_count, hidden = z.shape[1], z.shape[2], z.shape[3]
    channels = x.shape[2]
    for b in range(b0, b1):
        gx = grad_x[b]
        xb = x[b]
        gs = grad_sum[b]
        for n in range(n_seeds):
            g = grad_out[b, n]
            g_last = g[hidden]
            zn = z[b, n]
            gzn = grad_z[b, n]
            ind = index[b, n]
            for k in range(k_count):
                i = ind[k]
                row = xb[i]
                target = gx[i]
                for c in range(channels):
                    target[c] += g_last[c]
                for j in range(hidden):
                    if zn[k, j] <= 0.0:  # relu: no gradient, no contribution
                        gzn[k, j] = 0.0
                        continue
                    s = zn[k, j]
                    gj = g[j]
                    acc = 0.0
                    for c in range(channels):
                        acc += row[c] * gj[c]
                        target[c] += s * gj[c]
                    gzn[k, j] = acc + gs[j]


class _PreviousGatherContract(torch.autograd.Function):
    """The fast path's contraction as it was before this change (bench only)."""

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
        _split_batch(_prev_forward, b, z_c.numpy(), v_c.numpy(), idx.numpy(), out.numpy(), h_sum.numpy())
        ctx.save_for_backward(z_c, v_c, idx)
        return out, h_sum

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor, grad_sum: torch.Tensor):  # type: ignore[override]
        z, values, index = ctx.saved_tensors
        grad_z = torch.empty_like(z)
        grad_x = torch.zeros_like(values)
        # autograd materialises the gradient of an unused output as zeros (the default)
        _split_batch(_prev_backward, z.shape[0], z.numpy(), values.numpy(), index.numpy(),
                     grad_out.contiguous().numpy(), grad_sum.contiguous().numpy(), grad_z.numpy(), grad_x.numpy())
        return grad_z, grad_x, None


if __name__ == "__main__":
    sys.exit(main())
