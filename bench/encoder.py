"""Encoder benchmark: factorised RPR-Net against the paper's materialised-kernel form.

Each variant runs in its own process so that its peak resident memory is its own.

    .venv/bin/python bench/encoder.py            # table + bench/results/encoder.json
    .venv/bin/python bench/encoder.py --quick    # fewer repetitions
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "encoder.json"


def clouds(n: int, seed: int = 0) -> np.ndarray:
    from model.preprocess import normalize

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        centres = rng.uniform(-20, 20, size=(12, 3)) * [1, 1, 0.2]
        pts = centres[rng.integers(0, 12, 4096)] + rng.normal(size=(4096, 3)) * [2, 2, 1]
        out.append(normalize(pts))
    return np.stack(out)


def worker(variant: str, reps: int) -> dict:
    """Time one variant in this process; print its figures as JSON."""
    import torch

    from model.encoder import Encoder
    from model.network import parameter_count

    enc = Encoder.from_config(seed=0)
    net = enc.model
    data = clouds(16)
    result: dict = {"variant": variant, "threads": torch.get_num_threads(),
                    "params": parameter_count(net)}
    if variant == "factorised":
        enc.encode(data[:2])  # warm-up: numba compile, allocator
        b1 = []
        for i in range(reps):
            t = time.perf_counter()
            enc.encode(data[i % 16][None])
            b1.append((time.perf_counter() - t) * 1000)
        b16 = []
        for _ in range(max(3, reps // 8)):
            t = time.perf_counter()
            enc.encode(data)
            b16.append((time.perf_counter() - t) * 1000 / 16)
        stages: dict = {}
        with torch.inference_mode():
            for i in range(reps):
                net(torch.from_numpy(data[i % 16][None]), timings=stages)
        result.update(b1=b1, b16=b16, stages={k: v * 1000 / reps for k, v in stages.items()})
    elif variant == "workers2":  # the same batches, chunks spread over two 1-thread workers
        par = Encoder(net, workers=2)
        par.encode(data[:4])
        b16 = []
        for _ in range(max(3, reps // 8)):
            t = time.perf_counter()
            par.encode(data)
            b16.append((time.perf_counter() - t) * 1000 / 16)
        result.update(b16=b16, max_abs_diff_vs_sequential=float(np.abs(par.encode(data) - enc.encode(data)).max()))
    else:
        with torch.inference_mode():
            x = torch.from_numpy(data[:1])
            geometry = net.geometry(data[:1])
            net(x, geometry, reference=True)
            b1 = []
            for _ in range(reps):
                t = time.perf_counter()
                net(x, net.geometry(data[:1]), reference=True)
                b1.append((time.perf_counter() - t) * 1000)
            # same weights, same outputs: the reference is the paper's definition
            gap = float((net(x, geometry, reference=True) - net(x, geometry)).abs().max())
        result.update(b1=b1, max_abs_diff_vs_factorised=gap)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def run_variant(variant: str, reps: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--worker", variant, "--reps", str(reps)],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--reps", type=int, default=40)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker, args.reps)))
        return
    reps = 10 if args.quick else args.reps
    fast = run_variant("factorised", reps)
    par = run_variant("workers2", reps)  # a fresh process each: no OpenMP state carried over
    ref = run_variant("reference", 3)
    p = lambda xs, q: float(np.percentile(xs, q))  # noqa: E731
    res = {
        "ms_per_scan_b1": p(fast["b1"], 50), "ms_per_scan_b1_p90": p(fast["b1"], 90),
        "ms_per_scan_b16": p(fast["b16"], 50), "ms_per_scan_b16_p90": p(fast["b16"], 90),
        "reference_ms_per_scan_b1": p(ref["b1"], 50), "reference_ms_per_scan_b1_p90": p(ref["b1"], 90),
        "speedup_vs_reference": p(ref["b1"], 50) / p(fast["b1"], 50),
        "params": fast["params"], "peak_rss_mb": fast["peak_rss_mb"],
        "reference_peak_rss_mb": ref["peak_rss_mb"], "torch_threads": fast["threads"],
        "reference_max_abs_diff": ref["max_abs_diff_vs_factorised"],
        "stages_ms_b1": fast["stages"], "reps": reps,
        "ms_per_scan_b16_workers2": p(par["b16"], 50), "ms_per_scan_b16_workers2_p90": p(par["b16"], 90),
        "workers2_speedup_b16": p(fast["b16"], 50) / p(par["b16"], 50),
        "workers2_max_abs_diff": par["max_abs_diff_vs_sequential"],
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    print(f"RPR-Net encoder, 4096 points, {res['params']:,} parameters, torch threads {res['torch_threads']}")
    print(f"{'variant':<14}{'b1 p50 ms':>11}{'b1 p90 ms':>11}{'b16 p50 ms/scan':>17}{'b16 p90':>9}{'peak RSS MB':>13}")
    print(f"{'factorised':<14}{res['ms_per_scan_b1']:>11.1f}{res['ms_per_scan_b1_p90']:>11.1f}"
          f"{res['ms_per_scan_b16']:>17.1f}{res['ms_per_scan_b16_p90']:>9.1f}{res['peak_rss_mb']:>13.0f}")
    print(f"{'2 workers':<14}{'-':>11}{'-':>11}{res['ms_per_scan_b16_workers2']:>17.1f}"
          f"{res['ms_per_scan_b16_workers2_p90']:>9.1f}{'-':>13}")
    print(f"{'materialised':<14}{res['reference_ms_per_scan_b1']:>11.1f}{res['reference_ms_per_scan_b1_p90']:>11.1f}"
          f"{'-':>17}{'-':>9}{res['reference_peak_rss_mb']:>13.0f}")
    print(f"speed-up {res['speedup_vs_reference']:.1f}x, outputs agree to {res['reference_max_abs_diff']:.1e}")
    print(f"2 workers x 1 thread vs 1 call x {res['torch_threads']} threads at batch 16: "
          f"{res['workers2_speedup_b16']:.2f}x, outputs agree to {res['workers2_max_abs_diff']:.1e}")
    print("where the time goes at batch 1 (ms): " +
          ", ".join(f"{k} {v:.1f}" for k, v in res["stages_ms_b1"].items()))
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
