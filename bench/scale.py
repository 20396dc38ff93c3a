"""Scale-out benchmark: index builds on Ray (1 and 2 workers) against the local build, and the
service with 1 and 2 replicas (``rpr-serve --replicas``), in one run, on this machine.

    .venv/bin/python bench/scale.py                  # a generated map of 48 raw scans
    .venv/bin/python bench/scale.py --map demo/town  # any map folder rpr-index build reads
    .venv/bin/python bench/scale.py --skip-serve     # builds only
    .venv/bin/python bench/scale.py --repeats 3      # each build 3 times (medians)

Builds: the local build as ``rpr-index build`` runs it (one encoder worker per core), then the
same map on a local Ray cluster started here (``ray.init(num_cpus=cores)``) with 1 and 2
encoder actors. Every build must give the same ``index_id`` (a hash of the index files: byte-
equal descriptors, metadata and clouds); the run fails otherwise. Throughput is the encode
step's submaps per second (reading, preprocessing, registration clouds and RPR-Net).

Serving: the local build's index served by ``rpr-serve --replicas 1`` and ``--replicas 2`` (each
replica then gets one encoder worker per core it shares), loaded with ``POST /localize`` of
the map's own scans, verified and ``verify=false``, at concurrency ``--concurrency``.

On a 2-core machine both halves measure overhead more than speed-up: 2 Ray workers and 2
replicas share the same two cores the local build and the single server already use; the
figures are for projecting to a cluster (per-worker and per-replica rates), not a speed-up
here. Results: a table and ``bench/results/scale.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "scale.json"


def make_scan_map(root: Path, n: int, points: int = 60000, seed: int = 0) -> Path:
    """A poses.csv folder of ``n`` seeded street-like raw scans (ground, boxes, poles), 4 m apart."""
    from model.io import write_kitti

    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    rows = ["file,timestamp,x,y,z,yaw"]
    for i in range(n):
        ground = np.c_[rng.uniform(-40, 40, (points // 2, 2)), rng.normal(-1.7, 0.03, points // 2)]
        boxes = []
        for _ in range(12):
            c, size = rng.uniform(-35, 35, 2), rng.uniform([1, 1, 2], [10, 10, 12])
            pts = rng.uniform(-0.5, 0.5, (points // 24, 3)) * size
            pts[:, :2] += c
            pts[:, 2] += size[2] / 2 - 1.7
            boxes.append(pts)
        cloud = np.concatenate([ground, *boxes])
        write_kitti(root / f"{i:06d}.bin", cloud, np.zeros(len(cloud)))
        rows.append(f"{i:06d}.bin,{1000 + i},{4.0 * i},0,0,0")
    (root / "poses.csv").write_text("\n".join(rows) + "\n")
    return root


def run_builds(map_dir: Path, work: Path, ray_workers: list[int], batch_size: int, repeats: int = 1) -> dict:
    """Each build ``repeats`` times, in the order local, ray-1, ray-2, then backwards, and so on
    (a drifting load on a shared machine then weighs on every configuration alike); medians."""
    import ray

    from index.build import build_index
    from index.distributed import EncoderFactory, build_index_on_ray
    from model.encoder import Encoder, default_workers

    encoder = Encoder.from_pretrained(None)
    encoder.workers = default_workers()  # as rpr-index build sets it
    factory = EncoderFactory.for_weights(None, chunk=encoder.chunk)
    cores = os.cpu_count() or 1
    ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    names = ["local"] + [f"ray-{n}" for n in ray_workers]
    runs: dict[str, list[dict]] = {name: [] for name in names}
    try:
        for r in range(repeats):
            for name in (names if r % 2 == 0 else names[::-1]):
                t = time.perf_counter()
                if name == "local":
                    s = build_index(map_dir, work / "local", encoder, batch_size=batch_size, progress=False,
                                    resume=False)
                    workers = encoder.workers
                else:
                    workers = int(name.split("-")[1])
                    s = build_index_on_ray(map_dir, work / name, encoder, factory=factory, ray_workers=workers,
                                           batch_size=batch_size, progress=False, resume=False)
                runs[name].append({**_figures(s), "wall_s": time.perf_counter() - t, "workers": workers})
                print(f"{name}: {runs[name][-1]['submaps_per_s']:.2f} submaps/s ({s['count']} entries, "
                      f"load {os.getloadavg()[0]:.1f})", flush=True)
    finally:
        ray.shutdown()
    out: dict = {}
    for name, rs in runs.items():
        med = {k: float(np.median([r[k] for r in rs if r[k] is not None])) if any(r[k] is not None for r in rs)
               else None for k in ("submaps_per_s", "wall_s", "start_s", "after_start_per_s")}
        out[name] = {**rs[0], **med, "runs": [r["submaps_per_s"] for r in rs]}
    out["equal"] = len({r["index_id"] for rs in runs.values() for r in rs}) == 1
    return out


def _figures(s: dict) -> dict:
    return {"count": s["count"], "index_id": s["index_id"], "submaps_per_s": s["submaps_per_s"],
            "encode_wall_s": s["wall_s"], "total_s": s["total_s"],
            # Ray only: the workers' start-up, and the rate once the first one had its encoder
            "start_s": s.get("ray_start_s"), "after_start_per_s": s.get("ray_submaps_per_s")}


async def _load(url: str, bodies: list[bytes], concurrency: int, n: int, params: dict) -> dict:
    import httpx

    latencies, bad = [], 0
    next_i = 0
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        async def worker():
            nonlocal next_i, bad
            while next_i < n:
                i = next_i
                next_i += 1
                t = time.perf_counter()
                r = await client.post("/localize", params={"format": "kitti", "top_k": 5, **params},
                                      content=bodies[i % len(bodies)],
                                      headers={"content-type": "application/octet-stream"})
                if r.status_code == 200:
                    latencies.append((time.perf_counter() - t) * 1e3)
                else:
                    bad += 1

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - start
    return {"rps": len(latencies) / wall, "p50_ms": float(np.percentile(latencies, 50)) if latencies else None,
            "p99_ms": float(np.percentile(latencies, 99)) if latencies else None, "errors": bad}


def run_serving(index_dir: Path, bodies: list[bytes], replicas: list[int], concurrency: int,
                requests: int, work: Path) -> dict:
    import httpx

    from service.demo import _free_port

    out: dict = {}
    for n in replicas:
        port = _free_port()
        url = f"http://127.0.0.1:{port}"
        log = open(work / f"serve-{n}.log", "wb")
        env = {**os.environ, "PYTHONPATH": str(ROOT), "RPR_LOG_LEVEL": "WARNING"}
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "--index", str(index_dir), "--port", str(port),
                                 "--replicas", str(n)], cwd=ROOT, env=env, stdout=log, stderr=log)
        try:
            deadline = time.monotonic() + 300
            seen: set = set()
            while len(seen) < n:  # every replica answered /ready
                assert proc.poll() is None and time.monotonic() < deadline, (work / f"serve-{n}.log").read_text()[-2000:]
                try:
                    with httpx.Client(timeout=5) as c:
                        r = c.get(f"{url}/ready")
                    if r.status_code == 200:
                        seen.add(r.json()["replica"])
                except httpx.HTTPError:
                    pass
                time.sleep(0.1)
            asyncio.run(_load(url, bodies, concurrency, 2 * concurrency, {}))  # warm up
            res = {}
            for name, params in (("verify", {}), ("no-verify", {"verify": "false"})):
                res[name] = asyncio.run(_load(url, bodies, concurrency, requests, params))
                lv = res[name]
                print(f"{n} replica(s), {name}: {lv['rps']:.2f} req/s, p50 {lv['p50_ms']:.0f} ms, "
                      f"p99 {lv['p99_ms']:.0f} ms, errors {lv['errors']}", flush=True)
            out[f"replicas-{n}"] = res
        finally:
            proc.terminate()
            proc.wait(timeout=90)
            log.close()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", type=Path, default=None, help="a map folder (default: 48 generated raw scans)")
    p.add_argument("--scans", type=int, default=48, help="scans of the generated map")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--ray-workers", default="1,2")
    p.add_argument("--replicas", default="1,2")
    p.add_argument("--concurrency", type=int, default=8)
    p.add_argument("--requests", type=int, default=80, help="requests per configuration")
    p.add_argument("--repeats", type=int, default=2, help="runs of each build (medians)")
    p.add_argument("--skip-serve", action="store_true")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.WARNING)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="rpr-scale-") as tmp:
        work = Path(tmp)
        map_dir = args.map or make_scan_map(work / "map", args.scans)
        builds = run_builds(map_dir, work, [int(x) for x in args.ray_workers.split(",")], args.batch_size,
                            args.repeats)
        serving = {}
        if not args.skip_serve:
            from index.sources import read_source

            _, items, _ = read_source(map_dir, None, None, work / "scans")
            bodies = [Path(it.path).read_bytes() for it in items[:: max(1, len(items) // 16)]]
            if items and items[0].fmt != "kitti":
                print("serving needs a map of KITTI .bin scans: skipped", flush=True)
            else:
                serving = run_serving(work / "local", bodies, [int(x) for x in args.replicas.split(",")],
                                      args.concurrency, args.requests, work)
    load_after = os.getloadavg()
    cores = os.cpu_count()
    print(f"\n{cores} cores; load average {load_before[0]:.1f} before, {load_after[0]:.1f} after "
          f"(the machine is shared: compare ratios within this run)")
    base = builds["local"]["submaps_per_s"]
    print(f"\n{'build':>8} {'workers':>7} {'submaps/s':>9} {'vs local':>8} {'start s':>7} "
          f"{'after start/s':>13} {'wall s':>7}  index_id")
    for name, b in builds.items():
        if name == "equal":
            continue
        start = f"{b['start_s']:.1f}" if b.get("start_s") is not None else "-"
        after = f"{b['after_start_per_s']:.2f}" if b.get("after_start_per_s") is not None else "-"
        print(f"{name:>8} {b['workers']:>7} {b['submaps_per_s']:>9.2f} {b['submaps_per_s'] / base:>8.2f} "
              f"{start:>7} {after:>13} {b['wall_s']:>7.1f}  {b['index_id']}")
    print(f"all builds byte-equal (same index_id): {builds['equal']}")
    if serving:
        first = next(iter(serving.values()))
        print(f"\n{'serving':>11} {'mode':>9} {'req/s':>7} {'vs 1':>5} {'p50 ms':>7} {'p99 ms':>7} {'errors':>6}")
        for name, res in serving.items():
            for mode, lv in res.items():
                print(f"{name:>11} {mode:>9} {lv['rps']:>7.2f} {lv['rps'] / first[mode]['rps']:>5.2f} "
                      f"{lv['p50_ms']:>7.0f} {lv['p99_ms']:>7.0f} {lv['errors']:>6}")
    result = {"builds": builds, "serving": serving, "concurrency": args.concurrency, "requests": args.requests,
              "map": str(args.map) if args.map else f"generated: {args.scans} raw scans",
              "machine": {"cpus": cores, "platform": platform.platform(), "loadavg_before": load_before,
                          "loadavg_after": load_after}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if builds["equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
