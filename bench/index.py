"""Map-index benchmark: end-to-end build throughput, and search latency and recall by size.

    .venv/bin/python bench/index.py                 # build on the small simulated map, 10k and 100k
    .venv/bin/python bench/index.py --million       # also 1M stored descriptors (HNSW build 10-16 min)
    .venv/bin/python bench/index.py --skip-build    # search part only
    nice -n 10 .venv/bin/python bench/index.py --ten-million   # ivfpq vs IVF-SQ8 at 10M, on disk

--ten-million writes 10M clustered 256-d descriptors (float16, 5.1 GB) to --big-dir in chunks,
searches them exactly by chunked brute force over the memory-mapped file for the ground truth,
builds the compressed kind (ivfpq: IVF-PQ with float16 re-ranking) and IVF-SQ8 on one shared
coarse quantizer, and serves each from a fresh process, memory-mapped: recall@1 against exact
search, p50/p99 one query at a time, build time, size on disk and RSS. ~14 GB in --big-dir;
a re-run reuses its finished stages; delete the folder afterwards.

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


def timed_single(index, queries: np.ndarray, k: int = 1, params=None,
                 cpu_ms: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-query latencies (ms) and top-1 ids, one query per search call, on one OpenMP thread.

    ``params``: per-call FAISS search parameters, as ``MapIndex.search`` passes them.
    ``cpu_ms``: where given, each query's CPU time (ms) is appended: on a shared machine the
    wall-clock tail is mostly time spent waiting for a core, which CPU time leaves out.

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
            c, t = time.thread_time(), time.perf_counter()
            _, ids = index.search(queries[i:i + 1], k, params=params)
            ms[i] = (time.perf_counter() - t) * 1e3
            if cpu_ms is not None:
                cpu_ms.append((time.thread_time() - c) * 1e3)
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


# ---------------------------------------------------------------------------------------------
# --ten-million: the compressed kind (ivfpq) against IVF-SQ8 on descriptors that live on disk

BIG_DIM = 256
BIG_SEGMENT = 1000      # keyframes per simulated drive segment
BIG_DISTRICTS = 200     # groups of segments (a town's districts): segments in one are alike
BIG_CHUNK = 250_000     # rows handled at once: 256 MB of float32
PQ_RERANK_SWEEP = (1, 16, 64, 128, 256)
BIG_TIMING_PASSES = 3  # each point times the queries this often: p99 of 900, not of 300
BIG_NPROBE_SWEEP = (8, 16, 32)


def log_progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def clustered_segments(first: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` simulated drive segments (from segment ``first``) of BIG_SEGMENT keyframes, float16.

    Clustered like place descriptors, not uniform: each segment has a centre drawn around one
    of BIG_DISTRICTS district centres (cosine ~0.5 between segments of a district), and its
    keyframes follow a mean-reverting random walk in an 8-d subspace of its own (a drive moves
    through similar places: consecutive keyframes ~0.15 apart, the walk's spread ~0.5 around the
    centre), plus isotropic noise of norm ~0.1. Rows are unit-norm. Deterministic per segment.
    """
    from scipy.signal import lfilter

    districts = unit(np.random.default_rng([seed, 0]).standard_normal((BIG_DISTRICTS, BIG_DIM)))
    out = np.empty((count * BIG_SEGMENT, BIG_DIM), np.float16)
    rho, var = 0.986, 0.045  # AR(1) per walk axis: stationary variance 0.045, step norm ~0.1 over 8 axes
    for j in range(count):
        rng = np.random.default_rng([seed, 1, first + j])
        centre = districts[rng.integers(BIG_DISTRICTS)] + unit(rng.standard_normal((1, BIG_DIM)))[0]
        centre /= np.linalg.norm(centre)
        basis = rng.standard_normal((8, BIG_DIM)) / np.sqrt(BIG_DIM)
        eps = rng.normal(0, np.sqrt(var * (1 - rho ** 2)), (BIG_SEGMENT, 8))
        start = rng.normal(0, np.sqrt(var), 8)  # start the walk in its stationary spread
        walk = lfilter([1.0], [1.0, -rho], eps, axis=0, zi=(rho * start)[None, :])[0]
        x = centre + walk @ basis + rng.normal(0, 0.1 / np.sqrt(BIG_DIM), (BIG_SEGMENT, BIG_DIM))
        out[j * BIG_SEGMENT:(j + 1) * BIG_SEGMENT] = unit(x)
    return out


def rss_mib() -> dict:
    """This process' resident memory (MiB): total, anonymous (heap), file-backed (mapped pages), peak."""
    fields = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
            fields[key] = round(int(value.split()[0]) / 1024, 1)
    return fields


def drop_file_cache(paths: list[Path]) -> None:
    """Evict these files' clean pages from the page cache (only ours: other work keeps its cache)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def big_stage(root: Path, name: str) -> Path | None:
    """The file of a finished stage (a re-run after a crash skips it), else None."""
    p = root / name
    return p if (root / f"{name}.done").is_file() and p.exists() else None


def big_generate(root: Path, n: int, n_queries: int, seed: int) -> tuple[np.memmap, np.ndarray]:
    base_path = root / "base.f16"
    if big_stage(root, "base.f16") is None:
        t = time.perf_counter()
        base = np.memmap(base_path, np.float16, "w+", shape=(n, BIG_DIM))
        per_chunk = BIG_CHUNK // BIG_SEGMENT
        for first in range(0, n // BIG_SEGMENT, per_chunk):
            count = min(per_chunk, n // BIG_SEGMENT - first)
            base[first * BIG_SEGMENT:(first + count) * BIG_SEGMENT] = clustered_segments(first, count, seed)
            if (first // per_chunk) % 4 == 0:
                log_progress(f"generate: {(first + count) * BIG_SEGMENT:,}/{n:,} rows")
        base.flush()
        del base
        (root / "base.f16.done").write_text(f"{time.perf_counter() - t:.1f}\n")
    base = np.memmap(base_path, np.float16, "r", shape=(n, BIG_DIM))
    rng = np.random.default_rng([seed, 2])
    picks = np.sort(rng.choice(n, n_queries, replace=False))
    # re-visits: a stored descriptor moved by an offset of norm ~0.2, as in the smaller sizes
    queries = unit(base[picks].astype(np.float32) + rng.normal(0, 0.0125, (n_queries, BIG_DIM)))
    return base, queries


def big_exact(root: Path, base: np.memmap, queries: np.ndarray) -> tuple[np.ndarray, float]:
    """Exact top-1 of every query: chunked brute force over the memory-mapped float16 rows."""
    done = big_stage(root, "exact.npy")
    if done is not None:
        return np.load(done), float((root / "exact.npy.done").read_text())
    t = time.perf_counter()
    best = np.full(len(queries), -np.inf, np.float32)
    arg = np.full(len(queries), -1, np.int64)
    for start in range(0, len(base), BIG_CHUNK):
        scores = queries @ base[start:start + BIG_CHUNK].astype(np.float32).T
        top = scores.argmax(axis=1)
        value = scores[np.arange(len(queries)), top]
        better = value > best
        best[better], arg[better] = value[better], top[better] + start
        if (start // BIG_CHUNK) % 8 == 0:
            log_progress(f"exact search: {start + len(scores[0]):,}/{len(base):,} rows")
    seconds = time.perf_counter() - t
    np.save(root / "exact.npy", arg)
    (root / "exact.npy.done").write_text(f"{seconds:.2f}\n")
    return arg, seconds


def add_preassigned(index, x: np.ndarray, assign: np.ndarray) -> None:
    """Add rows (ids = positions) to an IDMap2 over an IVF or IndexRefine(IVF) whose cells are known.

    What ``index.add_with_ids(x, positions)`` does, minus the coarse assignment, computed once
    for both kinds compared: it is exact search against every cell centroid, the dearest part.
    """
    import faiss

    inner = faiss.downcast_index(index.index)
    refine = inner if isinstance(inner, faiss.IndexRefine) else None
    ivf = faiss.downcast_index(refine.base_index) if refine is not None else inner
    start = ivf.ntotal
    positions = np.arange(start, start + len(x), dtype=np.int64)
    ivf.add_core(len(x), faiss.swig_ptr(x), faiss.swig_ptr(positions), faiss.swig_ptr(assign))
    if refine is not None:
        refine.refine_index.add(x)
        refine.ntotal = ivf.ntotal
    index.id_map.resize(ivf.ntotal)
    faiss.copy_array_to_vector(np.arange(ivf.ntotal, dtype=np.int64), index.id_map)
    index.ntotal = ivf.ntotal


def big_build(root: Path, base: np.memmap, seed: int) -> dict:
    """Train one coarse quantizer, assign every row once, encode both kinds; write both indexes."""
    import faiss

    from index.kinds import make_index, training_sample

    stats_path = root / "build.json"
    if stats_path.is_file():
        return json.loads(stats_path.read_text())
    n = len(base)
    t = time.perf_counter()
    rows = np.sort(np.random.default_rng([seed, 3]).choice(n, min(n, 64 * 4096), replace=False))
    sample = base[rows].astype(np.float32)
    read_sample_s = time.perf_counter() - t
    t = time.perf_counter()
    pq, pq_params = make_index("ivfpq", BIG_DIM, train=sample, count=n)  # the builder's own call
    pq_train_s = time.perf_counter() - t
    ivf = faiss.downcast_index(faiss.downcast_index(pq.index).base_index)
    nlist = ivf.nlist
    centroids = ivf.quantizer.reconstruct_n(0, nlist)
    log_progress(f"trained ivfpq ({pq_params}) in {pq_train_s:.0f} s")
    t = time.perf_counter()
    quantizer = faiss.IndexFlatIP(BIG_DIM)
    quantizer.add(centroids)  # the same cells for SQ8: only the codes differ
    sq_inner = faiss.IndexIVFScalarQuantizer(quantizer, BIG_DIM, nlist, faiss.ScalarQuantizer.QT_8bit,
                                             faiss.METRIC_INNER_PRODUCT)
    sq_inner.train(training_sample(sample, nlist))  # trains the SQ ranges only: the quantizer is full
    sq = faiss.IndexIDMap2(sq_inner)
    sq_train_s = time.perf_counter() - t
    del sample
    assign_path = root / "assign.i64"
    assign = np.memmap(assign_path, np.int64, "w+" if big_stage(root, "assign.i64") is None else "r", shape=(n,))
    assign_s = float((root / "assign.i64.done").read_text()) if big_stage(root, "assign.i64") else 0.0
    if not assign_s:
        t = time.perf_counter()
        for start in range(0, n, BIG_CHUNK):
            _, a = quantizer.search(base[start:start + BIG_CHUNK].astype(np.float32), 1)
            assign[start:start + len(a)] = a[:, 0]
            if (start // BIG_CHUNK) % 4 == 0:
                log_progress(f"assign: {start + len(a):,}/{n:,} rows, {time.perf_counter() - t:.0f} s")
        assign.flush()
        assign_s = time.perf_counter() - t
        (root / "assign.i64.done").write_text(f"{assign_s:.1f}\n")
    out: dict = {"nlist": nlist, "read_sample_s": round(read_sample_s, 1), "assign_s": round(assign_s, 1)}
    jobs = [("ivfpq", pq, pq_train_s, pq_params), ("ivfsq8", sq, sq_train_s, {"nlist": nlist, "nprobe": 16})]
    del pq, sq
    while jobs:  # one index in memory at a time: the ivfpq one holds a 5 GB float16 copy at 10M
        name, index, train_s, params = jobs.pop(0)
        t = time.perf_counter()
        for start in range(0, n, BIG_CHUNK):
            x = np.ascontiguousarray(base[start:start + BIG_CHUNK], dtype=np.float32)
            add_preassigned(index, x, np.ascontiguousarray(assign[start:start + len(x)]))
            if (start // BIG_CHUNK) % 8 == 0:
                log_progress(f"{name} encode: {start + len(x):,}/{n:,} rows")
        encode_s = time.perf_counter() - t
        index.construct_rev_map()
        t = time.perf_counter()
        faiss.write_index(index, str(root / f"{name}.index"))
        write_s = time.perf_counter() - t
        out[name] = {"params": params, "train_s": round(train_s, 1), "encode_s": round(encode_s, 1),
                     "write_s": round(write_s, 1),
                     "build_s": round(read_sample_s + train_s + assign_s + encode_s + write_s, 1),
                     "bytes_on_disk": (root / f"{name}.index").stat().st_size,
                     "build_rss_mib": rss_mib()}
        log_progress(f"{name}: built in {out[name]['build_s']} s, {out[name]['bytes_on_disk'] / 1e9:.2f} GB")
        del index
    stats_path.write_text(json.dumps(out, indent=2))
    return out


def serve_probe(index_path: str, kind: str, queries_path: str, exact_path: str) -> dict:
    """Open one index as ``rpr-serve`` would (memory-mapped) in this fresh process and time it.

    Cold: its file evicted from the page cache first, the first pass pays the page faults.
    Then warm passes over operating points (nprobe, and for ivfpq the re-ranking depth).
    """
    import faiss

    from index.kinds import apply_search_params, read_flags, search_params

    queries, exact = np.load(queries_path), np.load(exact_path)
    drop_file_cache([Path(index_path)])
    before = rss_mib()
    t = time.perf_counter()
    index = faiss.read_index(index_path, read_flags("ivfpq" if kind == "ivfpq" else "ivf"))
    open_s = time.perf_counter() - t
    opened = rss_mib()
    default = {"nprobe": 16, "rerank": 256}  # the builder's (kinds.IVFPQ_NPROBE, IVFPQ_RERANK)
    apply_search_params(index, kind if kind == "ivfpq" else "ivf", default)
    ms, top = timed_single(index, queries)
    cold = {"ms_p50": round(float(np.percentile(ms, 50)), 3), "ms_p99": round(float(np.percentile(ms, 99)), 3),
            "recall_at_1": round(float((top == exact).mean()), 4), "rss_mib": rss_mib()}
    points = {}

    def point(params: dict, k: int = 1, per_call=None) -> dict:
        apply_search_params(index, kind if kind == "ivfpq" else "ivf", params)
        timed_single(index, queries[:50], k, per_call)  # warm-up
        cpu: list = []
        passes = [timed_single(index, queries, k, per_call, cpu) for _ in range(BIG_TIMING_PASSES)]
        ms = np.concatenate([m for m, _ in passes])
        return {"ms_p50": round(float(np.percentile(ms, 50)), 3), "ms_p99": round(float(np.percentile(ms, 99)), 3),
                "cpu_ms_p50": round(float(np.percentile(cpu, 50)), 3),
                "cpu_ms_p99": round(float(np.percentile(cpu, 99)), 3),
                "recall_at_1": round(float((passes[0][1] == exact).mean()), 4)}

    for nprobe in BIG_NPROBE_SWEEP:
        for rerank in PQ_RERANK_SWEEP if kind == "ivfpq" else (None,):
            params = {"nprobe": nprobe} | ({"rerank": rerank} if rerank else {})
            points[f"nprobe {nprobe}" + (f" rerank {rerank}" if rerank else "")] = point(params)
    # the service asks for max(top_k, verify_k) = 10 by default: IndexRefine alone re-ranks
    # k * k_factor (2560); MapIndex.search passes kinds.search_params (256 whatever k)
    if kind == "ivfpq":
        params = {"nprobe": 16, "rerank": 256}
        points["k 10 nprobe 16 rerank 10x256"] = point(params, k=10)
        points["k 10 nprobe 16 rerank 256"] = point(params, k=10, per_call=search_params("ivfpq", params, 10))
    else:
        points["k 10 nprobe 16"] = point({"nprobe": 16}, k=10)
    return {"open_s": round(open_s, 2), "rss_before_open_mib": before, "rss_opened_mib": opened,
            "cold_first_pass": cold, "rss_after_sweep_mib": rss_mib(), "points": points,
            "load_average_1m": round(os.getloadavg()[0], 2)}


def bench_ten_million(n: int, n_queries: int, root: Path, seed: int = 0) -> dict:
    import subprocess

    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log_progress(f"{n:,} clustered {BIG_DIM}-d descriptors in {root} ({n * BIG_DIM * 2 / 1e9:.1f} GB float16)")
    base, queries = big_generate(root, n, n_queries, seed)
    exact, exact_s = big_exact(root, base, queries)
    log_progress(f"exact search: {exact_s:.0f} s for {len(queries)} queries (batched, 2 threads)")
    np.save(root / "queries.npy", queries)
    build = big_build(root, base, seed)
    out = {"stored": n, "queries": n_queries, "data": "clustered (bench/index.py clustered_segments)",
           "float16_descriptors_bytes": (root / "base.f16").stat().st_size,
           "exact_batched_ms_per_query": round(exact_s / n_queries * 1e3, 1), "build": build}
    del base
    # two rounds, alternating, each from a fresh process: the machine is shared, and a round
    # measured while other work runs would otherwise pass for a difference between the kinds
    for round_ in range(2):
        for kind in ("ivfpq", "ivfsq8"):
            log_progress(f"round {round_ + 1}: serving {kind} from a fresh process")
            probe = subprocess.run([sys.executable, __file__, "--serve-probe", str(root / f"{kind}.index"), kind,
                                    str(root / "queries.npy"), str(root / "exact.npy")],
                                   check=True, capture_output=True, text=True)
            out.setdefault(f"{kind}_rounds", []).append(json.loads(probe.stdout.strip().splitlines()[-1]))
    for kind in ("ivfpq", "ivfsq8"):
        rounds = out[f"{kind}_rounds"]
        # headline: the first round's memory and cold pass (its file was evicted then), and per
        # point the median of the rounds' p50/p99 (recall is the same in every round)
        out[kind] = {**rounds[0], "points": {
            name: {key: round(float(np.median([r["points"][name][key] for r in rounds])), 4) for key in v}
            for name, v in rounds[0]["points"].items()}}
    out["total_s"] = round(time.perf_counter() - t0, 1)
    out["load_average_1m"] = round(os.getloadavg()[0], 2)
    return out


def big_rows(r: dict) -> list[str]:
    """The 10M table: one row per kind and operating point."""
    rows = [f"{r['stored']:,} clustered descriptors, {r['queries']} re-visit queries; exact search "
            f"{r['exact_batched_ms_per_query']} ms a query (batched brute force over the float16 file)"]
    for kind in ("ivfpq", "ivfsq8"):
        if kind not in r:
            continue
        p, b = r[kind], r["build"][kind]
        rows.append(f"{kind}: build {b['build_s']:.0f} s (train {b['train_s']:.0f}, assign "
                    f"{r['build']['assign_s']:.0f}, encode {b['encode_s']:.0f}), {b['bytes_on_disk'] / 1e9:.2f} GB "
                    f"on disk, open {p['open_s']} s; RSS opened {p['rss_opened_mib']['VmRSS']:.0f} MiB "
                    f"(anon {p['rss_opened_mib']['RssAnon']:.0f}), after queries "
                    f"{p['rss_after_sweep_mib']['VmRSS']:.0f} MiB (anon {p['rss_after_sweep_mib']['RssAnon']:.0f}, "
                    f"file {p['rss_after_sweep_mib']['RssFile']:.0f}); cold first pass p50 "
                    f"{p['cold_first_pass']['ms_p50']} p99 {p['cold_first_pass']['ms_p99']} ms")
        for name, v in p["points"].items():
            rows.append(f"  {kind:7} {name:28}: p50 {v['ms_p50']:7.3f}  p99 {v['ms_p99']:7.3f}  "
                        f"cpu p50 {v.get('cpu_ms_p50', float('nan')):6.3f}  p99 {v.get('cpu_ms_p99', float('nan')):6.3f}  "
                        f"recall@1 {v['recall_at_1']:.4f}")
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
    p.add_argument("--ten-million", action="store_true",
                   help="only the compressed kinds at 10M clustered descriptors on disk (~1 h on 2 cores, ~14 GB)")
    p.add_argument("--big-n", type=int, default=10_000_000, help="stored descriptors for --ten-million")
    p.add_argument("--big-queries", type=int, default=300, help="re-visit queries for --ten-million")
    p.add_argument("--big-dir", type=Path, default=Path("/tmp/bench10m"),
                   help="where --ten-million keeps its files (a re-run reuses finished stages)")
    p.add_argument("--serve-probe", nargs=4, metavar=("INDEX", "KIND", "QUERIES", "EXACT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.serve_probe:  # the serving half of --ten-million, in a fresh process
        print(json.dumps(serve_probe(*args.serve_probe)))
        return
    if args.ten_million:
        if args.big_n % BIG_SEGMENT:
            p.error(f"--big-n must be a multiple of {BIG_SEGMENT} (keyframes per simulated segment)")
        results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
        key = "10M" if args.big_n == 10_000_000 else str(args.big_n)
        results.setdefault("compressed", {})[key] = bench_ten_million(args.big_n, args.big_queries, args.big_dir)
        results["compressed"][key]["measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=2) + "\n")
        print("\n".join(big_rows(results["compressed"][key])))
        print(f"wrote {RESULTS}")
        return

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
