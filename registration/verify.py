"""Register two LiDAR clouds for any relative rotation, and score the result.

``register(source, target)`` = features (unless given prepared clouds) -> global estimate
(:mod:`registration.global_align`) -> fine alignment (:mod:`registration.fine_align`) ->
fitness and RMSE. ``verify_candidates(query, candidates)`` does the same for the top-k of a
place-recognition answer with the query's features and search structures built once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from registration.errors import RegistrationInputError
from registration.features import RegCloud, prepare_for_registration
from registration.fine_align import (
    FINE_BACKENDS,
    GICP_NEIGHBOURS,
    fine_align,
    gicp_structures,
    prepare_target,
)
from registration.global_align import GlobalResult, estimate
from registration.grid import ParallelMap, serial_map
from registration.nearest import nearest_within, prepare_nearest


@dataclass(frozen=True)
class RegistrationConfig:
    """Settings of :func:`register`; the defaults are the ones measured in bench/registration.py.

    Attributes:
        voxel: voxel size in metres (every distance below defaults to a multiple of it).
        max_range: crop radius in metres around the sensor; None keeps all points.
        max_keypoints: points that carry FPFH descriptors (the least planar ones).
        feature_radius: FPFH radius, metres (None: 3 voxels).
        inlier_threshold: correspondence inlier distance, metres (None: 1.5 voxels).
        max_matches, n_seeds, consensus, ransac_samples: see :func:`global_align.estimate`.
        fine_method: ``"GICP"``, ``"PLANE_ICP"`` or ``"none"`` (global estimate only).
        fine_max_distance: fine alignment's correspondence distance, metres (None: 2 voxels).
        fine_iterations: most fine-alignment iterations.
        fine_backend: who runs GICP: ``"rpr"`` (:mod:`registration.gicp`, on the clouds' own
            normals, no neighbour search; the default) or ``"small_gicp"`` (its k-nearest
            covariances; PLANE_ICP always runs there). Measured on the 18 KITTI pairs of
            bench/registration.py: the same success and pose errors, the fine step ~3x cheaper.
        fine_min_inliers: the fine step runs only when the global estimate has at least this
            many inliers. From a wrong start GICP spends its whole iteration budget and more
            (measured: 195 ms for an unrelated pair against 7 ms for a revisit), and no fine
            step turns a 2-inlier guess into a verified match.
        fitness_distance: a source point counts for the fitness when a target point is this
            close after alignment, metres (None: 1 voxel).
        fine_candidates: in :func:`verify_candidates`, only this many candidates, those with
            the most global inliers, are refined by the fine step; the others keep their
            global estimate, scored the same way (None: all). The re-ranking is by inliers,
            which the global step already gives, and only the best candidate's pose is
            answered, so refining the rest of the list only costs time: one GICP instead of
            three was the same pose on every query of bench/registration.py and ~25% less
            verification time (the others' inliers move by at most 2 between their global and
            refined transforms).
        fine_order: which candidates ``fine_candidates`` picks: ``"inliers"``, the most global
            inliers (what a calibrated map's confidence was fitted on), or ``"support"``, the
            highest :func:`support` of the global estimate, each candidate scored first (the
            order an uncalibrated map answers in: refining its first candidate gives the pose
            answered; with ``"inliers"`` the pose of a candidate ranked first by support was
            often its rough global one, measured as 87.2 -> 84.8% of real Livox keyframes
            localised within 1 m and 5 deg). The scoring costs one fitness pass more per
            refined candidate.
        early_exit_inliers: in :func:`verify_candidates`, stop after the first candidate (in
            the order given, i.e. the descriptor's rank) whose global estimate has at least
            this many inliers; the candidates after it are not registered and come back with
            ``skipped=True`` and zero scores. None (the default) registers every candidate:
            an early exit trades the re-ranking among the rest (and noticing an ambiguous
            second place) for time, a choice for the caller.
        seed: RANSAC seed; the same seed gives the same result.
        level_min_tilt: degrees, or None (the default): a cloud whose ground plane is tilted
            more than this from its xy plane is voxelised on a grid levelled to that plane (the
            results are turned back into the cloud's frame; see
            :func:`~registration.features.prepare_for_registration`); None keeps the
            axis-aligned grid. Opt-in because the evidence is mixed: on 60 KITTI pairs 3-9
            frames apart (``bench/registration.py --wide``) 0 raised mean inliers from 24.5 to
            30.5 under SO(3) and from 31.1 to 34.0 unrotated, GICP poses 60/60 either way; on
            simulated towns the revisit protocol was about even; on the real handheld Livox
            keyframes the share of queries localised within 1 m fell from 83.4 to 74.9
            (``eval/revisit-rerank-real/``), the plane fit levelling some scans by a wall.
            Query and map should share the setting: levelling only one side gains nothing.
    """

    voxel: float = 1.0
    max_range: float | None = 60.0
    max_keypoints: int = 1000
    feature_radius: float | None = None
    inlier_threshold: float | None = None
    max_matches: int = 600
    n_seeds: int = 48
    consensus: int = 24
    ransac_samples: int = 400
    fine_method: str = "GICP"
    fine_max_distance: float | None = None
    fine_iterations: int = 20
    fine_backend: str = "rpr"
    fine_min_inliers: int = 5
    fitness_distance: float | None = None
    fine_candidates: int | None = 1
    fine_order: str = "inliers"
    early_exit_inliers: int | None = None
    seed: int = 0
    level_min_tilt: float | None = None

    def __post_init__(self) -> None:
        if not self.voxel > 0:
            raise RegistrationInputError(f"voxel must be positive, got {self.voxel}")
        if self.fine_method not in ("GICP", "PLANE_ICP", "none"):
            raise RegistrationInputError(
                f"fine_method must be 'GICP', 'PLANE_ICP' or 'none', got {self.fine_method!r}"
            )
        if self.fine_backend not in FINE_BACKENDS:
            raise RegistrationInputError(
                f"fine_backend must be one of {', '.join(FINE_BACKENDS)}, got {self.fine_backend!r}"
            )
        if self.max_keypoints < 3 or self.max_matches < 3:
            raise RegistrationInputError("max_keypoints and max_matches must be at least 3")
        if self.fine_candidates is not None and self.fine_candidates < 0:
            raise RegistrationInputError(
                f"fine_candidates must be None or at least 0, got {self.fine_candidates}"
            )
        if self.level_min_tilt is not None and not 0.0 <= self.level_min_tilt <= 180.0:
            raise RegistrationInputError(
                f"level_min_tilt must be None or 0-180 degrees, got {self.level_min_tilt}"
            )
        if self.fine_order not in FINE_ORDERS:
            raise RegistrationInputError(f"fine_order must be one of {', '.join(FINE_ORDERS)}, got {self.fine_order!r}")
        if self.early_exit_inliers is not None and self.early_exit_inliers < 1:
            raise RegistrationInputError(
                f"early_exit_inliers must be None or at least 1, got {self.early_exit_inliers}"
            )


FINE_ORDERS = ("inliers", "support")


def support(inliers: float, fitness: float) -> float:
    """A registration's inliers weighed by its fitness (the share of the query's points the
    alignment explains): the score an uncalibrated map orders its candidates by
    (``index.verification``) and, with ``fine_order="support"``, refines the first of.

    Inliers alone pick wrong answers that are 90- or 180-degree flips on symmetric streets: the
    repeated facades give many feature inliers, but the rest of the scan does not overlap (low
    fitness). The figures are in the CHANGELOG (issue 11, "support") and ``eval/revisit-support-*``.
    """
    return float(inliers) * float(fitness)


AGREE_M = 2.0  # two registrations place the query alike within this distance ...
AGREE_DEG = 10.0  # ... and this angle: loose enough for unrefined global estimates, tight beside flips (90+ deg) and other places (5+ m)


def agreeing_support(inliers: Sequence[float], fitness: Sequence[float], poses: Sequence[np.ndarray | None],
                     agree_m: float = AGREE_M, agree_deg: float = AGREE_DEG) -> np.ndarray:
    """Each registration's :func:`support` plus that of every other whose pose of the query
    (4x4, map frame; None: no pose) agrees with its own within ``agree_m`` and ``agree_deg``.

    Neighbouring map entries of the right place each register the query to the same pose; a
    wrong match (a flip on a symmetric street, a look-alike corner) stands alone or with a
    different pose. Measured in the CHANGELOG (issue 11, "agreeing support")."""
    return _grouped(inliers, fitness, poses, agree_m, agree_deg)[2]


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two 4x4 poses: the translation and the rotation angle of
    ``truth^-1 estimate``."""
    delta = np.linalg.inv(truth) @ estimate
    cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.arccos(cos)))


def pose_agreement(poses: Sequence[np.ndarray | None], agree_m: float, agree_deg: float) -> np.ndarray:
    """(n, n) bool: poses i and j (4x4) within ``agree_m`` metres and ``agree_deg`` degrees of each
    other; each agrees with itself, a None pose with nothing else. Also the calibrated model's
    ``support`` feature (:mod:`index.confidence`, its own tolerances)."""
    ok = np.array([p is not None for p in poses], bool)
    t = np.array([p[:3, 3] if p is not None else np.zeros(3) for p in poses], np.float64).reshape(-1, 3)
    r = np.array([p[:3, :3] if p is not None else np.eye(3) for p in poses], np.float64).reshape(-1, 3, 3)
    near = np.linalg.norm(t[:, None] - t[None], axis=2) <= agree_m
    cos = np.clip((np.einsum("aij,bij->ab", r, r) - 1.0) / 2.0, -1.0, 1.0)  # trace(Ra^T Rb) = 1 + 2 cos
    agree = near & (np.degrees(np.arccos(cos)) <= agree_deg) & np.outer(ok, ok)
    np.fill_diagonal(agree, True)
    return agree


def _grouped(inliers, fitness, poses, agree_m: float, agree_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(own support (n,), agreement (n, n) bool, agreeing support (n,))."""
    own = np.array([support(i, f) for i, f in zip(inliers, fitness, strict=True)], np.float64)
    agree = pose_agreement(poses, agree_m, agree_deg)
    return own, agree, agree.astype(np.float64) @ own


def support_order(inliers: Sequence[float], fitness: Sequence[float],
                  poses: Sequence[np.ndarray | None] | None = None) -> list[int]:
    """Positions of registrations by :func:`support`, then inliers, then position (the
    candidates' rank before): the order of an uncalibrated map's verified answer.

    With ``poses`` (each registration's pose of the query in the map frame, None where it has
    none), by :func:`agreeing_support` instead, except that the first is the best supported of
    the registrations that agree with the best agreed: the poses agreeing say which place, the
    best registration among them gives the pose (and is the one the fine step refines).
    """
    if poses is None:
        own = [support(i, f) for i, f in zip(inliers, fitness, strict=True)]
        return sorted(range(len(own)), key=lambda i: (-own[i], -inliers[i], i))
    own, agree, group = _grouped(inliers, fitness, poses, AGREE_M, AGREE_DEG)
    order = sorted(range(len(own)), key=lambda i: (-group[i], -own[i], -inliers[i], i))
    if order:
        lead = min(np.flatnonzero(agree[order[0]]), key=lambda i: (-own[i], -inliers[i], i))
        order.remove(lead)
        order.insert(0, int(lead))
    return order


@dataclass(frozen=True)
class RegistrationResult:
    """The estimated source -> target transform and how well it holds.

    Attributes:
        transform: 4x4 float64; ``target ~ transform @ source`` (homogeneous coordinates).
        fitness: fraction of the source's voxel points with a target point within
            ``fitness_distance`` after alignment (0-1; overlap, not correctness alone).
        inliers: feature correspondences consistent with ``transform`` (within
            ``inlier_threshold``); the sharper signal for "same place or not".
        rmse: RMS distance of the points counted in ``fitness``, metres (inf if none).
        correspondences: mutual feature matches the global step considered.
        time_ms: wall time of this call, with a per-stage breakdown in ``stages_ms``
            (``features``, ``global``, ``fine``, ``score``).
        refined: whether the fine step ran on this transform (see ``fine_candidates``).
        skipped: not registered at all (``early_exit_inliers``): identity, zero scores.
    """

    transform: np.ndarray
    fitness: float
    inliers: int
    rmse: float
    correspondences: int
    time_ms: float
    stages_ms: dict[str, float] = field(default_factory=dict)
    refined: bool = False
    skipped: bool = False


def prepare(xyz: np.ndarray, config: RegistrationConfig | None = None, *,
            on_points: Callable[[np.ndarray], None] | None = None,
            parallel_map: ParallelMap = serial_map) -> RegCloud:
    """:func:`prepare_for_registration` with the settings of ``config`` (``on_points`` and
    ``parallel_map``: see there)."""
    cfg = config or RegistrationConfig()
    return prepare_for_registration(
        xyz,
        cfg.voxel,
        max_range=cfg.max_range,
        feature_radius=cfg.feature_radius,
        max_keypoints=cfg.max_keypoints,
        level_min_tilt=cfg.level_min_tilt,
        on_points=on_points,
        parallel_map=parallel_map,
    )


def _as_cloud(x: np.ndarray | RegCloud, cfg: RegistrationConfig, what: str,
              on_points: Callable[[np.ndarray], None] | None = None,
              parallel_map: ParallelMap = serial_map) -> RegCloud:
    if isinstance(x, RegCloud):
        if len(x.keypoints) < 3 or len(x) < 3:
            raise RegistrationInputError(
                f"{what}: a prepared cloud with {len(x.keypoints)} keypoints, at least 3 needed"
            )
        return x
    try:
        return prepare(x, cfg, on_points=on_points, parallel_map=parallel_map)
    except RegistrationInputError as e:
        raise RegistrationInputError(f"{what}: {e}") from None


def register(
    source: np.ndarray | RegCloud,
    target: np.ndarray | RegCloud,
    config: RegistrationConfig | None = None,
) -> RegistrationResult:
    """Estimate the rigid transform taking ``source`` onto ``target``, for any rotation.

    Args:
        source: (N, 3) or (N, 4) points in metres, or a cloud from :func:`prepare` /
            :func:`prepare_for_registration` (e.g. a map entry's stored features).
        target: the same kinds. Prepared clouds are reused as they are (their voxel settings
            should match ``config``), and their search structures are cached on them.
        config: settings; default :class:`RegistrationConfig`.

    Returns:
        A :class:`RegistrationResult`. Clouds of different places are not an error: they give a
        low ``fitness`` and few ``inliers``.

    Raises:
        RegistrationInputError: (a ``ValueError``) bad shape, NaN or infinite coordinates, or
            too few points after cropping and downsampling.
    """
    cfg = config or RegistrationConfig()
    t0 = time.perf_counter()
    src = _as_cloud(source, cfg, "source")
    tgt = _as_cloud(target, cfg, "target")
    features_ms = (time.perf_counter() - t0) * 1e3
    return _finish(src, tgt, _global(src, tgt, cfg), cfg, features_ms)


def _threshold(cfg: RegistrationConfig) -> float:
    return cfg.inlier_threshold if cfg.inlier_threshold is not None else 1.5 * cfg.voxel


def _fine_distance(cfg: RegistrationConfig) -> float:
    return cfg.fine_max_distance if cfg.fine_max_distance is not None else 2.0 * cfg.voxel


def _uses_small_gicp(cfg: RegistrationConfig) -> bool:
    """Whether the fine step needs small_gicp's structures (PLANE_ICP, or its GICP)."""
    return cfg.fine_method == "PLANE_ICP" or (cfg.fine_method == "GICP" and cfg.fine_backend == "small_gicp")


def _global(src: RegCloud, tgt: RegCloud, cfg: RegistrationConfig) -> tuple[GlobalResult, float]:
    """The global estimate of ``src -> tgt`` and the milliseconds it took."""
    t0 = time.perf_counter()
    glob = estimate(
        src.keypoint_xyz,
        tgt.keypoint_xyz,
        src.features,
        tgt.features,
        inlier_threshold=_threshold(cfg),
        max_matches=cfg.max_matches,
        n_seeds=cfg.n_seeds,
        consensus=cfg.consensus,
        ransac_samples=cfg.ransac_samples,
        seed=cfg.seed,
        tgt_norms=tgt.feature_norms,
    )
    return glob, (time.perf_counter() - t0) * 1e3


def _finish(src: RegCloud, tgt: RegCloud, stage: tuple[GlobalResult, float],
            cfg: RegistrationConfig, features_ms: float, refine: bool = True) -> RegistrationResult:
    """Refine a global estimate (``refine`` and enough inliers) and score the transform."""
    glob, global_ms = stage
    thr = _threshold(cfg)
    t2 = time.perf_counter()
    transform = glob.transform
    refined = refine and cfg.fine_method != "none" and glob.inliers >= max(3, cfg.fine_min_inliers)
    if refined:
        dmax = _fine_distance(cfg)
        transform = fine_align(
            src,
            tgt,
            transform,
            method=cfg.fine_method,
            max_correspondence_distance=dmax,
            max_iterations=cfg.fine_iterations,
            backend=cfg.fine_backend,
        ).transform
    t3 = time.perf_counter()
    # Score the final transform: fitness/RMSE on all voxel points, inliers on the matches.
    fdist = cfg.fitness_distance if cfg.fitness_distance is not None else cfg.voxel
    pts = np.asarray(src.points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    d = nearest_within(tgt, pts, fdist)
    close = np.isfinite(d)
    fitness = float(close.mean())
    rmse = float(np.sqrt(np.mean(d[close] ** 2))) if close.any() else float("inf")
    if glob.correspondences:
        s = src.keypoint_xyz[glob.src_idx] @ transform[:3, :3].T + transform[:3, 3]
        inliers = int((np.linalg.norm(s - tgt.keypoint_xyz[glob.tgt_idx], axis=1) < thr).sum())
    else:
        inliers = 0
    t4 = time.perf_counter()
    ms = {
        "features": features_ms,
        "global": global_ms,
        "fine": (t3 - t2) * 1e3,
        "score": (t4 - t3) * 1e3,
    }
    return RegistrationResult(
        transform=transform,
        fitness=fitness,
        inliers=inliers,
        rmse=rmse,
        correspondences=glob.correspondences,
        time_ms=sum(ms.values()),
        stages_ms=ms,
        refined=refined,
    )


def verify_candidates(
    query: np.ndarray | RegCloud,
    candidates: list[RegCloud],
    config: RegistrationConfig | None = None,
    workers: int = 1,
    poses: Sequence[np.ndarray | None] | None = None,
) -> list[RegistrationResult]:
    """Register a query against each of a place-recognition answer's candidates.

    The query's features are computed once (if raw points are given) and each candidate is
    registered as the *source* onto the query as the *target*, so the query's k-d trees and
    small_gicp structures are built once for all candidates; the transforms returned are then
    inverted, so each result's ``transform`` takes **query** points into the **candidate's**
    frame (the query's pose in the candidate frame), as ``register(query, candidate)`` would.
    ``fitness`` is the fraction of the *candidate's* points the aligned query explains.

    A cascade: every candidate gets the global estimate (unless ``config.early_exit_inliers``
    stops the list early); only the ``config.fine_candidates`` with the most global inliers are
    refined by the fine step (see :class:`RegistrationConfig`).

    Args:
        query: raw (N, 3) points or a prepared cloud.
        candidates: prepared clouds (e.g. :meth:`RegCloud.from_compact` of stored entries).
        config: settings; default :class:`RegistrationConfig`.
        workers: threads registering candidates side by side. A candidate's global step is
            one BLAS product and three compiled calls without the GIL (~90% of its time), so
            candidates overlap; small_gicp holds the GIL (measured: a Python thread runs at a
            tenth of its speed beside its covariance estimation), so with a second worker the
            query's small_gicp structures are built while the query's FPFH runs (compiled, no
            GIL) instead of after the global steps; the results are bit for bit those of one
            worker (tested). Limit numpy's BLAS to one thread per worker
            (:func:`limit_blas_threads`).
        poses: each candidate's pose in the map frame (4x4; None: unknown). With
            ``config.fine_order="support"`` the fine step then goes to the first by
            :func:`agreeing_support` of the global estimates, the order the answer will take.

    Returns:
        One :class:`RegistrationResult` per candidate, in the candidates' order; the query's
        feature time is included in the first result's ``time_ms``.
    """
    cfg = config or RegistrationConfig()
    raw_query = not isinstance(query, RegCloud)
    with _pool(workers, max(len(candidates), 2 if raw_query else 1)) as (run, submit):
        t0 = time.perf_counter()
        # With a second worker, the query's small_gicp structures (which hold the GIL, ~4 ms)
        # are built while the query's FPFH (compiled, no GIL) runs: the same structures the
        # fine step would build on the same points, only earlier.
        gicp_future: list[Future] = []
        on_points = None
        if submit is not None and raw_query and candidates and _uses_small_gicp(cfg):
            def on_points(points: np.ndarray) -> None:
                gicp_future.append(submit(gicp_structures, points, GICP_NEIGHBOURS))
        # With two workers the query's pair search, normals and SPFH run in halves side by side.
        q = _as_cloud(query, cfg, "query", on_points, parallel_map=run)
        prep_ms = (time.perf_counter() - t0) * 1e3
        if not candidates:
            return []
        # the query's shared structures, built before threads read them
        prepare_nearest(q, cfg.fitness_distance if cfg.fitness_distance is not None else cfg.voxel)
        q.keypoint_xyz, q.feature_norms  # noqa: B018 - cached on first use
        if cfg.early_exit_inliers is None:
            stages = run(lambda c: _global(c, q, cfg), candidates)
        else:
            stages = []  # in rank order, one at a time: the point is to stop early
            for c in candidates:
                stages.append(_global(c, q, cfg))
                if stages[-1][0].inliers >= cfg.early_exit_inliers:
                    break
        done = len(stages)
        coarse = None
        if cfg.fine_order == "support" and cfg.fine_candidates is not None:
            # score every global estimate first: the fine step goes to the best supported
            coarse = run(lambda i: _finish(candidates[i], q, stages[i], cfg, 0.0, refine=False), list(range(done)))
            seen = None if poses is None else [  # the query's pose in the map by each global estimate
                None if poses[i] is None else poses[i] @ np.linalg.inv(coarse[i].transform) for i in range(done)]
            order = support_order([r.inliers for r in coarse], [r.fitness for r in coarse], seen)
        else:
            order = sorted(range(done), key=lambda i: -stages[i][0].inliers)
        fine = set(order if cfg.fine_candidates is None else order[: cfg.fine_candidates])
        if gicp_future:
            q._cache.setdefault(f"gicp:{GICP_NEIGHBOURS}", gicp_future[0].result())
        if cfg.fine_method != "none" and fine:
            prepare_target(q, cfg.fine_method, backend=cfg.fine_backend,
                           max_correspondence_distance=_fine_distance(cfg))
        if coarse is None:
            results = run(lambda i: _finish(candidates[i], q, stages[i], cfg, 0.0, refine=i in fine),
                          list(range(done)))
        else:
            again = sorted(fine)
            refined = dict(zip(again, run(lambda i: _finish(candidates[i], q, stages[i], cfg, 0.0, refine=True),
                                          again), strict=True))
            results = [refined.get(i, coarse[i]) for i in range(done)]
    results += [
        RegistrationResult(np.eye(4), 0.0, 0, float("inf"), 0, 0.0,
                           {"features": 0.0, "global": 0.0, "fine": 0.0, "score": 0.0},
                           skipped=True)
        for _ in range(done, len(candidates))
    ]
    out = []
    for i, r in enumerate(results):
        extra = prep_ms if i == 0 else 0.0
        stages_ms = dict(r.stages_ms)
        stages_ms["features"] += extra
        out.append(
            RegistrationResult(
                transform=np.linalg.inv(r.transform),
                fitness=r.fitness,
                inliers=r.inliers,
                rmse=r.rmse,
                correspondences=r.correspondences,
                time_ms=r.time_ms + extra,
                stages_ms=stages_ms,
                refined=r.refined,
                skipped=r.skipped,
            )
        )
    return out


@contextmanager
def _pool(workers: int, n: int):
    """``(run, submit)``: ``run(fn, items) -> list`` in order, in this thread or on ``workers``
    threads; ``submit`` is the pool's (None without one)."""
    if workers <= 1 or n <= 1:
        yield (lambda fn, items: [fn(x) for x in items]), None
        return
    with ThreadPoolExecutor(max_workers=min(workers, n), thread_name_prefix="rpr-register") as pool:
        yield (lambda fn, items: list(pool.map(fn, items))), pool.submit


def limit_blas_threads(threads: int = 1) -> None:
    """Cap numpy's BLAS (OpenBLAS) thread team for this process.

    Registration multiplies small matrices (1000 x 33 features, <= 600 x 600 compatibility):
    OpenBLAS's threads cost more to wake than the product, and on a busy 2-core machine they
    spin against the work (measured: a query's global estimates 2x slower, its feature matches
    3x). The service and the CLIs call this once at start; it is process-wide (threadpoolctl).
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(threads), user_api="blas")
