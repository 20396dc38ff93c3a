"""What an opposite-direction revisit has to go on: the scans that saw what the query sees.

A query whose every revisit within ``--radius`` m faces more than 135 deg away (the revisit
protocol's *opposite* queries) shares little with those revisits when its sensor looks one
way only: a Livox-like 70-degree cone facing back along a street sees what the mapping run saw
tens of metres earlier, from the other end. This measures, for each such query, an oracle's
best case: the candidates of its own pool whose view overlaps its view most (world-frame voxels,
``--voxel`` m, of both scans within ``--range`` m of their sensors; overlap = shared voxels over
the query's). For those, it reports

- how far the overlapping scans are from the query (the protocol counts a hit within the radius,
  and the service answers the map entry nearest the verified pose);
- their rank in the RPR-Net descriptor's order among the pool (the service verifies the top 10,
  a Livox map the top 25);
- whether registering the query onto the best ``--top`` of them (the service's settings for the
  profile) gives its pose within 1 m and 5 deg of the truth: what a perfect retrieval would win;
- with ``--accumulate M``, whether registering it onto the nearest true match accumulated with
  every scan of that match's run within M m of it (in the match's frame, from the unthinned
  run) does: what a map of accumulated entries would offer the same registration.

    rpr-data synth --size small --seed 12 --sensor hdl64e,vlp16,os1-128,livox --scan-spacing 2 \\
        --out /tmp/revisit/small12
    .venv/bin/python bench/opposite_views.py --data /tmp/revisit/small12 --profile livox
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.rotation import RotationSetting  # noqa: E402
from registration import pose_error  # noqa: E402
from training import revisit, revisit_rerank  # noqa: E402

SEARCH_DEPTH = 100  # descriptor ranks looked at; deeper counts as "> 100"


def world_voxels(scan, voxel: float, max_range: float) -> set[tuple[int, int, int]]:
    """The world-frame voxels the scan's returns within ``max_range`` m of its sensor occupy."""
    p = scan.read()[:, :3]
    p = p[np.linalg.norm(p, axis=1) <= max_range]
    world = p @ scan.pose[:3, :3].T + scan.pose[:3, 3]
    return set(map(tuple, np.floor(world / voxel).astype(np.int64)))


def accumulated(match, scans, metres: float) -> np.ndarray:
    """The points of every scan of ``match``'s run within ``metres`` of it, in its sensor frame."""
    to_match = np.linalg.inv(match.pose)
    parts = []
    for s in scans:
        if s.run == match.run and np.linalg.norm(s.position - match.position) <= metres:
            t = to_match @ s.pose
            parts.append(s.read()[:, :3] @ t[:3, :3].T + t[:3, 3])
    return np.concatenate(parts)


def descriptor_ranks(scans, data, queries) -> list[dict[int, int]]:
    """For each query, ``{scan index: rank}`` of its pool's best SEARCH_DEPTH by the shipped
    RPR-Net descriptor (unrotated, each profile's own preprocessing)."""
    from training.evaluate_cli import build_method

    clouds, _ = revisit.prepare_all(scans, RotationSetting.parse("none"))
    method = build_method("rprnet", None)
    desc, valid = revisit.embed_prepared(method, clouds)
    # every scan's search (the function takes scan i's descriptor for list entry i), the queries' kept
    found, _ = revisit.search_candidates(method, desc, valid, data.candidates, k=SEARCH_DEPTH)
    return [{int(c): r for r, c in enumerate(found[i])} for i in queries]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a revisit source (rpr-data synth output, a KITTI sequence, ...)")
    p.add_argument("--profile", action="append", help="only this sensor profile (repeatable; default: all)")
    p.add_argument("--radius", type=float, default=10.0, help="revisit radius, m (default 10)")
    p.add_argument("--max-scans", type=int, default=None, help="thin each run to this many scans")
    p.add_argument("--voxel", type=float, default=1.0, help="overlap voxel, m (default 1)")
    p.add_argument("--range", type=float, default=60.0, help="returns counted within this range, m")
    p.add_argument("--top", type=int, default=3, help="overlapping scans registered per query")
    p.add_argument("--accumulate", type=float, default=0.0,
                   help="also register onto the nearest true match accumulated over this many metres of its run")
    args = p.parse_args(argv)

    from registration import limit_blas_threads, prepare, verify_candidates

    everything = revisit.load_scans(args.data)
    if args.profile:
        everything = [s for s in everything if s.profile in args.profile]
    scans = revisit.thin(everything, args.max_scans)
    data = revisit.revisit_data(Path(args.data).name, scans, radii=[args.radius])
    truth = data.truths[args.radius]
    queries = [int(i) for i in np.flatnonzero(truth.opposite)]
    if not queries:
        print(f"no opposite-direction revisits within {args.radius:g} m")
        return 0
    ranks = descriptor_ranks(scans, data, queries)
    limit_blas_threads(1)
    voxels: dict[int, set] = {}
    clouds: dict[int, object] = {}

    def vox(i: int) -> set:
        if i not in voxels:
            voxels[i] = world_voxels(scans[i], args.voxel, args.range)
        return voxels[i]

    def reg_cloud(i: int, cfg):
        if i not in clouds:
            clouds[i] = prepare(scans[i].read(), cfg)
        return clouds[i]

    per_profile: dict[str, list[dict]] = {}
    for n, (i, rank) in enumerate(zip(queries, ranks, strict=True)):
        q = vox(i)
        pool = data.candidates[i]
        overlap = np.array([len(q & vox(int(c))) / max(1, len(q)) for c in pool])
        best = pool[np.argsort(-overlap, kind="stable")[:args.top]]
        true_overlap = max(len(q & vox(int(c))) / max(1, len(q)) for c in truth.true[i])
        cfg = revisit_rerank.uncalibrated_config_for(scans[i].profile)
        results = verify_candidates(reg_cloud(i, cfg), [reg_cloud(int(c), cfg) for c in best], cfg)
        errors = [pose_error(scans[int(c)].pose @ r.transform, scans[i].pose)
                  for c, r in zip(best, results, strict=True)]
        row = {}
        if args.accumulate > 0:
            match = min(truth.true[i], key=lambda c: float(np.linalg.norm(scans[c].position - scans[i].position)))
            result = verify_candidates(reg_cloud(i, cfg), [prepare(accumulated(scans[match], everything,
                                                                                args.accumulate), cfg)], cfg)[0]
            m, d = pose_error(scans[match].pose @ result.transform, scans[i].pose)
            row["accumulated"] = m <= revisit_rerank.LOCALISED_M and d <= revisit_rerank.LOCALISED_DEG
        per_profile.setdefault(scans[i].profile, []).append({**row,
            "overlap": float(overlap.max()), "true_overlap": true_overlap,
            "distance": float(np.linalg.norm(scans[int(best[0])].position - scans[i].position)),
            "rank": min(rank.get(int(c), SEARCH_DEPTH) for c in best),
            "localised": any(m <= revisit_rerank.LOCALISED_M and d <= revisit_rerank.LOCALISED_DEG
                             for m, d in errors)})
        print(f"\r{n + 1}/{len(queries)} queries", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)

    print(f"# Opposite-direction revisits within {args.radius:g} m: {data.name}\n")
    print(f"best {args.top} overlapping scans of each query's pool; voxels {args.voxel:g} m, returns "
          f"within {args.range:g} m\n")
    print("| profile | queries | overlap with a true match (median) | best overlap (median) | its distance, m "
          "(median) | best descriptor rank (median) | in descriptor top 25 | registration localises |"
          + (f" onto the true match accumulated over {args.accumulate:g} m |" if args.accumulate > 0 else ""))
    print("|---|---|---|---|---|---|---|---|" + ("---|" if args.accumulate > 0 else ""))
    for profile, rows in sorted(per_profile.items()):
        def med(key: str, rows=rows) -> float:
            return float(np.median([r[key] for r in rows]))

        rank = med("rank")
        print(f"| {profile} | {len(rows)} | {med('true_overlap'):.2f} | {med('overlap'):.2f} | {med('distance'):.1f} "
              f"| {'> 100' if rank >= SEARCH_DEPTH else f'{rank:.0f}'} "
              f"| {100 * np.mean([r['rank'] < 25 for r in rows]):.1f}% "
              f"| {100 * np.mean([r['localised'] for r in rows]):.1f}% |"
              + (f" {100 * np.mean([r['accumulated'] for r in rows]):.1f}% |" if args.accumulate > 0 else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
