"""The demo: simulate a small town, map it from raw scans, serve it, localise another drive.

``python -m service.demo`` (or ``make demo``):

1. simulates the small town (``sim.synth``) into ``./demo/map`` with a raw HDL-64E scan every
   2 m along every run (kept for re-runs): run00 and run01 on their own routes, and run02
   retracing run00's route the other way round on the inner lane (``retrace=0``), 3.6 m
   across the street from run00 wherever run00 kept to its inner lane,
2. builds an index of the raw scans of every run but the last (``./demo/index``): each entry
   a single scan in its own sensor frame with its 6-DoF pose, as a vehicle records them,
3. starts ``rpr-serve`` on a free loopback port in a subprocess,
4. posts 20 raw scans of the last run, exactly as the sensor gives them (KITTI ``.bin``): those
   that pass within 5 m of a mapped scan, evenly spread along the route (see
   :func:`raw_scan_queries`); most see the place only from the other direction (run00 drove it
   the other way), some also the same way (where run01 drove that street in run02's direction),
5. prints, per scan, the true and answered positions, the rank of the first entry within 5 m
   after verification and in the descriptor search alone, the heading difference to the nearest
   mapped scan and whether the map has the place only the other way round ("opposite"), the
   verified status and the error of the verified 6-DoF pose; then R@1 within 5 m overall, for the
   opposite and the same-direction scans, and the pose errors,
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

from registration import pose_error

TRUE_MATCH_M = 5.0  # a scan-to-scan answer is right within 5 m (issue 11's revisit protocol)
SCAN_SPACING_M = 2.0  # metres between the simulated raw scans of every run
QUERY_COUNT = 20
DEMO_RUNS = 3
RETRACE_RUN = 0  # the last run drives run00's route the other way: opposite-direction queries all along
OPPOSITE_DEG, SAME_DEG = 135.0, 45.0  # heading differences that count as the other way / the same way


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
    # what this demo simulates: a town made by an older demo (no dense scans, or no retrace) is redone
    made = f"seed={seed} scan_spacing={SCAN_SPACING_M} runs={DEMO_RUNS} retrace={RETRACE_RUN}\n"
    marker = dataset / ".demo-scans"
    simulate = (rebuild or not (dataset / DATASET_JSON).is_file() or not marker.is_file()
                or marker.read_text() != made)
    if simulate:
        print(f"simulating the small town into {dataset}, a raw scan every {SCAN_SPACING_M:.0f} m, the last "
              f"run retracing run{RETRACE_RUN:02d} the other way (a few minutes) ...", flush=True)
        summary = synthesize(dataset, size="small", runs=DEMO_RUNS, seed=seed, overwrite=True,
                             scan_spacing=SCAN_SPACING_M, progress=True, retrace=RETRACE_RUN)
        marker.write_text(made)
        print(f"  {summary['raw_scans']} raw scans in {summary['runs']} runs, {summary['seconds']} s", flush=True)
    runs = sorted({p.parent.name for p in dataset.glob("*/scan_poses.csv")})
    if len(runs) < 2:
        raise SystemExit(f"{dataset}: expected at least two runs with raw scans, found {runs}")
    query_run, map_runs = runs[-1], runs[:-1]
    index_dir = work / "index"
    encoder = Encoder.from_pretrained(weights=None)
    map_dir = work / "map_scans"  # a plain scan folder (poses.csv) over the mapped runs' scans
    # a town simulated just now may differ from the one indexed (another seed): index it again
    if not rebuild and not simulate and _index_fits(index_dir, encoder, map_runs, map_dir):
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


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 300.0) -> dict:
    """Poll /ready until 200; the server warms its encoder first (minutes on a loaded 2-core machine)."""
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
    ``TRUE_MATCH_M`` of a mapped one come first (spread evenly along the route by :func:`spread`,
    whatever their heading or how hard they are; recall at 5 m is defined for them only, as in
    the revisit protocol), and the rest fill up to ``limit``.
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


def direction(query_yaw: float, yaws: list[float | None]) -> str:
    """How the map saw a place, from the headings of its entries within ``TRUE_MATCH_M``:
    "same" (one within ``SAME_DEG`` of the query's), "opposite" (all beyond ``OPPOSITE_DEG``: the
    place only the other way round), "cross" (otherwise), "?" (no heading), "-" (no entry)."""
    known = [_angle_deg(query_yaw, y) for y in yaws if y is not None]
    if not yaws:
        return "-"
    if not known:
        return "?"
    if min(known) <= SAME_DEG:
        return "same"
    return "opposite" if min(known) > OPPOSITE_DEG else "cross"


def run_queries(url: str, queries: list[Query], index_dir: Path) -> list[dict]:
    """Post each query (verified, as a client would); one row per query for the table.

    ``rank`` is the first entry within ``TRUE_MATCH_M`` in the answer's order (re-ranked by
    registration), ``desc_rank`` the same in the descriptor search's order (by descriptor
    distance over the returned candidates): the two tell a search miss from a registration one.
    """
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
            by_descriptor = sorted(range(len(dists)), key=lambda i: body["matches"][i]["distance"])
            desc_rank = next((n + 1 for n, i in enumerate(by_descriptor) if dists[i] <= TRUE_MATCH_M), None)
            gaps = np.hypot(pos[:, 0] - q.east, pos[:, 1] - q.north)
            nearest = stored[int(np.argmin(gaps))]
            pose_err = (pose_error(np.asarray(answer["pose"]["matrix"]), q.pose)
                        if answer.get("pose") else None)
            rows.append({
                "scan": q.label, "true": (q.east, q.north), "answer": (ans["x"], ans["y"]),
                "error_m": math.hypot(ans["x"] - q.east, ans["y"] - q.north), "rank": rank,
                "desc_rank": desc_rank, "candidates": len(dists),
                "nearest_m": math.hypot(nearest.x - q.east, nearest.y - q.north),
                "heading_deg": None if nearest.yaw is None else _angle_deg(q.yaw, nearest.yaw),
                "direction": direction(q.yaw, [stored[int(i)].yaw for i in np.flatnonzero(gaps <= TRUE_MATCH_M)]),
                "status": answer.get("status", "?"), "pose_error": pose_err,
                "ms": body["timings_ms"]["total"],
            })
    return rows


def _recall(rows: list[dict], key: str = "rank") -> str:
    hits = sum(1 for r in rows if r[key] == 1)
    return f"{hits} of {len(rows)}"


def print_table(rows: list[dict], title: str) -> None:
    """The per-scan table, then R@1 within ``TRUE_MATCH_M`` overall and by direction, and the
    pose errors; where a scan misses rank 1, whether the search or the registration lost it."""
    print(f"\n{title}")
    print(f"{'scan':>17} {'true E, N (m)':>15} {'answer E, N (m)':>15} {'rank<=5m':>8} {'desc':>4} {'map m':>6} "
          f"{'d-head':>6} {'map saw it':>10} {'status':>9} {'pose err':>13} {'ms':>5}")
    for r in rows:
        if "error" in r:
            print(f"{r['scan']:>17} refused: {r['error']}")
            continue
        rank = "-" if r["rank"] is None else str(r["rank"])
        desc = "-" if r["desc_rank"] is None else str(r["desc_rank"])
        head = "?" if r["heading_deg"] is None else f"{r['heading_deg']:.0f}"
        err = "-" if r["pose_error"] is None else f"{r['pose_error'][0]:.2f}m {r['pose_error'][1]:.1f}d"
        print(f"{r['scan']:>17} {r['true'][0]:>7.1f},{r['true'][1]:>6.1f}  {r['answer'][0]:>7.1f},"
              f"{r['answer'][1]:>6.1f}  {rank:>8} {desc:>4} {r['nearest_m']:>6.1f} {head:>6} {r['direction']:>10} "
              f"{r['status']:>9} {err:>13} {r['ms']:>5.0f}")
    print(f"(rank<=5m: the first answer within {TRUE_MATCH_M:.0f} m after verification re-ranked the candidates; "
          f"desc: the same by descriptor distance alone; map m, d-head: distance and heading difference to the "
          f"nearest mapped scan; map saw it: the headings of all mapped scans within {TRUE_MATCH_M:.0f} m, "
          f"'opposite' = only driven the other way, 'same' = one within {SAME_DEG:.0f} deg)")
    done = [r for r in rows if "error" not in r]
    if not done:
        return
    near = [r for r in done if r["nearest_m"] <= TRUE_MATCH_M]  # places the map has seen
    opposite = [r for r in near if r["direction"] == "opposite"]
    same = [r for r in near if r["direction"] == "same"]
    print(f"\n{len(done)} raw scans; {len(near)} have a mapped scan within {TRUE_MATCH_M:.0f} m: {len(opposite)} "
          f"of them mapped only the other way round, {len(same)} also the same way, "
          f"{len(near) - len(opposite) - len(same)} otherwise.")
    print(f"R@1 ({TRUE_MATCH_M:.0f} m), verified answer: {_recall(near)} overall, {_recall(opposite)} opposite, "
          f"{_recall(same)} same direction; within the top {max((r['candidates'] for r in near), default=0)}: "
          f"{sum(1 for r in near if r['rank'] is not None)} of {len(near)}.")
    print(f"R@1 ({TRUE_MATCH_M:.0f} m), descriptor search alone: {_recall(near, 'desc_rank')} overall, "
          f"{_recall(opposite, 'desc_rank')} opposite, {_recall(same, 'desc_rank')} same direction.")
    missed = [r for r in near if r["rank"] != 1]
    if missed:
        lost = sum(1 for r in missed if r["desc_rank"] == 1)  # the search had it first, registration moved it
        found = sum(1 for r in missed if r["desc_rank"] is not None and r["desc_rank"] > 1)
        # the answer's entry just past the radius (across the street and a few metres along) with the
        # scan's verified pose right: the place is found, the entry is not the nearest one
        beside = sum(1 for r in missed if r["error_m"] <= 2 * TRUE_MATCH_M and r["pose_error"] is not None
                     and r["pose_error"][0] <= 1.0 and r["pose_error"][1] <= 2.0)
        print(f"of the {len(missed)} not at rank 1: {lost} were first by descriptor (verification re-ranked "
              f"them away), {found} were lower in the descriptor ranking, "
              f"{len(missed) - lost - found} not among the candidates at all; {beside} of the {len(missed)} "
              f"answered with an entry within {2 * TRUE_MATCH_M:.0f} m and a verified pose within 1 m and 2 deg.")
    posed = [r["pose_error"] for r in done if r["pose_error"] is not None]

    def good(rs: list[dict]) -> int:
        return sum(1 for r in rs if r["pose_error"] is not None and r["pose_error"][0] <= 1.0
                   and r["pose_error"][1] <= 2.0)

    print(f"verified pose within 1 m and 2 deg of the truth: {good(done)} of {len(done)} scans, {good(opposite)} "
          f"of the {len(opposite)} opposite (the pose is the scan's own, not the entry's: right also where the "
          f"answer's entry is farther than {TRUE_MATCH_M:.0f} m).")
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
              f"({ready['weights_digest'][:12]}); querying run {query_run}, not in the map: it drives "
              f"run{RETRACE_RUN:02d}'s route the other way round", flush=True)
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
