"""Global registration: feature correspondences and a robust rigid-transform estimate.

No initial guess is used, so the result does not depend on the relative rotation of the two
clouds (any yaw, any tilt). Steps:

1. Mutual nearest neighbours in FPFH space (one BLAS product for the cross terms and one
   compiled pass for both directions' minima: with ~1000 keypoints a side this beats a 33-d
   k-d tree here).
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
    fa: np.ndarray, fb: np.ndarray, max_matches: int, *, reference: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours between two descriptor sets (squared L2).

    One BLAS product gives the cross terms; the compiled :func:`kernels.mutual_nn` then finds
    the nearest neighbours both ways and each row's second nearest in one pass, instead of the
    dense distance matrix, two ``argmin`` passes and a row copy of the numpy form
    (``reference=True``; the two are tested to give the same matches in the same order).

    Returns:
        (ia, ib): index arrays of equal length, the ``max_matches`` with the best ratio of
        nearest to second-nearest distance (Lowe's test as a ranking, not a cut-off) first.
    """
    if reference:
        return _mutual_matches_numpy(fa, fb, max_matches)
    fa = np.asarray(fa, dtype=np.float32)
    fb = np.asarray(fb, dtype=np.float32)
    na = (fa * fa).sum(1)
    nb = (fb * fb).sum(1)
    ab, best, second, ba = kernels.mutual_nn(fa @ fb.T, na, nb)
    ia = np.nonzero(ba[ab] == np.arange(len(fa)))[0]
    ib = ab[ia]
    if len(ia) > max_matches:
        ratio = np.maximum(best[ia], 0) / np.maximum(second[ia], 1e-12)
        order = np.argsort(ratio, kind="stable")[:max_matches]
        ia, ib = ia[order], ib[order]
    return ia, ib


def _mutual_matches_numpy(
    fa: np.ndarray, fb: np.ndarray, max_matches: int
) -> tuple[np.ndarray, np.ndarray]:
    """The numpy reference of :func:`mutual_matches`: the dense float32 distance matrix."""
    fa = np.asarray(fa, dtype=np.float32)
    fb = np.asarray(fb, dtype=np.float32)
    d = (fa * fa).sum(1)[:, None] + (fb * fb).sum(1)[None, :] - 2.0 * (fa @ fb.T)
    ab = np.argmin(d, axis=1)
    ba = np.argmin(d, axis=0)
    ia = np.nonzero(ba[ab] == np.arange(len(fa)))[0]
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

    Batched ``matmul`` rather than ``einsum`` (whose generic loops cost ~3x on these small
    shapes); :func:`_kabsch_einsum` is the reference it is tested against.

    Returns:
        (..., 4, 4) float64 transforms with ``tgt ~ R @ src + t``; reflections are excluded.
    """
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if w is None:
        w = np.ones(src.shape[:-1])
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-12)
    wc = w[..., None, :]  # (..., 1, n)
    cs = (wc @ src)[..., 0, :]
    ct = (wc @ tgt)[..., 0, :]
    h = np.swapaxes((src - cs[..., None, :]) * w[..., :, None], -1, -2) @ (tgt - ct[..., None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    v = np.swapaxes(vt, -1, -2).copy()
    v[..., :, 2] *= d[..., None]  # V diag(1, 1, d)
    r = v @ np.swapaxes(u, -1, -2)
    out = np.zeros(h.shape[:-2] + (4, 4))
    out[..., :3, :3] = r
    out[..., :3, 3] = ct - (r @ cs[..., :, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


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

    Returns:
        A :class:`GlobalResult`; with fewer than 3 correspondences it is the identity with 0
        inliers (a failed verification, not an error: unrelated clouds are expected).
    """
    ia, ib = mutual_matches(src_feat, tgt_feat, max_matches)
    m = len(ia)
    s = np.asarray(src_pts, dtype=np.float64)[ia]
    t = np.asarray(tgt_pts, dtype=np.float64)[ib]
    if m < 3:
        return GlobalResult(np.eye(4), 0, m, ia, ib)

    compat = kernels.length_compatibility(s, t, float(inlier_threshold))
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
    tri = np.zeros((0, 3), dtype=np.int64)
    if ransac_samples > 0:
        rng = np.random.default_rng(seed)
        tri = rng.integers(0, m, size=(ransac_samples, 3))
        ok = (
            (compat[tri[:, 0], tri[:, 1]] > 0)
            & (compat[tri[:, 1], tri[:, 2]] > 0)
            & (compat[tri[:, 0], tri[:, 2]] > 0)
        )
        tri = tri[ok]
    hyps = [kabsch(s[sets], t[sets], wts)]
    if len(tri):
        hyps.append(kabsch(s[tri], t[tri]))
    hyps_all = np.concatenate(hyps, axis=0)
    counts = kernels.count_inliers(np.ascontiguousarray(hyps_all), s, t, float(inlier_threshold))
    best = hyps_all[int(np.argmax(counts))]

    # Refit on the inliers: first at the threshold, then at two thirds of it.
    for thr in (inlier_threshold, inlier_threshold * 2.0 / 3.0):
        res = np.linalg.norm(s @ best[:3, :3].T + best[:3, 3] - t, axis=1)
        inl = res < thr
        if inl.sum() >= 3:
            best = kabsch(s[inl], t[inl])
    res = np.linalg.norm(s @ best[:3, :3].T + best[:3, 3] - t, axis=1)
    return GlobalResult(best, int((res < inlier_threshold).sum()), m, ia, ib)
