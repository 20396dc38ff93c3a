"""Verified answers: re-rank descriptor candidates by registration, give a 6-DoF pose and a status.

The descriptor search proposes the top-k entries; each is registered against the query
(:mod:`registration`, any relative rotation), scored, and the list re-ranked by that score.
The best candidate's transform composed with its stored pose is the query's pose in the map
frame. The candidates are then answered nearest that pose first (:func:`nearest_first`): the
best-registered entry is often a neighbour a few metres on (more overlap, or a denser scan),
while the entry the robot stands at is the one it wants on top.

A confidence in [0, 1] comes from a logistic model of registration features fitted on the
map's own revisits (``rpr-index calibrate``, stored in the manifest's ``calibration``), or, for a
map never calibrated, the shipped one (:func:`shipped_default_calibration`); below its threshold
the answer is ``unknown``, and two confident candidates placing the query at different poses
make it ``ambiguous``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from index.confidence import AMBIGUOUS_DISTANCE_M, Scored, candidate_features, confidence
from index.records import SubmapRecord
from registration import (
    RegCloud,
    RegistrationConfig,
    RegistrationInputError,
    limit_blas_threads,
    pose_agreement,
    support_order,
    verify_candidates,
)
from registration import prepare as prepare_registration
from registration.verify import AGREE_DEG, AGREE_M

# Uncalibrated maps order their candidates by agreeing support (:func:`registration.support_order`)
# and judge the first by the shipped model (:func:`shipped_default_calibration`). Calibrate a
# map to replace both by its own fit.
# Where the top verify_k leave a query unknown, the search's candidates up to this rank are
# registered too (verify's more_ids; 0: never). Measured with `python -m training.calibration_eval
# --more-k 25` on two held-out towns (CHANGELOG): R@1 after verification 84.8 -> 91.6 and
# 89.9 -> 94.2 (R@25 93.5, 92.5), no new wrong `matched`, every unmapped query still unknown;
# a query that goes deeper takes about twice the verification time.
DEFAULT_VERIFY_MORE_K = 25
# The verified pose looks up the map's entries this close (metres) for one nearer than the candidates.
NEAR_POSE_RADIUS_M = 10.0

# Before the shipped model, an uncalibrated map's status was this: 15 inliers of the candidate
# that comes first. On held-out towns it called 18-43% of the places the map lacks `matched` or
# `ambiguous` (eval/unmapped-status/). Kept to compare against (training.calibration_eval --judge legacy).
LEGACY_DEFAULT_CALIBRATION: dict[str, Any] = {"a": 0.5, "b": -5.0, "threshold": 0.9, "feature": "inliers",
                                              "calibrated": False, "target_precision": None, "samples": 0}
DEFAULT_CALIBRATION_FILE = Path(__file__).with_name("default_calibration.json")


def shipped_default_calibration(path: Path = DEFAULT_CALIBRATION_FILE) -> dict[str, Any]:
    """The confidence model a map nobody calibrated judges its status by (``path``).

    :mod:`index.confidence`'s logistic model, fitted as ``rpr-index calibrate`` fits a map's own,
    but pooled over maps of four sensor profiles of a simulated town of a training seed
    (``python -m training.default_calibration``; the file records how, and its out-of-fold
    figures). It keeps ``"calibrated": false``: such a map still orders its candidates by agreeing
    support and refines the first; only the status is the model's. ``rpr-index calibrate``
    replaces it by the map's own fit.
    """
    cal = json.loads(path.read_text())
    if cal.get("model") != "logistic" or cal.get("calibrated") is not False or "threshold" not in cal:
        raise ValueError(f"{path}: not an uncalibrated default (a logistic model with calibrated false)")
    return cal


DEFAULT_CALIBRATION: dict[str, Any] = shipped_default_calibration()


@dataclass(frozen=True)
class VerifiedCandidate:
    """One candidate after registration."""

    id: int
    rank_before: int  # 0-based rank in the descriptor search; -1: found at the verified pose
    transform: np.ndarray  # 4x4, query points -> candidate frame
    pose: np.ndarray | None  # 4x4, the query's sensor pose in the map frame (None: entry has no pose)
    fitness: float
    inliers: int
    rmse: float
    confidence: float
    metric: bool
    time_ms: float
    correspondences: int = 0  # mutual feature matches the global step weighed (inlier ratio's denominator)
    offset_m: float = float("nan")  # |translation| query -> entry, metres (NaN: benchmark-form entry)
    refined: bool = False  # the fine step ran on ``transform`` (else the global estimate alone)


@dataclass(frozen=True)
class Verdict:
    """What verification concluded.

    ``best`` is the candidate whose registration scored highest: its ``pose`` is the answer's.
    ``candidates`` is the answer's order: nearest that pose first where its registration was
    refined (:func:`rescore`), else by score; ``candidates[0]`` need not be ``best``.
    """

    status: str  # "matched", "ambiguous" or "unknown"
    confidence: float
    candidates: list[VerifiedCandidate]
    verify_ms: float
    best: VerifiedCandidate | None = None


def record_pose(record: SubmapRecord) -> np.ndarray | None:
    """The 4x4 sensor pose of a map entry in the map frame (None when it has no rotation)."""
    if record.qw is None:
        if record.yaw is None:
            return None
        c, s = math.cos(record.yaw), math.sin(record.yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    else:
        w, x, y, z = (float(v or 0.0) for v in (record.qw, record.qx, record.qy, record.qz))
        rot = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = (record.x, record.y, record.z)
    return pose


def confidence_of(inliers: int, fitness: float, calibration: dict) -> float:
    """The one-feature confidence of calibrations made before :mod:`index.confidence`'s model
    (``a``, ``b``, ``feature``); :func:`index.confidence.confidence` applies either kind."""
    feature = inliers if calibration.get("feature", "inliers") == "inliers" else fitness
    z = calibration["a"] * feature + calibration["b"]
    return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))


def is_uncalibrated(calibration: dict) -> bool:
    """Whether ``calibration`` is the default of a map never calibrated (:data:`DEFAULT_CALIBRATION`)."""
    return calibration.get("calibrated", True) is False


def check_verify_depth(verify_k: int, more_k: int) -> None:
    """Refuse a verification depth that cannot be meant: ``verify_k`` below 1, or a
    ``more_k`` that is neither 0 (off) nor above ``verify_k``."""
    from index.errors import IndexError_

    if verify_k < 1:
        raise IndexError_(f"verify_k must be at least 1, got {verify_k}")
    if more_k != 0 and more_k <= verify_k:
        raise IndexError_(f"verify_more_k must be 0 (off) or above verify_k ({verify_k}), got {more_k}")


def more_depth(verify_k: int, requested: int | None, default: int) -> int:
    """The deeper pass's depth: ``requested``, or ``default`` where None; a default that reaches
    no further than this query's ``verify_k`` turns the pass off (0). A requested depth is
    checked (:func:`check_verify_depth`: IndexError_ where it cannot be meant)."""
    more = default if requested is None else requested
    if requested is None and more <= verify_k:
        return 0
    check_verify_depth(verify_k, more)
    return more


@dataclass(frozen=True)
class PreparedQuery:
    """A query's registration cloud, computed once (:func:`prepare_query`), and the ms it took.

    ``cloud`` is None where the scan has too few points to register: its verdict is ``unknown``.
    The service computes it while the encoder runs, so the verification after the search starts
    from it. ``config`` is what it was prepared with (None: not known); :func:`verify` refuses
    one prepared otherwise than the map's entries.
    """

    cloud: RegCloud | None
    ms: float
    config: RegistrationConfig | None = None


def prepare_query(query_points: np.ndarray, config: RegistrationConfig | None = None) -> PreparedQuery:
    """The query's registration features (sensor frame, metres; a benchmark-form cloud is
    scaled as the builder scales such entries), for :func:`verify`.

    ``config``: the map's (``MapIndex.registration_config``: its entries were prepared with it,
    the range of its sensor profile above all); default ``RegistrationConfig()``, the settings of
    an index built before they were recorded."""
    import time

    t0 = time.perf_counter()
    _one_blas_thread()
    xyz = np.asarray(query_points, np.float64)[:, :3]
    if len(xyz) and np.linalg.norm(xyz, axis=1).max() <= 1.01:
        # a benchmark-form cloud (unit ball; no real scan fits in a metre): the builder's scale
        from index.build import NOMINAL_SUBMAP_RADIUS_M

        xyz = xyz * NOMINAL_SUBMAP_RADIUS_M
    cfg = config or RegistrationConfig()
    try:
        cloud = prepare_registration(xyz, cfg)
    except RegistrationInputError:  # too few points to register: nothing can be verified
        cloud = None
    return PreparedQuery(cloud, (time.perf_counter() - t0) * 1e3, cfg)


def verify(map_index, query_points: np.ndarray | PreparedQuery, candidate_ids: list[int], *,
           config: RegistrationConfig | None = None, calibration: dict | None = None,
           workers: int = 1, more_ids: list[int] | None = None) -> Verdict:
    """Register the query scan (sensor frame, metres) against stored candidates and decide.

    Args:
        map_index: an open ``MapIndex`` with stored clouds.
        query_points: (n, 3+) raw points of the query, or its :func:`prepare_query` (made with
            the same ``config``).
        candidate_ids: the descriptor search's ids, best first (-1 padding is skipped).
        config: registration settings (default: the map's, ``map_index.registration_config``,
            what its entries were prepared with). One given must prepare clouds as the map's
            entries were (the same ``max_range``, voxel, keypoints...); its other fields (RANSAC,
            the fine step) are free.
        calibration: the manifest's calibration (default: :data:`DEFAULT_CALIBRATION`).
        workers: threads registering candidates side by side.
        more_ids: the search's next candidates, registered only where the verdict on
            ``candidate_ids`` is ``unknown``; the verdict is then taken on all of them. The
            place a query misses in the top 10 is often in the next 15 (opposite-direction
            revisits above all), and a query answered ``matched`` pays nothing for them.

    Returns:
        The :class:`Verdict`; its ``verify_ms`` counts the query's features only where they were
        computed here (raw points given).

    Raises:
        IndexMismatchError: ``config``, or the config a :class:`PreparedQuery` was made with,
            prepares clouds otherwise than the map's entries were.
    """
    import time

    from index.registration_settings import check_same_clouds

    _one_blas_thread()
    t0 = time.perf_counter()
    entries = map_registration_config(map_index)
    cfg = config or entries
    where = str(getattr(map_index, "index_dir", "index"))
    check_same_clouds(cfg, entries, where)
    if isinstance(query_points, PreparedQuery) and query_points.config is not None:
        check_same_clouds(query_points.config, entries, where)
    cal = calibration or DEFAULT_CALIBRATION
    if is_uncalibrated(cal):  # refine the candidate this map's order puts first (by support)
        cfg = replace(cfg, fine_order="support")
    prepared = query_points if isinstance(query_points, PreparedQuery) else prepare_query(query_points, cfg)
    query = prepared.cloud
    if query is None:
        return Verdict("unknown", 0.0, [], (time.perf_counter() - t0) * 1e3)
    verified, by_id = _register(map_index, query, list(enumerate(int(c) for c in candidate_ids)), cfg, workers)
    verdict = rescore(verified, by_id, cal)
    if verdict.status == "unknown" and more_ids:
        first = len(candidate_ids)
        seen = {v.id for v in verified}
        deeper = [(first + n, int(c)) for n, c in enumerate(more_ids) if int(c) not in seen]
        more, more_by_id = _register(map_index, query, deeper, cfg, workers)
        verified += more
        by_id.update(more_by_id)
        verdict = rescore(verified, by_id, cal)
    verdict, verified = _refine_answer(map_index, query, verdict, verified, by_id, cfg, cal)
    extra = _entry_at_pose(map_index, verdict, by_id, cfg.fine_min_inliers)
    if extra is not None:  # the map holds an entry nearer the verified pose than any candidate
        stored = map_index.cloud(extra.id)
        [r] = verify_candidates(query, [RegCloud.from_compact(stored.arrays)], cfg)
        by_id[extra.id] = extra
        verdict = rescore([*verified, _verified(-1, extra.id, stored, r, extra)], by_id, cal)
    return replace(verdict, verify_ms=(time.perf_counter() - t0) * 1e3)


# Re-registrations of the answer at most: refining it changes its scores, and another unrefined
# candidate may come out on top; the bound keeps the cost to two registrations more a query.
MAX_ANSWER_REFINEMENTS = 2


def _refine_answer(map_index, query: RegCloud, verdict: Verdict, verified: list[VerifiedCandidate],
                   by_id: dict[int, SubmapRecord], cfg: RegistrationConfig,
                   cal: dict) -> tuple[Verdict, list[VerifiedCandidate]]:
    """The verdict with its answer's registration refined by the fine step, where it was not.

    Registration refines only the candidate with the most global inliers (``fine_candidates``,
    ``fine_order``), but a calibrated map answers with the most *confident*, often another one,
    whose pose would then be its global estimate alone. The answer is registered again with the
    fine step and the candidates judged again."""
    for _ in range(MAX_ANSWER_REFINEMENTS):
        best = verdict.best
        if (best is None or best.refined or best.rank_before < 0 or cfg.fine_method == "none"
                or best.inliers < max(3, cfg.fine_min_inliers)):
            break
        stored = map_index.cloud(best.id)
        if stored is None:
            break
        [r] = verify_candidates(query, [RegCloud.from_compact(stored.arrays)], replace(cfg, fine_candidates=None))
        again = _verified(best.rank_before, best.id, stored, r, by_id.get(best.id))
        verified = [again if v.id == best.id else v for v in verified]
        verdict = rescore(verified, by_id, cal)
    return verdict, verified


def map_registration_config(map_index) -> RegistrationConfig:
    """The settings ``map_index``'s entries were prepared with (``MapIndex.registration_config``;
    ``RegistrationConfig()`` for a map object without them, e.g. a test's stand-in)."""
    cfg = getattr(map_index, "registration_config", None)
    return cfg if isinstance(cfg, RegistrationConfig) else RegistrationConfig()


def _register(map_index, query: RegCloud, ranked_ids: list[tuple[int, int]], cfg: RegistrationConfig,
              workers: int) -> tuple[list[VerifiedCandidate], dict[int, SubmapRecord]]:
    """Register ``query`` against the stored clouds of ``(rank, id)`` pairs (-1 ids and entries
    without a cloud are skipped); the candidates and their records by id."""
    entries = []
    for rank, cid in ranked_ids:
        stored = map_index.cloud(cid) if cid >= 0 else None
        if stored is not None:
            entries.append((rank, cid, stored))
    clouds = [RegCloud.from_compact(s.arrays) for _, _, s in entries]
    records = map_index.metadata([cid for _, cid, _ in entries])
    # the entries' poses let the fine step go to the first by agreeing support (uncalibrated)
    poses = [record_pose(rec) if rec is not None and stored.metric else None
             for (_, _, stored), rec in zip(entries, records, strict=True)]
    results = verify_candidates(query, clouds, cfg, workers=workers, poses=poses)
    verified = [_verified(rank, cid, stored, r, rec)
                for (rank, cid, stored), r, rec in zip(entries, results, records, strict=True)]
    return verified, {r.id: r for r in records if r is not None}


def _verified(rank: int, cid: int, stored, r, rec: SubmapRecord | None) -> VerifiedCandidate:
    """A registration result as a candidate of the answer (pose in the map frame where metric)."""
    transform = r.transform.copy()
    if not stored.metric:
        transform[:3, 3] /= stored.unit  # back into the entry's normalised units
    base = record_pose(rec) if rec is not None else None
    pose = base @ transform if base is not None and stored.metric else None
    return VerifiedCandidate(
        id=cid, rank_before=rank, transform=transform, pose=pose, fitness=float(r.fitness),
        inliers=int(r.inliers), rmse=float(r.rmse), confidence=0.0, metric=stored.metric,
        time_ms=float(r.time_ms), correspondences=int(r.correspondences),
        offset_m=float(np.linalg.norm(r.transform[:3, 3])) if stored.metric else math.nan,
        refined=bool(r.refined))


def _entry_at_pose(map_index, verdict: Verdict, records_by_id: dict[int, SubmapRecord],
                   min_inliers: int) -> SubmapRecord | None:
    """The map's entry nearest the best registration's pose, where that registration was refined
    (``min_inliers``), the entry is none of the candidates and nearer than all of them (within
    :data:`NEAR_POSE_RADIUS_M`, with a stored cloud).

    The descriptor may rank the entry the query stands at below ``k`` (measured: the demo's
    opposite-direction scans at descriptor ranks 21 and 22, their poses verified through an
    entry 7 m on); the map's own poses say which entry that is. Whatever the status, as the
    order of the list (:func:`rescore`): on two calibration towns every query the right entry
    missed at rank 1 had answered ``unknown``, a third of them with a right pose.
    """
    best = verdict.best
    if best is None or best.pose is None or best.inliers < min_inliers:
        return None
    near = map_index.within(best.pose[:3, 3], NEAR_POSE_RADIUS_M)
    if not near:
        return None
    dist, rec = near[0]
    if rec.id in {c.id for c in verdict.candidates} or map_index.cloud(rec.id) is None:
        return None
    position = best.pose[:3, 3]
    nearest = min((math.dist((r.x, r.y, r.z), position) for r in
                   (records_by_id.get(c.id) for c in verdict.candidates) if r is not None), default=math.inf)
    return rec if dist < nearest else None


def rescore(candidates: list[VerifiedCandidate], records_by_id: dict[int, SubmapRecord],
            calibration: dict, near_min_inliers: int = RegistrationConfig.fine_min_inliers) -> Verdict:
    """Confidences, order and status of registered candidates under ``calibration``.

    What :func:`verify` does after registration; separate so that one registration can be
    judged under several calibrations (the evaluation compares the old fit with the model).
    The best-scoring candidate gives the pose; where it has at least ``near_min_inliers``
    (those the fine step refines), the list is ordered nearest that pose first, whatever the
    status: the order is the best estimate of where the query is, and the status says how far
    to trust it (``pose`` is answered only when trusted).

    An entry added at the pose (``rank_before`` -1) is listed with its confidence among the
    others, but the status, confidence and pose are judged on the search's candidates alone: an
    entry picked for lying at the pose agrees with that pose by construction and would vouch for
    it (measured: judged with it, 2 wrong ``matched`` answers in 470 on two calibration towns).
    """
    searched = [v for v in candidates if v.rank_before >= 0]
    out = _scored(searched, records_by_id, calibration)
    if is_uncalibrated(calibration):
        # a map never calibrated: by support (inliers x fitness) summed over the candidates whose
        # poses of the query agree; the status is judged on the confidence of the candidate that
        # comes first (the shipped model's, or the legacy inlier bar's)
        out.sort(key=lambda v: v.rank_before)  # the search's order breaks ties
        out = [out[i] for i in support_order([v.inliers for v in out], [v.fitness for v in out],
                                             [v.pose for v in out])]
    else:
        # by confidence (a calibrated model weighs inliers with the other evidence), then inliers
        out.sort(key=lambda v: (-v.confidence, -v.inliers, -v.fitness, v.rank_before))
    status, best_conf = decide(out, records_by_id=records_by_id, threshold=float(calibration["threshold"]),
                               min_inliers=int(calibration.get("min_inliers", 0)))
    best = out[0] if out else None
    if len(searched) < len(candidates):
        conf = {v.id: v.confidence for v in _scored(candidates, records_by_id, calibration)}
        out += [replace(v, confidence=conf[v.id]) for v in candidates if v.rank_before < 0]
    if best is not None and best.pose is not None and best.inliers >= near_min_inliers:
        out = nearest_first(out, records_by_id, best.pose[:3, 3])
    return Verdict(status, best_conf, out, 0.0, best)


def _scored(candidates: list[VerifiedCandidate], records_by_id: dict[int, SubmapRecord],
            calibration: dict) -> list[VerifiedCandidate]:
    """The candidates with their confidences under ``calibration`` (features among one another)."""
    scored = []
    for v in candidates:
        rec = records_by_id.get(v.id)
        scored.append(Scored(inliers=v.inliers, correspondences=v.correspondences, fitness=v.fitness, rmse=v.rmse,
                             offset_m=v.offset_m, pose=v.pose,
                             position=(rec.x, rec.y, rec.z) if rec is not None else (math.nan,) * 3))
    conf = confidence(candidate_features(scored), calibration, inliers=[s.inliers for s in scored],
                      fitness=[s.fitness for s in scored]) if scored else np.zeros(0)
    return [replace(v, confidence=float(c)) for v, c in zip(candidates, conf, strict=True)]


def nearest_first(candidates: list[VerifiedCandidate], records_by_id: dict[int, SubmapRecord],
                  position: np.ndarray) -> list[VerifiedCandidate]:
    """``candidates`` by the distance of their stored position from ``position`` (the verified
    pose's, map frame), nearest first; ties, and entries without a record (last), keep their order.

    Measured on the revisit protocol (``rpr-eval --rerank``, rows ``+pose`` against ``+reg``):
    the right place came first more often, the pose answered being the same.
    """
    def distance(v: VerifiedCandidate) -> float:
        rec = records_by_id.get(v.id)
        if rec is None:
            return math.inf
        return math.dist((rec.x, rec.y, rec.z), (float(position[0]), float(position[1]), float(position[2])))

    return sorted(candidates, key=distance)  # stable: equal distances keep the score order


_BLAS_LIMITED = False


def _one_blas_thread() -> None:
    """Once per process: registration's small products run best on one BLAS thread."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        limit_blas_threads(1)
        _BLAS_LIMITED = True


def decide(verified: list[VerifiedCandidate], *, records_by_id: dict[int, SubmapRecord],
           threshold: float, min_inliers: int = 0) -> tuple[str, float]:
    """``matched`` when the best candidate (the first) clears the threshold and no other confident
    candidate places the query elsewhere (:func:`places_elsewhere`); ``ambiguous`` when one does;
    ``unknown`` below the threshold, or where the best rests on fewer than ``min_inliers`` feature
    matches (a map's own fit: :data:`index.calibrate.MIN_MATCHED_INLIERS`). The others need not
    be in order of confidence."""
    if not verified or verified[0].confidence < threshold or verified[0].inliers < min_inliers:
        return "unknown", verified[0].confidence if verified else 0.0
    best = verified[0]
    for other in verified[1:]:
        if other.confidence >= threshold and places_elsewhere(best, other, records_by_id):
            return "ambiguous", best.confidence
    return "matched", best.confidence


def places_elsewhere(a: VerifiedCandidate, b: VerifiedCandidate, records_by_id: dict[int, SubmapRecord]) -> bool:
    """Whether candidate ``b`` puts the query somewhere else than ``a`` does.

    Where both give a metric pose, their poses of the query disagree by more than the agreeing
    order's 2 m / 10 deg (:data:`registration.verify.AGREE_M`): an entry 12 m along the street
    that registers the query at the same pose confirms ``a``'s answer (measured: on the held-out
    towns about half the right poses the shipped default gave came back ``ambiguous`` when this
    was judged on the entries' positions). Otherwise their entries lie farther apart than
    :data:`index.confidence.AMBIGUOUS_DISTANCE_M`.
    """
    if a.pose is not None and b.pose is not None:
        return not bool(pose_agreement([a.pose, b.pose], AGREE_M, AGREE_DEG)[0, 1])
    ra, rb = records_by_id.get(a.id), records_by_id.get(b.id)
    return ra is not None and rb is not None and math.dist((ra.x, ra.y, ra.z), (rb.x, rb.y, rb.z)) > AMBIGUOUS_DISTANCE_M


def fit_logistic(x: np.ndarray, y: np.ndarray, iterations: int = 50) -> tuple[float, float]:
    """(a, b) of P(y = 1) = sigmoid(a x + b) by Newton's method with a little L2 damping."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    a, b = 0.0, 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(a * x + b)))
        w = p * (1 - p) + 1e-9
        grad = np.array([np.sum((p - y) * x) + 1e-3 * a, np.sum(p - y)])
        hess = np.array([[np.sum(w * x * x) + 1e-3, np.sum(w * x)], [np.sum(w * x), np.sum(w)]])
        step = np.linalg.solve(hess, grad)
        a, b = a - step[0], b - step[1]
        if np.abs(step).max() < 1e-8:
            break
    return float(a), float(b)


def threshold_for_precision(scores: np.ndarray, correct: np.ndarray, target: float) -> float | None:
    """The smallest score whose answers at or above it are at least ``target`` precise (None: none)."""
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    s, c = np.asarray(scores, np.float64)[order], np.asarray(correct, bool)[order]
    precision = np.cumsum(c) / np.arange(1, len(c) + 1)
    ok = np.nonzero(precision >= target)[0]
    if not len(ok):
        return None
    # the deepest cut that still keeps the target, at a score boundary
    last = ok[-1]
    return float(s[last])
