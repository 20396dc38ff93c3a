"""``rpr-index calibrate``: fit verification confidence on the map's own revisits.

Each sampled entry becomes a query (its stored registration cloud and descriptor, so nothing
is re-encoded), tried twice (:func:`place_trials`):

- as a *revisit*: it may not find itself; with several runs its whole run is left out, with
  one run the entries within ``gap`` positions of it along the run are. Its candidates are
  right when within ``radius_m`` of where the entry was taken;
- as an *unmapped place*: every entry within ``unmapped_radius_m`` (25 m) of it is left out
  too, so every answer is wrong. A map's own revisits rarely hold enough places it lacks;
  these trials give the calibration the wrong answers a deployed map will be asked about.

A logistic model over a few registration features (:mod:`index.confidence`: inliers, inlier
ratio, fitness, RMSE, the runner-up at another place, pose agreement, registered offset) is
fitted to which candidates are right, and the threshold is the lowest confidence at which the
trials' answers were at least ``target_precision`` precise, measured out of fold, and never
below :data:`CONFIDENCE_FLOOR`; an answer on fewer than :data:`MIN_MATCHED_INLIERS` inliers is
never ``matched``. A candidate is right (``label``, :func:`labelled`) where the
query's pose through it lies within 1 m and 5 deg of the query's true pose (``pose``, default),
or where its entry lies within ``radius_m`` of the query (``place``, the fit before poses were
judged; maps whose entries have no orientation or no metric clouds fall back to it). Both go
into the manifest's ``calibration``, which the service and ``rpr-index query`` read.
``method="inliers"`` keeps the earlier fit (a logistic of the inlier count on the revisit
trials alone), and manifests calibrated that way still load and mean what they meant.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np

from index import kinds
from index.calibration_state import CALIBRATION_KEY, stamped
from index.confidence import FEATURES, Scored, candidate_features, fit_logistic_model, out_of_fold
from index.errors import IndexError_
from index.lock import writer_lock
from index.manifest import MANIFEST_FILE
from index.store import MapIndex
from index.verification import (
    DEFAULT_VERIFY_MORE_K,
    confidence_of,
    fit_logistic,
    record_pose,
    threshold_for_precision,
)
from registration import RegCloud, pose_error, verify_candidates

log = logging.getLogger(__name__)

UNMAPPED_RADIUS_M = 25.0  # a query with no entry this close is from a place the map lacks
POSE_RIGHT_M, POSE_RIGHT_DEG = 1.0, 5.0  # a trial's registered pose this close to the truth is right
METHODS = ("logistic", "inliers")
LABELS = ("pose", "place")


# Candidates a calibration trial registers: as deep as the service goes for a scan it is unsure
# of (verify_more_k), so that the threshold holds for the best of that many wrong candidates.
# Measured: calibrated on 10 but answering from up to 25, seed 21's town answered 3 of 600
# unmapped queries `matched` (CHANGELOG).
CALIBRATION_K = max(10, DEFAULT_VERIFY_MORE_K)

# The lowest threshold a map's own fit may set: the model's probability that its answer is right.
# A map's trials are few, and a place it confuses may be missing from them: fitted by pose on
# seed 32's town, the out-of-fold cut fell to 0.58 and 5 of its 167 `matched` answers to
# queries were wrong, at confidences 0.60-0.77, where right answers had 0.93-1.00 (CHANGELOG).
CONFIDENCE_FLOOR = 0.9

# Fewest feature matches under a `matched` answer of a map's own fit, whatever its confidence: on
# the grid towns of seeds 31 and 32, every wrong `matched` answer of a fit by pose registered an
# unmapped query onto another crossing turned 90 or 180 deg, with 4-12 inliers and a fitness
# (0.4-0.6) the model trusts (confidence up to 0.99). 15 is the bar the uncalibrated default
# used before its model (LEGACY_DEFAULT_CALIBRATION), not a value fitted to those answers.
MIN_MATCHED_INLIERS = 15


def calibrate(index_dir: str | Path, *, target_precision: float = 0.99, radius_m: float = 5.0,
              k: int = CALIBRATION_K, max_queries: int = 200, gap: int = 50, seed: int = 0,
              progress: bool = True, method: str = "logistic",
              unmapped_radius_m: float = UNMAPPED_RADIUS_M, label: str = "pose") -> dict:
    """Calibrate an index in place (its manifest's ``calibration``); returns the summary.

    Args:
        k: candidates each trial registers (default :data:`CALIBRATION_K`, the service's
            ``verify_more_k``: set it to the deepest the answers will go).
        method: ``logistic`` (the feature model, default) or ``inliers`` (the earlier
            one-feature fit, kept for comparison).
        unmapped_radius_m: the held-out-place trials leave out every entry this close.
        label: what makes a trial's candidate right (:func:`labelled`; ``logistic`` only):
            ``pose`` (default) or ``place``. ``pose`` falls back to ``place``, and the summary
            says why, where the map's entries give no poses to judge.

    Raises:
        IndexError_: the index stores no clouds, or too few revisits to fit anything.
    """
    if not 0 < target_precision <= 1:
        raise IndexError_(f"target precision must be in (0, 1], got {target_precision}")
    if method not in METHODS:
        raise IndexError_(f"calibration method must be one of {', '.join(METHODS)}, got {method!r}")
    if label not in LABELS:
        raise IndexError_(f"calibration label must be one of {', '.join(LABELS)}, got {label!r}")
    if not 0 < radius_m < unmapped_radius_m:
        raise IndexError_(f"need 0 < radius ({radius_m}) < unmapped radius ({unmapped_radius_m})")
    index_dir = Path(index_dir)
    with writer_lock(index_dir, "calibrate"):
        mi = MapIndex.open(index_dir, expected_spec=None, mmap=False)
        try:
            summary = _calibrate(mi, target_precision, radius_m, k, max_queries, gap, seed, progress,
                                 method=method, unmapped_radius_m=unmapped_radius_m, label=label)
        finally:
            mi.close()
        manifest = json.loads((index_dir / MANIFEST_FILE).read_text())
        summary["calibration"] = stamped(summary["calibration"], manifest)
        manifest[CALIBRATION_KEY] = summary["calibration"]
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
    cfg = mi.registration_config  # the entries' own settings (their clouds are already prepared)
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




def place_trials(mi: MapIndex, *, radius_m: float = 5.0, unmapped_radius_m: float = UNMAPPED_RADIUS_M, k: int = 10,
                 max_queries: int = 200, gap: int = 50, seed: int = 0, progress: bool = True,
                 desc: str = "calibrating", query_cloud=None) -> list[dict]:
    """Two trials per sampled entry, each its candidates' features and whether each is right.

    - ``revisit``: the entry searched among the entries it may find (other runs; with one run,
      those more than ``gap`` positions away along it), as :func:`revisit_trials`;
    - ``held_out``: the same entry searched in the map *without its place*: every entry within
      ``unmapped_radius_m`` of it is left out, so every answer is wrong. These are the
      "unmapped" queries a deployed map gets, made from the map itself.

    ``query_cloud``: where given, ``query_cloud(record) -> (RegCloud, turn) | None`` is the
    sampled entry's registration cloud as a query and the 4x4 rotation its points were turned by
    (None: the entry is not tried), e.g. its raw scan under a random rotation
    (``training.default_calibration``); default: the entry's stored cloud, unturned.

    Returns one dict per trial: ``query`` (id), ``kind``, ``features`` (n, len(FEATURES)),
    ``right`` (n,) candidate within ``radius_m``, ``pose_right`` (n,) the query's pose through
    the candidate within 1 m and 5 deg of its true pose, ``posed`` (the query has a true pose and
    a candidate gave one: ``pose_right`` means something), ``inliers``, ``fitness`` (n,), ``mapped``.
    """
    if not mi.has_clouds:
        raise IndexError_(f"{mi.index_dir}: stores no registration clouds (built before verification "
                          "existed); rebuild it with rpr-index build to calibrate it")
    records = mi.records()
    ids = kinds.stored_ids(mi.faiss_index)
    vectors = kinds.stored_vectors(mi.faiss_index).astype(np.float32)
    by_id = {r.id: r for r in records}
    rec_rows = [by_id[int(i)] for i in ids]  # records in storage order (the vectors' rows)
    row_pos = np.array([(r.x, r.y, r.z) for r in rec_rows], np.float64)
    row_run = np.array([r.run for r in rec_rows])
    order = {r.id: n for n, r in enumerate(sorted(records, key=lambda r: (r.run, r.timestamp, r.id)))}
    row_order = np.array([order[int(i)] for i in ids])
    row_of = {int(i): n for n, i in enumerate(ids)}
    several_runs = len(set(row_run.tolist())) > 1

    rng = np.random.default_rng(seed)
    pool = [r for r in records if mi.cloud(r.id) is not None]
    if not pool:
        return []
    sample = [pool[i] for i in sorted(rng.choice(len(pool), size=min(max_queries, len(pool)), replace=False))]
    cfg = mi.registration_config  # the entries' own settings (their clouds are already prepared)
    trials: list[dict] = []
    from tqdm import tqdm

    for q in tqdm(sample, desc=desc, unit="query", disable=not progress, dynamic_ncols=True):
        own = mi.cloud(q.id)
        if own is None:
            continue
        turned = (RegCloud.from_compact(own.arrays), np.eye(4)) if query_cloud is None else query_cloud(q)
        if turned is None:
            continue
        query, turn = turned
        q_pose = record_pose(q)
        truth = None if q_pose is None else q_pose @ np.linalg.inv(turn)  # the turned query's true pose
        row = row_of[q.id]
        sims = vectors @ vectors[row]
        dist = np.linalg.norm(row_pos - row_pos[row], axis=1)
        allowed = row_run != q.run if several_runs else np.abs(row_order - row_order[row]) > gap
        for kind, keep in (("revisit", allowed), ("held_out", allowed & (dist > unmapped_radius_m))):
            rows = np.nonzero(keep)[0]
            if not len(rows):
                continue
            top = rows[np.argsort(-sims[rows], kind="stable")]
            stored = [(int(ids[r]), c) for r, c in ((r, mi.cloud(int(ids[r]))) for r in top[: 4 * k]) if c is not None][:k]
            if not stored:
                continue
            results = verify_candidates(query, [RegCloud.from_compact(c.arrays) for _, c in stored], cfg)
            scored = []
            for (cid, c), res in zip(stored, results, strict=True):
                rec = by_id[cid]
                base = record_pose(rec)
                pose = base @ res.transform if base is not None and c.metric else None
                scored.append(Scored(inliers=int(res.inliers), correspondences=int(res.correspondences),
                                     fitness=float(res.fitness), rmse=float(res.rmse),
                                     offset_m=float(np.linalg.norm(res.transform[:3, 3])) if c.metric else math.nan,
                                     position=(rec.x, rec.y, rec.z), pose=pose))
            trials.append({
                "query": q.id, "kind": kind, "features": candidate_features(scored),
                "right": np.array([dist[row_of[cid]] <= radius_m for cid, _ in stored], bool),
                # the query's registered pose within POSE_RIGHT_M / POSE_RIGHT_DEG of its true one
                "pose_right": np.array([s.pose is not None and truth is not None and _pose_within(s.pose, truth)
                                        for s in scored], bool),
                "posed": truth is not None and any(s.pose is not None for s in scored),
                "inliers": np.array([s.inliers for s in scored], np.int64),
                "fitness": np.array([s.fitness for s in scored], np.float64),
                "mapped": bool(kind == "revisit" and (keep & (dist <= radius_m)).any())})
    return trials


def labelled(trials: list[dict], label: str) -> list[dict]:
    """``trials`` (:func:`place_trials`) with ``right`` as ``label`` (:data:`LABELS`) says.

    ``place``: the candidate's entry lies within ``radius_m`` of the query. A neighbour 7 m on
    that registers the query exactly is then wrong, and the fit learns to distrust the registered
    offset itself: fitted so, the shipped default gave 8 of the demo's 20 right poses, its
    queries 3-5 m off the lane the map drove the other way. ``pose``: the query's pose through
    the candidate lies within 1 m and 5 deg of its true pose, what a robot acts on.
    """
    if label not in LABELS:
        raise ValueError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
    return trials if label == "place" else [{**t, "right": t["pose_right"]} for t in trials]


def _pose_within(pose: np.ndarray, truth: np.ndarray) -> bool:
    metres, degrees = pose_error(pose, truth)
    return metres <= POSE_RIGHT_M and degrees <= POSE_RIGHT_DEG


def best_of(conf: np.ndarray, inliers: np.ndarray) -> int:
    """The answer among one trial's candidates: the most confident, then the most inliers (the
    order :func:`index.verification.verify` re-ranks by)."""
    return int(np.lexsort((-inliers, -conf))[0])


def fit_calibration(trials: list[dict], target: float, *, folds: int = 5, seed: int = 0,
                    features: tuple[str, ...] = FEATURES, l2: float = 1.0,
                    floor: float = 0.0, min_inliers: int = 0) -> tuple[dict, dict]:
    """Fit the confidence model on ``trials`` (:func:`place_trials`) and choose its threshold.

    The model is fitted on every candidate (right or not); the threshold is the lowest
    confidence at which the trials' *answers* were at least ``target`` precise, judged on
    out-of-fold confidences (folds by query entry, so an entry's two trials fall together), and
    at least ``floor`` (``rpr-index calibrate``: :data:`CONFIDENCE_FLOOR`). An answer with fewer
    than ``min_inliers`` inliers never passes (:data:`MIN_MATCHED_INLIERS`; the manifest keeps it).
    Returns (calibration for the manifest, summary figures measured out of fold).
    """
    if not trials:
        raise IndexError_("no calibration trials: the map has no entries with stored clouds")
    x = np.vstack([t["features"] for t in trials])
    y = np.concatenate([t["right"] for t in trials])
    groups = np.concatenate([np.full(len(t["right"]), t["query"]) for t in trials])
    if y.all() or not y.any():
        raise IndexError_(f"{len(trials)} calibration trials, {int(y.sum())} of {len(y)} candidates right; "
                          "need both right and wrong ones (a map with revisits)")
    oof = out_of_fold(x, y, groups, folds=folds, seed=seed, names=features, l2=l2)
    ends = np.cumsum([len(t["right"]) for t in trials])
    answer_conf, answer_right, mapped, held = [], [], [], []
    for t, stop in zip(trials, ends, strict=True):
        c = oof[stop - len(t["right"]):stop]
        b = best_of(c, t["inliers"])
        # an answer on too few inliers never passes: below every threshold
        answer_conf.append(c[b] if t["inliers"][b] >= min_inliers else -1.0)
        answer_right.append(bool(t["right"][b]))
        mapped.append(t["mapped"])
        held.append(t["kind"] == "held_out")
    conf, right = np.array(answer_conf), np.array(answer_right, bool)
    mapped_a, held_a = np.array(mapped, bool), np.array(held, bool)
    cut = threshold_for_precision(conf, right, target)
    model = fit_logistic_model(x, y, names=features, l2=l2)
    threshold = float(cut) if cut is not None else 1.0  # no cut reaches the target: nothing is matched
    threshold = max(threshold, floor, 0.0)  # confidences lie in [0, 1]; too few inliers sit at -1
    passed = conf >= threshold
    calibration = {**model, "calibrated": True, "target_precision": target, "threshold": threshold,
                   "threshold_fitted": float(cut) if cut is not None else None, "threshold_floor": floor,
                   "min_inliers": int(min_inliers),
                   "samples": len({t["query"] for t in trials}), "trials": len(trials), "candidates": int(len(y)), "reached_target": cut is not None}
    summary = {
        "queries": len({t["query"] for t in trials}), "trials": len(trials),
        "correct_at_1": int(right.sum()),
        "precision_matched": round(float(right[passed].mean()), 4) if passed.any() else None,
        "recall_matched": round(float((passed & right)[mapped_a].mean()), 4) if mapped_a.any() else None,
        "unmapped_queries": int(held_a.sum()),
        "unmapped_unknown": round(float((~passed[held_a]).mean()), 4) if held_a.any() else None,
    }
    return calibration, summary


def _calibrate(mi: MapIndex, target: float, radius_m: float, k: int, max_queries: int, gap: int,
               seed: int, progress: bool, method: str = "logistic",
               unmapped_radius_m: float = UNMAPPED_RADIUS_M, label: str = "pose") -> dict:
    if method == "inliers":
        return _calibrate_inliers(mi, target, radius_m, k, max_queries, gap, seed, progress)
    trials = place_trials(mi, radius_m=radius_m, unmapped_radius_m=unmapped_radius_m, k=k,
                          max_queries=max_queries, gap=gap, seed=seed, progress=progress)
    if len({t["query"] for t in trials}) < 10:
        raise IndexError_(f"{mi.index_dir}: {len(trials)} calibration trials; need at least 10 queries "
                          "with stored clouds")
    label_note = None
    if label == "pose" and not all(t["posed"] for t in trials):
        # one rule for the whole fit: a model half on poses and half on places means neither
        unposed = sum(not t["posed"] for t in trials)
        label_note = (f"{unposed} of {len(trials)} trials have no pose to judge (entries without orientation, "
                      "or clouds without metric scale): labelled by place")
        log.warning("calibration: %s", label_note)
        label = "place"
    try:
        calibration, summary = fit_calibration(labelled(trials, label), target, seed=seed, floor=CONFIDENCE_FLOOR,
                                               min_inliers=MIN_MATCHED_INLIERS)
    except IndexError_ as e:
        raise IndexError_(f"{mi.index_dir}: {e}") from None
    calibration.update(radius_m=radius_m, unmapped_radius_m=unmapped_radius_m, k=k, label=label)
    summary = {"calibration": calibration, **summary, "label": label}
    if label_note:
        summary["label_note"] = label_note
    log.info("calibration: %s", {key: v for key, v in summary.items() if key != "calibration"})
    return summary


def _calibrate_inliers(mi: MapIndex, target: float, radius_m: float, k: int, max_queries: int, gap: int,
                       seed: int, progress: bool) -> dict:
    """The calibration before the model: a logistic of the best candidate's inlier count."""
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
        "calibration": calibration, "label": "place",  # revisit_trials judge by place
        "queries": len(s), "correct_at_1": int(c.sum()),
        "precision_matched": round(float(c[passed].mean()), 4) if passed.any() else None,
        "recall_matched": round(float(passed[c].mean()), 4) if c.any() else None,
        "unmapped_queries": int(unmapped.sum()),
        "unmapped_unknown": round(float((~passed[unmapped]).mean()), 4) if unmapped.any() else None,
    }
    log.info("calibration: %s", summary)
    return summary
