"""Verified evaluation (issue 12): descriptor top-k re-ranked by registration, on raw scans.

A map is built with ``rpr-index build`` (:func:`index.build.build_index`) from part of the
scans, queries come from the rest, and each query goes through what ``rpr-index query``
does: descriptor search for the top ``k`` (default 10), then :func:`index.verification.verify`
(registration of every candidate, re-ranking, pose, status, confidence).

The split (:func:`split_map`):

- runs sharing one world frame (a simulated town): the map is ``map_runs`` (default the first
  run) *without* its scans inside the dataset's held-out regions (``dataset.json``
  ``test_regions``); the queries are the other runs' scans, so those inside the regions, or on
  streets the map run never drove, come from places the map does not hold;
- a run alone in its frame (a KITTI sequence, a keyframe folder): the map is its first
  ``map_fraction`` in time, the queries the rest.

A query is *mapped* when a map scan lies within ``radius`` metres of it and *unmapped* when
none lies within ``unmapped_radius`` (default 25 m: a scan a few metres beyond ``radius`` still
overlaps the map and registers to a correct pose, so it is neither); an answer is right when
the candidate's scan lies within ``radius``. Queries between the two radii count in no
``matched`` / ``unknown`` figure (reported as ``n_between``). Figures per rotation of the queries (``none``, ``yaw:DEG``,
``so3``; the map stays as recorded, queries are turned about their sensor and, under SO(3),
both are prepared with ``gravity="unknown"``):

- recall@1, @k and @25 of the descriptor search, and recall@1 after re-ranking, over mapped queries;
- the verified pose's error against ground truth (the query's pose composed with the inverse
  of its rotation), median and 95th percentile in metres and degrees, over queries whose
  re-ranked top-1 is right; also for the opposite-direction ones (every map scan within
  ``radius`` faces more than 135 degrees away);
- ``matched``: precision (right / matched), recall (right and matched / mapped), the share of
  unmapped queries answered ``unknown``; F1max and the precision-recall curve over the best
  candidate's inlier count (the confidence is a monotone function of it);
- verification time per query (all ``k`` candidates, one thread), p50 and p95.
"""

from __future__ import annotations

import csv
import logging
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError
from model.rotation import RotationSetting
from registration import pose_error
from training.revisit import (
    OPPOSITE_DEG,
    Scan,
    heading_difference_deg,
    precision_recall,
    prepare_config_for,
    rotated_scan,
    rotation_of,
)

log = logging.getLogger(__name__)

DEFAULT_K = 10
DEFAULT_QUERIES = 80
DEFAULT_MAP_FRACTION = 0.5
UNMAPPED_RADIUS_M = 25.0
SEARCH_DEPTH = 25  # descriptor recall@25 is the ceiling re-ranking is measured against


def _in_regions(scan: Scan, regions: Sequence[dict]) -> bool:
    x, y = scan.position[:2]
    return any(abs(y - r["northing"]) <= r["half_width"] and abs(x - r["easting"]) <= r["half_width"]
               for r in regions)


def split_map(scans: Sequence[Scan], regions: Sequence[dict] | None = None, map_runs: Sequence[str] | None = None,
              map_fraction: float = DEFAULT_MAP_FRACTION) -> tuple[list[int], list[int]]:
    """(map scan indices, query scan indices); see the module docstring."""
    if not 0 < map_fraction < 1:
        raise DatasetError(f"map fraction must be in (0, 1), found {map_fraction}")
    map_idx, query_idx = [], []
    frames: dict[str, list[str]] = {}
    for s in scans:
        frames.setdefault(s.frame, [])
        if s.run not in frames[s.frame]:
            frames[s.frame].append(s.run)
    for frame, runs in frames.items():
        if len(runs) > 1:
            chosen = [r for r in runs if r in map_runs] if map_runs else sorted(runs)[:1]
            if not chosen:
                raise DatasetError(f"none of the map runs {list(map_runs or [])} is among {sorted(runs)}")
            for i, s in enumerate(scans):
                if s.frame != frame:
                    continue
                if s.run in chosen:
                    if not _in_regions(s, regions or []):
                        map_idx.append(i)
                else:
                    query_idx.append(i)
        else:
            mine = [i for i, s in enumerate(scans) if s.frame == frame]
            mine.sort(key=lambda i: scans[i].time)
            cut = max(1, int(round(len(mine) * map_fraction)))
            map_idx += mine[:cut]
            query_idx += mine[cut:]
    if not map_idx or not query_idx:
        raise DatasetError(f"the split left {len(map_idx)} map scans and {len(query_idx)} queries; expected both")
    return sorted(map_idx), sorted(query_idx)


def write_map_folder(scans: Sequence[Scan], folder: Path) -> Path:
    """A ``poses.csv`` map folder (the index's plain-folder layout) naming the scans in place."""
    from index.records import quaternion_from_matrix

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "poses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "x", "y", "z", "qw", "qx", "qy", "qz", "timestamp", "run"])
        for s in scans:
            w.writerow([str(Path(s.path).resolve()), *(f"{v:.6f}" for v in s.position),
                        *(f"{v:.9f}" for v in quaternion_from_matrix(s.pose[:3, :3])), int(round(s.time * 1e6)), s.run])
    return folder


def _pct(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if len(values) else None


def _errors(rows: list[dict]) -> dict:
    m = [r["pose_error_m"] for r in rows]
    d = [r["pose_error_deg"] for r in rows]
    return {"n": len(rows), "median_m": _pct(m, 50), "p95_m": _pct(m, 95), "median_deg": _pct(d, 50),
            "p95_deg": _pct(d, 95)}


def _pose_right(q: dict) -> bool:
    """The query's answered pose lies within 1 m and 5 deg of its true pose."""
    from index.calibrate import POSE_RIGHT_DEG, POSE_RIGHT_M

    return (q.get("pose_error_m") is not None and q["pose_error_m"] <= POSE_RIGHT_M
            and q["pose_error_deg"] <= POSE_RIGHT_DEG)


def _share(flags: list[bool]) -> float | None:
    """Percent of ``flags`` true, to 2 decimals (None: no flags)."""
    return round(100.0 * sum(flags) / len(flags), 2) if flags else None


def summarise(per_query: list[dict], k: int) -> dict:
    """The figures of one rotation setting from the per-query records."""
    mapped = [q for q in per_query if q["mapped"]]
    unmapped = [q for q in per_query if q["unmapped"]]
    judged = mapped + unmapped

    def rate(rows: list[dict], key: str) -> float | None:
        return _share([bool(r[key]) for r in rows])

    right_after = [q for q in per_query if q["right_after"] and q.get("pose_error_m") is not None]
    matched = [q for q in judged if q["status"] == "matched"]
    score = np.array([q["best_inliers"] + q["best_fitness"] if q["best_inliers"] is not None else np.nan
                      for q in judged])
    pr = precision_recall(-score, np.array([q["right_after"] for q in judged], bool), len(mapped))
    times = [q["verify_ms"] for q in per_query]
    from training.revisit import _thin_curve

    return {
        "n_queries": len(per_query), "n_mapped": len(mapped), "n_unmapped": len(unmapped),
        "n_between": len(per_query) - len(judged),
        "recall_at_1_before": rate(mapped, "right_before_1"),
        f"recall_at_{k}_before": rate(mapped, "right_before_k"),
        "recall_at_25_before": rate(mapped, "right_before_25"),
        "recall_at_1_after": rate(mapped, "right_after"),
        "pose_error": _errors(right_after),
        "pose_error_opposite": _errors([q for q in right_after if q["opposite"]]),
        "pose_error_matched": _errors([q for q in matched if q["right_after"] and q.get("pose_error_m") is not None]),
        "n_opposite": sum(q["opposite"] for q in mapped),
        "recall_at_1_after_opposite": rate([q for q in mapped if q["opposite"]], "right_after"),
        "matched": len(matched),
        "matched_precision": rate(matched, "right_after"),
        "matched_recall": rate(mapped, "matched_right"),
        # judged by pose (index.calibrate's POSE_RIGHT_M / POSE_RIGHT_DEG): what a robot acts on
        "matched_pose_precision": _share([_pose_right(q) for q in matched]),
        "matched_pose_recall": _share([q["status"] == "matched" and _pose_right(q) for q in mapped]),
        "unmapped_unknown": rate(unmapped, "unknown"),
        "unmapped_not_matched": rate(unmapped, "not_matched"),
        "status_counts": {s: sum(q["status"] == s for q in judged) for s in ("matched", "ambiguous", "unknown")},
        "f1max": round(pr["f1max"], 4),
        "f1_inlier_threshold": pr["threshold"] if pr["threshold"] is None else -pr["threshold"],
        "pr_curve": _thin_curve(pr["precision"], pr["recall"]),
        "verify_ms_p50": _pct(times, 50), "verify_ms_p95": _pct(times, 95),
    }


def _encode(encoder, clouds: list[np.ndarray | None]) -> np.ndarray:
    ok = [c for c in clouds if c is not None]
    out = np.zeros((len(clouds), encoder.spec.dim), np.float32)
    if ok:
        out[[i for i, c in enumerate(clouds) if c is not None]] = encoder.encode(np.stack(ok))
    return out


def _prepared(points: np.ndarray, config) -> np.ndarray | None:
    from model.errors import RprError
    from model.preprocess import prepare

    try:
        return prepare(points, config)
    except RprError:
        return None


def evaluate_verified(scans: Sequence[Scan], encoder, *, settings: Sequence[str] = ("none", "yaw:180", "so3"),
                      regions: Sequence[dict] | None = None, map_runs: Sequence[str] | None = None,
                      map_fraction: float = DEFAULT_MAP_FRACTION, k: int = DEFAULT_K, radius: float = 5.0,
                      unmapped_radius: float = UNMAPPED_RADIUS_M,
                      max_queries: int | None = DEFAULT_QUERIES, calibrate_map: bool = True,
                      calibration_queries: int = 100, seed: int = 0, work_dir: str | Path | None = None,
                      progress: bool = False, balanced_queries: int | None = None,
                      calibration_methods: Sequence[str] = ("logistic",),
                      index_dir: str | Path | None = None, more_k: int = 0,
                      judge_under: dict[str, dict] | None = None) -> dict:
    """Build a map from part of ``scans``, verify the others' top-``k``, and score (see module doc).

    Args:
        encoder: a ``model.encoder.Encoder`` (or anything :func:`index.build.build_index` takes).
        regions: held-out squares (``northing``, ``easting``, ``half_width``) left out of the map.
        max_queries: queries used, evenly spread over the query scans (None: all).
        calibrate_map: fit the map's confidence on its own revisits (``rpr-index calibrate``);
            where it has too few, the uncalibrated default stays and the report says so.
        work_dir: where the map and its index are written (default: a temporary folder).
        balanced_queries: instead of ``max_queries`` spread over all query scans, up to this
            many mapped (a map scan within ``radius``) and as many unmapped (none within
            ``unmapped_radius``) queries, each evenly spread: precision on unmapped places
            needs enough of them.
        calibration_methods: ``rpr-index calibrate`` methods (``logistic``, ``inliers``), each
            with its ``--label`` after a colon where not the default (``logistic:place``), fitted
            one after the other; every query is registered once and judged under each
            (:func:`index.verification.rescore`), so they compare on the same registrations. The
            last is the index's and the one ``settings`` reports; ``by_calibration`` has all.
        index_dir: build the map's index here and keep it; where it already holds an index
            (of the same split: a previous run's), it is reused as it is and only calibrated.
        more_k: where the top ``k`` leave a query ``unknown``, the search's candidates up to this
            rank are registered too (:func:`index.verification.verify`'s ``more_ids``; at most
            25, the search depth; 0: off).
        judge_under: more calibrations, by name, each query's registrations are judged under
            (as ``calibration_methods``' fits are; e.g. the uncalibrated default before and now).

    Returns:
        ``{"split", "calibration", "settings": {label: figures}, "queries": {label: [records]},
        "by_calibration": {method: {"calibration", "summary", "settings"}}}``.
    """
    from index import kinds
    from index.build import build_index
    from index.errors import IndexError_
    from index.store import MapIndex
    from index.verification import rescore, verify

    if more_k and not k < more_k <= SEARCH_DEPTH:
        raise ValueError(f"more_k must be 0 or in {k + 1}-{SEARCH_DEPTH}, got {more_k}")

    if len({s.frame for s in scans}) > 1:
        raise DatasetError(f"the verified evaluation takes one frame at a time, found {len({s.frame for s in scans})} "
                           "(evaluate each sequence of its own frame separately)")
    profiles = sorted({s.profile for s in scans})
    # one sensor's preprocessing for the map and its queries; mixed sensors take the default
    profile = profiles[0] if len(profiles) == 1 else None
    map_idx, query_idx = split_map(scans, regions, map_runs, map_fraction)
    if balanced_queries:
        query_idx = balanced(scans, map_idx, query_idx, balanced_queries, radius, unmapped_radius)
    elif max_queries and len(query_idx) > max_queries:
        pick = np.unique(np.round(np.linspace(0, len(query_idx) - 1, max_queries)).astype(int))
        query_idx = [query_idx[i] for i in pick]
    map_scans = [scans[i] for i in map_idx]
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp_name:
        tmp = Path(tmp_name)
        t0 = time.perf_counter()
        where = Path(index_dir) if index_dir is not None else tmp / "index"
        if (where / "manifest.json").is_file():
            with MapIndex.open(where, expected_spec=None) as mi:
                build = {"count": mi.manifest.get("count"), "kind": mi.manifest.get("kind")}
        else:
            from training.revisit_rerank import registration_config_for

            # the profile's registration range too, as rpr-index build --sensor (queries follow the manifest)
            build = build_index(write_map_folder(map_scans, where.parent / f"{where.name}.map"), where, encoder,
                                progress=progress, prepare_config=prepare_config_for(RotationSetting.parse("none"), profile),
                                registration_config=registration_config_for(profile))
        build_s = time.perf_counter() - t0
        calibration: dict = {"calibrated": False}
        fitted: dict[str, dict] = {}
        if calibrate_map:
            from index.calibrate import calibrate

            for method in calibration_methods:
                fit, _, label = method.partition(":")  # e.g. logistic:place
                try:
                    # the trials as deep as the answers go (index.calibrate.CALIBRATION_K)
                    calibration = calibrate(where, max_queries=calibration_queries, k=max(k, more_k),
                                            radius_m=radius,
                                            progress=progress, seed=seed, method=fit,
                                            unmapped_radius_m=unmapped_radius, label=label or "pose")
                except IndexError_ as e:
                    calibration = {"calibrated": False, "reason": str(e)}
                    log.warning("calibration (%s) skipped: %s", method, e)
                fitted[method] = calibration
        with MapIndex.open(where, expected_spec=None) as mi:
            cal = mi.manifest.get("calibration")
            records = mi.records()
            rec_by_id = {r.id: r for r in records}
            judged_under = {**{m: c.get("calibration") for m, c in fitted.items()}, **(judge_under or {})}
            by_path = {str(Path(s.path).resolve()): i for i, s in zip(map_idx, map_scans, strict=True)}
            scan_of_id = {r.id: by_path[r.source] for r in records}
            ids = kinds.stored_ids(mi.faiss_index)
            known = kinds.stored_vectors(mi.faiss_index)
            row_of = {int(i): r for r, i in enumerate(ids)}
            map_pos = np.array([scans[scan_of_id[int(i)]].position for i in ids])
            map_head = np.array([scans[scan_of_id[int(i)]].heading for i in ids])
            descriptors = {"known": known}
            out_settings, out_queries = {}, {}
            for text in settings:
                setting = RotationSetting.parse(text)
                config = prepare_config_for(setting, profile)
                if config.gravity not in descriptors:  # the map's descriptors under this preprocessing
                    order = [scans[scan_of_id[int(i)]] for i in ids]
                    descriptors[config.gravity] = _encode(encoder, [_prepared(s.read(), config) for s in order])
                db = descriptors[config.gravity]
                rows = []
                from tqdm import tqdm

                for qi in tqdm(query_idx, desc=f"verifying ({setting.label})", unit="query", disable=not progress,
                               dynamic_ncols=True, leave=False):
                    q = scans[qi]
                    rot = rotation_of(setting, q.key, seed)
                    points = rotated_scan(q.read(), rot)
                    undo = np.eye(4)
                    undo[:3, :3] = rot.T
                    truth = q.pose @ undo
                    dist = np.linalg.norm(map_pos - q.position, axis=1)
                    near = dist <= radius
                    mapped = bool(near.any())
                    opposite = mapped and bool((heading_difference_deg(q.heading, map_head[near]) > OPPOSITE_DEG).all())
                    cloud = _prepared(points, config)
                    if cloud is None:
                        order_ids = np.zeros(0, np.int64)
                    else:
                        sims = db @ encoder.encode(cloud[None])[0]
                        order_ids = ids[np.argsort(-sims, kind="stable")[:SEARCH_DEPTH]]
                    right = [bool(near[row_of[int(c)]]) for c in order_ids]
                    verdict = verify(mi, points, [int(c) for c in order_ids[:k]], calibration=cal,
                                     more_ids=[int(c) for c in order_ids[k:more_k]])
                    best = verdict.best  # whose pose is answered; candidates[0] is the answer's entry
                    right_after = bool(verdict.candidates) and bool(near[row_of[int(verdict.candidates[0].id)]])
                    sim_of = {int(c): float(sims[row_of[int(c)]]) for c in order_ids} if cloud is not None else {}
                    rec = {"scan": q.key, "mapped": mapped, "unmapped": bool(dist.min() > unmapped_radius),
                           "nearest_map_m": round(float(dist.min()), 2), "opposite": opposite,
                           "right_before_1": any(right[:1]), "right_before_k": any(right[:k]),
                           "right_before_25": any(right[:SEARCH_DEPTH]), "right_after": bool(right_after),
                           "status": verdict.status, "confidence": round(verdict.confidence, 6),
                           "unknown": verdict.status == "unknown", "not_matched": verdict.status != "matched",
                           "matched_right": verdict.status == "matched" and bool(right_after),
                           "best_inliers": None if best is None else best.inliers,
                           "best_fitness": None if best is None else round(best.fitness, 4),
                           "verify_ms": round(verdict.verify_ms, 2), "candidates": len(verdict.candidates)}
                    if best is not None and best.pose is not None:
                        rec["pose_error_m"], rec["pose_error_deg"] = (round(v, 4) for v in pose_error(best.pose, truth))
                    rec["evidence"] = _evidence(verdict.candidates, rec_by_id, near, row_of, sim_of)
                    rec["under"] = {}
                    for method, c in judged_under.items():
                        if c is None:
                            continue
                        again = rescore(verdict.candidates, rec_by_id, c)
                        b2 = again.best
                        ok = bool(again.candidates) and bool(near[row_of[int(again.candidates[0].id)]])
                        under = {"status": again.status, "confidence": round(again.confidence, 6),
                                 "right_after": ok, "unknown": again.status == "unknown",
                                 "not_matched": again.status != "matched",
                                 "matched_right": again.status == "matched" and ok,
                                 "best_inliers": None if b2 is None else b2.inliers,
                                 "best_fitness": None if b2 is None else round(b2.fitness, 4)}
                        if b2 is not None and b2.pose is not None:
                            under["pose_error_m"], under["pose_error_deg"] = (
                                round(v, 4) for v in pose_error(b2.pose, truth))
                        else:
                            under["pose_error_m"] = under["pose_error_deg"] = None
                        rec["under"][method] = under
                    rows.append(rec)
                out_settings[setting.label] = summarise(rows, k)
                out_queries[setting.label] = rows
                s = out_settings[setting.label]
                log.info("verified %s: R@1 %s -> %s (R@25 %s), pose %s, matched precision %s, unknown %s, %s ms p50",
                         setting.label, s["recall_at_1_before"], s["recall_at_1_after"], s["recall_at_25_before"],
                         s["pose_error"], s["matched_precision"], s["unmapped_unknown"], s["verify_ms_p50"])
    by_calibration = {}
    for method, c in {**fitted, **{n: {"calibration": c} for n, c in (judge_under or {}).items()}}.items():
        if not c.get("calibration"):
            continue
        by_calibration[method] = {
            "calibration": c["calibration"],
            "summary": {kk: v for kk, v in c.items() if kk != "calibration"},
            "settings": {label: summarise([{**q, **q["under"][method]} for q in rows], k)
                         for label, rows in out_queries.items()}}
    return {
        "by_calibration": by_calibration,
        "split": {"map_scans": len(map_idx), "query_scans": len(query_idx), "map_runs": sorted({s.run for s in map_scans}),
                  "held_out_regions": list(regions or []), "map_fraction": map_fraction},
        "k": k, "more_k": more_k, "radius_m": radius, "unmapped_radius_m": unmapped_radius, "index_build_s": round(build_s, 1), "index_build": {
            key: build.get(key) for key in ("count", "kind") if key in build},
        "calibration": calibration.get("calibration", calibration) if isinstance(calibration, dict) else calibration,
        "calibration_summary": {kk: v for kk, v in calibration.items() if kk != "calibration"},
        "settings": out_settings,
        "queries": out_queries,
    }


def balanced(scans: Sequence[Scan], map_idx: Sequence[int], query_idx: Sequence[int], n: int, radius: float,
             unmapped_radius: float) -> list[int]:
    """Up to ``n`` mapped and ``n`` unmapped queries of ``query_idx``, each kind evenly spread."""
    where = np.array([scans[i].position for i in map_idx])
    nearest = np.array([np.linalg.norm(where - scans[q].position, axis=1).min() for q in query_idx])

    def spread(xs: list[int]) -> list[int]:
        if len(xs) <= n:
            return xs
        return [xs[i] for i in np.unique(np.round(np.linspace(0, len(xs) - 1, n)).astype(int))]

    mapped = [q for q, d in zip(query_idx, nearest, strict=True) if d <= radius]
    unmapped = [q for q, d in zip(query_idx, nearest, strict=True) if d > unmapped_radius]
    return sorted(spread(mapped) + spread(unmapped))


def _xyz(record) -> tuple[float, float, float]:
    return (math.nan, math.nan, math.nan) if record is None else (record.x, record.y, record.z)


def _evidence(candidates, records_by_id: dict, near: np.ndarray, row_of: dict, sim_of: dict) -> list[dict]:
    """Per verified candidate (best first): what the confidence weighs, and whether it is right."""
    from index.confidence import FEATURES, Scored, candidate_features

    scored = [Scored(inliers=c.inliers, correspondences=c.correspondences, fitness=c.fitness, rmse=c.rmse,
                     offset_m=c.offset_m, pose=c.pose,
                     position=_xyz(records_by_id.get(c.id)))
              for c in candidates]
    feats = candidate_features(scored)
    return [{"id": int(c.id), "rank_before": c.rank_before + 1, "right": bool(near[row_of[int(c.id)]]),
             "similarity": None if sim_of.get(int(c.id)) is None else round(sim_of[int(c.id)], 4),
             "confidence": round(c.confidence, 6), "inliers": c.inliers, "correspondences": c.correspondences,
             **{name: round(float(v), 4) for name, v in zip(FEATURES, f, strict=True)}}
            for c, f in zip(candidates, feats, strict=True)]


def markdown(results: dict) -> str:
    """The verified figures of each source, one row per rotation setting."""
    lines = ["# Verified evaluation: re-ranking by registration", ""]
    for name, r in results.get("datasets", {}).items():
        sp = r["split"]
        cal = r.get("calibration") or {}
        lines += [f"## {name}", "",
                  f"Map: {sp['map_scans']} scans of {', '.join(sp['map_runs'])}"
                  + (f", {len(sp['held_out_regions'])} regions held out" if sp["held_out_regions"] else "")
                  + f"; {sp['query_scans']} queries; top-{r['k']} verified; right within {r['radius_m']:g} m, "
                  f"unmapped beyond {r.get('unmapped_radius_m', 25):g} m; "
                  f"calibrated: {bool(cal.get('calibrated'))}"
                  + _calibration_text(cal), "",
                  f"| rotation | mapped / unmapped / between | R@1 before | R@{r['k']} before | R@25 before | R@1 after | "
                  "pose err. median m / deg | p95 m / deg | opposite n, median / p95 m | matched precision | "
                  "matched recall | unmapped unknown | F1max | verify ms p50 / p95 |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for label, s in r["settings"].items():
            e, o = s["pose_error"], s["pose_error_opposite"]
            at_k = s[f"recall_at_{r['k']}_before"]
            lines.append(
                f"| {label} | {s['n_mapped']} / {s['n_unmapped']} / {s['n_between']} | {_c(s['recall_at_1_before'])} | "
                f"{_c(at_k)} | {_c(s['recall_at_25_before'])} | {_c(s['recall_at_1_after'])} | "
                f"{_c(e['median_m'], 3)} / {_c(e['median_deg'], 2)} | {_c(e['p95_m'], 3)} / {_c(e['p95_deg'], 2)} | "
                f"{o['n']}, {_c(o['median_m'], 3)} / {_c(o['p95_m'], 3)} | {_c(s['matched_precision'])} | "
                f"{_c(s['matched_recall'])} | {_c(s['unmapped_unknown'])} | {s['f1max']:.3f} | "
                f"{_c(s['verify_ms_p50'], 0)} / {_c(s['verify_ms_p95'], 0)} |")
        lines.append("")
        compared = r.get("by_calibration") or {}
        if compared:
            lines += ["The same registrations judged under each calibration (`rpr-index calibrate --method`, "
                      "after a colon its `--label`; `inliers`: a logistic of the inlier count, `logistic`: the "
                      "feature model; the figures on the map's own trials are out of fold, judged by the fit's "
                      "label). Matched precision and recall by place (the first entry within the radius) and by "
                      "pose (the answered pose within 1 m and 5 deg):", "",
                      "| calibration | threshold | on its own trials: precision / unknown | rotation | R@1 after | "
                      "R@25 before | matched | matched precision, place / pose | matched recall, place / pose | "
                      "unmapped unknown | pose err. median m / deg |",
                      "|---|---|---|---|---|---|---|---|---|---|---|"]
            for method, c in compared.items():
                own = c.get("summary") or {}
                for label, s in c["settings"].items():
                    e = s["pose_error"]
                    lines.append(
                        f"| {method} | {c['calibration'].get('threshold', float('nan')):.3f} | "
                        f"{_c(_pc(own.get('precision_matched')))} / {_c(_pc(own.get('unmapped_unknown')))} | {label} | "
                        f"{_c(s['recall_at_1_after'])} | {_c(s['recall_at_25_before'])} | {s['matched']} | "
                        f"{_c(s['matched_precision'])} / {_c(s.get('matched_pose_precision'))} | "
                        f"{_c(s['matched_recall'])} / {_c(s.get('matched_pose_recall'))} | {_c(s['unmapped_unknown'])} | "
                        f"{_c(e['median_m'], 3)} / {_c(e['median_deg'], 2)} |")
            lines.append("")
    return "\n".join(lines) + "\n"


def _calibration_text(cal: dict) -> str:
    if not cal.get("calibrated"):
        return " (uncalibrated: the shipped default model, index/default_calibration.json)"
    if cal.get("model") == "logistic":
        return (f" (threshold {cal['threshold']:.3f} on a logistic of {', '.join(cal['features'])}, "
                f"labelled by {cal.get('label', 'place')})")
    return f" (threshold {cal.get('threshold'):.3f}, {cal.get('inlier_threshold')} inliers)"


def _pc(v: float | None) -> float | None:
    return None if v is None else 100.0 * v


def _c(v, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def plot_pr(results: dict, path: str | Path) -> None:
    """Precision-recall of ``matched`` over the inlier threshold: a line per source and rotation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for name, r in results.get("datasets", {}).items():
        for label, s in r["settings"].items():
            ax.plot(s["pr_curve"]["recall"], s["pr_curve"]["precision"], label=f"{name} {label} (F1max {s['f1max']:.2f})")
    ax.set_xlabel("recall (right answers accepted / mapped queries)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=7)
    ax.set_title("verified top-1, threshold on inliers")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
