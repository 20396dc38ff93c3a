"""Re-ranking in the revisit protocol: each query's descriptor top-k ordered by registration.

What ``POST /localize`` does with ``verify=true``, on the revisit protocol's own candidates:
the query scan and each of its top ``k`` candidate scans (both turned as the rotation setting
turns them) are registered (:func:`registration.verify_candidates`, the service's settings),
and the ``k`` are re-ordered by support (inliers x fitness, :func:`registration.support`), then
inliers, then descriptor rank: the order of an uncalibrated map's answer
(:func:`registration.support_order`). Ranks beyond ``k`` keep the descriptor's order, so
recall@k and beyond are unchanged and recall@1 after re-ranking is bounded by recall@k before.

A second order, ``found_near``, is what a robot wants on top once the pose is verified: the
candidates sorted by the distance of their stored position from the query's position that the
best registration gives (:func:`order_near_pose`), as the service lists its matches. It is
used where that registration was refined (at least ``fine_min_inliers`` global inliers);
elsewhere the inlier order stands. Where the query's own candidate pool (``pools``) holds a
scan nearer that pose than every candidate (within ``NEAR_POSE_RADIUS_M``), that scan comes
first, as the service adds the map's entry nearest the pose. The pose answered is the best
registration's either way.

Registration clouds are prepared as the service prepares them: with the range of the sensor
profile of the map entry's scan (:func:`registration_config_for`: ``livox`` 100 m, the others
and unknown labels 60 m), the query like the entries it is registered against, as the service
prepares a query with its map's manifest settings.

The top-1 "distance" of the re-ranked answer (what the precision-recall curve thresholds) is
minus its support: more inliers explaining more of the scan, a more confident answer.

The answer also carries a pose: the candidate's pose composed with the registration. Its error
against the query's true pose is what a robot acts on, whichever scan was answered: a query is
*localised* when its top-1's pose lies within :data:`LOCALISED_M` metres and
:data:`LOCALISED_DEG` degrees of the truth (a scan 7 m away, registered right, localises the
query although recall at 5 m counts it a miss; a wrong registration of a near scan does not).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_RERANK_K = 10
LOCALISED_M = 1.0
LOCALISED_DEG = 5.0


class Reranked(NamedTuple):
    """What :func:`rerank_by_registration` gives back, indexed like its ``found``."""

    found: list[np.ndarray]  # candidate indices, the top k re-ordered
    top1_distance: np.ndarray  # (n,) minus the top-1's support (inliers x fitness); NaN without an answer
    pose_error: np.ndarray  # (n, 2) metres and degrees of the top-1's pose; NaN without one
    found_near: list[np.ndarray]  # the top k by distance from the verified pose (and the pool's nearest)
    top1_inliers: np.ndarray | None = None  # (n,) the top-1's inliers
    # (n,) the top-1's confidence under the uncalibrated default, judged among the registered
    # candidates as the service judges it (index.verification.rescore); NaN without an answer
    top1_confidence: np.ndarray | None = None

    def localised(self) -> np.ndarray:
        """(n,) bool: the top-1's pose within LOCALISED_M and LOCALISED_DEG of the truth."""
        err = np.nan_to_num(self.pose_error, nan=np.inf)
        return (err[:, 0] <= LOCALISED_M) & (err[:, 1] <= LOCALISED_DEG)


def rerank_by_registration(scans: Sequence, setting, found: Sequence[np.ndarray], k: int = DEFAULT_RERANK_K,
                           seed: int = 0, config=None, progress: bool = False,
                           trusted_inliers: int | None = None,
                           pools: Sequence[np.ndarray] | None = None, more_k: int = 0,
                           per_sensor_k: bool = False, agreeing: bool = True,
                           calibration: dict | None = None) -> Reranked:
    """Each query's top ``k`` re-ordered by registration onto the query.

    Args:
        scans: the protocol's scans (:class:`training.revisit.Scan`), indexed like ``found``.
        setting: the :class:`~model.rotation.RotationSetting` the descriptors were computed under;
            every scan is turned the same way here.
        found: per query, candidate indices best first (:func:`training.revisit.search_candidates`).
        k: how many of each list are registered and re-ordered.
        config: :class:`registration.RegistrationConfig` for every scan (default: the service's,
            per sensor profile: :func:`registration_config_for` of the candidate's profile, the
            query prepared with its candidates' settings, the fine step on the first by
            support as an uncalibrated map's ``fine_order``).
        trusted_inliers: the best registration's inliers from which its pose orders
            ``found_near`` (default: the config's ``fine_min_inliers``, as the service does).
        pools: per query, every scan it may be answered with (the protocol's candidates): where
            given, the pool's scan nearest the pose may come to the top.
        more_k: where the top ``k``'s first candidate leaves the query ``unknown`` under the
            uncalibrated default (``calibration``), the list's candidates up to this rank are
            registered too and re-ordered with the first ``k``, as the service's
            ``verify_more_k`` (0: off).
        per_sensor_k: a query of a sensor profile :mod:`model.sensors` knows registers that
            profile's number of candidates (:func:`model.sensors.verify_depth`: ``livox`` 25, the
            others 10) instead of ``k``, as a map built with ``rpr-index build --sensor`` verifies
            its queries; ``more_k`` then applies only where it reaches past that number.
        agreeing: order (and refine the first) by :func:`registration.agreeing_support`, each
            candidate's support plus that of the others whose pose of the query agrees with its
            own, as an uncalibrated map does; False: by each candidate's own support.
        calibration: what the first candidate's status is judged by (``top1_confidence``, the
            deeper pass): default :data:`index.verification.DEFAULT_CALIBRATION`.

    Returns:
        A :class:`Reranked`.
        A scan registration cannot take (too few points after cropping) is a candidate with 0
        inliers, or a query whose list keeps the descriptor's order.
    """
    from registration import (
        RegistrationConfig,
        RegistrationInputError,
        limit_blas_threads,
        prepare,
        verify_candidates,
    )
    from training.revisit import _bar, rotated_scan, rotation_of

    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    if more_k and more_k <= k:
        raise ValueError(f"more_k must be 0 or above k ({k}), got {more_k}")
    cfg = config or RegistrationConfig()
    if trusted_inliers is None:
        trusted_inliers = cfg.fine_min_inliers
    by_profile: dict[str, RegistrationConfig] = {}

    def cfg_of(i: int) -> RegistrationConfig:
        """The settings scan ``i`` is prepared with as a map entry (and a query against it)."""
        if config is not None:
            return config
        p = scans[i].profile
        if p not in by_profile:
            by_profile[p] = uncalibrated_config_for(p)
        return by_profile[p]
    from index.confidence import Scored, candidate_features, confidence
    from index.verification import DEFAULT_CALIBRATION, NEAR_POSE_RADIUS_M
    from model.sensors import names_a_sensor, verify_depth
    from registration import pose_error as registration_pose_error
    from registration import support, support_order

    cal = calibration or DEFAULT_CALIBRATION

    def k_of(i: int) -> int:
        """Candidates query ``i`` registers first."""
        p = scans[i].profile
        return verify_depth(p) if per_sensor_k and names_a_sensor(p) else k
    limit_blas_threads(1)  # small products: one BLAS thread is fastest (registration/verify.py)
    clouds: dict[tuple[int, tuple], object] = {}

    def cloud(i: int, c: RegistrationConfig):
        key = (i, _cloud_key(c))  # one per scan, unless a query meets candidates of two ranges
        if key not in clouds:
            s = scans[i]
            try:
                clouds[key] = prepare(rotated_scan(s.read(), rotation_of(setting, s.key, seed)), c)
            except RegistrationInputError as e:
                log.warning("%s: not registered under %s (%s)", s.key, setting.label, e)
                clouds[key] = None
        return clouds[key]

    def register(i: int, cand: np.ndarray, ranks: range, scores: tuple) -> None:
        """Register query ``i`` onto its candidates at ``ranks``, each group of candidates
        prepared alike against the query prepared the same way (the service's: a query is
        prepared with its map's settings)."""
        groups: dict[tuple, list[int]] = {}
        for j in ranks:
            groups.setdefault(_cloud_key(cfg_of(int(cand[j]))), []).append(j)
        for group in groups.values():
            c = cfg_of(int(cand[group[0]]))
            query = cloud(i, c)
            if query is not None:
                poses = [map_frame(int(cand[j])) for j in group] if agreeing else None
                _register_ranks(query, [(j, cloud(int(cand[j]), c)) for j in group], c, verify_candidates, scores,
                                poses)

    out: list[np.ndarray] = []
    near: list[np.ndarray] = []
    positions = np.array([s.pose[:3, 3] for s in scans])  # once: each query's pool may be every scan
    top1 = np.full(len(found), np.nan)
    top1_inliers = np.zeros(len(found), np.int64)
    top1_confidence = np.full(len(found), np.nan)
    pose_error = np.full((len(found), 2), np.nan)
    turn: dict[int, np.ndarray] = {}

    def rotation(i: int) -> np.ndarray:  # 4x4: the turn applied to scan i's points
        if i not in turn:
            turn[i] = np.eye(4)
            turn[i][:3, :3] = rotation_of(setting, scans[i].key, seed)
        return turn[i]

    def map_frame(c: int) -> np.ndarray:
        """4x4: scan ``c``'s turned frame in the map (a transform onto it composes to a map pose)."""
        return scans[c].pose @ np.linalg.inv(rotation(c))

    def order_of(i: int, cand: np.ndarray, m: int, scores: tuple) -> list[int]:
        """Query ``i``'s first ``m`` candidates in the uncalibrated map's order."""
        inliers, fitness, transforms, _ = scores
        if not agreeing:
            return support_order(inliers[:m], fitness[:m])
        return support_order(inliers[:m], fitness[:m], poses_of(i, cand, m, transforms))

    def poses_of(i: int, cand: np.ndarray, m: int, transforms: dict) -> list:
        """Query ``i``'s pose in the map through each of its first ``m`` candidates (None: not registered)."""
        return [map_frame(int(cand[j])) @ transforms[j] @ rotation(i) if j in transforms else None
                for j in range(m)]

    def first_confidence(i: int, cand: np.ndarray, m: int, first: int, scores: tuple) -> float:
        """The confidence of candidate ``first`` under ``cal``, its features among the first ``m``."""
        inliers, fitness, transforms, results = scores
        poses = poses_of(i, cand, m, transforms)
        scored = [Scored(inliers=int(inliers[j]), correspondences=results[j].correspondences if j in results else 0,
                         fitness=float(fitness[j]), rmse=results[j].rmse if j in results else float("nan"),
                         offset_m=float(np.linalg.norm(transforms[j][:3, 3])) if j in transforms else float("nan"),
                         position=tuple(positions[int(cand[j])]), pose=poses[j]) for j in range(m)]
        conf = confidence(candidate_features(scored), cal, inliers=[s.inliers for s in scored],
                          fitness=[s.fitness for s in scored])
        return float(conf[first])

    bar = _bar(sum(1 for f in found if len(f)), f"re-ranking ({setting.label})", progress)
    for i, cand in enumerate(found):
        cand = np.asarray(cand)
        if not len(cand):
            out.append(cand)
            near.append(cand)
            continue
        ki = k_of(i)
        depth = min(len(cand), max(ki, more_k))
        inliers = np.zeros(depth, np.int64)
        fitness = np.zeros(depth)
        transforms: dict[int, np.ndarray] = {}

        n = min(ki, depth)
        scores = (inliers, fitness, transforms, {})
        register(i, cand, range(n), scores)
        best = order_of(i, cand, n, scores)[0] if n else 0
        if more_k > ki and depth > n and first_confidence(i, cand, n, best, scores) < cal["threshold"]:
            # unknown on the first k: the next candidates too, as the service's verify_more_k
            register(i, cand, range(n, depth), scores)
            n = depth
        head, tail = cand[:n], cand[n:]
        order = order_of(i, cand, n, scores)
        inliers, fitness = inliers[:n], fitness[:n]
        out.append(np.concatenate([head[order], tail]))
        top1[i] = -support(inliers[order[0]], fitness[order[0]])
        top1_inliers[i] = inliers[order[0]]
        top1_confidence[i] = first_confidence(i, cand, n, order[0], scores)
        ranked = head[order]
        if order[0] in transforms:
            c = int(head[order[0]])
            # the transform takes the turned query into the turned candidate's frame
            est = map_frame(c) @ transforms[order[0]] @ rotation(i)
            pose_error[i] = registration_pose_error(est, scans[i].pose)
            if inliers[order[0]] >= trusted_inliers:
                ranked = ranked[order_near_pose(positions[ranked], est[:3, 3])]
                if pools is not None and len(pools[i]):
                    pool = np.asarray(pools[i])
                    d = np.linalg.norm(positions[pool] - est[:3, 3], axis=1)
                    j = int(np.argmin(d))
                    nearest_candidate = float(np.linalg.norm(positions[ranked[0]] - est[:3, 3]))
                    if d[j] <= NEAR_POSE_RADIUS_M and d[j] < nearest_candidate and pool[j] not in ranked:
                        ranked = np.concatenate([[pool[j]], ranked])
                        tail = tail[tail != pool[j]]
        near.append(np.concatenate([ranked, tail]))
        bar.update(1)
    bar.close()
    return Reranked(out, top1, pose_error, near, top1_inliers, top1_confidence)


def registration_config_for(profile: str | None):
    """The service's registration settings for scans of sensor ``profile``: the
    :class:`registration.RegistrationConfig` defaults with the profile's registration range
    (:func:`model.sensors.registration_range`) for a sensor :mod:`model.sensors` knows, as
    ``rpr-index build --sensor`` records it; the defaults for any other label (``kitti``, a
    label of one's own), as a map built without ``--sensor``.
    """
    from model.sensors import names_a_sensor
    from registration import RegistrationConfig

    if not names_a_sensor(profile):
        return RegistrationConfig()
    from index.registration_settings import registration_config_for_sensor

    return registration_config_for_sensor(profile)


def uncalibrated_config_for(profile: str | None):
    """:func:`registration_config_for` ``profile`` refined as an uncalibrated map refines: the
    fine step on the first candidate by support (``fine_order="support"``)."""
    return replace(registration_config_for(profile), fine_order="support")


def _cloud_key(config) -> tuple:
    """What of ``config`` shapes a prepared cloud (index.registration_settings.CLOUD_FIELDS)."""
    from index.registration_settings import CLOUD_FIELDS

    return tuple(getattr(config, name) for name in CLOUD_FIELDS)


def _register_ranks(query, ranked_clouds: list, cfg, verify_candidates, scores: tuple,
                    poses: list | None = None) -> None:
    """Register ``query`` onto the ``(rank, cloud)`` pairs (None clouds skipped; ``poses``, the
    candidates' poses in the map, alongside) and write each rank's inliers, fitness and transform
    into ``scores`` = (inliers, fitness, transforms, results)."""
    inliers, fitness, transforms, kept = scores
    usable = [(n, j, c) for n, (j, c) in enumerate(ranked_clouds) if c is not None]
    if usable:
        results = verify_candidates(query, [c for _, _, c in usable], cfg,
                                    poses=None if poses is None else [poses[n] for n, _, _ in usable])
        for (_, j, _), r in zip(usable, results, strict=True):
            inliers[j], fitness[j], transforms[j], kept[j] = r.inliers, r.fitness, r.transform, r


def order_near_pose(positions: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Indices of ``positions`` (m, 3) by distance from ``position``, nearest first; ties keep
    their given order (the registration score's)."""
    d = np.linalg.norm(np.asarray(positions, np.float64) - np.asarray(position, np.float64), axis=1)
    return np.argsort(d, kind="stable")


