"""Soak test of the HTTP service: N minutes of mixed good and bad traffic at bounded concurrency.

Starts ``rpr-serve`` on loopback in a subprocess over the demo's small simulated map (built by
``service.demo`` into ./demo, reused when present) and keeps ``--concurrency`` clients busy for
``--minutes``: good requests (``POST /localize`` with and without verification, ``GET
/submaps/{id}``, ``GET /index``, ``GET /health``) mixed with bad ones (malformed PCD/PLY/npy
headers, torn KITTI bodies, NaN points, unknown formats, ids past 64 bits, broken multipart
forms, bodies over the size limit, wrong content types).

    .venv/bin/python bench/soak.py                 # 10 minutes, table + bench/results/soak.json
    .venv/bin/python bench/soak.py --minutes 1     # a quick look

Targets (issue 13): zero errors on good requests (anything but 200 with the same answer as the
first time that request was made); no 5xx on bad ones; request ids unique; the server's
resident memory in the last minute within 5% of the first minute (after ``--warmup-s``); p99
of good requests steady (last minute within 1.5x of the first).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import platform
import random
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "bench" / "results" / "soak.json"
MAX_BODY = 2_000_000  # the server's body limit here, so that over-limit bodies stay cheap to send
OCTET = {"content-type": "application/octet-stream"}


def rss_mb(pid: int) -> float:
    """Resident memory of a process, from /proc (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def bad_requests() -> list[tuple[str, str, str, dict, dict, bytes]]:
    """(name, method, path, params, headers, body) of requests that must get a 4xx, never a 5xx."""
    nan = np.full((10, 4), np.nan, dtype="<f4").tobytes()
    boundary = "soakboundary"
    broken_form = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"scan\"\r\n\r\n"
                   "no file here\r\n--{boundary}").encode()
    return [
        ("pcd_short_size", "POST", "/localize", {"format": "pcd"}, OCTET,
         b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 12),
        ("pcd_count_text", "POST", "/localize", {"format": "pcd"}, OCTET,
         b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 a 1\nPOINTS 1\nDATA ascii\n1 2 3\n"),
        ("pcd_torn_body", "POST", "/localize", {"format": "pcd"}, OCTET,
         b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 100\nDATA binary\n" + b"\1" * 37),
        ("ply_count_text", "POST", "/localize", {"format": "ply"}, OCTET,
         b"ply\nformat ascii 1.0\nelement vertex many\nproperty float x\nend_header\n"),
        ("ply_no_end", "POST", "/localize", {"format": "ply"}, OCTET, b"ply\nformat ascii 1.0\n"),
        ("npy_garbage", "POST", "/localize", {"format": "npy"}, OCTET, b"\x93NUMPY\x01\x00garbage"),
        ("npy_1d", "POST", "/localize", {"format": "npy"}, OCTET, _npy(np.zeros(9))),
        ("kitti_torn", "POST", "/localize", {"format": "kitti"}, OCTET, b"\0" * 10),
        ("kitti_nan", "POST", "/localize", {"format": "kitti"}, OCTET, nan),
        ("empty", "POST", "/localize", {"format": "kitti"}, OCTET, b""),
        ("unknown_format", "POST", "/localize", {"format": "las"}, OCTET, b"\0" * 16),
        ("top_k_huge", "POST", "/localize", {"format": "kitti", "top_k": "100000"}, OCTET, b"\0" * 16),
        ("over_limit", "POST", "/localize", {"format": "kitti"}, OCTET, b"\0" * (MAX_BODY + 16)),
        ("batch_not_form", "POST", "/localize/batch", {"format": "kitti"}, OCTET, b"\0" * 16),
        ("broken_form", "POST", "/localize", {"format": "kitti"},
         {"content-type": f"multipart/form-data; boundary={boundary}"}, broken_form),
        ("id_21_digits", "GET", "/submaps/123456789012345678901", {}, {}, b""),
        ("id_text", "GET", "/submaps/abc", {}, {}, b""),
        ("id_missing", "GET", "/submaps/99999999", {}, {}, b""),
        ("no_route", "GET", "/nope", {}, {}, b""),
        # answered 200, but with a request id of the server's own, not the malformed one sent
        ("bad_request_id", "GET", "/health", {}, {"x-request-id": "bad id <>"}, b""),
    ]


def good_requests(bodies: list[bytes], ids: list[int]) -> list[tuple[str, float, str, str, dict, bytes]]:
    """(name, weight, method, path, params, body) of the good requests."""
    out: list[tuple[str, float, str, str, dict, bytes]] = []
    for i, b in enumerate(bodies):
        out.append((f"localize_fast_{i}", 0.45 / len(bodies), "POST", "/localize",
                    {"format": "oxford", "preprocessed": "true", "verify": "false"}, b))
        out.append((f"localize_verified_{i}", 0.10 / len(bodies), "POST", "/localize",
                    {"format": "oxford", "preprocessed": "true"}, b))
    for i in ids:
        out.append((f"submap_{i}", 0.25 / len(ids), "GET", f"/submaps/{i}", {}, b""))
    out.append(("index", 0.10, "GET", "/index", {}, b""))
    out.append(("health", 0.10, "GET", "/health", {}, b""))
    return out


def answer_key(name: str, body: dict):
    """What must not change between two identical good requests."""
    if name.startswith("localize"):
        return [(m["id"], round(m["score"], 4)) for m in body["matches"]], body["answer"].get("submap_id")
    return body


async def soak(url: str, pid: int, args) -> dict:
    import httpx

    rng = random.Random(args.seed)
    bodies = args.bodies
    goods = good_requests(bodies, args.ids)
    bads = bad_requests()
    weights = [g[1] for g in goods]
    t_start = time.monotonic()
    t_measure = t_start + args.warmup_s
    t_end = t_measure + 60 * args.minutes
    minute = lambda t: int((t - t_measure) // 60)  # noqa: E731 - -1 during the warm-up
    stats: dict[int, dict] = defaultdict(lambda: {"good": 0, "bad": 0, "good_errors": 0, "bad_5xx": 0,
                                                  "transport_errors": 0, "good_ms": [], "rss": []})
    first_answers: dict[str, object] = {}
    problems: list[str] = []
    request_ids: set[str] = set()
    by_kind: dict[str, list[float]] = defaultdict(list)  # good requests' latencies, whole run
    duplicate_ids = 0
    limits = httpx.Limits(max_connections=args.concurrency, max_keepalive_connections=args.concurrency)

    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as client:
        async def one(now_minute: int) -> None:
            nonlocal duplicate_ids
            s = stats[now_minute]
            bad = rng.random() < args.bad_share
            if bad:
                name, method, path, params, headers, body = rng.choice(bads)
            else:
                name, _, method, path, params, body = rng.choices(goods, weights)[0]
                headers = OCTET if body else {}
            t = time.perf_counter()
            try:
                r = await client.request(method, path, params=params, headers=headers,
                                         content=body or None)
            except httpx.HTTPError as exc:
                s["transport_errors"] += 1
                s["good_errors" if not bad else "bad_5xx"] += 1
                problems.append(f"{name}: {type(exc).__name__} {exc}")
                return
            ms = (time.perf_counter() - t) * 1e3
            rid = r.headers.get("x-request-id", "")
            if rid in request_ids:
                duplicate_ids += 1
            request_ids.add(rid)
            if bad:
                s["bad"] += 1
                if name == "bad_request_id":
                    refused = r.status_code == 200 and rid not in ("", headers["x-request-id"])
                else:
                    refused = 400 <= r.status_code < 500
                if not refused:
                    s["bad_5xx"] += 1
                    problems.append(f"{name}: {r.status_code} {r.text[:200]}")
                return
            s["good"] += 1
            s["good_ms"].append(ms)
            by_kind[name.rstrip("0123456789").rstrip("_")].append(ms)
            if r.status_code != 200:
                s["good_errors"] += 1
                problems.append(f"{name}: {r.status_code} {r.text[:200]}")
                return
            key = answer_key(name, r.json())
            if first_answers.setdefault(name, key) != key:
                s["good_errors"] += 1
                problems.append(f"{name}: the answer changed")

        async def worker() -> None:
            while (now := time.monotonic()) < t_end:
                await one(minute(now))

        async def sampler() -> None:
            while (now := time.monotonic()) < t_end:
                stats[minute(now)]["rss"].append(rss_mb(pid))
                await asyncio.sleep(2.0)

        async def progress() -> None:
            while time.monotonic() < t_end:
                await asyncio.sleep(60)
                m = minute(time.monotonic()) - 1
                if m >= 0 and m in stats:
                    print(f"  minute {m + 1}: {_row(m, stats[m])}", flush=True)

        await asyncio.gather(sampler(), progress(), *(worker() for _ in range(args.concurrency)))

    minutes = sorted(m for m in stats if 0 <= m < args.minutes)
    table = {m: _summary(stats[m]) for m in minutes}
    first, last = table[minutes[0]], table[minutes[-1]]
    total = {k: sum(table[m][k] for m in minutes) for k in ("good", "bad", "good_errors", "bad_5xx",
                                                           "transport_errors")}
    rss_growth = (last["rss_mb"] - first["rss_mb"]) / first["rss_mb"]
    p99_ratio = last["good_p99_ms"] / first["good_p99_ms"]
    return {
        "minutes": args.minutes, "concurrency": args.concurrency, "bad_share": args.bad_share,
        "warmup_s": args.warmup_s, "per_minute": table, **total,
        "duplicate_request_ids": duplicate_ids, "rss_first_mb": first["rss_mb"], "rss_last_mb": last["rss_mb"],
        "rss_growth": rss_growth, "p99_first_ms": first["good_p99_ms"], "p99_last_ms": last["good_p99_ms"],
        "p99_ratio": p99_ratio, "problems": problems[:50],
        "by_kind": {k: {"n": len(v), "p50_ms": float(np.percentile(v, 50)), "p99_ms": float(np.percentile(v, 99))}
                    for k, v in sorted(by_kind.items())},
        "targets": {"good_errors_ok": total["good_errors"] == 0, "bad_5xx_ok": total["bad_5xx"] == 0,
                    "ids_unique_ok": duplicate_ids == 0, "rss_growth_ok": rss_growth < 0.05,
                    "p99_steady_ok": p99_ratio <= 1.5},
    }


def _summary(s: dict) -> dict:
    ms = s["good_ms"] or [float("nan")]
    return {"good": s["good"], "bad": s["bad"], "good_errors": s["good_errors"], "bad_5xx": s["bad_5xx"],
            "transport_errors": s["transport_errors"],
            "good_p50_ms": float(np.percentile(ms, 50)), "good_p99_ms": float(np.percentile(ms, 99)),
            "rss_mb": float(np.mean(s["rss"])) if s["rss"] else float("nan")}


def _row(m: int, s: dict) -> str:
    x = _summary(s)
    return (f"good {x['good']}, bad {x['bad']}, good errors {x['good_errors']}, bad 5xx {x['bad_5xx']}, "
            f"p50 {x['good_p50_ms']:.0f} ms, p99 {x['good_p99_ms']:.0f} ms, RSS {x['rss_mb']:.0f} MB")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="measured minutes (default 10)")
    p.add_argument("--concurrency", type=int, default=16, help="clients busy at once (default 16)")
    p.add_argument("--bad-share", type=float, default=0.3, help="share of bad requests (default 0.3)")
    p.add_argument("--warmup-s", type=float, default=30.0, help="traffic before measuring (default 30 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", type=Path, default=ROOT / "demo", help="the demo's work folder")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    if args.minutes < 1 or args.concurrency < 1 or not 0 <= args.bad_share < 1:
        p.error("expected --minutes >= 1, --concurrency >= 1 and 0 <= --bad-share < 1")
    args.minutes = int(args.minutes)
    import logging

    import httpx

    logging.basicConfig(level=logging.WARNING)
    from service.demo import _free_port, prepare_demo, start_server, wait_ready

    dataset, index_dir, query_run = prepare_demo(args.work)
    files = sorted((dataset / query_run / "pointcloud_20m").glob("*.bin"))
    args.bodies = [f.read_bytes() for f in files[:: max(1, len(files) // 8)][:8]]
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = args.work / "soak_server.log"
    proc = start_server(index_dir, port, log_path, {"RPR_MAX_BODY_BYTES": str(MAX_BODY),
                                                    "RPR_LOG_LEVEL": "WARNING"})
    try:
        wait_ready(url, proc)
        count = httpx.get(f"{url}/index").json()["count"]
        args.ids = sorted(random.Random(1).sample(range(count), min(count, 20)))
        print(f"soak: {args.minutes} min at concurrency {args.concurrency} against {url} "
              f"(pid {proc.pid}, {count} submaps), {args.bad_share:.0%} bad requests, "
              f"{args.warmup_s:.0f} s warm-up", flush=True)
        load_before = os.getloadavg()
        result = asyncio.run(soak(url, proc.pid, args))
        alive = proc.poll() is None
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    result.update(server_alive_at_end=alive, machine={
        "cpus": os.cpu_count(), "platform": platform.platform(),
        "loadavg_before": load_before, "loadavg_at_end": os.getloadavg()})
    print(f"\n{'minute':>6} {'good':>6} {'bad':>6} {'good err':>8} {'bad 5xx':>7} {'p50 ms':>8} "
          f"{'p99 ms':>8} {'RSS MB':>7}")
    for m, x in result["per_minute"].items():
        print(f"{m + 1:>6} {x['good']:>6} {x['bad']:>6} {x['good_errors']:>8} {x['bad_5xx']:>7} "
              f"{x['good_p50_ms']:>8.0f} {x['good_p99_ms']:>8.0f} {x['rss_mb']:>7.0f}")
    print(f"\ngood {result['good']}, bad {result['bad']}, good errors {result['good_errors']}, "
          f"bad 5xx {result['bad_5xx']}, duplicate request ids {result['duplicate_request_ids']}")
    print(f"RSS {result['rss_first_mb']:.0f} -> {result['rss_last_mb']:.0f} MB ({result['rss_growth']:+.1%}); "
          f"p99 {result['p99_first_ms']:.0f} -> {result['p99_last_ms']:.0f} ms (x{result['p99_ratio']:.2f}); "
          f"load average {result['machine']['loadavg_at_end'][0]:.1f} on {os.cpu_count()} cores")
    for kind, x in result["by_kind"].items():
        print(f"  {kind:>18}: {x['n']:>6} good, p50 {x['p50_ms']:>7.0f} ms, p99 {x['p99_ms']:>7.0f} ms")
    print("targets:", json.dumps(result["targets"]))
    for line in result["problems"][:10]:
        print("  problem:", line)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if all(result["targets"].values()) and alive else 1


if __name__ == "__main__":
    sys.exit(main())
