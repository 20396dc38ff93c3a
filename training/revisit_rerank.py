"""Re-ranking in the revisit protocol: each query's descriptor top-k ordered by registration.

What ``POST /localize`` does with ``verify=true``, on the revisit protocol's own candidates:
the query scan and each of its top ``k`` candidate scans (both turned as the rotation setting
turns them) are registered (:func:`registration.verify_candidates`, the service's settings),
and the ``k`` are re-ordered by inlier count, then fitness, then descriptor rank: the order of
the service's default (inlier) calibration. Ranks beyond ``k`` keep the descriptor's order, so
recall@k and beyond are unchanged and recall@1 after re-ranking is bounded by recall@k before.

The top-1 "distance" of the re-ranked answer (what the precision-recall curve thresholds) is
minus its inlier count: more inliers, a more confident answer.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

log = logging.getLogger(__name__)

DEFAULT_RERANK_K = 10


def rerank_by_registration(scans: Sequence, setting, found: Sequence[np.ndarray], k: int = DEFAULT_RERANK_K,
                           seed: int = 0, config=None, progress: bool = False
                           ) -> tuple[list[np.ndarray], np.ndarray]:
    """Each query's top ``k`` re-ordered by registration onto the query.

    Args:
        scans: the protocol's scans (:class:`training.revisit.Scan`), indexed like ``found``.
        setting: the :class:`~model.rotation.RotationSetting` the descriptors were computed under;
            every scan is turned the same way here.
        found: per query, candidate indices best first (:func:`training.revisit.search_candidates`).
        k: how many of each list are registered and re-ordered.
        config: :class:`registration.RegistrationConfig` (default: the service's).

    Returns:
        (found re-ordered, top-1 score as a distance: minus its inliers; NaN without an answer).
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
    cfg = config or RegistrationConfig()
    limit_blas_threads(1)  # small products: one BLAS thread is fastest (registration/verify.py)
    clouds: dict[int, object] = {}

    def cloud(i: int):
        if i not in clouds:
            s = scans[i]
            try:
                clouds[i] = prepare(rotated_scan(s.read(), rotation_of(setting, s.key, seed)), cfg)
            except RegistrationInputError as e:
                log.warning("%s: not registered under %s (%s)", s.key, setting.label, e)
                clouds[i] = None
        return clouds[i]

    out: list[np.ndarray] = []
    top1 = np.full(len(found), np.nan)
    bar = _bar(sum(1 for f in found if len(f)), f"re-ranking ({setting.label})", progress)
    for i, cand in enumerate(found):
        cand = np.asarray(cand)
        if not len(cand):
            out.append(cand)
            continue
        head, tail = cand[:k], cand[k:]
        query = cloud(i)
        stored = [(j, cloud(int(c))) for j, c in enumerate(head.tolist())]
        usable = [(j, c) for j, c in stored if c is not None]
        inliers = np.zeros(len(head), np.int64)
        fitness = np.zeros(len(head))
        if query is not None and usable:
            results = verify_candidates(query, [c for _, c in usable], cfg)
            for (j, _), r in zip(usable, results, strict=True):
                inliers[j], fitness[j] = r.inliers, r.fitness
        order = sorted(range(len(head)), key=lambda j: (-inliers[j], -fitness[j], j))
        out.append(np.concatenate([head[order], tail]))
        top1[i] = -float(inliers[order[0]])
        bar.update(1)
    bar.close()
    return out, top1
