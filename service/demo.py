"""The demo: simulate a small town, map it from raw scans, serve it, localise another drive.

``python -m service.demo`` (or ``make demo``):

1. simulates the small town (``sim.synth``) into ``./demo/map`` with a raw HDL-64E scan every
   2 m along every run (kept for re-runs),
2. builds an index of the raw scans of every run but the last (``./demo/index``): each entry
   a single scan in its own sensor frame with its 6-DoF pose, as a vehicle records them,
3. starts ``rpr-serve`` on a free loopback port in a subprocess,
4. posts 20 raw scans spread along the last run, driven on its own route and so partly the
   other way round, exactly as the sensor gives them (KITTI ``.bin``),
5. prints, per scan, the true and answered positions, the rank of the first entry within 5 m,
   the heading difference to the nearest mapped scan, the verified status and the error of the
   verified 6-DoF pose; then R@1 within 5 m and the pose errors,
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

TRUE_MATCH_M = 5.0  # a scan-to-scan answer is right within 5 m (issue 11's revisit protocol)
SCAN_SPACING_M = 2.0  # metres between the simulated raw scans of every run
QUERY_COUNT = 20


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _angle_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(a - b), math.cos(a - b))))


def prepare_demo(work: Path, seed: int = 0, rebuild: bool = False) -> tuple[Path, Path, str]:
    """Simulate (once) and index the mapped runs' raw scans; returns (dataset, index, query run)."""
    from datasets.layout import DATASET_JSON, SCAN_DIR, read_scan_poses
    from index.build import build_index
    from model.encoder import Encoder
    from sim.synth import synthesize

    dataset = work / "map"
    marker = dataset / ".demo-scans"  # a town simulated by an older demo has no dense scans
    if rebuild or not (dataset / DATASET_JSON).is_file() or not marker.is_file():
        print(f"simulating the small town into {dataset}, a raw scan every {SCAN_SPACING_M:.0f} m "
              "(a few minutes) ...", flush=True)
        summary = synthesize(dataset, size="small", seed=seed, overwrite=True, scan_spacing=SCAN_SPACING_M,
                             progress=True)
        marker.write_text(f"scan_spacing={SCAN_SPACING_M}\n")
        print(f"  {summary['raw_scans']} raw scans in {summary['runs']} runs, {summary['seconds']} s", flush=True)
    runs = sorted({p.parent.name for p in dataset.glob("*/scan_poses.csv")})
    if len(runs) < 2:
        raise SystemExit(f"{dataset}: expected at least two runs with raw scans, found {runs}")
    query_run, map_runs = runs[-1], runs[:-1]
    index_dir = work / "index"
    encoder = Encoder.from_pretrained(weights=None)
    map_dir = work / "map_scans"  # a plain scan folder (poses.csv) over the mapped runs' scans
    if not rebuild and _index_fits(index_dir, encoder, map_runs, map_dir):
        print(f"reusing the index in {index_dir} (runs {', '.join(map_runs)}, weights {encoder.source})")
        return dataset, index_dir, query_run
    if map_dir.exists():
        shutil.rmtree(map_dir)
    map_dir.mkdir(parents=True)
    rows = ["file,run,timestamp,x,y,z,qw,qx,qy,qz"]
    for run in map_runs:  # the query run stays out of the map
        (map_dir / run).symlink_to((dataset / run / SCAN_DIR).resolve(), target_is_directory=True)
        for sp in read_scan_poses(dataset / run):
            qw, qx, qy, qz = _quaternion(sp.rotation)
            rows.append(f"{run}/{sp.path.name},{run},{sp.timestamp},{sp.x:.4f},{sp.y:.4f},{sp.z:.4f},"
                        f"{qw:.8f},{qx:.8f},{qy:.8f},{qz:.8f}")
    (map_dir / "poses.csv").write_text("\n".join(rows) + "\n")
    print(f"building the index of the {len(rows) - 1} raw scans of runs {', '.join(map_runs)} with weights "
          f"{encoder.source} ({encoder.weights_digest[:12]}) ...", flush=True)
    stats = build_index(map_dir, index_dir, encoder, progress=True)
    print(f"  {stats.get('count')} scans indexed ({stats.get('kind')}), {stats.get('total_s')} s", flush=True)
    return dataset, index_dir, query_run


def _quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    from index.records import quaternion_from_matrix

    return quaternion_from_matrix(rotation)


def _index_fits(index_dir: Path, encoder, runs: list[str], map_dir: Path) -> bool:
    """An index already built from ``map_dir`` (these runs) with this encoder's weights."""
    from index.store import MapIndex
    from model.errors import RprError

    if not (index_dir / "manifest.json").is_file():
        return False
    try:
        with MapIndex.open(index_dir, expected_spec=encoder.spec,
                           expected_weights_digest=encoder.weights_digest) as idx:
            return (sorted(idx.info().get("runs") or []) == sorted(runs)
                    and idx.manifest.get("sources") == [str(map_dir.resolve())])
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
    pose: np.ndarray  # 4x4 sensor-to-map, the ground truth
    fmt: str = "kitti"
    preprocessed: bool = False  # already in benchmark form (tests post such clouds)

    @property
    def east(self) -> float:
        return float(self.pose[0, 3])

    @property
    def north(self) -> float:
        return float(self.pose[1, 3])

    @property
    def yaw(self) -> float:
        return math.atan2(self.pose[1, 0], self.pose[0, 0])


def spread(items: list, limit: int) -> list:
    """At most ``limit`` items evenly spaced over ``items`` (the whole route, not its start)."""
    if len(items) <= limit:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, limit).round()]


def raw_scan_queries(dataset: Path, run: str, limit: int, mapped: np.ndarray | None = None) -> list[Query]:
    """The run's raw single scans (KITTI format, sensor frame, need preprocessing), spread along it.

    With ``mapped`` ((M, 2) east, north of the map's entries), the scans that pass within
    ``TRUE_MATCH_M`` of a mapped one come first (spread along the route; recall at 5 m is defined
    for them only, as in the revisit protocol), and the rest fill up to ``limit``.
    """
    from datasets.layout import read_scan_poses

    poses = read_scan_poses(dataset / run)
    if mapped is not None and len(mapped):
        near = [p for p in poses
                if np.hypot(mapped[:, 0] - p.matrix[0, 3], mapped[:, 1] - p.matrix[1, 3]).min() <= TRUE_MATCH_M]
        chosen = spread(near, limit)
        taken = {id(p) for p in chosen}
        poses = chosen + spread([p for p in poses if id(p) not in taken], limit - len(chosen))
    else:
        poses = spread(poses, limit)
    return [Query(str(p.timestamp), p.path, p.matrix) for p in poses]


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(truth) @ estimate
    angle = math.degrees(math.acos(float(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    return float(np.linalg.norm(d[:3, 3])), angle


def run_queries(url: str, queries: list[Query], index_dir: Path) -> list[dict]:
    """Post each query; one row per query for the table."""
    import httpx

    from index.store import MapIndex

    with MapIndex.open(index_dir, expected_spec=None) as idx:
        stored = idx.records()
    pos = np.array([[r.x, r.y] for r in stored])  # x = easting, y = northing, as the scan poses
    rows = []
    with httpx.Client(base_url=url, timeout=120) as client:
        for q in queries:
            r = client.post("/localize", params={"format": q.fmt, "top_k": 25,
                                                 "preprocessed": str(q.preprocessed).lower()},
                            content=q.path.read_bytes(),
                            headers={"content-type": "application/octet-stream"})
            if r.status_code != 200:
                rows.append({"scan": q.label, "error": r.json()["error"]["code"]})
                continue
            body = r.json()
            answer = body["answer"]
            ans = answer["position"]
            dists = [math.hypot(m["position"]["x"] - q.east, m["position"]["y"] - q.north)
                     for m in body["matches"]]
            rank = next((i + 1 for i, d in enumerate(dists) if d <= TRUE_MATCH_M), None)
            nearest = stored[int(np.argmin(np.hypot(pos[:, 0] - q.east, pos[:, 1] - q.north)))]
            pose_err = (_pose_error(np.asarray(answer["pose"]["matrix"]), q.pose)
                        if answer.get("pose") else None)
            rows.append({
                "scan": q.label, "true": (q.east, q.north), "answer": (ans["x"], ans["y"]),
                "error_m": math.hypot(ans["x"] - q.east, ans["y"] - q.north), "rank": rank,
                "nearest_m": math.hypot(nearest.x - q.east, nearest.y - q.north),
                "heading_deg": None if nearest.yaw is None else _angle_deg(q.yaw, nearest.yaw),
                "status": answer.get("status", "?"), "pose_error": pose_err,
                "ms": body["timings_ms"]["total"],
            })
    return rows


def print_table(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    print(f"{'scan':>17} {'true E, N (m)':>15} {'answer E, N (m)':>15} {'rank<=5m':>8} {'map m':>6} "
          f"{'d-head':>6} {'status':>9} {'pose err':>13} {'ms':>5}")
    for r in rows:
        if "error" in r:
            print(f"{r['scan']:>17} refused: {r['error']}")
            continue
        rank = "-" if r["rank"] is None else str(r["rank"])
        head = "?" if r["heading_deg"] is None else f"{r['heading_deg']:.0f}"
        err = "-" if r["pose_error"] is None else f"{r['pose_error'][0]:.2f}m {r['pose_error'][1]:.1f}d"
        print(f"{r['scan']:>17} {r['true'][0]:>7.1f},{r['true'][1]:>6.1f}  {r['answer'][0]:>7.1f},"
              f"{r['answer'][1]:>6.1f}  {rank:>8} {r['nearest_m']:>6.1f} {head:>6} {r['status']:>9} "
              f"{err:>13} {r['ms']:>5.0f}")
    done = [r for r in rows if "error" not in r]
    if not done:
        return
    near = [r for r in done if r["nearest_m"] <= TRUE_MATCH_M]  # places the map has seen
    opposite = [r for r in near if r["heading_deg"] is not None and r["heading_deg"] > 135]
    hits = sum(1 for r in near if r["rank"] == 1)
    print(f"\n{len(done)} raw scans; {len(near)} have a mapped scan within {TRUE_MATCH_M:.0f} m "
          f"({len(opposite)} of them driven the other way). R@1 ({TRUE_MATCH_M:.0f} m): {hits} of {len(near)}"
          f" ({sum(1 for r in opposite if r['rank'] == 1)} of {len(opposite)} opposite); within the top 25: "
          f"{sum(1 for r in near if r['rank'] is not None)}.")
    posed = [r["pose_error"] for r in done if r["pose_error"] is not None]
    good = sum(1 for e in posed if e[0] <= 1.0 and e[1] <= 2.0)
    print(f"verified pose within 1 m and 2 deg of the truth: {good} of {len(done)} scans "
          f"(also those whose nearest mapped scan is farther than {TRUE_MATCH_M:.0f} m: the pose is "
          f"the scan's own, not the entry's).")
    statuses = {s: sum(1 for r in done if r["status"] == s) for s in ("matched", "ambiguous", "unknown")}
    print(f"verified: {statuses}; verified pose error median "
          + (f"{np.median([e[0] for e in posed]):.2f} m, {np.median([e[1] for e in posed]):.2f} deg "
             f"over {len(posed)} answers with a pose" if posed else "- (no verified pose)")
          + f"; median latency {np.median([r['ms'] for r in done]):.0f} ms.")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path("demo"), help="work folder (default ./demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--queries", type=int, default=QUERY_COUNT,
                   help=f"raw scans to send, spread along the query run, those passing a mapped place first "
                        f"(default {QUERY_COUNT})")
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
        weights = ready.get("weights_source") or ready.get("weights_digest", "")[:12]
        print(f"ready: index {ready['index_id']}, weights {weights} "
              f"({ready['weights_digest'][:12]}); querying run {query_run}, not in the map", flush=True)
        from index.store import MapIndex

        with MapIndex.open(index_dir, expected_spec=None) as idx:
            mapped = np.array([[r.x, r.y] for r in idx.records()])
        queries = raw_scan_queries(dataset, query_run, args.queries, mapped)
        print_table(run_queries(url, queries, index_dir),
                    f"Raw single scans of run {query_run} (KITTI format, as the sensor gives them):")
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
