"""Turn a raw LiDAR scan into the network's input, the way the benchmark's submaps were made.

Steps: crop to a radius around the sensor, remove the ground (a RANSAC plane fit, with a
height fallback), voxel-grid downsample, pick exactly ``n_points`` (seeded choice or
farthest-point), shift to zero mean, scale into the unit ball (so inside [-1, 1]).

Clouds already in benchmark form (exactly ``n_points`` points, zero mean, inside [-1, 1])
pass through untouched. Every step is deterministic for the same input.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from model.errors import PointCountError, ScanValueError

BENCHMARK_POINTS = 4096


@dataclass(frozen=True)
class PrepareConfig:
    """Parameters of :func:`prepare`; the defaults suit a Velodyne HDL-64E in a street."""

    n_points: int = BENCHMARK_POINTS
    min_points: int = 1024  # fewer real points than this after cropping cannot feed 1024 seeds
    crop_radius: float = 40.0  # metres, horizontal, around the sensor
    ground_threshold: float = 0.25  # metres above the fitted plane still counted as ground
    ransac_iterations: int = 60
    voxel_size: float = 0.2  # metres
    sampler: str = "random"  # "random" (seeded, fast) or "fps" (farthest-point, slower)
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def is_benchmark_form(points: np.ndarray, n_points: int = BENCHMARK_POINTS, tol: float = 1e-3) -> bool:
    """True for a cloud already in the benchmark's form (count, zero mean, inside [-1, 1])."""
    return (
        points.ndim == 2
        and points.shape == (n_points, 3)
        and bool(np.all(np.abs(points) <= 1.0 + 1e-6))
        and bool(np.all(np.abs(points.mean(axis=0)) < tol))
    )


def fit_ground_plane(points: np.ndarray, config: PrepareConfig) -> tuple[np.ndarray, float] | None:
    """RANSAC fit of a near-horizontal plane among the lowest points; (normal, offset) or None.

    The plane satisfies ``normal @ p + offset = 0`` with ``normal[2] > 0``.
    """
    if len(points) < 3:
        return None
    z = points[:, 2]
    low = points[z < np.percentile(z, 40)]  # ground lies among the lowest returns of a street scan
    if len(low) < 3:
        return None
    rng = np.random.default_rng(config.seed)
    best, best_inliers = None, 0
    sample = low if len(low) <= 20000 else low[rng.choice(len(low), 20000, replace=False)]
    for _ in range(config.ransac_iterations):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal = normal / norm
        if normal[2] < 0:
            normal = -normal
        if normal[2] < 0.9:  # ignore walls and steep slopes: ground is within ~25 degrees of level
            continue
        offset = -normal @ a
        inliers = int((np.abs(sample @ normal + offset) < config.ground_threshold).sum())
        if inliers > best_inliers:
            best, best_inliers = (normal, offset), inliers
    if best is None:
        return None
    # refine by least squares on the inliers
    normal, offset = best
    inl = sample[np.abs(sample @ normal + offset) < config.ground_threshold]
    if len(inl) >= 3:
        centroid = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
        n = vt[-1] / np.linalg.norm(vt[-1])
        if n[2] < 0:
            n = -n
        if n[2] >= 0.9:
            normal, offset = n, -n @ centroid
    return normal, float(offset)


def remove_ground(points: np.ndarray, config: PrepareConfig) -> np.ndarray:
    """Drop points on or below the fitted ground plane (or below a height fallback)."""
    plane = fit_ground_plane(points, config)
    if plane is None:
        # fallback: a fixed height above the lowest returns
        return points[points[:, 2] > np.percentile(points[:, 2], 5) + config.ground_threshold]
    normal, offset = plane
    return points[points @ normal + offset > config.ground_threshold]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel: the mean of the points that fall into it."""
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def _choose(points: np.ndarray, n: int, config: PrepareConfig) -> np.ndarray:
    """Exactly ``n`` points: a subset when there are more, seeded repeats when fewer."""
    rng = np.random.default_rng(config.seed)
    if len(points) >= n:
        if config.sampler == "fps":
            from model.geometry import farthest_point_sample

            return points[farthest_point_sample(points, n)]
        return points[np.sort(rng.choice(len(points), n, replace=False))]
    extra = rng.choice(len(points), n - len(points), replace=True)
    return np.concatenate([points, points[np.sort(extra)]], axis=0)


def normalize(points: np.ndarray) -> np.ndarray:
    """Shift to zero mean and scale by the largest radius, so the cloud fits the unit ball.

    Scaling by the radius (not the largest coordinate) keeps the step rotation-invariant.
    """
    centred = points - points.mean(axis=0)
    radius = np.linalg.norm(centred, axis=1).max()
    return centred / radius if radius > 0 else centred


def prepare(points: np.ndarray, config: PrepareConfig | None = None) -> np.ndarray:
    """Turn a raw scan (N, 3) into a (n_points, 3) float64 network input.

    Raises:
        ScanValueError: non-finite coordinates or a wrongly shaped array.
        PointCountError: fewer than ``config.min_points`` points survive cropping and ground removal.
    """
    config = config or PrepareConfig()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ScanValueError(f"expected an (N, 3) array of points, found shape {points.shape}")
    points = points[:, :3]
    if not np.isfinite(points).all():
        raise ScanValueError("points hold NaN or infinite coordinates")
    if is_benchmark_form(points, config.n_points):
        return points
    kept = points[np.hypot(points[:, 0], points[:, 1]) <= config.crop_radius]
    kept = remove_ground(kept, config) if len(kept) else kept
    if len(kept) < config.min_points:
        raise PointCountError(
            f"{len(kept)} points left after cropping to {config.crop_radius} m and removing the ground "
            f"(from {len(points)}); the encoder needs at least {config.min_points}")
    voxels = voxel_downsample(kept, config.voxel_size)
    source = voxels if len(voxels) >= config.n_points else kept  # too sparse for voxels: keep raw points
    return normalize(_choose(source, config.n_points, config))
