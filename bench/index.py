"""Map-index benchmark: end-to-end build throughput, and search latency and recall by size.

    .venv/bin/python bench/index.py                 # build on the small simulated map, 10k and 100k
    .venv/bin/python bench/index.py --million       # also 1M stored descriptors (HNSW build 10-16 min)
    .venv/bin/python bench/index.py --skip-build    # search part only

Search uses random unit vectors as stored descriptors and queries a small step from stored
ones (offset norm ~0.2, as a re-visit is; see docs/measured.md), one query at a time.
Flat, HNSW and IVF are measured on the same vectors and queries in one run.
Writes bench/results/index.json (sizes already there are kept unless measured again).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "index.json"
SIZES = {"10k": 10_000, "100k": 100_000, "1M": 1_000_000}
EF_SWEEP = (64, 128, 256, 384, 512)
NPROBE_SWEEP = (4, 8, 16, 32)


def bench_build(runs: int, batch_size: int, workers: int) -> dict:
    """Build an index of the small simulated map; compare with the encoder alone on the same clouds.

    Two encoder set-ups in one run, as `rpr-index build --encode-workers` offers them: one call
    with torch's threads (1), and each batch's chunks spread over one-thread workers (the
    default, one per usable core). The headline figures are the default's.
    """
    from index.build import build_index, load_cloud
    from index.sources import read_map
    from model.encoder import Encoder, default_workers
    from model.preprocess import PrepareConfig
    from sim.synth import synthesize

    setups = sorted({1, default_workers()}, reverse=True)  # the default first
    out: dict = {"setups": {}}
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(Path(tmp) / "map", size="small", runs=runs, seed=0)
        _, items = read_map(Path(tmp) / "map")
        clouds = np.stack([load_cloud(it, PrepareConfig()) for it in items])
        for n_workers in setups:
            encoder = Encoder.from_pretrained(weights=None, workers=n_workers)
            encoder.encode(clouds[:4])  # warm-up: the first forward pass pays one-off allocation costs

            def encoder_alone(enc=encoder) -> float:
                """The encoder's own batch throughput on the same, already prepared clouds."""
                t = time.perf_counter()
                for start in range(0, len(clouds), batch_size):
                    enc.encode(clouds[start:start + batch_size])
                return len(clouds) / (time.perf_counter() - t)

            # alone, build, alone: the machine is shared, so bracket the build by two references
            before = encoder_alone()
            summary = build_index(Path(tmp) / "map", Path(tmp) / f"idx{n_workers}", encoder,
                                  batch_size=batch_size, workers=workers, progress=True)
            after = encoder_alone()
            alone = (before + after) / 2
            out["setups"][str(n_workers)] = {
                "encode_workers": n_workers,
                # end to end: listing the map, reading, preprocessing, encoding, FAISS, SQLite, swap-in
                "build_submaps_per_s": round(summary["count"] / summary["total_s"], 3),
                "pipeline_submaps_per_s": summary["submaps_per_s"], "build_total_s": summary["total_s"],
                "encoder_alone_submaps_per_s": round(alone, 3),
                "encoder_alone_before_after": [round(before, 3), round(after, 3)],
                "build_vs_encoder": round(summary["count"] / summary["total_s"] / alone, 3),
                "encoder_busy_during_build": summary["encoder_busy"],
            }
    head = out["setups"][str(setups[0])]
    out.update(submaps=len(items), batch_size=batch_size, workers=workers, **head,
               load_average_1m=round(os.getloadavg()[0], 2))
    return out


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def timed_single(index, queries: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-query latencies (ms) and top-1 ids, one query per search call, on one OpenMP thread.

    One thread per query is how a server answers (parallel over requests, not inside one);
    an OpenMP team for a single query mostly measures thread wake-ups on a busy machine.
    """
    import faiss

    ms = np.empty(len(queries))
    top = np.empty(len(queries), np.int64)
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        for i in range(len(queries)):
            t = time.perf_counter()
            _, ids = index.search(queries[i:i + 1], k)
            ms[i] = (time.perf_counter() - t) * 1e3
            top[i] = ids[0, 0]
    finally:
        faiss.omp_set_num_threads(threads)
    return ms, top


def bench_search(n: int, n_queries: int, flat_timed: int, seed: int = 0) -> dict:
    import faiss

    from index.kinds import make_index

    rng = np.random.default_rng(seed)
    base = np.empty((n, 256), np.float32)
    for start in range(0, n, 100_000):  # in slices, to bound temporary float64 memory
        base[start:start + 100_000] = unit(rng.standard_normal((min(100_000, n - start), 256)))
    picks = rng.choice(n, n_queries, replace=False)
    # per-coordinate sigma 0.0125 in 256-d: offset norm ~0.2
    queries = unit(base[picks] + rng.normal(0, 0.0125, (n_queries, 256)).astype(np.float32))
    ids = np.arange(n, dtype=np.int64)

    flat, _ = make_index("flat", 256)
    flat.add_with_ids(base, ids)
    _, exact = flat.search(queries, 1)  # batched ground truth (BLAS), not timed
    flat_ms, flat_top = timed_single(flat, queries[:flat_timed])
    assert (flat_top == exact[:flat_timed, 0]).all()
    del flat

    t = time.perf_counter()
    # one graph (M 32, efConstruction 80) at every size; efSearch is swept below, and the headline
    # figures are taken at the efSearch the builder gives a map of this size (see builder_point)
    hnsw, params = make_index("hnsw", 256, count=n)
    hnsw.add_with_ids(base, ids)
    build_s = time.perf_counter() - t
    timed_single(hnsw, queries[:50])  # warm-up
    inner = faiss.downcast_index(hnsw.index)
    sweep = {}
    for ef in EF_SWEEP:  # efSearch is a search-time knob: one graph, several operating points
        inner.hnsw.efSearch = ef
        ms, top = timed_single(hnsw, queries)
        sweep[ef] = {"ms_p50": round(float(np.percentile(ms, 50)), 3), "ms_p99": round(float(np.percentile(ms, 99)), 3),
                     "recall_at_1": round(float((top == exact[:, 0]).mean()), 4)}
    default = sweep[params["efSearch"]] if params["efSearch"] in sweep else sweep[EF_SWEEP[0]]
    enough = [ef for ef in EF_SWEEP if sweep[ef]["recall_at_1"] >= 0.99]
    del hnsw, inner

    t = time.perf_counter()
    ivf, ivf_params = make_index("ivf", 256, train=base)  # the builder's own call: trains on a sample
    ivf.add_with_ids(base, ids)
    ivf_build_s = time.perf_counter() - t
    timed_single(ivf, queries[:50])  # warm-up
    ivf_inner = faiss.downcast_index(ivf.index)
    probes = {}
    for nprobe in NPROBE_SWEEP:
        ivf_inner.nprobe = nprobe
        ms, top = timed_single(ivf, queries)
        probes[nprobe] = {"ms_p50": round(float(np.percentile(ms, 50)), 3),
                          "ms_p99": round(float(np.percentile(ms, 99)), 3),
                          "recall_at_1": round(float((top == exact[:, 0]).mean()), 4)}
    ivf_default = probes[ivf_params["nprobe"]] if ivf_params["nprobe"] in probes else probes[16]
    del ivf, ivf_inner
    return {
        "stored": n, "queries": n_queries, "flat_timed_queries": flat_timed,
        "query_offset_norm": round(float(np.linalg.norm(queries - base[picks], axis=1).mean()), 3),
        "flat_ms_p50": round(float(np.percentile(flat_ms, 50)), 3),
        "flat_ms_p99": round(float(np.percentile(flat_ms, 99)), 3),
        "hnsw_ms_p50": default["ms_p50"], "hnsw_ms_p99": default["ms_p99"],
        "hnsw_recall_at_1": default["recall_at_1"],
        "hnsw_build_s": round(build_s, 1), "hnsw_params": params,
        "hnsw_ef_search_sweep": {str(k): v for k, v in sweep.items()},
        "hnsw_min_ef_search_for_recall_0_99": enough[0] if enough else None,
        "ivf_ms_p50": ivf_default["ms_p50"], "ivf_ms_p99": ivf_default["ms_p99"],
        "ivf_recall_at_1": ivf_default["recall_at_1"], "ivf_build_s": round(ivf_build_s, 1),
        "ivf_params": ivf_params, "ivf_nprobe_sweep": {str(k): v for k, v in probes.items()},
        "load_average_1m": round(os.getloadavg()[0], 2),  # other work on the machine inflates p99
    }


def builder_point(r: dict, n: int) -> None:
    """Set the headline hnsw_* figures of ``r`` to the sweep point at the builder's efSearch for n.

    `rpr-index build --kind hnsw` uses efSearch 64 up to 200k submaps and 512 beyond; the
    headline must describe what a user gets, not a setting the builder never uses.
    """
    from index.kinds import hnsw_params

    ef = hnsw_params(n)["efSearch"]
    point = r.get("hnsw_ef_search_sweep", {}).get(str(ef))
    if point is None:
        return
    r["hnsw_params"] = {**r.get("hnsw_params", {}), "efSearch": ef}
    r.update(hnsw_ms_p50=point["ms_p50"], hnsw_ms_p99=point["ms_p99"], hnsw_recall_at_1=point["recall_at_1"])


def target_rows(r: dict) -> list[str]:
    """The issue's 1M target (p99 < 5 ms, recall@1 >= 0.99) per kind and operating point."""
    rows = []
    for ef, v in r.get("hnsw_ef_search_sweep", {}).items():
        ok = v["ms_p99"] < 5 and v["recall_at_1"] >= 0.99
        rows.append(f"  hnsw efSearch {ef:>4}: p50 {v['ms_p50']:7.3f}  p99 {v['ms_p99']:7.3f}  "
                    f"recall@1 {v['recall_at_1']:.4f}  {'meets' if ok else 'misses'}")
    for nprobe, v in r.get("ivf_nprobe_sweep", {}).items():
        ok = v["ms_p99"] < 5 and v["recall_at_1"] >= 0.99
        rows.append(f"  ivf  nprobe   {nprobe:>4}: p50 {v['ms_p50']:7.3f}  p99 {v['ms_p99']:7.3f}  "
                    f"recall@1 {v['recall_at_1']:.4f}  {'meets' if ok else 'misses'}")
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--million", action="store_true", help="also measure 1M stored descriptors")
    p.add_argument("--only", choices=list(SIZES), nargs="*", help="measure only these sizes")
    p.add_argument("--skip-build", action="store_true", help="skip the build-throughput part")
    p.add_argument("--skip-search", action="store_true", help="skip the search part")
    p.add_argument("--runs", type=int, default=3, help="runs of the small simulated map (default 3, ~150 submaps)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--queries", type=int, default=1000)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)

    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    results.setdefault("sizes", {})
    if not (args.skip_build and args.skip_search):  # a re-print keeps the measuring machine's record
        results["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(),
                              "faiss": __import__("faiss").__version__}
    if not args.skip_build:
        build = bench_build(args.runs, args.batch_size, args.workers)
        results["build"] = build
        results["build_submaps_per_s"] = build["build_submaps_per_s"]
    sizes = [] if args.skip_search else args.only or [s for s in SIZES if s != "1M" or args.million]
    for name in sizes:
        n = SIZES[name]
        flat_timed = args.queries if n <= 100_000 else min(args.queries, 200)  # exact 1M: ~0.1 s each
        results["sizes"][name] = bench_search(n, args.queries, flat_timed)
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")  # after each size: 1M takes long

    for name, r in results["sizes"].items():  # also sizes measured by an earlier run
        builder_point(r, SIZES[name])
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    if not (args.skip_build and args.skip_search):  # both skipped: only re-prints (and re-derives)
        results["measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    if "build" in results:
        b = results["build"]
        for setup in b.get("setups", {"": b}).values():
            print(f"build ({setup.get('encode_workers', 1)} encode workers): {b['submaps']} submaps at "
                  f"{setup['build_submaps_per_s']} submaps/s end to end; encoder alone "
                  f"{setup['encoder_alone_submaps_per_s']}/s (ratio {setup['build_vs_encoder']}, target >= 0.8)")
    print(f"{'size':>6} {'flat p50':>9} {'flat p99':>9} | {'hnsw p50':>9} {'hnsw p99':>9} {'recall@1':>9} "
          f"{'build s':>8} | {'ivf p50':>8} {'ivf p99':>8} {'recall@1':>9} {'build s':>8}")
    for name, r in results["sizes"].items():
        ivf = [r.get(k, float("nan")) for k in ("ivf_ms_p50", "ivf_ms_p99", "ivf_recall_at_1", "ivf_build_s")]
        print(f"{name:>6} {r['flat_ms_p50']:9.3f} {r['flat_ms_p99']:9.3f} | {r['hnsw_ms_p50']:9.3f} "
              f"{r['hnsw_ms_p99']:9.3f} {r['hnsw_recall_at_1']:9.4f} {r['hnsw_build_s']:8.1f} | "
              f"{ivf[0]:8.3f} {ivf[1]:8.3f} {ivf[2]:9.4f} {ivf[3]:8.1f}")
    for name, r in results["sizes"].items():
        print(f"{name} operating points (target at 1M: p99 < 5 ms and recall@1 >= 0.99):")
        print("\n".join(target_rows(r)))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
