"""The confidence of a verified candidate: a small logistic model over registration features.

A raw inlier count does not separate right answers from wrong ones on its own (issue 12: on
the seed-11 town 22-60% of ``matched`` answers were wrong). What tells them apart, measured on
simulated and real revisits, is a handful of facts registration already gives
(:func:`candidate_features`):

- ``log_inliers``: log(1 + consistent feature matches);
- ``inlier_ratio``: inliers / mutual feature matches weighed (a right pose explains a larger
  share of them than a lucky fit through a repeated facade);
- ``fitness``: share of the candidate's points the aligned query explains (overlap);
- ``rmse``: of those points, metres (capped at :data:`RMSE_CAP_M`);
- ``runner_up``: log(1 + the inliers of the best candidate at *another* place, farther than
  ``AMBIGUOUS_DISTANCE_M`` from this one) minus ``log_inliers``: near 0 when something else
  fits as well, very negative when this candidate stands alone;
- ``support``: how many other candidates put the query at the same pose (within
  :data:`AGREE_M` and :data:`AGREE_DEG`): neighbouring entries of a right place agree;
- ``offset_m``: the registered distance from the entry to the query (capped at
  :data:`OFFSET_CAP_M`): a correct registration of a scan 30 m from the nearest entry is a
  right pose but not "this place is in the map";
- ``rival``: as ``runner_up``, but the rival is the best candidate that puts the *query*
  elsewhere (its pose disagrees by more than the uncalibrated order's 2 m / 10 deg,
  :data:`registration.verify.AGREE_M`), wherever its entry lies: an entry 12 m along the street
  that registers the query at the same pose confirms the answer, while ``runner_up`` counts it
  a rival (measured: the right answers an uncalibrated map left ``unknown`` had ``runner_up``
  near 0). Candidates without a pose fall back on ``runner_up``'s rule.

``rpr-index calibrate`` fits the weights (:func:`fit_logistic_model`) on the map's own revisits
and stores ``{"model": "logistic", "features", "mean", "scale", "weights", "bias",
"threshold", ...}`` in the manifest's ``calibration``; :func:`confidence` applies it. Manifests
written before (``{"a", "b", "feature": "inliers", "threshold"}``) keep their meaning: a
logistic of one feature.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from registration import pose_agreement
from registration.verify import AGREE_DEG as RIVAL_AGREE_DEG  # the uncalibrated order's tolerances
from registration.verify import AGREE_M as RIVAL_AGREE_M

FEATURES: tuple[str, ...] = ("log_inliers", "inlier_ratio", "fitness", "rmse", "runner_up", "support", "offset_m",
                             "rival")
AMBIGUOUS_DISTANCE_M = 10.0  # two candidates farther apart than this are different places
AGREE_M = 1.0  # two candidates' poses of the query closer than this (and AGREE_DEG) agree
AGREE_DEG = 5.0
RMSE_CAP_M = 2.0
OFFSET_CAP_M = 50.0
MODEL = "logistic"


@dataclass(frozen=True)
class Scored:
    """What :func:`candidate_features` needs of one registered candidate.

    Attributes:
        inliers, correspondences, fitness, rmse: the registration's scores.
        offset_m: registered entry-to-query distance in metres (NaN: unknown scale).
        position: the entry's stored position (x, y, z), map frame.
        pose: the query's 4x4 pose in the map frame through this candidate (None: no metric pose).
    """

    inliers: int
    correspondences: int
    fitness: float
    rmse: float
    offset_m: float
    position: tuple[float, float, float]
    pose: np.ndarray | None


def candidate_features(candidates: Sequence[Scored]) -> np.ndarray:
    """(n, len(FEATURES)) features of each candidate of one query, in :data:`FEATURES` order."""
    n = len(candidates)
    out = np.zeros((n, len(FEATURES)), np.float64)
    if not n:
        return out
    pos = np.array([c.position for c in candidates], np.float64)
    log_inl = np.log1p(np.array([max(c.inliers, 0) for c in candidates], np.float64))
    apart = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2) > AMBIGUOUS_DISTANCE_M
    agree = pose_agreement([c.pose for c in candidates], AGREE_M, AGREE_DEG)
    has_pose = np.array([c.pose is not None for c in candidates], bool)
    # elsewhere: both have poses and they disagree; else (no pose) the entries lie apart
    elsewhere = np.where(np.outer(has_pose, has_pose),
                         ~pose_agreement([c.pose for c in candidates], RIVAL_AGREE_M, RIVAL_AGREE_DEG), apart)
    for i, c in enumerate(candidates):
        others = log_inl[apart[i]]
        runner = float(others.max()) if len(others) else 0.0
        rivals = log_inl[elsewhere[i]]
        rival = float(rivals.max()) if len(rivals) else 0.0
        support = int(agree[i].sum()) - 1 if c.pose is not None else 0  # the others that agree
        rmse = c.rmse if math.isfinite(c.rmse) else RMSE_CAP_M
        offset = c.offset_m if math.isfinite(c.offset_m) else 0.0
        out[i] = (log_inl[i], c.inliers / max(c.correspondences, 1), c.fitness, min(rmse, RMSE_CAP_M),
                  runner - log_inl[i], float(support), min(offset, OFFSET_CAP_M), rival - log_inl[i])
    return out


def _sigmoid(z: np.ndarray | float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))


def confidence(features: np.ndarray, calibration: dict, *, inliers: Sequence[int] | None = None,
               fitness: Sequence[float] | None = None) -> np.ndarray:
    """Confidence in [0, 1] of each row of ``features`` under ``calibration``.

    A calibration with ``"model": "logistic"`` weighs the standardised features it names; an
    older one (``a``, ``b`` and one ``feature``, ``inliers`` or ``fitness``) is a logistic of
    that score alone, taken from ``inliers`` / ``fitness`` (or the features where not given).
    """
    x = np.atleast_2d(np.asarray(features, np.float64))
    if calibration.get("model") == MODEL:
        names = list(calibration["features"])
        unknown = [f for f in names if f not in FEATURES]
        if unknown:
            raise ValueError(f"calibration names unknown features {unknown}; known: {', '.join(FEATURES)}")
        cols = x[:, [FEATURES.index(f) for f in names]]
        z = ((cols - np.asarray(calibration["mean"])) / np.asarray(calibration["scale"])) @ np.asarray(
            calibration["weights"]) + float(calibration["bias"])
        return _sigmoid(z)
    # the one-feature logistic of manifests calibrated before the model existed
    if calibration.get("feature", "inliers") == "inliers":
        score = np.asarray(inliers, np.float64) if inliers is not None else np.expm1(x[:, FEATURES.index("log_inliers")])
    else:
        score = np.asarray(fitness, np.float64) if fitness is not None else x[:, FEATURES.index("fitness")]
    return _sigmoid(float(calibration["a"]) * score + float(calibration["b"]))


def fit_logistic_model(x: np.ndarray, y: np.ndarray, names: Sequence[str] = FEATURES, l2: float = 1.0,
                       iterations: int = 100) -> dict:
    """An L2-damped logistic regression of ``y`` on the standardised columns of ``x`` (Newton).

    Args:
        x: (n, len(FEATURES)) from :func:`candidate_features`.
        y: (n,) bool, the candidate was the right place.
        names: the features used (a subset of :data:`FEATURES`).
        l2: ridge on the standardised weights; keeps the fit finite when the classes separate.

    Returns:
        ``{"model", "features", "mean", "scale", "weights", "bias"}`` (JSON-ready).
    """
    x = np.atleast_2d(np.asarray(x, np.float64))
    y = np.asarray(y, np.float64)
    if len(x) != len(y) or not len(y):
        raise ValueError(f"features and labels differ in length or are empty: {len(x)} and {len(y)}")
    cols = x[:, [FEATURES.index(f) for f in names]]
    mean = cols.mean(axis=0)
    scale = cols.std(axis=0)
    scale[scale < 1e-9] = 1.0  # a constant column: weight stays ~0 under the ridge
    z = (cols - mean) / scale
    a = np.hstack([z, np.ones((len(z), 1))])
    w = np.zeros(a.shape[1])
    ridge = np.full(a.shape[1], float(l2))
    ridge[-1] = 1e-6  # the bias is not damped
    for _ in range(iterations):
        p = _sigmoid(a @ w)
        grad = a.T @ (p - y) + ridge * w
        hess = (a * (p * (1 - p) + 1e-9)[:, None]).T @ a + np.diag(ridge)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return {"model": MODEL, "features": list(names), "mean": mean.tolist(), "scale": scale.tolist(),
            "weights": w[:-1].tolist(), "bias": float(w[-1])}


def out_of_fold(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0,
                **fit_kw) -> np.ndarray:
    """Confidences of each row from a model fitted without its group's rows (k-fold by group).

    The threshold for a target precision is chosen on these, not on the fit's own rows: a
    model scored on what it was fitted on looks more precise than it will be.
    """
    groups = np.asarray(groups)
    uniq = np.unique(groups)
    rng = np.random.default_rng(seed)
    fold_of = dict(zip(uniq.tolist(), rng.permutation(len(uniq)) % max(2, folds), strict=True))
    f = np.array([fold_of[g] for g in groups.tolist()])
    out = np.full(len(y), np.nan)
    y = np.asarray(y, bool)
    for k in np.unique(f):
        train = f != k
        if train.sum() == 0 or y[train].all() or not y[train].any():
            out[~train] = y[train].mean() if train.any() else 0.5
            continue
        out[~train] = confidence(x[~train], fit_logistic_model(x[train], y[train], **fit_kw))
    return out
