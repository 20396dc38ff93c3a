"""``rpr-index calibrate``: fit verification confidence on the map's own revisits.

Each sampled entry becomes a query (its stored descriptor and its stored registration cloud,
so nothing is re-encoded); it may not find itself: with several runs its whole run is left
out, with one run the entries within ``gap`` positions of it along the run are. Its verified
best answer is correct when within ``radius_m`` of where the entry was taken; queries with no
entry of the map within that radius are the map's own "unmapped" places, whose every answer is
wrong. A logistic of the inlier count is fitted to correctness, and the threshold is the
confidence above which answers were at least ``target_precision`` precise. Both go into the
manifest's ``calibration``, which the service and ``rpr-index query`` read.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from index import kinds
from index.errors import IndexError_
from index.lock import writer_lock
from index.manifest import MANIFEST_FILE
from index.store import MapIndex
from index.verification import confidence_of, fit_logistic, threshold_for_precision
from registration import RegCloud, RegistrationConfig, verify_candidates

log = logging.getLogger(__name__)


def calibrate(index_dir: str | Path, *, target_precision: float = 0.99, radius_m: float = 5.0,
              k: int = 10, max_queries: int = 200, gap: int = 50, seed: int = 0,
              progress: bool = True) -> dict:
    """Calibrate an index in place (its manifest's ``calibration``); returns the summary.

    Raises:
        IndexError_: the index stores no clouds, or too few revisits to fit anything.
    """
    if not 0 < target_precision <= 1:
        raise IndexError_(f"target precision must be in (0, 1], got {target_precision}")
    index_dir = Path(index_dir)
    with writer_lock(index_dir, "calibrate"):
        mi = MapIndex.open(index_dir, expected_spec=None, mmap=False)
        try:
            summary = _calibrate(mi, target_precision, radius_m, k, max_queries, gap, seed, progress)
        finally:
            mi.close()
        manifest = json.loads((index_dir / MANIFEST_FILE).read_text())
        manifest["calibration"] = summary["calibration"]
        tmp = index_dir / f".{MANIFEST_FILE}.tmp"
        tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, index_dir / MANIFEST_FILE)
    return summary


def revisit_trials(mi: MapIndex, *, radius_m: float = 5.0, k: int = 10, max_queries: int = 200, gap: int = 50,
                   seed: int = 0, progress: bool = True, desc: str = "calibrating") -> dict:
    """The map's own revisits as queries, answered by descriptor search and by verification.

    Shared by ``calibrate`` (which fits the confidence on them) and ``index.report`` (which
    reports recall and precision). Returns parallel lists, one item per query that had a
    candidate: ``query`` (id), ``top1``/``top1_score`` (the best allowed descriptor match),
    ``top1_correct``, ``answer`` (best after verification), ``inliers``, ``fitness``,
    ``correct`` (verified answer within ``radius_m``), ``mapped`` (the map holds the place).
    """
    if not mi.has_clouds:
        raise IndexError_(f"{mi.index_dir}: stores no registration clouds (built before verification "
                          "existed); rebuild it with rpr-index build to calibrate it")
    records = mi.records()
    ids = kinds.stored_ids(mi.faiss_index)
    vectors = kinds.stored_vectors(mi.faiss_index)
    row_of = {int(i): r for r, i in enumerate(ids)}
    by_id = {r.id: r for r in records}
    runs = sorted({r.run for r in records})
    order = {r.id: n for n, r in enumerate(sorted(records, key=lambda r: (r.run, r.timestamp, r.id)))}

    def allowed(q, c) -> bool:
        if len(runs) > 1:
            return c.run != q.run
        return abs(order[c.id] - order[q.id]) > gap

    rng = np.random.default_rng(seed)
    pool = [r for r in records if mi.cloud(r.id) is not None]
    sample = [pool[i] for i in sorted(rng.choice(len(pool), size=min(max_queries, len(pool)), replace=False))]
    positions = np.array([(r.x, r.y, r.z) for r in records])
    cfg = RegistrationConfig()
    out: dict[str, list] = {name: [] for name in ("query", "top1", "top1_score", "top1_correct", "answer",
                                                  "inliers", "fitness", "correct", "mapped")}

    from tqdm import tqdm

    for q in tqdm(sample, desc=desc, unit="query", disable=not progress, dynamic_ncols=True):
        found_scores, found = mi.search(vectors[row_of[q.id]][None, :], min(len(records), k + 4 * gap + 1))
        ranked = [(int(c), float(sc)) for c, sc in zip(found[0], found_scores[0], strict=True)
                  if c >= 0 and allowed(q, by_id[int(c)])]
        cands = [c for c, _ in ranked][:k]
        near = np.linalg.norm(positions - (q.x, q.y, q.z), axis=1) <= radius_m
        has_place = any(allowed(q, records[i]) for i in np.nonzero(near)[0])
        stored = [(c, s) for c, s in ((c, mi.cloud(c)) for c in cands) if s is not None]
        own = mi.cloud(q.id)
        if not stored or own is None:  # an entry too sparse to register has no cloud to try
            continue
        query = RegCloud.from_compact(own.arrays)
        results = verify_candidates(query, [RegCloud.from_compact(s.arrays) for _, s in stored], cfg)
        best = max(range(len(results)), key=lambda i: (results[i].inliers, results[i].fitness, -i))
        answer = by_id[stored[best][0]]
        top = by_id[ranked[0][0]]
        out["query"].append(q.id)
        out["top1"].append(top.id)
        out["top1_score"].append(ranked[0][1])
        out["top1_correct"].append(math.dist((top.x, top.y, top.z), (q.x, q.y, q.z)) <= radius_m)
        out["answer"].append(answer.id)
        out["inliers"].append(results[best].inliers)
        out["fitness"].append(results[best].fitness)
        out["correct"].append(math.dist((answer.x, answer.y, answer.z), (q.x, q.y, q.z)) <= radius_m)
        out["mapped"].append(has_place)
    return out


def _calibrate(mi: MapIndex, target: float, radius_m: float, k: int, max_queries: int, gap: int,
               seed: int, progress: bool) -> dict:
    trials = revisit_trials(mi, radius_m=radius_m, k=k, max_queries=max_queries, gap=gap, seed=seed,
                            progress=progress)
    scores, correct, mapped = trials["inliers"], trials["correct"], trials["mapped"]
    if len(scores) < 10 or not any(correct) or all(correct):
        raise IndexError_(f"{mi.index_dir}: {len(scores)} calibration queries, {sum(correct)} of them answered "
                          "right; need at least 10 with both right and wrong answers (a map with revisits)")
    s, c = np.array(scores, float), np.array(correct, bool)
    slope, intercept = fit_logistic(s, c)
    cut = threshold_for_precision(s, c, target)
    calibration = {"a": slope, "b": intercept, "feature": "inliers", "calibrated": True, "target_precision": target,
                   "radius_m": radius_m, "samples": len(s), "k": k}
    if cut is None:  # no cut reaches the target: only perfect-looking answers pass
        cut = float(s.max()) + 1
    calibration["threshold"] = confidence_of(int(math.ceil(cut)), 0.0, calibration)
    calibration["inlier_threshold"] = cut
    passed = s >= cut
    unmapped = ~np.array(mapped, bool)
    summary = {
        "calibration": calibration,
        "queries": len(s), "correct_at_1": int(c.sum()),
        "precision_matched": round(float(c[passed].mean()), 4) if passed.any() else None,
        "recall_matched": round(float(passed[c].mean()), 4) if c.any() else None,
        "unmapped_queries": int(unmapped.sum()),
        "unmapped_unknown": round(float((~passed[unmapped]).mean()), 4) if unmapped.any() else None,
    }
    log.info("calibration: %s", summary)
    return summary
