"""Fine alignment with small_gicp (GICP or point-to-plane ICP), from the global estimate.

small_gicp (Koide, 2024; C++ with a pybind11 wheel of ~0.4 MB) was measured faster here than
a numpy/scipy ICP of our own by an order of magnitude (see ``bench/registration.py``). Its
search structures for a cloud (point cloud object, k-d tree, covariances) are built once per
:class:`~registration.features.RegCloud` and cached on it, so a query registered against ten
candidates as the *target* builds them once.

small_gicp runs single-threaded here on purpose: its OpenMP path was 10x *slower* on this
2-core machine with another process busy (measured 9 ms -> 120 ms for one pair), and the
service already runs one request per core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import small_gicp

from registration.features import RegCloud
from registration.gicp import gicp, prepare_gicp_target

GICP_NEIGHBOURS = 10  # neighbours of a point's covariance and normal (small_gicp)
FINE_BACKENDS = ("rpr", "small_gicp")


@dataclass(frozen=True)
class FineResult:
    """small_gicp's answer: ``transform`` (4x4, source -> target), iterations, converged."""

    transform: np.ndarray
    iterations: int
    converged: bool


def gicp_structures(points: np.ndarray, k: int = GICP_NEIGHBOURS) -> tuple[small_gicp.PointCloud, small_gicp.KdTree]:
    """small_gicp's PointCloud (with covariances and normals) and k-d tree of (N, 3) points."""
    pc = small_gicp.PointCloud(np.asarray(points, dtype=np.float64))
    tree = small_gicp.KdTree(pc)
    # Normals and covariances from one neighbour search: PLANE_ICP reads the normals of
    # the target, GICP the covariances of both sides.
    small_gicp.estimate_normals_covariances(pc, tree, k)
    return pc, tree


def _gicp_cloud(cloud: RegCloud, k: int) -> tuple[small_gicp.PointCloud, small_gicp.KdTree]:
    """The cloud's :func:`gicp_structures`, cached on it."""
    key = f"gicp:{k}"
    hit = cloud._cache.get(key)
    if hit is None:
        hit = gicp_structures(cloud.points, k)
        cloud._cache[key] = hit
    return hit


def prepare_target(cloud: RegCloud, method: str = "GICP", covariance_k: int = GICP_NEIGHBOURS,
                   *, backend: str = "small_gicp", max_correspondence_distance: float = 2.0) -> None:
    """Build ``cloud``'s search structures for the fine step now (before threads share it as
    a target): small_gicp's, or the cell grid of the ``"rpr"`` GICP."""
    if method == "none":
        return
    if method == "GICP" and backend == "rpr":
        prepare_gicp_target(cloud, max_correspondence_distance)
    else:
        _gicp_cloud(cloud, covariance_k)


def fine_align(
    source: RegCloud,
    target: RegCloud,
    init: np.ndarray,
    *,
    method: str = "GICP",
    max_correspondence_distance: float = 2.0,
    max_iterations: int = 20,
    covariance_k: int = GICP_NEIGHBOURS,
    backend: str = "rpr",
) -> FineResult:
    """Refine ``init`` (source -> target) by GICP or point-to-plane ICP.

    Args:
        source, target: prepared clouds.
        init: 4x4 initial source -> target transform (the global estimate).
        method: ``"GICP"`` or ``"PLANE_ICP"`` (small_gicp's names).
        max_correspondence_distance: metres; pairs farther apart are ignored, which is also
            what keeps the non-overlapping parts of two scans from pulling the estimate.
        max_iterations: Gauss-Newton iterations at most (it usually converges in 4-8).
        covariance_k: neighbours for small_gicp's covariances and normals.
        backend: GICP by ``"rpr"`` (:func:`registration.gicp.gicp`: the clouds' own normals,
            compiled, no neighbour search; the default) or by ``"small_gicp"`` (its own
            k-nearest covariances, the reference). PLANE_ICP always runs on small_gicp.

    Returns:
        A :class:`FineResult`.
    """
    if backend not in FINE_BACKENDS:
        raise ValueError(f"backend must be one of {FINE_BACKENDS}, got {backend!r}")
    if method == "GICP" and backend == "rpr":
        res = gicp(source, target, init, max_correspondence_distance=max_correspondence_distance,
                   max_iterations=max_iterations)
        if res is not None:
            return FineResult(res.transform, res.iterations, res.converged)
    tgt_pc, tgt_tree = _gicp_cloud(target, covariance_k)
    if method == "GICP":
        src_pc, _ = _gicp_cloud(source, covariance_k)
    else:
        # Point-to-plane ICP reads nothing of the source but its points: skip its neighbour
        # search (~3 ms for a KITTI scan), the reason to choose PLANE_ICP when time is short.
        src_pc = small_gicp.PointCloud(np.asarray(source.points, dtype=np.float64))
    res = small_gicp.align(
        tgt_pc,
        src_pc,
        tgt_tree,
        init_T_target_source=np.asarray(init, dtype=np.float64),
        registration_type=method,
        max_correspondence_distance=max_correspondence_distance,
        num_threads=1,
        max_iterations=max_iterations,
    )
    return FineResult(
        np.asarray(res.T_target_source, dtype=np.float64), int(res.iterations), bool(res.converged)
    )
