"""The demo: simulate a small town, map it, serve it, localise scans from another drive.

``python -m service.demo`` (or ``make demo``):

1. simulates the small town (``sim.synth``) into ``./demo/map`` (kept for re-runs),
2. builds an index from every run but the last (``./demo/index``),
3. starts ``rpr-serve`` on a free loopback port in a subprocess,
4. posts scans of the last run, driven on its own route and so at other headings: raw single
   KITTI scans as the sensor gives them, then the run's accumulated 20 m submaps (what a
   vehicle that keeps a local map of its last 20 m would send, and what the map is made of),
5. prints true and answered positions, the error and the rank of the first match within 25 m,
6. stops the server.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TRUE_MATCH_M = 25.0  # the benchmark's radius for a correct place


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _angle_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(a - b), math.cos(a - b))))


def prepare_demo(work: Path, seed: int = 0, rebuild: bool = False) -> tuple[Path, Path, str]:
    """Simulate (once) and index the mapped runs; returns (dataset, index folder, query run)."""
    from datasets.layout import DATASET_JSON
    from index.build import build_index
    from model.encoder import Encoder
    from sim.synth import synthesize

    dataset = work / "map"
    if rebuild or not (dataset / DATASET_JSON).is_file():
        print(f"simulating the small town into {dataset} (about a minute or two) ...", flush=True)
        summary = synthesize(dataset, size="small", seed=seed, overwrite=True)
        print(f"  {summary['submaps']} submaps in {summary['runs']} runs, {summary['raw_scans']} raw "
              f"scans, {summary['seconds']} s", flush=True)
    runs = sorted(p.parent.name for p in dataset.glob("*/pointcloud_locations_20m.csv"))
    if len(runs) < 2:
        raise SystemExit(f"{dataset}: expected at least two runs, found {runs}")
    query_run, map_runs = runs[-1], runs[:-1]
    index_dir = work / "index"
    encoder = Encoder.from_pretrained(weights=None)
    if not rebuild and _index_fits(index_dir, encoder, map_runs):
        print(f"reusing the index in {index_dir} (runs {', '.join(map_runs)}, weights {encoder.source})")
        return dataset, index_dir, query_run
    map_dir = work / "map_runs"
    if map_dir.exists():
        shutil.rmtree(map_dir)
    map_dir.mkdir(parents=True)
    for run in map_runs:  # only the submap files: the query run and raw scans stay out of the map
        (map_dir / run).mkdir()
        shutil.copy2(dataset / run / "pointcloud_locations_20m.csv", map_dir / run)
        shutil.copytree(dataset / run / "pointcloud_20m", map_dir / run / "pointcloud_20m")
    print(f"building the index of runs {', '.join(map_runs)} with weights {encoder.source} "
          f"({encoder.weights_digest[:12]}) ...", flush=True)
    stats = build_index(map_dir, index_dir, encoder, progress=False)
    print(f"  {stats.get('count')} submaps indexed ({stats.get('kind')})", flush=True)
    return dataset, index_dir, query_run


def _index_fits(index_dir: Path, encoder, runs: list[str]) -> bool:
    """An index already built from these runs with this encoder's weights."""
    from index.store import MapIndex
    from model.errors import RprError

    if not (index_dir / "manifest.json").is_file():
        return False
    try:
        with MapIndex.open(index_dir, expected_spec=encoder.spec,
                           expected_weights_digest=encoder.weights_digest) as idx:
            return sorted(idx.info().get("runs") or []) == sorted(runs)
    except RprError:
        return False


def start_server(index_dir: Path, port: int, log_path: Path,
                 settings: dict[str, str] | None = None) -> subprocess.Popen:
    """``python -m service.cli`` on 127.0.0.1:port, logging to ``log_path``.

    ``settings`` are extra ``RPR_*`` environment variables; the caller's own are not inherited.
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith("RPR_")}
    env.update(RPR_INDEX_DIR=str(index_dir), RPR_PORT=str(port), RPR_HOST="127.0.0.1")
    env.update(settings or {})
    log = open(log_path, "w")  # noqa: SIM115 - handed to the child, closed with it
    return subprocess.Popen([sys.executable, "-m", "service.cli"], env=env, stdout=log,
                            stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1])


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the server exited with code {proc.returncode} before it was ready")
        try:
            r = httpx.get(f"{url}/ready", timeout=2)
            if r.status_code == 200:
                return r.json()
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"the server at {url} was not ready after {timeout:.0f} s")


@dataclass(frozen=True)
class Query:
    """One scan to post, with where it was really taken."""

    label: str
    path: Path
    east: float
    north: float
    yaw: float | None  # radians, None where unknown
    fmt: str
    preprocessed: bool


def spread(items: list, limit: int) -> list:
    """At most ``limit`` items evenly spaced over ``items`` (the whole route, not its start)."""
    if len(items) <= limit:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, limit).round()]


def raw_scan_queries(dataset: Path, run: str, limit: int) -> list[Query]:
    """The run's raw single scans (KITTI format, sensor frame, need preprocessing)."""
    from datasets.layout import read_scan_poses

    return [Query(str(p.timestamp), p.path, p.x, p.y, p.yaw, "kitti", False)
            for p in spread(read_scan_poses(dataset / run), limit)]


def submap_queries(dataset: Path, run: str, limit: int) -> list[Query]:
    """The run's accumulated 20 m submaps (benchmark form, oxford format)."""
    from datasets.layout import read_run

    return [Query(str(s.timestamp), s.path, s.easting, s.northing, s.heading, "oxford", True)
            for s in spread(read_run(dataset / run), limit)]


def run_queries(url: str, queries: list[Query], index_dir: Path) -> list[dict]:
    """Post each query; one row per query for the table."""
    import httpx

    from index.store import MapIndex

    with MapIndex.open(index_dir, expected_spec=None) as idx:
        stored = idx.records()
    pos = np.array([[r.x, r.y] for r in stored])  # x = easting, y = northing, as the scan poses
    rows = []
    with httpx.Client(base_url=url, timeout=60) as client:
        for q in queries:
            r = client.post("/localize", params={"format": q.fmt, "top_k": 25,
                                                 "preprocessed": str(q.preprocessed).lower()},
                            content=q.path.read_bytes(),
                            headers={"content-type": "application/octet-stream"})
            if r.status_code != 200:
                rows.append({"scan": q.label, "error": r.json()["error"]["code"]})
                continue
            body = r.json()
            ans = body["answer"]["position"]
            dists = [math.hypot(m["position"]["x"] - q.east, m["position"]["y"] - q.north)
                     for m in body["matches"]]
            rank = next((i + 1 for i, d in enumerate(dists) if d <= TRUE_MATCH_M), None)
            nearest = stored[int(np.argmin(np.hypot(pos[:, 0] - q.east, pos[:, 1] - q.north)))]
            rows.append({
                "scan": q.label, "true": (q.east, q.north), "answer": (ans["x"], ans["y"]),
                "error_m": math.hypot(ans["x"] - q.east, ans["y"] - q.north), "rank": rank,
                "nearest_m": math.hypot(nearest.x - q.east, nearest.y - q.north),
                "heading_deg": None if nearest.yaw is None or q.yaw is None else _angle_deg(q.yaw, nearest.yaw),
                "ms": body["timings_ms"]["total"],
            })
    return rows


def print_table(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    print(f"{'scan':>18} {'true E, N (m)':>17} {'answer E, N (m)':>17} {'error m':>8} "
          f"{'rank<=25m':>9} {'map dist m':>10} {'d-heading':>9} {'ms':>6}")
    for r in rows:
        if "error" in r:
            print(f"{r['scan']:>18} refused: {r['error']}")
            continue
        rank = "-" if r["rank"] is None else str(r["rank"])
        head = "?" if r["heading_deg"] is None else f"{r['heading_deg']:.0f} deg"
        print(f"{r['scan']:>18} {r['true'][0]:>8.1f},{r['true'][1]:>7.1f}  "
              f"{r['answer'][0]:>8.1f},{r['answer'][1]:>7.1f}  {r['error_m']:>8.1f} {rank:>9} "
              f"{r['nearest_m']:>10.1f} {head:>9} {r['ms']:>6.0f}")
    done = [r for r in rows if "error" not in r]
    if done:
        near = [r for r in done if r["nearest_m"] <= TRUE_MATCH_M]  # places the map has seen
        hits = sum(1 for r in near if r["rank"] == 1)
        print(f"\n{len(done)} queries; {len(near)} have a mapped place within {TRUE_MATCH_M:.0f} m; "
              f"of those {hits} answered within {TRUE_MATCH_M:.0f} m at rank 1, "
              f"{sum(1 for r in near if r['rank'] is not None)} within the top 25. "
              f"Median error {np.median([r['error_m'] for r in done]):.1f} m.")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path("demo"), help="work folder (default ./demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--queries", type=int, default=8,
                   help="raw scans, and then submaps, to send (default 8 of each)")
    p.add_argument("--rebuild", action="store_true", help="simulate the town again")
    args = p.parse_args(argv)

    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args.work.mkdir(parents=True, exist_ok=True)
    dataset, index_dir, query_run = prepare_demo(args.work, args.seed, args.rebuild)
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = args.work / "server.log"
    print(f"starting the server on {url} (log: {log_path}) ...", flush=True)
    proc = start_server(index_dir, port, log_path)
    try:
        ready = wait_ready(url, proc)
        print(f"ready: index {ready['index_id']}, weights {ready['weights_source']} "
              f"({ready['weights_digest'][:12]}); querying run {query_run}, not in the map", flush=True)
        print_table(run_queries(url, raw_scan_queries(dataset, query_run, args.queries), index_dir),
                    f"Raw single scans of run {query_run} (KITTI format, preprocessed by the service):")
        print_table(run_queries(url, submap_queries(dataset, query_run, args.queries), index_dir),
                    f"Accumulated 20 m submaps of run {query_run} (benchmark form, as the map is made of):")
        weights = ready["weights_source"]
        print(f"\nweights: {weights} (digest {ready['weights_digest'][:12]})")
        if str(weights).startswith("seeded-init"):
            print("(untrained, seeded network: no trained weights are packaged, so the answers are only "
                  "as good as a random rotation-invariant network makes them)")
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        print("server stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
