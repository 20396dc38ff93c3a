"""Per-cloud registration features: voxel points, normals and FPFH descriptors.

Everything here is computed once per cloud (a map entry offline, a query once per request) and
held as plain arrays in a :class:`RegCloud`, so a map can store them compactly and memory-map
them (see :meth:`RegCloud.to_compact`).

FPFH (Rusu et al., ICRA 2009) follows Open3D's definition (pair features, 3 x 11 bins, the
1/d^2-weighted neighbour sum normalised to 100 per sub-histogram, plus the point's own SPFH),
accumulated over the unordered pairs within a radius (:func:`registration.grid.radius_pairs`). It depends only on
distances and angles between points and normals, so it is invariant to any rotation and
translation as long as the normals are oriented the same way in both clouds: they are turned
towards the sensor origin (the cloud's own frame origin), which rotating a scan about its sensor
leaves in place.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import small_gicp
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from registration import kernels
from registration.errors import RegistrationInputError
from registration.grid import ParallelMap, radius_pairs, serial_map

FPFH_DIM = 33
_BINS = 11
# The int16 grid for stored points: 1 cm steps cover +-327 m, finer than any voxel we use.
_POINT_STEP = 0.01
_MIN_POINTS = 10


@dataclass
class RegCloud:
    """A cloud prepared for registration; arrays only, so it can be stored and memory-mapped.

    Attributes:
        points: (N, 3) float32, voxel-downsampled points in the cloud's own frame (metres).
        normals: (N, 3) float32 unit normals, oriented towards the frame origin (the sensor).
        keypoints: (K,) int32 indices into ``points`` of the points that carry descriptors.
        features: (K, 33) float32 FPFH descriptors of those keypoints.
        voxel: the voxel size (metres) the cloud was downsampled with.
    """

    points: np.ndarray
    normals: np.ndarray
    keypoints: np.ndarray
    features: np.ndarray
    voxel: float
    # Lazily built search structures (scipy / small_gicp objects); never stored, rebuilt on load.
    _cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def keypoint_xyz(self) -> np.ndarray:
        """(K, 3) float64 coordinates of the keypoints (computed once, cached)."""
        hit = self._cache.get("keypoint_xyz")
        if hit is None:
            hit = np.ascontiguousarray(self.points[self.keypoints], dtype=np.float64)
            self._cache["keypoint_xyz"] = hit
        return hit

    @property
    def feature_norms(self) -> np.ndarray:
        """(K,) float32 squared norms of the descriptors (cached: a query's serve every
        candidate's matching)."""
        hit = self._cache.get("feature_norms")
        if hit is None:
            f = np.asarray(self.features, dtype=np.float32)
            hit = (f * f).sum(1)
            self._cache["feature_norms"] = hit
        return hit

    def to_compact(self) -> dict[str, np.ndarray]:
        """Arrays for storage: int16 points (1 cm), int8 normals, uint8 features, int16 indices.

        About 42 bytes a descriptor-carrying point and 9 for the others (a KITTI scan at the
        default settings: ~50 KB). Read back with :meth:`from_compact`; the registration result
        moves by millimetres with small_gicp, by 1-2 cm with the default GICP, whose covariances
        come from the int8 normals (tested).
        """
        pts = np.asarray(self.points, dtype=np.float64)
        if len(pts) and np.abs(pts).max() / _POINT_STEP > 32767:
            raise RegistrationInputError(
                f"points reach {np.abs(pts).max():.1f} m; the int16 form holds at most "
                f"{32767 * _POINT_STEP:.0f} m from the origin (crop with max_range)"
            )
        feats = np.asarray(self.features, dtype=np.float32)
        # FPFH sub-histograms sum to 200 (own SPFH + neighbours); one scale per cloud keeps
        # uint8 quantisation error below half a percent of the largest bin.
        fscale = float(feats.max()) / 255.0 if feats.size and feats.max() > 0 else 1.0
        return {
            "points_i16": np.round(pts / _POINT_STEP).astype(np.int16),
            "normals_i8": np.round(np.asarray(self.normals) * 127.0).astype(np.int8),
            "keypoints_i16": np.asarray(self.keypoints).astype(np.uint16).view(np.int16),
            "features_u8": np.round(feats / fscale).clip(0, 255).astype(np.uint8),
            "scales_f32": np.array([_POINT_STEP, fscale, self.voxel], dtype=np.float32),
        }

    @classmethod
    def from_compact(cls, arrays: dict[str, np.ndarray]) -> RegCloud:
        """Rebuild a cloud from :meth:`to_compact` arrays (memory-mapped arrays work)."""
        step, fscale, voxel = (float(v) for v in np.asarray(arrays["scales_f32"]))
        normals = np.asarray(arrays["normals_i8"], dtype=np.float32) / 127.0
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-6)
        return cls(
            points=np.asarray(arrays["points_i16"], dtype=np.float32) * np.float32(step),
            normals=normals,
            keypoints=np.asarray(arrays["keypoints_i16"]).view(np.uint16).astype(np.int32),
            features=np.asarray(arrays["features_u8"], dtype=np.float32) * np.float32(fscale),
            voxel=voxel,
        )


def check_points(xyz: np.ndarray, what: str = "cloud", min_points: int = _MIN_POINTS) -> np.ndarray:
    """Validate an (N, 3+) array of coordinates and return it as C-contiguous float64 (N, 3).

    Raises:
        RegistrationInputError: wrong shape, NaN/inf coordinates or fewer than ``min_points``.
    """
    arr = np.asarray(xyz)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise RegistrationInputError(
            f"{what}: expected an (N, 3) array of points, got shape {arr.shape}"
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise RegistrationInputError(f"{what}: expected numeric coordinates, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr[:, :3], dtype=np.float64)
    # One flat pass first: the per-row reduction (all(axis=1) over rows of 3) costs ~4 ms on a
    # 120k-point scan and is only needed to count the bad rows for the message.
    if not np.isfinite(arr).all():
        bad = ~np.isfinite(arr).all(axis=1)
        raise RegistrationInputError(
            f"{what}: {int(bad.sum())} of {len(arr)} points have NaN or infinite coordinates"
        )
    if len(arr) < min_points:
        raise RegistrationInputError(
            f"{what}: {len(arr)} points, registration needs at least {min_points}"
        )
    return arr


def voxel_downsample(xyz: np.ndarray, voxel: float, *, reference: bool = False) -> np.ndarray:
    """Mean of the points in each occupied voxel, in small_gicp's voxel order.

    small_gicp's grid (``reference=True``) was 2x numpy's speed; the same keys computed by a
    compiled loop, numpy's radix argsort and a compiled pass over the runs are ~2.5x faster
    again (8 -> 3 ms for a KITTI scan) and give the same points in the same order (tested),
    so clouds stored by either registration path agree.
    """
    if reference:
        return np.ascontiguousarray(small_gicp.voxelgrid_sampling(xyz, voxel).points()[:, :3])
    pts = np.ascontiguousarray(xyz, dtype=np.float64)
    keys = kernels.voxel_keys(pts, 1.0 / float(voxel))
    return kernels.voxel_means(pts, keys, np.argsort(keys, kind="stable"))


def estimate_normals(
    points: np.ndarray, pairs: np.ndarray, radius: float, min_neighbours: int = 5,
    *, reference: bool = False, parallel_map: ParallelMap = serial_map,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA normals of radius neighbourhoods, turned towards the origin (the sensor).

    The neighbourhoods come from the unordered pair list the FPFH needs anyway (pairs farther
    than ``radius`` are dropped), so no second neighbour search is made; the covariances are
    accumulated over the pairs (compiled, :func:`kernels.neighbour_moments`; ``reference=True``
    takes the numpy bincount form it is tested against), in coordinates relative to each point,
    and decomposed by :func:`kernels.moments_eigh` (the reference: ``np.linalg.eigh``; the two
    agree except for the normal of a point whose two smallest eigenvalues nearly tie, which the
    data do not define).

    Args:
        points: (N, 3) float64.
        pairs: (P, 2) unordered index pairs within at least ``radius``.
        radius: neighbourhood radius in metres.
        min_neighbours: points with fewer neighbours get no reliable normal.
        parallel_map: runs the decompositions as two halves of the points (the same bits
            on one thread or two).

    Returns:
        (normals (N, 3), planarity (N,), neighbour counts (N,)): planarity is
        (l2 - l1) / l3 of the covariance eigenvalues l1 <= l2 <= l3, used to pick keypoints
        off bare planes; a point with fewer than ``min_neighbours`` gets planarity inf.
    """
    n = len(points)
    if reference:
        cnt, mean, m2 = _moments_numpy(points, pairs, radius)
        cov = np.empty((n, 3, 3))
        for k, (a, b) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
            m = m2[:, k] - mean[:, a] * mean[:, b]
            cov[:, a, b] = m
            cov[:, b, a] = m
        evals, evecs = np.linalg.eigh(cov)
        normals = np.ascontiguousarray(evecs[:, :, 0])
    else:
        cnt, mean, m2 = kernels.neighbour_moments(points, pairs, float(radius))
        evals = np.empty((n, 3))
        normals = np.empty((n, 3))
        parallel_map(lambda r: kernels.moments_eigh_rows(mean, m2, r[0], r[1], evals, normals),
                     [(0, n // 2), (n // 2, n)])
    # A lone point or a pair has no plane: its eigenvectors are arbitrary, so rotating the cloud
    # would change them. Give it the direction to the sensor instead, which rotates with it.
    degenerate = (cnt < 3) | (evals[:, 1] <= 1e-9 * np.maximum(evals[:, 2], 1e-300))
    if degenerate.any():
        view = -points[degenerate]
        normals[degenerate] = view / np.maximum(np.linalg.norm(view, axis=1), 1e-12)[:, None]
    flip = np.einsum("ni,ni->n", normals, points) > 0  # should point from the point to the origin
    normals[flip] *= -1.0
    planarity = (evals[:, 1] - evals[:, 0]) / np.maximum(evals[:, 2], 1e-12)
    planarity[cnt - 1 < min_neighbours] = np.inf
    return normals, planarity, cnt - 1


def _moments_numpy(points: np.ndarray, pairs: np.ndarray, radius: float):
    """The reference of :func:`kernels.neighbour_moments`: bincounts over both ends of each pair."""
    n = len(points)
    i, j = pairs[:, 0], pairs[:, 1]
    dp = points[j] - points[i]
    close = np.einsum("ij,ij->i", dp, dp) <= radius * radius
    i, j, dp = i[close], j[close], dp[close]
    ends = np.concatenate([i, j])
    rel = np.concatenate([dp, -dp])  # neighbour minus point, for both ends
    cnt = np.bincount(ends, minlength=n).astype(np.float64) + 1.0  # the point itself (rel 0)
    mean = np.stack([np.bincount(ends, rel[:, a], minlength=n) for a in range(3)], 1) / cnt[:, None]
    m2 = np.stack([np.bincount(ends, rel[:, a] * rel[:, b], minlength=n) / cnt
                   for a, b in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))], 1)
    return cnt, mean, m2


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross's generic broadcasting costs ~3x this on (P, 3) arrays.
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _pair_features(ps: np.ndarray, ns: np.ndarray, pt: np.ndarray, nt: np.ndarray) -> np.ndarray:
    """Open3D's ComputePairFeatures, vectorised: (theta, alpha, phi) per pair, shape (P, 3)."""
    dp = pt - ps
    dist = np.sqrt(_dot(dp, dp))
    dp = dp / np.maximum(dist, 1e-12)[:, None]
    a1 = _dot(ns, dp)
    a2 = _dot(nt, dp)
    # Use as the frame's origin the point whose normal is closer to the connecting line, as
    # PCL/Open3D do (acos is decreasing, so comparing |cos| is the same test), so the feature
    # does not depend on which of the two is listed first. The margin makes near-ties, common
    # on planes, break the same way in a rotated copy instead of by rounding noise.
    swap = np.abs(a2) > np.abs(a1) + 1e-9
    sw = swap[:, None]
    n1 = np.where(sw, nt, ns)
    n2 = np.where(sw, ns, nt)
    dp = np.where(sw, -dp, dp)
    phi = np.where(swap, -a2, a1)
    v = _cross(dp, n1)
    vnorm = np.sqrt(_dot(v, v))
    ok = (vnorm > 1e-9) & (dist > 1e-12)
    v = v / np.maximum(vnorm, 1e-12)[:, None]
    w = _cross(n1, v)
    alpha = _dot(v, n2)
    theta = np.arctan2(_dot(w, n2), _dot(n1, n2))
    # Opposite normals give theta = +-pi by rounding alone: the first and last bins. Fold the
    # edge onto -pi so that a rotated copy lands in the same bin.
    theta[theta > np.pi - 1e-6] = -np.pi
    out = np.stack([theta, alpha, phi], axis=1)
    out[~ok] = 0.0
    return out


def compute_fpfh(
    points: np.ndarray,
    normals: np.ndarray,
    tree: cKDTree | None,
    radius: float,
    query: np.ndarray | None = None,
    pairs: np.ndarray | None = None,
    *,
    reference: bool = False,
    parallel_map: ParallelMap = serial_map,
) -> np.ndarray:
    """FPFH descriptors (Open3D's definition) of ``points[query]`` (all points by default).

    The neighbourhoods are all pairs within ``radius`` (no nearest-k cap): voxel downsampling
    already bounds the density, and unordered pairs let each pair feature be computed once and
    binned into both of its points (the feature is symmetric by PCL's choice of frame origin).

    Args:
        points: (N, 3) float64, voxel-downsampled.
        normals: (N, 3) unit normals.
        tree: a cKDTree over ``points``, or None (only used to find ``pairs`` when not given;
            None finds them by :func:`registration.grid.radius_pairs`).
        radius: neighbourhood radius in metres (SPFH and FPFH alike, as Open3D).
        query: optional indices of the points to describe (distinct).
        pairs: optional precomputed unordered pairs within ``radius``.
        reference: the numpy form (bincounts and a sparse product) instead of the compiled
            loops of :mod:`registration.kernels`; the two are tested equal.
        parallel_map: runs the SPFH's pair features as two halves of the pairs, then its
            sums as two halves of the points (:func:`kernels.pair_bins`,
            :func:`kernels.spfh_scatter`): the same bits on one thread or two.

    Returns:
        (len(query), 33) float32.
    """
    n = len(points)
    query = np.arange(n) if query is None else np.asarray(query)
    if pairs is None:
        pairs = (radius_pairs(np.ascontiguousarray(points, dtype=np.float64), radius)
                 if tree is None else tree.query_pairs(radius, output_type="ndarray"))
    if not reference:
        pts = np.ascontiguousarray(points, dtype=np.float64)
        nrm = np.ascontiguousarray(normals, dtype=np.float64)
        n_pairs = len(pairs)
        bins = np.empty((n_pairs, 3), np.int8)
        parallel_map(lambda r: kernels.pair_bins(pts, nrm, pairs, r[0], r[1], bins),
                     [(0, n_pairs // 2), (n_pairs // 2, n_pairs)])
        counts = kernels.pair_counts(pairs, n)
        table = np.zeros((n, FPFH_DIM))
        parallel_map(lambda r: kernels.spfh_scatter(pairs, bins, counts, r[0], r[1], table),
                     [(0, n // 2), (n // 2, n)])
        rows = np.full(n, -1, dtype=np.int64)
        rows[query] = np.arange(len(query))
        return kernels.fpfh(pts, pairs, table, rows, query.astype(np.int64)).astype(np.float32)
    i, j = pairs[:, 0], pairs[:, 1]
    f = _pair_features(points[i], normals[i], points[j], normals[j])
    # Bin edges as Open3D: theta in [-pi, pi], alpha and phi in [-1, 1], 11 bins each.
    b0 = np.clip(np.floor(_BINS * (f[:, 0] + np.pi) / (2 * np.pi)), 0, _BINS - 1).astype(np.int64)
    b1 = np.clip(np.floor(_BINS * (f[:, 1] + 1.0) * 0.5), 0, _BINS - 1).astype(np.int64) + _BINS
    b2 = np.clip(np.floor(_BINS * (f[:, 2] + 1.0) * 0.5), 0, _BINS - 1).astype(np.int64) + 2 * _BINS
    counts = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    inc = 100.0 / np.maximum(counts, 1)
    # Each unordered pair adds one count to each sub-histogram of both of its points.
    ends = np.concatenate([i, j])
    bins = np.concatenate([np.stack([b0, b1, b2], 1)] * 2)  # (2P, 3)
    flat_idx = (ends[:, None] * FPFH_DIM + bins).reshape(-1)
    spfh = np.bincount(flat_idx, weights=np.repeat(inc[ends], 3), minlength=n * FPFH_DIM)
    spfh = spfh.reshape(n, FPFH_DIM)

    # FPFH = own SPFH + per-sub-histogram-normalised sum of neighbours' SPFH / d^2: a sparse
    # (query x N) weight matrix times the SPFH table.
    d2 = np.einsum("ij,ij->i", points[j] - points[i], points[j] - points[i])
    w = np.where(d2 > 0, 1.0 / np.maximum(d2, 1e-12), 0.0)
    rows = np.full(n, -1, dtype=np.int64)
    rows[query] = np.arange(len(query))
    r = np.concatenate([rows[i], rows[j]])
    c = np.concatenate([j, i])
    ww = np.concatenate([w, w])
    keep = r >= 0
    wmat = csr_matrix((ww[keep], (r[keep], c[keep])), shape=(len(query), n))
    acc = np.asarray(wmat @ spfh).reshape(-1, 3, _BINS)
    sub = acc.sum(axis=2, keepdims=True)
    acc = acc * np.where(sub > 0, 100.0 / np.maximum(sub, 1e-12), 0.0)
    return (acc.reshape(-1, FPFH_DIM) + spfh[query]).astype(np.float32)


# The ground fit that levels the voxel grid: a strided sample of the raw points (the sensor's
# order, so a turned copy of a scan samples the same points), seeded RANSAC triples.
_PLANE_SAMPLE = 3000
_PLANE_TRIPLES = 150
_PLANE_THRESHOLD = 0.15  # metres; ground returns of a spinning LiDAR are within a few cm


def ground_normal(pts: np.ndarray, min_r2: float, max_r2: float) -> np.ndarray | None:
    """Unit normal of the cloud's largest plane (the ground for a vehicle), towards the sensor.

    A strided sample of the points (in their given order, which a rotation of the cloud keeps,
    so a turned copy fits the same points) within the crop, seeded RANSAC over triples and two
    least-squares refits (:func:`kernels.plane_ransac`); ~0.5 ms. None when no plane holds a
    fifth of the sample.
    """
    stride = max(1, len(pts) // _PLANE_SAMPLE)
    sample = pts[::stride]
    r2 = np.einsum("ij,ij->i", sample, sample)
    sample = np.ascontiguousarray(sample[(r2 >= min_r2) & (r2 <= max_r2)])
    if len(sample) < 10:
        return None
    triples = np.random.default_rng(0).integers(0, len(sample), size=(_PLANE_TRIPLES, 3))
    plane, count = kernels.plane_ransac(sample, triples, _PLANE_THRESHOLD)
    if count < 0.2 * len(sample):
        return None
    normal = plane[:3] if plane[3] >= 0 else -plane[:3]  # the sensor (origin) on the + side
    return normal / np.linalg.norm(normal)


def levelling_rotation(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking the unit ``normal`` to +z (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(normal, z)
    s = float(np.linalg.norm(axis))
    c = float(normal @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def prepare_for_registration(
    xyz: np.ndarray,
    voxel: float = 1.0,
    *,
    max_range: float | None = 60.0,
    min_range: float = 1.0,
    normal_radius: float | None = None,
    feature_radius: float | None = None,
    max_keypoints: int = 1000,
    level_min_tilt: float | None = None,
    on_points: Callable[[np.ndarray], None] | None = None,
    parallel_map: ParallelMap = serial_map,
) -> RegCloud:
    """Downsample a cloud and compute its normals and FPFH keypoint descriptors, once.

    The voxel grid is laid out in the cloud's levelled frame (its ground plane's normal as z,
    :func:`ground_normal`) when the ground is tilted more than ``level_min_tilt`` degrees,
    and the results are turned back into the cloud's frame: FPFH is rotation invariant, but
    the voxel means it is computed on are not (an axis-aligned grid cuts tilted poles and
    walls differently), so a tilted copy of a scan is cut as its upright original is, up to
    a turn of the grid about the vertical. See bench/registration.py for the effect.

    Args:
        xyz: (N, 3) or (N, 4) points in the cloud's own (sensor) frame, metres.
        voxel: voxel size in metres; sets the density of every later step.
        max_range: points farther from the origin are dropped (sparse far returns add noise
            and points the other cloud never sees); None keeps all.
        min_range: points nearer than this (the vehicle itself) are dropped.
        normal_radius: neighbourhood radius of a normal, metres (default 2 * voxel).
        feature_radius: FPFH radius in metres (default 3 * voxel; see bench/registration.py).
        max_keypoints: how many points carry descriptors: the least planar ones, because
            bare ground and walls all look alike to FPFH and only add false matches.
        level_min_tilt: degrees; a ground tilted more than this gets the levelled grid
            (0: every cloud with a ground plane; None, the default: always axis-aligned; see
            :class:`registration.RegistrationConfig`).
        on_points: called with the cloud's final (N, 3) float32 points (``RegCloud.points``)
            just before the FPFH, the longest compiled step (no GIL): a caller can build other
            structures on them meanwhile (verify_candidates: small_gicp's, which hold the GIL).
        parallel_map: runs the pair search, the normals' decompositions and the SPFH in two
            halves each (on two threads in :func:`registration.verify_candidates` with two
            workers); the cloud is the same to the bit however they run (tested).

    Returns:
        A :class:`RegCloud`.

    Raises:
        RegistrationInputError: bad shape, NaN/inf, or too few points left after cropping.
    """
    pts = check_points(xyz, "cloud")
    if not voxel > 0:
        raise RegistrationInputError(f"voxel must be positive, got {voxel}")
    if level_min_tilt is not None and not 0.0 <= level_min_tilt <= 180.0:
        raise RegistrationInputError(
            f"level_min_tilt must be None or 0-180 degrees, got {level_min_tilt}"
        )
    min_r2 = min_range * min_range
    max_r2 = np.inf if max_range is None else max_range * max_range
    level = None
    if level_min_tilt is not None:
        normal = ground_normal(pts, min_r2, max_r2)
        if normal is not None and np.degrees(np.arccos(np.clip(normal[2], -1, 1))) > level_min_tilt:
            level = levelling_rotation(normal)
            pts = pts @ level.T  # levelled frame; turned back at the end
    # Crop and voxel means in one compiled pass (kernels.crop_voxel_means: a hash of the voxel
    # keys instead of sorting every point), equal to crop_range + voxel_downsample (tested).
    down, kept = kernels.crop_voxel_means(pts, min_r2, max_r2, 1.0 / float(voxel))
    if kept < _MIN_POINTS:
        raise RegistrationInputError(
            f"cloud: {kept} points within {min_range}-{max_range} m of the origin, "
            f"registration needs at least {_MIN_POINTS}"
        )
    if len(down) < _MIN_POINTS:
        raise RegistrationInputError(
            f"cloud: {len(down)} occupied {voxel} m voxels, registration needs at least {_MIN_POINTS}"
        )
    radius = 3.0 * voxel if feature_radius is None else feature_radius
    nrad = 2.0 * voxel if normal_radius is None else normal_radius
    pairs = radius_pairs(down, max(radius, nrad), parallel_map=parallel_map)
    normals, planarity, _ = estimate_normals(down, pairs, nrad, parallel_map=parallel_map)
    usable = np.isfinite(planarity)
    if usable.sum() < 3:
        raise RegistrationInputError(
            f"cloud: {int(usable.sum())} of {len(down)} voxel points have enough neighbours "
            f"within {nrad} m for a normal, registration needs at least 3"
        )
    # The least planar points carry descriptors (a stable sort keeps ties in voxel order).
    kp = np.sort(np.argsort(planarity, kind="stable")[: min(max_keypoints, int(usable.sum()))])
    if nrad > radius:
        d = down[pairs[:, 1]] - down[pairs[:, 0]]
        pairs = pairs[np.einsum("ij,ij->i", d, d) <= radius * radius]
    # back to the cloud's own frame (row vectors: p = p_level @ L); FPFH is frame-free
    points32 = (down if level is None else down @ level).astype(np.float32)
    if on_points is not None:
        on_points(points32)
    feats = compute_fpfh(down, normals, None, radius, query=kp, pairs=pairs,
                         parallel_map=parallel_map)
    if level is not None:
        normals = normals @ level
    cloud = RegCloud(
        points=points32,
        normals=normals.astype(np.float32),
        keypoints=kp.astype(np.int32),
        features=feats,
        voxel=float(voxel),
    )
    return cloud
