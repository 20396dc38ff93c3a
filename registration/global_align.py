"""Global registration: feature correspondences and a robust rigid-transform estimate.

No initial guess is used, so the result does not depend on the relative rotation of the two
clouds (any yaw, any tilt). Steps:

1. Mutual nearest neighbours in FPFH space (one BLAS product for the cross terms, a compiled
   pass for the distances and the column minima, numpy's SIMD argmin for the row minima: with
   ~1000 keypoints a side this beats a 33-d k-d tree here).
2. Pairwise length consistency: two true correspondences keep their distance under a rigid
   motion. The binary compatibility matrix, squared (SC^2, Chen et al., CVPR 2022), ranks the
   correspondences by how many others agree with them *and* with each other, which is far more
   selective than a plain degree at low inlier ratios.
3. Hypotheses: for the best-ranked seeds, a Kabsch fit on the seed's most compatible
   neighbours (SC^2-PCR's consensus sets), plus seeded RANSAC on 3-point samples restricted to
   mutually compatible triples. All are fitted and scored in batched numpy.
4. The hypothesis with most inliers is refitted on its inliers (twice, with a shrinking
   threshold).

Everything is deterministic given ``seed`` (numpy's PCG64 for the RANSAC samples; stable sorts).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from registration import kernels


@dataclass(frozen=True)
class GlobalResult:
    """What the global step found.

    Attributes:
        transform: 4x4 float64, source -> target.
        inliers: correspondences within ``inlier_threshold`` under ``transform``.
        correspondences: mutual-nearest-neighbour correspondences considered.
        src_idx, tgt_idx: keypoint row indices of the correspondences (for diagnostics).
    """

    transform: np.ndarray
    inliers: int
    correspondences: int
    src_idx: np.ndarray
    tgt_idx: np.ndarray


def mutual_matches(
    fa: np.ndarray, fb: np.ndarray, max_matches: int, *, reference: bool = False,
    fb_norms: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours between two descriptor sets (squared L2).

    One BLAS product gives the cross terms; :func:`kernels.distances_and_column_nn` turns them
    into distances in place and finds each column's nearest row (four rows a pass, so the
    compare-selects vectorise), and numpy's SIMD ``argmin(axis=1)`` each row's nearest column.
    The second-nearest distances of Lowe's ratio are only needed when more than
    ``max_matches`` mutual pairs must be cut, and then only for those rows. About twice as fast
    as the one-pass branchy loop it replaces (1.6-1.8 -> 0.85 ms for 1000 x 1000 after the
    0.9 ms product); ``reference=True`` is the numpy form, tested to give the same matches in
    the same order.

    Args:
        fa, fb: (A, D), (B, D) descriptors.
        max_matches: most pairs returned.
        reference: the dense numpy form.
        fb_norms: optional precomputed ``(fb * fb).sum(1)`` in float32 (the query's, shared by
            all candidates).

    Returns:
        (ia, ib): index arrays of equal length, the ``max_matches`` with the best ratio of
        nearest to second-nearest distance (Lowe's test as a ranking, not a cut-off) first.
    """
    if reference:
        return _mutual_matches_numpy(fa, fb, max_matches)
    fa = np.asarray(fa, dtype=np.float32)
    fb = np.asarray(fb, dtype=np.float32)
    na = (fa * fa).sum(1)
    nb = (fb * fb).sum(1) if fb_norms is None else fb_norms
    d = fa @ fb.T  # a fresh array: overwritten with the distances
    ba = kernels.distances_and_column_nn(d, na, nb)
    ab = np.argmin(d, axis=1)
    return _mutual_and_ranked(d, ab, ba, max_matches)


def _mutual_matches_numpy(
    fa: np.ndarray, fb: np.ndarray, max_matches: int
) -> tuple[np.ndarray, np.ndarray]:
    """The numpy reference of :func:`mutual_matches`: the dense float32 distance matrix."""
    fa = np.asarray(fa, dtype=np.float32)
    fb = np.asarray(fb, dtype=np.float32)
    d = (fa * fa).sum(1)[:, None] + (fb * fb).sum(1)[None, :] - 2.0 * (fa @ fb.T)
    ab = np.argmin(d, axis=1)
    ba = np.argmin(d, axis=0)
    return _mutual_and_ranked(d, ab, ba, max_matches)


def _mutual_and_ranked(d: np.ndarray, ab: np.ndarray, ba: np.ndarray, max_matches: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The mutual pairs of row minima ``ab`` and column minima ``ba`` of the (A, B) distances
    ``d``, the ``max_matches`` best by nearest-to-second-nearest ratio first when there are more
    (the rows of ``d`` involved are copied, not changed). Both forms of :func:`mutual_matches`
    end here."""
    ia = np.nonzero(ba[ab] == np.arange(len(ab)))[0]
    ib = ab[ia]
    if len(ia) > max_matches:
        rows = d[ia]
        best = rows[np.arange(len(ia)), ib]
        rows[np.arange(len(ia)), ib] = np.inf
        second = rows.min(axis=1)
        ratio = np.maximum(best, 0) / np.maximum(second, 1e-12)
        order = np.argsort(ratio, kind="stable")[:max_matches]
        ia, ib = ia[order], ib[order]
    return ia, ib


def kabsch(src: np.ndarray, tgt: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transforms for batches: src, tgt (..., n, 3), weights (..., n).

    Compiled (:func:`kernels.kabsch_batch`: Horn's quaternion instead of numpy's batched SVD,
    whose per-call and per-matrix overheads made the ~4 calls a candidate cost ~1.5 ms);
    :func:`_kabsch_einsum` is the reference it is tested against (to 1e-9).

    Returns:
        (..., 4, 4) float64 transforms with ``tgt ~ R @ src + t``; reflections are excluded.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    lead, n = src.shape[:-2], src.shape[-2]
    ww = np.ones(src.shape[:-1]) if w is None else np.asarray(w, dtype=np.float64)
    out = kernels.kabsch_batch(
        np.ascontiguousarray(src.reshape(-1, n, 3)),
        np.ascontiguousarray(tgt.reshape(-1, n, 3)),
        np.ascontiguousarray(np.broadcast_to(ww, src.shape[:-1]).reshape(-1, n)),
    )
    return out.reshape(lead + (4, 4))


def _kabsch_einsum(src: np.ndarray, tgt: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """The einsum reference of :func:`kabsch` (tests hold them equal to 1e-9)."""
    if w is None:
        w = np.ones(src.shape[:-1])
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-12)
    cs = np.einsum("...n,...ni->...i", w, src)
    ct = np.einsum("...n,...ni->...i", w, tgt)
    h = np.einsum("...n,...ni,...nj->...ij", w, src - cs[..., None, :], tgt - ct[..., None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("...ij,...jk->...ik", u, vt)))
    fix = np.ones(h.shape[:-1])
    fix[..., 2] = d
    r = np.einsum("...ji,...j,...kj->...ik", vt, fix, u)  # V diag(1,1,d) U^T
    out = np.zeros(h.shape[:-2] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = ct - np.einsum("...ij,...j->...i", r, cs)
    out[..., 3, 3] = 1.0
    return out


def _count_inliers(
    transforms: np.ndarray, src: np.ndarray, tgt: np.ndarray, thr: float
) -> np.ndarray:
    """The numpy reference of :func:`kernels.count_inliers` (tests hold them equal)."""
    moved = np.einsum("hij,nj->hni", transforms[:, :3, :3], src) + transforms[:, None, :3, 3]
    res2 = ((moved - tgt[None]) ** 2).sum(-1)
    return (res2 < thr * thr).sum(-1)


def _compatibility(s: np.ndarray, t: np.ndarray, thr: float) -> np.ndarray:
    """The numpy reference of :func:`kernels.length_compatibility`."""
    ds = np.linalg.norm(s[:, None] - s[None], axis=-1)
    dt = np.linalg.norm(t[:, None] - t[None], axis=-1)
    compat = (np.abs(ds - dt) < thr).astype(np.float32)
    np.fill_diagonal(compat, 0.0)
    return compat


def estimate(
    src_pts: np.ndarray,
    tgt_pts: np.ndarray,
    src_feat: np.ndarray,
    tgt_feat: np.ndarray,
    *,
    inlier_threshold: float,
    max_matches: int = 600,
    n_seeds: int = 48,
    consensus: int = 24,
    ransac_samples: int = 400,
    seed: int = 0,
    tgt_norms: np.ndarray | None = None,
    reference: bool = False,
) -> GlobalResult:
    """Estimate the source -> target rigid transform from keypoints and their descriptors.

    Args:
        src_pts, tgt_pts: (Ks, 3), (Kt, 3) keypoint coordinates.
        src_feat, tgt_feat: (Ks, D), (Kt, D) descriptors.
        inlier_threshold: metres; a correspondence is an inlier when it lands this close. It
            is also the tolerance of the pairwise length test (voxelised points move by up to a
            voxel between scans, so about 1.5 voxel).
        max_matches: most correspondences kept (best descriptor ratio first); bounds the
            M x M compatibility matrix.
        n_seeds: seeds whose consensus sets become hypotheses.
        consensus: size of a seed's consensus set.
        ransac_samples: random 3-point samples drawn (the compatible ones are fitted).
        seed: seed of the random samples.
        tgt_norms: optional ``(tgt_feat ** 2).sum(1)`` in float32, shared by a query's
            candidates (see :func:`mutual_matches`).
        reference: every step in numpy (the dense form of :func:`mutual_matches`, then
            :func:`_consensus_numpy` with the SVD Kabsch) instead of the compiled path whose
            steps 2-4 are one call, :func:`kernels.consensus_estimate` (no GIL, so
            verification threads overlap, and none of the ~60 numpy calls a candidate); the
            two are tested equal (same inliers and matches, transforms within 1e-9).

    Returns:
        A :class:`GlobalResult`; with fewer than 3 correspondences it is the identity with 0
        inliers (a failed verification, not an error: unrelated clouds are expected).
    """
    ia, ib = mutual_matches(src_feat, tgt_feat, max_matches, fb_norms=tgt_norms, reference=reference)
    m = len(ia)
    s = np.asarray(src_pts, dtype=np.float64)[ia]
    t = np.asarray(tgt_pts, dtype=np.float64)[ib]
    if m < 3:
        return GlobalResult(np.eye(4), 0, m, ia, ib)
    tri = _triples(m, ransac_samples, seed)
    if reference:
        best, inliers = _consensus_numpy(s, t, float(inlier_threshold), n_seeds, consensus, tri)
    else:
        best, inliers = kernels.consensus_estimate(
            s, t, float(inlier_threshold), int(n_seeds), int(consensus), tri
        )
    return GlobalResult(best, int(inliers), m, ia, ib)


@functools.lru_cache(maxsize=256)
def _triples(m: int, samples: int, seed: int) -> np.ndarray:
    """The RANSAC samples: ``samples`` random index triples below ``m`` (numpy's PCG64).

    Cached (read-only): they depend on nothing else, and a generator costs ~0.3 ms to seed,
    a tenth of a candidate's compiled global step.
    """
    if samples <= 0:
        out = np.zeros((0, 3), dtype=np.int64)
    else:
        out = np.random.default_rng(seed).integers(0, m, size=(samples, 3))
    out.flags.writeable = False
    return out


def _consensus_numpy(
    s: np.ndarray, t: np.ndarray, inlier_threshold: float, n_seeds: int, consensus: int,
    tri: np.ndarray,
) -> tuple[np.ndarray, int]:
    """The numpy reference of :func:`kernels.consensus_estimate` (steps 2-4 of the module)."""
    m = len(s)
    compat = _compatibility(s, t, inlier_threshold)
    sc2 = compat * (compat @ compat)  # common compatible neighbours of each compatible pair
    score = sc2.sum(1)

    # Consensus sets of the best seeds (stable sort: ties keep correspondence order).
    k = min(consensus, m)
    seeds = np.argsort(-score, kind="stable")[: min(n_seeds, m)]
    nbrs = np.argsort(-sc2[seeds], axis=1, kind="stable")[:, : k - 1]
    sets = np.concatenate([seeds[:, None], nbrs], axis=1)  # (S, k)
    wts = np.take_along_axis(sc2[seeds], nbrs, 1)
    wts = np.concatenate([np.full((len(seeds), 1), wts.max(initial=1.0)), wts], axis=1)
    wts = np.maximum(wts, 1e-6)  # a set may hold incompatible fill-ins; weight them ~0

    # RANSAC on compatible triples: cheap insurance where SC^2 ranks a repetitive structure
    # (a long straight wall, a row of poles) above the true overlap.
    ok = (
        (compat[tri[:, 0], tri[:, 1]] > 0)
        & (compat[tri[:, 1], tri[:, 2]] > 0)
        & (compat[tri[:, 0], tri[:, 2]] > 0)
    )
    tri = tri[ok]
    hyps = [_kabsch_einsum(s[sets], t[sets], wts.astype(np.float64))]
    if len(tri):
        hyps.append(_kabsch_einsum(s[tri], t[tri]))
    hyps_all = np.concatenate(hyps, axis=0)
    counts = _count_inliers(hyps_all, s, t, inlier_threshold)
    best = hyps_all[int(np.argmax(counts))]

    # Refit on the inliers: first at the threshold, then at two thirds of it.
    for thr in (inlier_threshold, inlier_threshold * 2.0 / 3.0):
        res = np.linalg.norm(s @ best[:3, :3].T + best[:3, 3] - t, axis=1)
        inl = res < thr
        if inl.sum() >= 3:
            best = _kabsch_einsum(s[inl], t[inl])
    res = np.linalg.norm(s @ best[:3, :3].T + best[:3, 3] - t, axis=1)
    return best, int((res < inlier_threshold).sum())
