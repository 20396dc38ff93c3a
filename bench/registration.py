"""Benchmark of registration (package ``registration``) on the real KITTI scans of shared/data.

Prints, for the default configuration (and the fine-alignment variants):

- ms per cloud for the features (``prepare``), and ms per pair for the global and fine steps
  and the scoring, median / p90;
- success rate (rotation < 2 deg and translation < 0.5 m) and median rotation / translation
  error over KITTI pairs (frames a few metres apart in each of sequences 00-05) with the
  source unrotated, turned 180 degrees in yaw, and under a random SO(3) rotation;
- inliers and fitness of the answers, with the default axis-aligned voxel grid and the opt-in
  grid levelled to each scan's ground (``RegistrationConfig.level_min_tilt=0``) side by side;
- GICP by registration/gicp.py (the default) and by small_gicp (``fine_backend``) side by side;
- the verification scenario of issue 12: one query's features computed once, then 10 stored
  candidates (read back from their compact arrays) registered onto it, ms per query, with the
  query turned 180 degrees in yaw or by a random SO(3) rotation; and what is left of it after
  the search when the query's features are computed before (the service: beside the encoder).

Run: ``.venv/bin/python bench/registration.py [--repeats 3] [--json out.json] [--wide]``
(``--wide``: the levelled against the axis-aligned voxel grid on 60 pairs as well). On a shared
machine compare within one run; the load average at the start is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
# Run as a script, this file's folder comes first on sys.path and this module, named
# "registration" too, would shadow the package: put the project root there instead.
sys.path[:] = [str(ROOT)] + [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]

from registration import (  # noqa: E402
    RegCloud,
    RegistrationConfig,
    limit_blas_threads,
    prepare,
    register,
    support,
    verify_candidates,
)

KITTI = ROOT.parent / "shared" / "data" / "kitti-mini"
SEQS = ("00", "01", "02", "03", "04", "05")
PAIRS = ((0, 9), (0, 5), (3, 9))


def scan(seq: str, frame: int) -> np.ndarray:
    path = KITTI / "sequences" / seq / "velodyne" / f"{frame:06d}.bin"
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def velo_poses(seq: str) -> list[np.ndarray]:
    tr = np.eye(4)
    for line in (KITTI / "sequences" / seq / "calib.txt").read_text().splitlines():
        if line.startswith("Tr"):
            tr[:3] = np.array(line.split()[1:], dtype=float).reshape(3, 4)
    out = []
    for row in np.loadtxt(KITTI / "poses" / f"{seq}.txt").reshape(-1, 3, 4):
        p = np.eye(4)
        p[:3] = row
        out.append(p @ tr)
    return out


def errors(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = est[:3, :3] @ truth[:3, :3].T
    rot = float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
    return rot, float(np.linalg.norm(est[:3, 3] - truth[:3, 3]))


def stats(xs: list[float]) -> str:
    return f"{np.median(xs):7.1f} / {np.percentile(xs, 90):7.1f}"


def turn(mode: str, i: int) -> np.ndarray:
    m = np.eye(4)
    if mode == "yaw180":
        m[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    elif mode == "so3":
        m[:3, :3] = Rotation.random(random_state=100 + i).as_matrix()
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timing repeats per pair (median kept)")
    ap.add_argument("--json", type=Path, help="write the figures here too")
    ap.add_argument("--wide", action="store_true",
                    help="also the levelled vs axis-aligned grid on 60 pairs (3-9 frames apart)")
    args = ap.parse_args()
    if not KITTI.is_dir():
        raise SystemExit(f"KITTI scans not found at {KITTI}")
    limit_blas_threads(1)  # as the service and the CLIs do (index.verification)
    print(f"load average at start: {os.getloadavg()[0]:.2f} (2 cores); repeats {args.repeats}")
    results: dict = {}

    variants = {
        "GICP (default)": RegistrationConfig(),
        # the GICP this project ran before registration/gicp.py: small_gicp's own covariances
        "GICP on small_gicp": RegistrationConfig(fine_backend="small_gicp"),
        # the opt-in grid levelled to each cloud's ground, on both sides (RegistrationConfig.level_min_tilt)
        "GICP, levelled grid": RegistrationConfig(level_min_tilt=0.0),
        "PLANE_ICP": RegistrationConfig(fine_method="PLANE_ICP"),
        "global only": RegistrationConfig(fine_method="none"),
        "fast: 40 m, 500 kp, PLANE_ICP": RegistrationConfig(
            max_range=40.0,
            max_keypoints=500,
            max_matches=300,
            fine_method="PLANE_ICP",
            fine_iterations=10,
        ),
    }
    raw = {(s, f): scan(s, f) for s in SEQS for f in range(10)}
    poses = {s: velo_poses(s) for s in SEQS}

    # Features per cloud (timed on the unrotated scans; the cost does not depend on rotation).
    cfg = variants["GICP (default)"]
    feat_ms = []
    for key in sorted(raw):
        ts = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            prepare(raw[key], cfg)
            ts.append((time.perf_counter() - t) * 1e3)
        feat_ms.append(float(np.median(ts)))
    prepared = {k: prepare(v, cfg) for k, v in raw.items()}
    sizes = [sum(a.nbytes for a in c.to_compact().values()) for c in prepared.values()]
    print(
        f"\nfeatures per cloud: {stats(feat_ms)} ms (p50 / p90), "
        f"{np.median([len(c) for c in prepared.values()]):.0f} voxel points, "
        f"{np.median([len(c.keypoints) for c in prepared.values()]):.0f} keypoints, "
        f"compact form {np.median(sizes) / 1e3:.0f} KB (max {max(sizes) / 1e3:.0f} KB)"
    )
    results["features_ms"] = {
        "p50": float(np.median(feat_ms)),
        "p90": float(np.percentile(feat_ms, 90)),
    }

    header = ("| variant | rotation | pairs | success | rot err deg (p50) | trans err m (p50) | "
              "inliers p50 / mean | fitness p50 | global ms p50/p90 | fine ms p50/p90 | "
              "score ms p50/p90 | pair total ms p50/p90 |")
    print("\n" + header + "\n" + "|---" * 12 + "|")
    for name, vcfg in variants.items():
        for mode in ("none", "yaw180", "so3"):
            rec = {
                "ok": [],
                "rot": [],
                "trans": [],
                "global": [],
                "fine": [],
                "score": [],
                "total": [],
                "inliers": [],
                "fitness": [],
            }
            for i, (s, (a, b)) in enumerate((s, p) for s in SEQS for p in PAIRS):
                m = turn(mode, i)
                truth = np.linalg.inv(poses[s][b]) @ poses[s][a] @ np.linalg.inv(m)
                src = prepare(raw[(s, a)] @ m[:3, :3].T, vcfg)
                same_prep = (vcfg.max_range, vcfg.max_keypoints, vcfg.level_min_tilt) == (
                    cfg.max_range, cfg.max_keypoints, cfg.level_min_tilt)
                tgt = prepared[(s, b)] if same_prep else prepare(raw[(s, b)], vcfg)
                runs = []
                for _ in range(args.repeats):
                    tgt = RegCloud(tgt.points, tgt.normals, tgt.keypoints, tgt.features, tgt.voxel)
                    runs.append(register(src, tgt, vcfg))  # fresh target caches: a stored entry
                res = runs[-1]
                rot, trans = errors(res.transform, truth)
                rec["ok"].append(rot < 2.0 and trans < 0.5)
                rec["rot"].append(rot)
                rec["trans"].append(trans)
                rec["inliers"].append(res.inliers)
                rec["fitness"].append(res.fitness)
                for k in ("global", "fine", "score"):
                    rec[k].append(float(np.median([r.stages_ms[k] for r in runs])))
                rec["total"].append(float(np.median([r.time_ms for r in runs])))
            n = len(rec["ok"])
            print(
                f"| {name} | {mode} | {n} | {sum(rec['ok'])}/{n} | {np.median(rec['rot']):.2f} | "
                f"{np.median(rec['trans']):.3f} | {np.median(rec['inliers']):.0f} / "
                f"{np.mean(rec['inliers']):.1f} | {np.median(rec['fitness']):.3f} | "
                f"{stats(rec['global'])} | {stats(rec['fine'])} | "
                f"{stats(rec['score'])} | {stats(rec['total'])} |"
            )
            results[f"{name}/{mode}"] = {
                k: (float(np.mean(v)) if k == "ok" else float(np.median(v))) for k, v in rec.items()
            }
            results[f"{name}/{mode}"]["inliers_mean"] = float(np.mean(rec["inliers"]))

    # Issue 12's scenario: query features once + 10 stored candidates (9 from the query's own
    # sequence, one from another), the query turned 180 degrees. Wall time and process CPU time
    # (all threads) side by side: on a shared machine the CPU time is the steadier figure.
    # The early exit is opt-in (it gives up re-ranking the rest of the list): shown for its time.
    scenarios = {
        "all refined, 1 thread": (dataclasses.replace(cfg, fine_candidates=None), 1, "yaw180"),
        "top 3 refined, 1 thread": (dataclasses.replace(cfg, fine_candidates=3), 1, "yaw180"),
        "default (top 1 refined), 1 thread": (cfg, 1, "yaw180"),
        "default on small_gicp, 1 thread": (variants["GICP on small_gicp"], 1, "yaw180"),
        "default (top 1 refined), 2 threads": (cfg, 2, "yaw180"),
        # an uncalibrated map: every global estimate scored, the best supported one refined
        "support order (uncalibrated map), 2 threads": (dataclasses.replace(cfg, fine_order="support"), 2, "yaw180"),
        "default on small_gicp, 2 threads": (variants["GICP on small_gicp"], 2, "yaw180"),
        # the service computes the query's features beside the encoder: what is left after the search
        "default, query features before, 1 thread": (cfg, 1, "yaw180+prepared"),
        "default, query features before, 2 threads": (cfg, 2, "yaw180+prepared"),
        "support order, query features before, 2 threads": (
            dataclasses.replace(cfg, fine_order="support"), 2, "yaw180+prepared"),
        "default, 2 threads, SO(3) query": (cfg, 2, "so3"),
        "levelled grid, 2 threads, SO(3) query": (variants["GICP, levelled grid"], 2, "so3"),
        "early exit at 40 inliers, 1 thread": (
            dataclasses.replace(cfg, early_exit_inliers=40), 1, "yaw180"),
        "fast variant, 2 threads": (variants["fast: 40 m, 500 kp, PLANE_ICP"], 2, "yaw180"),
    }
    print("\n| verify 10 candidates | query | wall ms p50 / p90 | CPU ms p50 | query features ms | "
          "global / fine / score ms (per-candidate sums; threads overlap them) | "
          "best candidate's pose ok | its inliers p50 | target 40 ms p50 |"
          "\n|---|---|---|---|---|---|---|---|---|")
    compacts: dict = {}
    for name, (vcfg, workers, qmode) in scenarios.items():
        ckey = (vcfg.max_range, vcfg.max_keypoints, vcfg.level_min_tilt)
        if ckey not in compacts:
            compacts[ckey] = {k: prepare(v, vcfg).to_compact() for k, v in raw.items()}
        compact = compacts[ckey]
        per_query, cpu, feat_q, ok, best_inliers = [], [], [], 0, []
        sums: dict[str, list[float]] = {"global": [], "fine": [], "score": []}
        for i, s in enumerate(SEQS):
            other = SEQS[(i + 1) % len(SEQS)]
            keys = [(s, f) for f in range(1, 10)] + [(other, 0)]
            qturn, _, before = qmode.partition("+")
            m = turn(qturn, i)
            q = raw[(s, 0)] @ m[:3, :3].T
            ts, cs = [], []
            for _ in range(args.repeats):
                cands = [RegCloud.from_compact(compact[k]) for k in keys]
                if before:  # prepared outside the timer, a fresh cloud each repeat
                    q = prepare(raw[(s, 0)] @ m[:3, :3].T, vcfg)
                t, c = time.perf_counter(), time.process_time()
                res = verify_candidates(q, cands, vcfg, workers=workers)
                ts.append((time.perf_counter() - t) * 1e3)
                cs.append((time.process_time() - c) * 1e3)
            per_query.append(float(np.median(ts)))
            cpu.append(float(np.median(cs)))
            feat_q.append(0.0 if before else res[0].stages_ms["features"])
            for k in sums:
                sums[k].append(sum(r.stages_ms[k] for r in res))
            if vcfg.fine_order == "support":  # the answer an uncalibrated map gives
                best = max(range(len(res)), key=lambda j: (support(res[j].inliers, res[j].fitness), res[j].inliers))
            else:
                best = max(range(len(res)), key=lambda j: (res[j].inliers, res[j].fitness))
            bs, bf = keys[best]
            # transform: query (turned) points -> candidate frame
            truth = np.linalg.inv(poses[bs][bf]) @ poses[s][0] @ np.linalg.inv(m)
            rot, trans = errors(res[best].transform, truth)
            ok += rot < 1.0 and trans < 0.2
            best_inliers.append(res[best].inliers)
        p50 = float(np.median(per_query))
        print(f"| {name} | {qmode} | {stats(per_query)} | {np.median(cpu):.1f} | "
              f"{np.median(feat_q):.1f} | "
              f"{' / '.join(f'{np.median(v):.1f}' for v in sums.values())} | "
              f"{ok}/{len(SEQS)} | {np.median(best_inliers):.0f} | "
              f"{'met' if p50 <= 40 else 'NOT met'} |")
        results[f"verify10_ms/{name}"] = {
            "p50": p50, "p90": float(np.percentile(per_query, 90)), "cpu_p50": float(np.median(cpu)),
            "query_features_p50": float(np.median(feat_q)), "pose_ok": ok / len(SEQS),
            "best_inliers_p50": float(np.median(best_inliers)),
        }
    if args.wide:
        results["wide"] = wide_grid_table(raw, poses)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


def wide_grid_table(raw: dict, poses: dict) -> dict:
    """The voxel grid levelled to each scan's ground (``level_min_tilt=0``, opt-in) against the
    axis-aligned grid (the default) on 60 KITTI pairs 3-9 frames apart: the 18
    pairs of the main table are too few to tell the two apart at the 0.5 m success cut."""
    pairs = [(s, a, b) for s in SEQS for a in range(0, 10, 2) for b in range(a + 3, 10, 2)]
    print(f"\n| grid ({len(pairs)} pairs) | rotation | fine step | success | rot err deg p50 | "
          "trans err m p50 / mean | inliers mean | fitness p50 |\n|---|---|---|---|---|---|---|---|")
    out = {}
    for mode in ("none", "so3"):
        for fine in ("none", "GICP"):
            for name, level in (("axis-aligned (default)", None), ("levelled", 0.0)):
                vcfg = RegistrationConfig(fine_method=fine, level_min_tilt=level)
                targets = {k: prepare(v, vcfg) for k, v in raw.items()}
                err, inl, fit = [], [], []
                for i, (s, a, b) in enumerate(pairs):
                    m = turn(mode, i)
                    truth = np.linalg.inv(poses[s][b]) @ poses[s][a] @ np.linalg.inv(m)
                    t = targets[(s, b)]
                    res = register(prepare(raw[(s, a)] @ m[:3, :3].T, vcfg),
                                   RegCloud(t.points, t.normals, t.keypoints, t.features, t.voxel),
                                   vcfg)
                    err.append(errors(res.transform, truth))
                    inl.append(res.inliers)
                    fit.append(res.fitness)
                e = np.array(err)
                ok = int(((e[:, 0] < 2.0) & (e[:, 1] < 0.5)).sum())
                print(f"| {name} | {mode} | {fine} | {ok}/{len(pairs)} | {np.median(e[:, 0]):.2f} | "
                      f"{np.median(e[:, 1]):.3f} / {e[:, 1].mean():.3f} | {np.mean(inl):.1f} | "
                      f"{np.median(fit):.3f} |")
                out[f"{name}/{mode}/{fine}"] = {"ok": ok / len(pairs),
                                                "inliers_mean": float(np.mean(inl))}
    return out


if __name__ == "__main__":
    main()
