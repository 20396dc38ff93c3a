"""What refining a calibrated map's answer costs: ``verify`` with and without it, side by side.

A calibrated map answers with its most confident candidate; registration refines only the one
with the most global inliers, so ``index.verification`` registers the answer again with the fine
step where it was not that one (``MAX_ANSWER_REFINEMENTS``). This times ``verify`` on the demo's
map (``make demo`` makes it) for raw scans of its query run, the 10 entries nearest each scan as
candidates, the shipped confidence model taken as the map's calibration; each query is verified
without and with the refinement in turn, twice, and the medians compared.

    .venv/bin/python bench/answer_refinement.py --queries 20
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "demo", help="the demo's folder (default ./demo)")
    p.add_argument("--queries", type=int, default=20, help="raw scans of the query run, evenly spread")
    p.add_argument("-k", type=int, default=10, help="candidates verified per query")
    args = p.parse_args(argv)

    import index.verification as verification
    from datasets.layout import read_scan_poses
    from index.store import MapIndex
    from model.io import read_scan

    index_dir, runs = args.work / "index", sorted((args.work / "map").glob("run*/scan_poses.csv"))
    if not (index_dir / "manifest.json").is_file() or not runs:
        print(f"answer_refinement: error: no demo map in {args.work}; run `make demo` first", file=sys.stderr)
        return 2
    poses = read_scan_poses(runs[-1].parent)  # the demo's query run, not in its map
    picked = [poses[int(i)] for i in np.unique(np.linspace(0, len(poses) - 1, args.queries).round().astype(int))]
    cal = {**verification.DEFAULT_CALIBRATION, "calibrated": True, "threshold": 0.5}
    times: dict[int, list[float]] = {0: [], verification.MAX_ANSWER_REFINEMENTS: []}
    settings = list(times)
    unrefined = 0
    with MapIndex.open(index_dir, expected_spec=None) as mi:
        records = mi.records()
        where = np.array([(r.x, r.y, r.z) for r in records])
        ids = np.array([r.id for r in records])
        for sp in picked:
            points = read_scan(str(sp.path), "kitti")
            near = ids[np.argsort(np.linalg.norm(where - np.array([sp.x, sp.y, sp.z]), axis=1))[: args.k]]
            order = [int(c) for c in near[::-1]]  # the nearest last: the search's order is not the answer's
            for setting in settings * 2:
                verification.MAX_ANSWER_REFINEMENTS = setting
                t0 = time.perf_counter()
                verdict = verification.verify(mi, points, order, calibration=cal)
                times[setting].append((time.perf_counter() - t0) * 1e3)
                if setting == 0:
                    unrefined += verdict.best is not None and not verdict.best.refined and verdict.best.inliers >= 5
        verification.MAX_ANSWER_REFINEMENTS = settings[-1]
    base, now = (float(np.median(times[s])) for s in settings)
    print(f"| {len(picked)} demo scans x {args.k} candidates, calibrated | verify p50, ms | ratio |")
    print("|---|---|---|")
    print(f"| answer as registered (the answer unrefined in {unrefined // 2} of {len(picked)}) | {base:.1f} | 1.00 |")
    print(f"| answer refined | {now:.1f} | {now / base:.2f} |")
    out = ROOT / "bench" / "results" / "answer_refinement.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"queries": len(picked), "k": args.k, "unrefined": unrefined // 2,
                               "p50_ms": {"as_registered": base, "refined": now}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
