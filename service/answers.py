"""From a descriptor search (and, where asked, its registration) to the answer a client acts on.

The search proposes candidates; :func:`verify_matches` registers the top ``verify_k`` against
the query's raw points (:func:`index.verification.verify`), re-ranks them by that check and
gives the scan's 6-DoF pose, a status and a calibrated confidence. Candidates past ``verify_k``
keep their descriptor order after the verified ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from index.records import quaternion_from_matrix, yaw_from_quaternion
from service.schemas import Answer, Check, Match, Orientation, Pose, Position


@dataclass(frozen=True)
class Verified:
    """The re-ranked matches and what verification concluded."""

    matches: list[Match]
    status: str
    confidence: float
    pose: Pose | None
    fitness: float | None
    inliers: int | None
    scale: str | None
    ms: float  # verification after the search (the query's features included where computed here)
    features_ms: float = 0.0  # the query's features, where computed before (beside the encoder)


def pose_of(matrix: np.ndarray) -> Pose:
    """A 4x4 sensor-to-map transform as the API's pose (matrix, position, quaternion, yaw)."""
    qw, qx, qy, qz = quaternion_from_matrix(matrix[:3, :3])
    x, y, z = (float(v) for v in matrix[:3, 3])
    return Pose(matrix=[[float(v) for v in row] for row in matrix], position=Position(x=x, y=y, z=z),
                orientation=Orientation(qw=qw, qx=qx, qy=qy, qz=qz, yaw=yaw_from_quaternion(qw, qx, qy, qz)))


def verify_matches(index: Any, query: Any, matches: list[Match], verify_k: int,
                   threads: int = 1, descriptor: np.ndarray | None = None, more_k: int = 0) -> Verified:
    """Register the query against its top ``verify_k`` matches and re-rank them (CPU work).

    ``query`` is the raw scan, or its registration features computed earlier
    (:func:`index.verification.prepare_query`, the service's: beside the encoder). Where the top
    ``verify_k`` leave it unknown, the matches up to rank ``more_k`` are registered too.

    ``descriptor`` (the query's) scores an entry that verification adds at the verified pose, one
    the search did not return (:func:`index.verification.verify`); without it such an entry is
    left out of the matches.
    """
    from index.verification import PreparedQuery, verify

    head = matches[:verify_k]
    verdict = verify(index, query, [m.id for m in head], calibration=index.calibration,
                     workers=threads, more_ids=[m.id for m in matches[verify_k:more_k]])
    by_id = {m.id: m for m in matches}  # an entry added at the pose may be a match past verify_k
    rank_of = {m.id: n for n, m in enumerate(matches, start=1)}
    added = [c.id for c in verdict.candidates if c.id not in by_id]
    if added:
        by_id.update(_matches_at_pose(index, added, descriptor))
    checked = []
    for c in verdict.candidates:
        if c.id not in by_id:
            continue
        check = Check(rank_before=c.rank_before + 1 if c.rank_before >= 0 else rank_of.get(c.id, 0),
                      inliers=c.inliers, fitness=c.fitness,
                      rmse=c.rmse if math.isfinite(c.rmse) else None, confidence=c.confidence)
        checked.append(by_id[c.id].model_copy(update={"check": check}))
    seen = {m.id for m in checked}
    rest = [m for m in matches if m.id not in seen]  # unchecked: no stored cloud, or past verify_k
    reranked = [m.model_copy(update={"rank": n}) for n, m in enumerate(checked + rest, start=1)]
    best = verdict.best  # the pose's candidate; a matched answer lists the entry nearest it first
    trusted = verdict.status in ("matched", "ambiguous")
    pose = pose_of(best.pose) if best is not None and best.pose is not None and trusted else None
    scale = None if best is None else ("metric" if best.metric else "normalised")
    return Verified(reranked, verdict.status, verdict.confidence, pose,
                    None if best is None else best.fitness, None if best is None else best.inliers,
                    scale, verdict.verify_ms, query.ms if isinstance(query, PreparedQuery) else 0.0)


def _matches_at_pose(index: Any, ids: list[int], descriptor: np.ndarray | None) -> dict[int, Match]:
    """Matches for entries the search did not return, scored by the query's descriptor."""
    from model.spec import DESCRIPTOR_SPEC
    from service.routers.common import to_submap

    scores = index.scores(descriptor, ids) if descriptor is not None else {}
    out = {}
    for r in index.metadata(ids):
        if r is None or r.id not in scores:
            continue
        sc = scores[r.id]
        out[r.id] = Match(**to_submap(r, index).model_dump(), rank=0, score=sc,
                          distance=float(DESCRIPTOR_SPEC.distance_from_score(sc)))
    return out


def answer_of(matches: list[Match], verified: Verified | None) -> Answer:
    """The best match as the answer, with verification's findings where it ran."""
    best = matches[0]
    answer = Answer(submap_id=best.id, score=best.score, position=best.position,
                    orientation=best.orientation)
    if verified is None:
        return answer
    return answer.model_copy(update={
        "status": verified.status, "confidence": verified.confidence, "pose": verified.pose,
        "fitness": verified.fitness, "inliers": verified.inliers, "scale": verified.scale})
