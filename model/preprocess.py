"""Turn a raw LiDAR scan into the network's input, the way the benchmark's submaps were made.

Steps: crop to a range around the sensor, remove the ground (a RANSAC plane fit, with a
height fallback), voxel-grid downsample, pick exactly ``n_points``, shift to zero mean, scale
into the unit ball (so inside [-1, 1]).

The result does not depend on how the scan is turned about the sensor, nor on the order of
its points (a sensor that faces another way also starts its sweep elsewhere); every step uses
only what a rotation about the sensor leaves unchanged:

- the crop keeps a shell of 3D range (``min_range`` .. ``crop_radius``), not a box on axes;
- the RANSAC sample is the set of points whose quantised range hashes below a threshold,
  ordered by that hash (not by their position in the array); the winning plane is refined to a
  fixed point of least squares on its inliers, so the plane is the same wherever it started;
- the voxel grid is laid in the cloud's own frame, anchored at the sensor: with
  ``gravity="known"`` the up axis and the principal horizontal direction of the ground-free
  cloud (a yaw fixes nothing else); with ``gravity="unknown"`` the normal of the ground plane
  it removed and the principal direction across it, or, where no plane was removed, its three
  principal axes; each principal axis signed by the skew of the cloud along it. The frame
  turns with the cloud, so each voxel holds the same points;
- the ``n_points`` voxels kept are those whose key *in that frame* hashes lowest (a seeded
  pseudo-random choice that a rotation cannot reorder); a rotation can only move points that
  lie within rounding error of a voxel face.

A scan that ground removal leaves with fewer than ``min_points`` (a narrow forward-looking
sensor on an open road) keeps its highest ground points up to ``min_points`` (the ground cut
lowered; heights above the plane turn with the cloud too); one with almost nothing above the
ground, or fewer than ``min_points`` in the range shell, is refused.

``gravity="known"`` (vehicles; the default) fits the ground as a near-level plane, so the whole
pipeline is invariant to yaw; ``gravity="unknown"`` (handheld, drones, tilted mounts) looks
for the largest plane in any orientation and removes it only when it holds at least
``ground_min_share`` of the points and passes within ``ground_max_distance`` of the sensor, so
the pipeline is invariant to every rotation in SO(3).

``sampler="random"`` and ``sampler="fps"`` are the pipeline before issue 11, kept bit for bit
so that an index built with it (its manifest records ``sampler``) prepares queries the same
way: horizontal crop, RANSAC on the sensor's z axis, an axis-aligned voxel grid, a seeded
sorted random choice (or farthest-point) — not rotation invariant.

Clouds already in benchmark form (exactly ``n_points`` points, zero mean, inside [-1, 1])
pass through untouched. Every step is deterministic for the same input.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numba
import numpy as np

from model.errors import ConfigError, PointCountError, ScanValueError

BENCHMARK_POINTS = 4096

SAMPLERS = ("hash", "farthest", "random", "fps")
LEGACY_SAMPLERS = ("random", "fps")  # the axis-dependent pipeline that indexes before issue 11 used
GRAVITY_MODES = ("known", "unknown")
UNKNOWN_UP_MODES = ("ground", "principal")

_RANSAC_SAMPLE = 8192  # points the plane hypotheses are drawn from and scored on
_RANGE_QUANTUM = 0.02  # metres: shells of range the RANSAC sample hashes (coarse: float32 rounding rarely crosses)
_IRLS_SAMPLE_STEPS = 100  # at most, on the RANSAC sample; it stops when the plane no longer moves
_IRLS_FULL_STEPS = 3  # then on all points
_FADE = 0.5  # metres over which frame weights rise from a cut (crop shell, ground)
_VOXEL_HALVINGS = 4  # a scan with fewer voxels than n_points is voxelised finer, at most this often
_MIN_STRUCTURE_SHARE = 0.25  # of min_points: the least a sparse scan must hold above the ground
_KEY_BITS = 21  # per axis in a packed voxel key
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


@dataclass(frozen=True)
class PrepareConfig:
    """Parameters of :func:`prepare`; the defaults suit a Velodyne HDL-64E in a street.

    The first eight fields are those of the manifests written before issue 11 (whose
    ``sampler`` is "random" or "fps", the legacy pipeline); the later ones have defaults, and
    :meth:`from_dict` loads old and new manifests alike.
    """

    n_points: int = BENCHMARK_POINTS
    min_points: int = 1024  # fewer real points than this after cropping cannot feed 1024 seeds
    crop_radius: float = 40.0  # metres: largest 3D range kept (legacy samplers: horizontal radius)
    ground_threshold: float = 0.25  # metres above the fitted plane still counted as ground
    ransac_iterations: int = 60
    voxel_size: float = 0.2  # metres
    # "hash" (rotation invariant, fast), "farthest" (rotation invariant farthest-point, slower),
    # "random" / "fps" (the legacy axis-aligned pipeline, not rotation invariant)
    sampler: str = "hash"
    seed: int = 0
    min_range: float = 0.0  # metres: nearer returns (the vehicle, the operator) are dropped
    gravity: str = "known"  # "known": z is up, invariant to yaw; "unknown": no up, invariant to SO(3)
    ground_max_distance: float = 3.0  # gravity unknown: the plane must pass this close to the sensor
    ground_min_share: float = 0.2  # gravity unknown: ... and hold this share of the cropped points
    # gravity unknown: the voxel grid's up axis. "ground": the normal of the ground plane where one
    # was removed (as stable as z is with gravity known), else the principal axes; "principal":
    # always the three principal axes (manifests written before this field: read as that)
    unknown_up: str = "ground"

    def __post_init__(self):
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"sampler must be one of {', '.join(SAMPLERS)}; found {self.sampler!r}")
        if self.gravity not in GRAVITY_MODES:
            raise ConfigError(f"gravity must be one of {', '.join(GRAVITY_MODES)}; found {self.gravity!r}")
        if self.unknown_up not in UNKNOWN_UP_MODES:
            raise ConfigError(f"unknown_up must be one of {', '.join(UNKNOWN_UP_MODES)}; found {self.unknown_up!r}")
        if self.sampler in LEGACY_SAMPLERS and (self.gravity != "known" or self.min_range > 0):
            raise ConfigError(f"the legacy sampler {self.sampler!r} crops horizontally and fits the ground on z: "
                              f"it takes gravity='known' and min_range=0 only; use sampler='hash'")
        if self.n_points < 1 or self.min_points < 1:
            raise ConfigError(f"n_points and min_points must be positive; found {self.n_points}, {self.min_points}")
        if not 0 <= self.min_range < self.crop_radius:
            raise ConfigError(f"expected 0 <= min_range < crop_radius; found {self.min_range}, {self.crop_radius}")
        if not self.voxel_size > 0 or self.crop_radius / self.voxel_size * 2**_VOXEL_HALVINGS >= _KEY_OFFSET:
            raise ConfigError(f"voxel_size must be positive and above crop_radius / {_KEY_OFFSET >> _VOXEL_HALVINGS}; "
                              f"found {self.voxel_size} with crop_radius {self.crop_radius}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PrepareConfig:
        """A config from a manifest's ``preprocess`` dict, old (eight keys) or new; unknown keys refused.

        A gravity-unknown manifest from before ``unknown_up`` prepared its clouds on the
        principal axes, so its queries are prepared that way too.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown preprocessing keys {unknown} (expected some of {sorted(known)}); "
                              f"the index was written by a newer rpr")
        if data.get("gravity") == "unknown" and "unknown_up" not in data:
            data = {**data, "unknown_up": "principal"}
        return cls(**data)

    @property
    def legacy(self) -> bool:
        return self.sampler in LEGACY_SAMPLERS


def is_benchmark_form(points: np.ndarray, n_points: int = BENCHMARK_POINTS, tol: float = 1e-3) -> bool:
    """True for a cloud already in the benchmark's form (count, zero mean, inside [-1, 1])."""
    return (
        points.ndim == 2
        and points.shape == (n_points, 3)
        and bool(np.all(np.abs(points) <= 1.0 + 1e-6))
        and bool(np.all(np.abs(points.mean(axis=0)) < tol))
    )


# ----------------------------------------------------------------------------------------------
# compiled kernels (numba, float64; one pass each)


@numba.njit(cache=True, nogil=True)
def _compact(points, keep, count):  # pragma: no cover - compiled
    """The ``count`` rows of ``points`` where ``keep`` is set, in order (one pass, no temporaries)."""
    out = np.empty((count, 3))
    j = 0
    for i in range(points.shape[0]):
        if keep[i]:
            out[j, 0], out[j, 1], out[j, 2] = points[i, 0], points[i, 1], points[i, 2]
            j += 1
    return out


@numba.njit(inline="always")
def _mix(x):  # pragma: no cover - compiled. splitmix64's finaliser: a bijection of uint64
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@numba.njit(cache=True, nogil=True)
def _crop_shell(points, r_min, r_max):  # pragma: no cover - compiled
    lo, hi = r_min * r_min, r_max * r_max
    keep = np.empty(points.shape[0], np.bool_)
    count = 0
    for i in range(points.shape[0]):
        d = points[i, 0] * points[i, 0] + points[i, 1] * points[i, 1] + points[i, 2] * points[i, 2]
        keep[i] = lo <= d <= hi
        count += keep[i]
    return _compact(points, keep, count)


@numba.njit(cache=True, nogil=True)
def _range_hash_sample(points, quantum, seed, threshold):  # pragma: no cover - compiled
    """Indices and hashes of the points whose quantised range hashes below ``threshold``."""
    n = points.shape[0]
    idx = np.empty(n, np.int64)
    hashes = np.empty(n, np.uint64)
    m = 0
    salt = _mix(np.uint64(seed) + np.uint64(0x9E3779B97F4A7C15))
    for i in range(n):
        r = np.sqrt(points[i, 0] * points[i, 0] + points[i, 1] * points[i, 1] + points[i, 2] * points[i, 2])
        h = _mix(np.uint64(np.int64(np.floor(r / quantum))) ^ salt)
        if h < threshold:
            idx[m] = i
            hashes[m] = h
            m += 1
    return idx[:m], hashes[:m]


@numba.njit(cache=True, nogil=True)
def _ransac(sample, triplets, threshold, min_nz):  # pragma: no cover - compiled
    """The hypothesis with the most inliers in ``sample``; min_nz < 0 allows any orientation."""
    best_count = 0
    best = np.zeros(4)
    for t in range(triplets.shape[0]):
        a, b, c = sample[triplets[t, 0]], sample[triplets[t, 1]], sample[triplets[t, 2]]
        u0, u1, u2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        v0, v1, v2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        n0, n1, n2 = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if norm < 1e-9:
            continue
        n0, n1, n2 = n0 / norm, n1 / norm, n2 / norm
        if min_nz >= 0:
            if n2 < 0:
                n0, n1, n2 = -n0, -n1, -n2
            if n2 < min_nz:
                continue
        off = -(n0 * a[0] + n1 * a[1] + n2 * a[2])
        count = 0
        for i in range(sample.shape[0]):
            if abs(n0 * sample[i, 0] + n1 * sample[i, 1] + n2 * sample[i, 2] + off) < threshold:
                count += 1
        if count > best_count:
            best_count = count
            best[0], best[1], best[2], best[3] = n0, n1, n2, off
    return best_count, best


@numba.njit(cache=True, nogil=True)
def _plane_moments(points, plane, scale, threshold):  # pragma: no cover - compiled
    """Tukey-weighted mean and covariance of the points near ``plane`` (weights vanish beyond
    ``scale``), and how many points lie within ``threshold`` of it."""
    s = np.zeros(3)
    ss = np.zeros((3, 3))
    wsum = 0.0
    count = 0
    ref = np.zeros(3)  # a point of the plane: subtracting it keeps the sums well conditioned
    for k in range(3):
        ref[k] = -plane[3] * plane[k]
    for i in range(points.shape[0]):
        x, y, z = points[i, 0] - ref[0], points[i, 1] - ref[1], points[i, 2] - ref[2]
        d = abs(plane[0] * x + plane[1] * y + plane[2] * z)
        if d < threshold:
            count += 1
        if d < scale:
            u = d / scale
            w = (1.0 - u * u) * (1.0 - u * u)
            wsum += w
            s[0] += w * x
            s[1] += w * y
            s[2] += w * z
            ss[0, 0] += w * x * x
            ss[0, 1] += w * x * y
            ss[0, 2] += w * x * z
            ss[1, 1] += w * y * y
            ss[1, 2] += w * y * z
            ss[2, 2] += w * z * z
    mean = s / max(wsum, 1e-300)
    cov = np.zeros((3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[a, b] = ss[a, b] / max(wsum, 1e-300) - mean[a] * mean[b]
            cov[b, a] = cov[a, b]
    return count, wsum, mean + ref, cov


@numba.njit(cache=True, nogil=True)
def _above(points, plane, threshold):  # pragma: no cover - compiled
    keep = np.empty(points.shape[0], np.bool_)
    count = 0
    for i in range(points.shape[0]):
        keep[i] = plane[0] * points[i, 0] + plane[1] * points[i, 1] + plane[2] * points[i, 2] + plane[3] > threshold
        count += keep[i]
    return _compact(points, keep, count)


@numba.njit(cache=True, nogil=True)
def _frame_weights(points, cut, has_cut, r_min, r_max, fade):  # pragma: no cover - compiled
    """Weights that fall smoothly to 0 at every hard cut before the frame (range shell, ground):
    a point that rounding moves across a cut then moves the frame by nothing."""
    w = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        r = np.sqrt(x * x + y * y + z * z)
        u = min(r / r_max, 1.0)
        wi = (1.0 - u * u) * (1.0 - u * u)
        if r_min > 0:
            t = min(max((r - r_min) / fade, 0.0), 1.0)
            wi *= t * t * (3.0 - 2.0 * t)
        if has_cut:
            t = min(max((cut[0] * x + cut[1] * y + cut[2] * z + cut[3]) / fade, 0.0), 1.0)
            wi *= t * t * (3.0 - 2.0 * t)
        w[i] = wi
    return w


@numba.njit(cache=True, nogil=True)
def _moments(points, weights):  # pragma: no cover - compiled
    n = points.shape[0]
    mean = np.zeros(3)
    wsum = 0.0
    for i in range(n):
        wsum += weights[i]
        for k in range(3):
            mean[k] += weights[i] * points[i, k]
    wsum = max(wsum, 1e-300)
    mean /= wsum
    cov = np.zeros((3, 3))
    for i in range(n):
        w = weights[i]
        x, y, z = points[i, 0] - mean[0], points[i, 1] - mean[1], points[i, 2] - mean[2]
        cov[0, 0] += w * x * x
        cov[0, 1] += w * x * y
        cov[0, 2] += w * x * z
        cov[1, 1] += w * y * y
        cov[1, 2] += w * y * z
        cov[2, 2] += w * z * z
    for a in range(3):
        for b in range(a, 3):
            cov[a, b] /= wsum
            cov[b, a] = cov[a, b]
    return mean, cov


@numba.njit(cache=True, nogil=True)
def _skews(points, weights, mean, axes):  # pragma: no cover - compiled
    """Weighted third central moment of the cloud along each column of ``axes``."""
    out = np.zeros(axes.shape[1])
    for i in range(points.shape[0]):
        x, y, z = points[i, 0] - mean[0], points[i, 1] - mean[1], points[i, 2] - mean[2]
        for k in range(axes.shape[1]):
            d = x * axes[0, k] + y * axes[1, k] + z * axes[2, k]
            out[k] += weights[i] * d * d * d
    return out


@numba.njit(cache=True, nogil=True)
def _voxelise(points, frame, voxel_size, seed):  # pragma: no cover - compiled
    """Voxel means on a grid laid along the columns of ``frame`` through the origin.

    Returns the means (in the input's coordinates) and, per voxel, a seeded hash of its key in
    that frame: distinct keys give distinct hashes, so ranking voxels by it has no ties.
    """
    n = points.shape[0]
    cap = 1
    while cap < 2 * n:
        cap *= 2
    mask = np.uint64(cap - 1)
    slot_key = np.empty(cap, np.uint64)
    slot_voxel = np.full(cap, -1, np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, np.int64)
    keys = np.empty(n, np.uint64)
    m = 0
    inv = 1.0 / voxel_size
    off = np.int64(1 << 20)
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        k0 = np.int64(np.floor((x * frame[0, 0] + y * frame[1, 0] + z * frame[2, 0]) * inv)) + off
        k1 = np.int64(np.floor((x * frame[0, 1] + y * frame[1, 1] + z * frame[2, 1]) * inv)) + off
        k2 = np.int64(np.floor((x * frame[0, 2] + y * frame[1, 2] + z * frame[2, 2]) * inv)) + off
        key = (np.uint64(k0) << np.uint64(42)) | (np.uint64(k1) << np.uint64(21)) | np.uint64(k2)
        slot = _mix(key) & mask
        while True:
            v = slot_voxel[slot]
            if v < 0:
                v = m
                slot_voxel[slot] = v
                slot_key[slot] = key
                keys[v] = key
                m += 1
                break
            if slot_key[slot] == key:
                break
            slot = (slot + np.uint64(1)) & mask
        sums[v, 0] += x
        sums[v, 1] += y
        sums[v, 2] += z
        counts[v] += 1
    means = np.empty((m, 3))
    ranks = np.empty(m, np.uint64)
    salt = _mix(np.uint64(seed) ^ np.uint64(0xD1B54A32D192ED03))
    for v in range(m):
        for k in range(3):
            means[v, k] = sums[v, k] / counts[v]
        ranks[v] = _mix(keys[v] + salt)
    return means, ranks


# ----------------------------------------------------------------------------------------------
# ground


def _ransac_sample(points: np.ndarray, config: PrepareConfig) -> np.ndarray:
    """About ``_RANSAC_SAMPLE`` points chosen and ordered by a hash of their range: the same set,
    in the same order, however the cloud is turned about the sensor or its points are ordered."""
    if len(points) <= _RANSAC_SAMPLE:
        threshold = np.uint64(2**64 - 1)
    else:
        threshold = np.uint64(int(2**64 * _RANSAC_SAMPLE / len(points)))
    idx, hashes = _range_hash_sample(points, _RANGE_QUANTUM, np.uint64(config.seed % 2**64), threshold)
    sample = points[idx]
    ranges = np.einsum("ij,ij->i", sample, sample)
    return sample[np.lexsort((ranges, hashes))]  # equal hashes (one range bin): by exact range


def _fit_plane(points: np.ndarray, config: PrepareConfig) -> tuple[np.ndarray, float, int] | None:
    """The ground plane (normal, offset, inliers among ``points``) or None; see :func:`fit_ground_plane`."""
    if len(points) < 3:
        return None
    known = config.gravity == "known"
    sample = full_sample = _ransac_sample(points, config)
    if known:  # ground lies among the lowest returns of a street scan
        sample = sample[sample[:, 2] < np.percentile(sample[:, 2], 40)]
    if len(sample) < 3:
        return None
    rng = np.random.default_rng(config.seed)
    triplets = rng.integers(0, len(sample), size=(config.ransac_iterations, 3))
    min_nz = 0.9 if known else -1.0  # gravity known: ground is within ~25 degrees of level
    count, plane = _ransac(np.ascontiguousarray(sample), triplets, config.ground_threshold, min_nz)
    if count == 0:
        return None
    # refine by iteratively reweighted least squares (Tukey weights): to convergence on the
    # whole sample (so which hypothesis won does not matter), then a few steps on all points.
    # A smooth estimate: the order of the points or their float32 rounding move the plane by
    # rounding error only, and with it only the few points near the threshold
    start = plane.copy()
    scale = 2.0 * config.ground_threshold
    plane = _irls(full_sample, plane, scale, _IRLS_SAMPLE_STEPS)
    plane = _irls(points, plane, scale, _IRLS_FULL_STEPS)
    if known and plane[2] < 0.9:  # refined onto a slope steeper than ground can be: keep the hypothesis
        plane = start
    count = _plane_moments(points, plane, scale, config.ground_threshold)[0]
    normal, offset = plane[:3], float(plane[3])
    if not known and offset < 0:  # the sensor's side of the plane is "up"
        normal, offset = -normal, -offset
    return normal, offset, int(count)


def _irls(points: np.ndarray, plane: np.ndarray, scale: float, steps: int) -> np.ndarray:
    """Up to ``steps`` Tukey-weighted least-squares refinements of ``plane`` (n0, n1, n2, offset)."""
    return _irls_kernel(np.ascontiguousarray(points), np.asarray(plane, dtype=np.float64), scale, steps)


@numba.njit(cache=True, nogil=True)
def _irls_kernel(points, plane, scale, steps):  # pragma: no cover - compiled
    plane = plane.copy()
    for _ in range(steps):
        _, wsum, centroid, cov = _plane_moments(points, plane, scale, 0.0)
        if wsum <= 0:
            break
        normal = np.linalg.eigh(cov)[1][:, 0].copy()
        if normal[0] * plane[0] + normal[1] * plane[1] + normal[2] * plane[2] < 0:
            normal = -normal
        offset = -(normal[0] * centroid[0] + normal[1] * centroid[1] + normal[2] * centroid[2])
        change = max(abs(offset - plane[3]), np.abs(normal - plane[:3]).max())
        plane[:3] = normal
        plane[3] = offset
        if change < 1e-12:
            break
    return plane


def fit_ground_plane(points: np.ndarray, config: PrepareConfig) -> tuple[np.ndarray, float] | None:
    """RANSAC fit of the ground plane; (normal, offset) or None.

    The plane satisfies ``normal @ p + offset = 0``. With gravity known it is near-horizontal,
    found among the lowest points, with ``normal[2] > 0``; with gravity unknown it is the
    largest plane in any orientation, its normal pointing to the sensor's side (offset >= 0).
    The legacy samplers use the fit from before issue 11.
    """
    if config.legacy:
        return _legacy_fit_ground_plane(points, config)
    fit = _fit_plane(np.ascontiguousarray(points, dtype=np.float64), config)
    return None if fit is None else (fit[0], fit[1])


def _ground_split(points: np.ndarray, config: PrepareConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """The points above the ground and the cut (n0, n1, n2, c): kept where ``n @ p + c > 0``."""
    fit = _fit_plane(points, config)
    if config.gravity == "unknown":
        if fit is None or fit[2] < config.ground_min_share * len(points) or fit[1] > config.ground_max_distance:
            return points, None
        cut = np.append(fit[0], fit[1] - config.ground_threshold)
    elif fit is None:  # a height above the lowest returns
        cut = np.array([0.0, 0.0, 1.0, -(np.percentile(points[:, 2], 5) + config.ground_threshold)])
    else:
        cut = np.append(fit[0], fit[1] - config.ground_threshold)
    return _above(points, cut, 0.0), cut


def remove_ground(points: np.ndarray, config: PrepareConfig) -> np.ndarray:
    """Drop points on or below the ground plane.

    Gravity known: the fitted plane, or a height above the lowest returns when none fits.
    Gravity unknown: the largest plane, only where it holds ``ground_min_share`` of the points
    and passes within ``ground_max_distance`` of the sensor; otherwise nothing is removed.
    """
    if config.legacy:
        return _legacy_remove_ground(points, config)
    return _ground_split(np.ascontiguousarray(points, dtype=np.float64), config)[0]


# ----------------------------------------------------------------------------------------------
# the cloud's own frame, voxels, choice


def cloud_frame(points: np.ndarray, gravity: str = "known", weights: np.ndarray | None = None,
                up: np.ndarray | None = None) -> np.ndarray:
    """A rotation (3, 3; columns = axes) that turns with the cloud about the origin.

    Gravity known: the principal horizontal direction, its perpendicular, and z. ``up`` given
    (gravity unknown, a ground plane removed: its normal): the same about ``up``. Otherwise the
    three principal axes. Each principal axis is signed so the cloud's skew along it is
    positive; the last axis completes a right-handed frame. ``weights`` (per point) weigh the
    moments; :func:`prepare` fades them out at the crop and ground cuts.

    Why ``up`` where there is one: two scans of one place a few metres apart should get nearly
    the same frame. On held-out towns of seeds 11 and 12 (pairs within 5 m,
    ``bench/frame_stability.py``) the three principal axes disagree by more than 45 deg in 38% /
    47% of pairs, the frame about the ground's normal in 20% / 30%, as often as gravity known's
    (19% / 30%). The descriptor's revisit R@1 at 5 m under SO(3): seed 11 57.0 -> 62.1
    (unrotated 61.7), seed 12 56.5 -> 56.5 (``eval/revisit-up-small11``, ``-small12``).
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    weights = np.ones(len(points)) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
    mean, cov = _moments(points, weights)
    if up is not None:  # as with gravity known, about this axis
        u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        flat = np.eye(3) - np.outer(u, u)
        e1 = np.linalg.eigh(flat @ cov @ flat)[1][:, 2]  # largest: a direction in the plane
        e1 = e1 - u * (u @ e1)
        e1 /= np.linalg.norm(e1)
        skew = _skews(points, weights, mean, np.ascontiguousarray(e1[:, None]))
        e1 = e1 if skew[0] >= 0 else -e1
        return np.column_stack([e1, np.cross(u, e1), u])
    if gravity == "known":
        v = np.linalg.eigh(cov[:2, :2])[1]
        e1 = np.array([v[0, 1], v[1, 1], 0.0])
        skew = _skews(points, weights, mean, e1[:, None])
        e1 = e1 if skew[0] >= 0 else -e1
        e2 = np.array([-e1[1], e1[0], 0.0])
        return np.column_stack([e1, e2, [0.0, 0.0, 1.0]])
    v = np.linalg.eigh(cov)[1]
    axes = np.ascontiguousarray(v[:, ::-1][:, :2])  # largest, second
    skew = _skews(points, weights, mean, axes)
    axes = axes * np.where(skew >= 0, 1.0, -1.0)
    return np.column_stack([axes, np.cross(axes[:, 0], axes[:, 1])])


def frame_voxels(points: np.ndarray, voxel_size: float, frame: np.ndarray, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Voxel means on a grid along ``frame`` through the origin, and each voxel's seeded rank key."""
    return _voxelise(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(frame),
                     float(voxel_size), np.uint64(seed % 2**64))


def _select(voxels: np.ndarray, ranks: np.ndarray, n: int, config: PrepareConfig) -> np.ndarray:
    """Exactly ``n`` voxels: the lowest ranks (or farthest-point), repeated in rank order when fewer."""
    if len(voxels) >= n:
        if config.sampler == "farthest":
            from model.geometry import farthest_point_sample

            return voxels[farthest_point_sample(voxels, n)]
        idx = np.argpartition(ranks, n - 1)[:n] if len(voxels) > n else np.arange(n)
        return voxels[idx[np.argsort(ranks[idx])]]
    return voxels[np.resize(np.argsort(ranks), n)]


def _lower_cut(shell: np.ndarray, above: np.ndarray, cut: np.ndarray | None, n_raw: int,
               config: PrepareConfig) -> tuple[np.ndarray, np.ndarray]:
    """A sparse scan: the ``min_points`` points of ``shell`` highest above the ground, and the cut
    lowered to the last of them; or PointCountError where the scan is hopeless.

    Where ground removal leaves fewer than ``min_points`` (a narrow forward-looking sensor on an
    open stretch of road sees mostly road), the cut is lowered until ``min_points`` remain
    (ties at the new cut all kept): the structure above the ground, then the highest ground
    points (kerbs, verges, the far rim of the road). Nothing changes for a scan that has enough
    points above the ground, and the descriptor of a scan just below the count stays close to
    that of one just above (a few ground points more), as its neighbours along the road are
    prepared. Heights above a plane that turns with the cloud do not depend on its rotation, so
    the choice does not either (gravity unknown and no plane removed: no cut to lower).

    Refused (PointCountError, naming what is left):
    - fewer than ``min_points`` points in the range shell at all: the encoder cannot seed on
      them, however the ground is treated;
    - fewer than ``min_points // 4`` (:data:`_MIN_STRUCTURE_SHARE`) above the ground: a scan
      of bare ground says nothing of the place (every open stretch looks alike), and matching
      it would answer a random one.
    """
    where = f"{config.min_range}-{config.crop_radius}" if config.min_range > 0 else f"{config.crop_radius}"
    hint = "a narrow field of view or a short frame sees little: accumulate frames (0.5-1 s for a Livox)"
    if len(shell) < config.min_points:
        raise PointCountError(
            f"{len(shell)} points left after cropping to {where} m of range (from {n_raw}); "
            f"the encoder needs at least {config.min_points}; {hint}")
    floor = int(config.min_points * _MIN_STRUCTURE_SHARE)
    if cut is None or len(above) < floor:
        raise PointCountError(
            f"{len(above)} points left after cropping to {where} m of range and removing the ground "
            f"(from {n_raw}; {len(shell)} with the ground); the encoder needs at least {config.min_points}, "
            f"at least {floor} of them above the ground; {hint}")
    height = shell @ cut[:3] + cut[3]  # above the cut: > 0
    lowest = np.partition(height, len(height) - config.min_points)[len(height) - config.min_points]
    keep = height >= lowest
    lowered = cut.copy()
    lowered[3] -= lowest  # the last point kept lies on the lowered cut: its frame weight fades from 0
    return _compact(np.ascontiguousarray(shell), keep, int(keep.sum())), lowered


def normalize(points: np.ndarray) -> np.ndarray:
    """Shift to zero mean and scale by the largest radius, so the cloud fits the unit ball.

    Scaling by the radius (not the largest coordinate) keeps the step rotation-invariant.
    """
    centred = points - points.mean(axis=0)
    radius = np.linalg.norm(centred, axis=1).max()
    return centred / radius if radius > 0 else centred


def prepare(points: np.ndarray, config: PrepareConfig | None = None) -> np.ndarray:
    """Turn a raw scan (N, 3) in the sensor's frame into a (n_points, 3) float64 network input.

    Raises:
        ScanValueError: non-finite coordinates or a wrongly shaped array.
        PointCountError: fewer than ``config.min_points`` points survive cropping, or fewer than
            ``config.min_points // 4`` survive ground removal too. A scan with at least that
            many above the ground, but fewer than ``min_points``, keeps its highest ground
            points to make up ``min_points`` (:func:`_lower_cut`); the legacy samplers refuse it.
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
    if config.legacy:
        return _legacy_prepare(points, config)
    shell = _crop_shell(np.ascontiguousarray(points), float(config.min_range), float(config.crop_radius))
    kept, cut = _ground_split(shell, config) if len(shell) >= config.min_points else (shell, None)
    if len(kept) < config.min_points:
        kept, cut = _lower_cut(shell, kept, cut, len(points), config)
    weights = _frame_weights(kept, np.zeros(4) if cut is None else cut, cut is not None,
                             float(config.min_range), float(config.crop_radius), _FADE)
    up = cut[:3] if cut is not None and config.gravity == "unknown" and config.unknown_up == "ground" else None
    frame = cloud_frame(kept, config.gravity, weights, up=up)
    size = config.voxel_size
    for _ in range(_VOXEL_HALVINGS + 1):  # too sparse for the voxels: finer ones, towards raw points
        voxels, ranks = frame_voxels(kept, size, frame, config.seed)
        if len(voxels) >= config.n_points:
            break
        size /= 2
    return normalize(_select(voxels, ranks, config.n_points, config))


# ----------------------------------------------------------------------------------------------
# the legacy pipeline (sampler "random" / "fps"): as before issue 11, not rotation invariant


def _legacy_fit_ground_plane(points: np.ndarray, config: PrepareConfig) -> tuple[np.ndarray, float] | None:
    if len(points) < 3:
        return None
    z = points[:, 2]
    low = points[z < np.percentile(z, 40)]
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
        if normal[2] < 0.9:
            continue
        offset = -normal @ a
        inliers = int((np.abs(sample @ normal + offset) < config.ground_threshold).sum())
        if inliers > best_inliers:
            best, best_inliers = (normal, offset), inliers
    if best is None:
        return None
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


def _legacy_remove_ground(points: np.ndarray, config: PrepareConfig) -> np.ndarray:
    plane = _legacy_fit_ground_plane(points, config)
    if plane is None:
        return points[points[:, 2] > np.percentile(points[:, 2], 5) + config.ground_threshold]
    normal, offset = plane
    return points[points @ normal + offset > config.ground_threshold]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per occupied voxel of the axis-aligned grid: the mean of its points (legacy)."""
    keys = np.floor(points / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def _legacy_choose(points: np.ndarray, n: int, config: PrepareConfig) -> np.ndarray:
    rng = np.random.default_rng(config.seed)
    if len(points) >= n:
        if config.sampler == "fps":
            from model.geometry import farthest_point_sample

            return points[farthest_point_sample(points, n)]
        return points[np.sort(rng.choice(len(points), n, replace=False))]
    extra = rng.choice(len(points), n - len(points), replace=True)
    return np.concatenate([points, points[np.sort(extra)]], axis=0)


def _legacy_prepare(points: np.ndarray, config: PrepareConfig) -> np.ndarray:
    kept = points[np.hypot(points[:, 0], points[:, 1]) <= config.crop_radius]
    kept = _legacy_remove_ground(kept, config) if len(kept) else kept
    if len(kept) < config.min_points:
        raise PointCountError(
            f"{len(kept)} points left after cropping to {config.crop_radius} m and removing the ground "
            f"(from {len(points)}); the encoder needs at least {config.min_points}")
    voxels = voxel_downsample(kept, config.voxel_size)
    source = voxels if len(voxels) >= config.n_points else kept
    return normalize(_legacy_choose(source, config.n_points, config))
