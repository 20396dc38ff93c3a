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
- ``recipe+fast`` and ``cached+fast``: the same with the training fast path
  (``ARIConv.forward_indexed``: fused neighbour gather and contraction with a hand-written
  backward; what training now runs by default).

Each is timed at 1 and 2 intra-op threads (on a shared machine one thread often wins), steps
interleaved so that load changes hit all alike. Prints clouds per second (wall, median over
steps), CPU seconds per cloud (process time, which load from other sessions does not inflate),
and the ratios to the recipe at 2 threads (today's default) by wall and by CPU time.

    .venv/bin/python bench/train_step.py --scanset /tmp/scantrain/train --steps 4
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.network import NetworkConfig, RPRNet  # noqa: E402
from training.gather_contract import gather_contract  # noqa: E402
from training.scanset import ScanTrainingSet  # noqa: E402
from training.train import AugmentConfig, augment, batch_hard_triplet_loss, batch_masks  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scanset", required=True, help="a scan set folder (rpr-train scanset)")
    ap.add_argument("--batch", type=int, default=8, help="clouds a step (pairs x 2; default 8)")
    ap.add_argument("--steps", type=int, default=4, help="timed steps per configuration (default 4)")
    ap.add_argument("--threads", default="2,1", help="intra-op thread counts to time (default 2,1)")
    ap.add_argument("--kinds", default="recipe,cached,recipe+fast,cached+fast",
                    help="configurations to time (default: all four)")
    args = ap.parse_args(argv)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = sorted(set(kinds) - {"recipe", "cached", "recipe+fast", "cached+fast"})
    if bad or not kinds:
        ap.error(f"--kinds: unknown {bad}; expected some of recipe, cached, recipe+fast, cached+fast")
    try:
        threads = [int(t) for t in args.threads.split(",")]
    except ValueError:
        ap.error(f"--threads: expected comma-separated integers, found {args.threads!r}")
    if not threads or min(threads) < 1:
        ap.error("--threads: expected positive thread counts")

    ts = ScanTrainingSet.open(args.scanset)
    rng = np.random.default_rng(0)
    batch = ts.batches(args.batch, 1, rng)[0]
    torch.manual_seed(0)
    model = RPRNet(NetworkConfig())
    model.train()
    opt = torch.optim.RAdam(model.parameters(), lr=1e-4)
    pos, neg = batch_masks(ts, batch)
    recipe_aug = AugmentConfig()

    def step(kind: str) -> None:
        model.gather_contract = gather_contract if kind.endswith("+fast") else None
        if kind.startswith("recipe"):
            clouds, _ = ts.inputs(batch, rng)
            clouds = np.stack([augment(c, rng, recipe_aug) for c in clouds])
            geometry = model.geometry(clouds)
        else:
            clouds, geometry = ts.inputs(batch, rng, 0.001, 0.002, 0.01)
        desc = model(torch.from_numpy(clouds), geometry)
        loss, _ = batch_hard_triplet_loss(desc, pos, neg, 0.2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    configs = [(k, t) for t in threads for k in kinds]
    wall: dict = {c: [] for c in configs}
    cpu: dict = {c: [] for c in configs}
    for c in configs:  # warm-up: first-call allocations and numba compilation
        torch.set_num_threads(c[1])
        step(c[0])
    for _ in range(args.steps):
        for c in configs:
            torch.set_num_threads(c[1])
            t0, c0 = time.perf_counter(), time.process_time()
            step(c[0])
            wall[c].append(time.perf_counter() - t0)
            cpu[c].append(time.process_time() - c0)
    ref = (kinds[0], threads[0])
    base_wall, base_cpu = statistics.median(wall[ref]), statistics.median(cpu[ref])
    with open("/proc/loadavg") as f:
        load = " ".join(f.read().split()[:3])
    print(f"batch {args.batch}, {args.steps} steps each, interleaved; load average {load} (1, 5, 15 min) at the end")
    print(f"| step | threads | clouds/s (median) | CPU s per cloud | speed vs {ref[0]} @{ref[1]} (wall) | "
          f"(CPU) |")
    print("|---|---|---|---|---|---|")
    for c in configs:
        w, u = statistics.median(wall[c]), statistics.median(cpu[c])
        print(f"| {c[0]} | {c[1]} | {args.batch / w:.2f} | {u / args.batch:.3f} | {base_wall / w:.2f}x | "
              f"{base_cpu / u:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
