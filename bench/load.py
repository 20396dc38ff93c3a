"""Load benchmark of the HTTP service: latency and throughput at concurrency 1, 4 and 16.

Starts ``rpr-serve`` on loopback in a subprocess over the demo's small simulated map (built by
``service.demo`` into ./demo, reused when present: a map of raw scans), then sends a bounded
number of ``POST /localize`` requests per concurrency level with httpx. The queries are the
held-out run's raw HDL-64E scans (KITTI ``.bin``, ~2 MB each), as a vehicle sends them, so the
figures include parsing, preprocessing and, where on, verification.

    .venv/bin/python bench/load.py                 # table + bench/results/load.json
    .venv/bin/python bench/load.py --requests 300  # quicker
    .venv/bin/python bench/load.py --configs default   # only the service's default settings

Configurations compared in one run (the first is reported at the top of load.json):
``verify`` (the service's defaults: one single-threaded encoder worker per core, and every
answer verified by registering its top 10 candidates), ``no-verify`` (the same server, requests
with ``verify=false``: the descriptor-only fast path) and ``one-worker`` (one encoder worker
using every core, no verification: the lowest latency for a lone request; not run by default).

Targets (issue 5): c1_p50_ms <= 1.5 x the encoder's own batch-1 time + 10 ms;
c16_rps >= 1.5 x c1_rps; no errors and no 5xx other than deliberate 503s.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "load.json"
# name -> (server environment, query parameters of every request)
CONFIGS: dict[str, tuple[dict, dict]] = {
    "verify": ({}, {}),
    "no-verify": ({}, {"verify": "false"}),
    "one-worker": ({"RPR_ENCODE_WORKERS": "1", "RPR_TORCH_THREADS": str(os.cpu_count() or 1)},
                   {"verify": "false"}),
}
DEFAULT_CONFIGS = "verify,no-verify"


def encoder_batch1_ms(bodies: list[bytes], reps: int) -> float:
    """Median time of ``Encoder.encode`` on one of the query clouds, in this process.

    The same scans the requests carry, prepared as the service prepares them: the encoder's
    cost depends on the cloud's geometry.
    """
    from model.encoder import Encoder
    from model.io import read_scan
    from model.preprocess import prepare

    enc = Encoder.from_pretrained(weights=None)
    clouds = [prepare(read_scan(b, "kitti")) for b in bodies[:reps]]
    enc.encode(clouds[0][None])
    times = []
    for i in range(reps):
        t = time.perf_counter()
        enc.encode(clouds[i % len(clouds)][None])
        times.append((time.perf_counter() - t) * 1e3)
    return float(np.median(times))


def _batch_stats(text: str) -> tuple[float, float, float]:
    """(clouds encoded, encoder calls, encoder seconds) so far, from the server's /metrics."""
    def value(name):
        m = re.search(rf"^{name} ([0-9.e+-]+)$", text, re.M)
        return float(m.group(1)) if m else 0.0

    return (value("rpr_encode_batch_size_sum"), value("rpr_encode_batch_size_count"),
            value("rpr_encode_seconds_sum"))


async def run_level(url: str, bodies: list[bytes], concurrency: int, n: int,
                    params: dict | None = None) -> dict:
    """``n`` requests from ``concurrency`` workers; latency percentiles, rate and failures."""
    import httpx

    latencies, statuses, failures = [], [], []
    next_i = 0
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        async def worker():
            nonlocal next_i
            while next_i < n:
                i = next_i
                next_i += 1
                t = time.perf_counter()
                try:
                    r = await client.post("/localize", params={"format": "kitti", "top_k": 5,
                                                               **(params or {})},
                                          content=bodies[i % len(bodies)],
                                          headers={"content-type": "application/octet-stream"})
                    statuses.append(r.status_code)
                except httpx.HTTPError as exc:
                    failures.append(type(exc).__name__)
                    continue
                latencies.append((time.perf_counter() - t) * 1e3)

        before = _batch_stats((await client.get("/metrics")).text)
        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - start
        after = _batch_stats((await client.get("/metrics")).text)
    ok = [lat for lat, s in zip(latencies, statuses, strict=True) if s == 200]
    rejected = sum(1 for s in statuses if s == 503)
    errors = len(failures) + sum(1 for s in statuses if s not in (200, 503))
    calls = after[1] - before[1]
    return {
        "concurrency": concurrency, "requests": n, "ok": len(ok), "rejected_503": rejected,
        "errors": errors, "other_5xx": sum(1 for s in statuses if s >= 500 and s != 503),
        "rps": len(ok) / wall, "p50_ms": float(np.percentile(ok, 50)) if ok else None,
        "p99_ms": float(np.percentile(ok, 99)) if ok else None, "wall_s": wall,
        "mean_batch": (after[0] - before[0]) / calls if calls else None,
        "server_encode_ms": 1e3 * (after[2] - before[2]) / calls if calls else None,
    }


def serve_and_load(index_dir: Path, bodies: list[bytes], args, name: str) -> dict:
    """Start a server with configuration ``name``, run every concurrency level, stop it."""
    from service.demo import _free_port, start_server, wait_ready

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env, params = CONFIGS[name]
    proc = start_server(index_dir, port, args.work / f"bench_server_{name}.log", env)
    levels = {}
    try:
        wait_ready(url, proc)
        for c in (int(x) for x in args.levels.split(",")):
            asyncio.run(run_level(url, bodies, c, min(4 * c, 32), params))  # warm the connections
            levels[c] = asyncio.run(run_level(url, bodies, c, args.requests, params))
            lv = levels[c]
            print(f"c={c}: {lv['rps']:.1f} req/s, p50 {lv['p50_ms']:.1f} ms, p99 {lv['p99_ms']:.1f} ms, "
                  f"mean batch {lv['mean_batch'] or 0:.2f} ({lv['server_encode_ms'] or 0:.0f} ms per call), "
                  f"errors {lv['errors']}, 503 {lv['rejected_503']}", flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return levels


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=1000, help="requests per concurrency level")
    p.add_argument("--levels", default="1,4,16")
    p.add_argument("--work", type=Path, default=ROOT / "demo", help="the demo's work folder")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--configs", default=DEFAULT_CONFIGS,
                   help=f"server configurations to compare, first one reported at the top ({', '.join(CONFIGS)})")
    args = p.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.WARNING)
    from service.demo import prepare_demo

    dataset, index_dir, query_run = prepare_demo(args.work)
    from datasets.layout import read_scan_poses
    from service.demo import spread

    bodies = [sp.path.read_bytes() for sp in spread(read_scan_poses(dataset / query_run), 40)]
    enc_ms = encoder_batch1_ms(bodies, reps=30)
    print(f"encoder batch-1: {enc_ms:.1f} ms (median of 30, in this process)", flush=True)

    runs = {}
    for name in args.configs.split(","):
        if name not in CONFIGS:
            p.error(f"unknown configuration {name!r}; expected some of {', '.join(CONFIGS)}")
        print(f"-- configuration {name}: environment {CONFIGS[name][0] or 'service defaults'}, "
              f"query {CONFIGS[name][1] or 'defaults'}", flush=True)
        runs[name] = serve_and_load(index_dir, bodies, args, name)

    print(f"\nload average at the end: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)")
    print(f"\n{'config':>10} {'concurrency':>11} {'requests':>8} {'req/s':>7} {'p50 ms':>8} {'p99 ms':>8} "
          f"{'batch':>6} {'errors':>6} {'503':>5}")
    for name, levels in runs.items():
        for c, lv in levels.items():
            print(f"{name:>10} {c:>11} {lv['requests']:>8} {lv['rps']:>7.1f} {lv['p50_ms']:>8.1f} "
                  f"{lv['p99_ms']:>8.1f} {lv['mean_batch'] or 0:>6.2f} {lv['errors']:>6} {lv['rejected_503']:>5}")
    first = next(iter(runs))
    levels = runs[first]
    result: dict = {"encoder_batch1_ms": enc_ms, "requests_per_level": args.requests, "config": first,
                    "configs": {name: {"settings": CONFIGS[name][0], "query_params": CONFIGS[name][1],
                                       **{f"c{c}_{k}": lv[k] for c, lv in lv_.items()
                                          for k in ("rps", "p50_ms", "p99_ms", "mean_batch", "errors")},
                                       "c16_vs_c1_rps": (lv_[16]["rps"] / lv_[1]["rps"]
                                                         if 1 in lv_ and 16 in lv_ else None)}
                                for name, lv_ in runs.items()},
                    "query": "held-out run's raw HDL-64E scans, KITTI format",
                    "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                                "loadavg_at_end": os.getloadavg()}}
    for c, lv in levels.items():
        for k in ("rps", "p50_ms", "p99_ms", "mean_batch", "server_encode_ms", "errors", "rejected_503",
                  "other_5xx"):
            result[f"c{c}_{k}"] = lv[k]
    result["errors"] = sum(lv["errors"] for levels_ in runs.values() for lv in levels_.values())
    # issue 5's targets are about the descriptor path: judge them on it where it ran
    base = runs.get("no-verify", levels)
    if 1 in base and 16 in base:
        levels = base
        result["targets"] = {
            "c1_p50_ms_max": 1.5 * enc_ms + 10, "c1_p50_ok": levels[1]["p50_ms"] <= 1.5 * enc_ms + 10,
            "c16_rps_min": 1.5 * levels[1]["rps"], "c16_rps_ok": levels[16]["rps"] >= 1.5 * levels[1]["rps"],
            "no_errors_ok": result["errors"] == 0 and all(lv["other_5xx"] == 0 for levels_ in runs.values()
                                                          for lv in levels_.values()),
        }
        print("targets:", json.dumps(result["targets"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
