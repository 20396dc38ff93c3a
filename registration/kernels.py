"""Compiled (numba) loops over neighbour pairs: normals' covariances, SPFH and FPFH sums.

Each is the same arithmetic as the numpy reference in :mod:`registration.features` in one
pass over the pair list, without the (P, 3) temporaries, bincounts and the sparse product that
made a query's features cost ~25 ms; ``tests/registration/test_kernels.py`` holds them equal to
the reference. ``nogil`` lets verification threads run them side by side.
"""

from __future__ import annotations

import math

import numba
import numpy as np

BINS = 11
DIM = 3 * BINS


@numba.njit(cache=True, nogil=True)
def neighbour_moments(points, pairs, radius):  # pragma: no cover - compiled
    """Per point: neighbour count + 1, mean and second moments of (neighbour - point).

    Pairs farther apart than ``radius`` are skipped. Returns (cnt (N,), mean (N, 3), m2 (N, 6))
    with ``m2`` = E[r_a r_b] for (a, b) in (00, 01, 02, 11, 12, 22), the point itself counted
    as a zero offset (as the reference does).
    """
    n = points.shape[0]
    cnt = np.ones(n)
    s1 = np.zeros((n, 3))
    s2 = np.zeros((n, 6))
    r2max = radius * radius
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        dz = points[j, 2] - points[i, 2]
        if dx * dx + dy * dy + dz * dz > r2max:
            continue
        cnt[i] += 1.0
        cnt[j] += 1.0
        s1[i, 0] += dx
        s1[i, 1] += dy
        s1[i, 2] += dz
        s1[j, 0] -= dx
        s1[j, 1] -= dy
        s1[j, 2] -= dz
        xx, xy, xz, yy, yz, zz = dx * dx, dx * dy, dx * dz, dy * dy, dy * dz, dz * dz
        s2[i, 0] += xx
        s2[i, 1] += xy
        s2[i, 2] += xz
        s2[i, 3] += yy
        s2[i, 4] += yz
        s2[i, 5] += zz
        s2[j, 0] += xx
        s2[j, 1] += xy
        s2[j, 2] += xz
        s2[j, 3] += yy
        s2[j, 4] += yz
        s2[j, 5] += zz
    for k in range(n):
        for a in range(3):
            s1[k, a] /= cnt[k]
        for a in range(6):
            s2[k, a] /= cnt[k]
    return cnt, s1, s2


@numba.njit(inline="always")
def _bin(value, lo, hi):  # pragma: no cover - compiled
    b = math.floor(BINS * (value - lo) / (hi - lo))
    return min(max(b, 0), BINS - 1)


@numba.njit(cache=True, nogil=True)
def spfh(points, normals, pairs):  # pragma: no cover - compiled
    """Each point's SPFH (N, 33): Open3D's pair features, binned into both ends of each pair."""
    n = points.shape[0]
    counts = np.zeros(n)
    for p in range(pairs.shape[0]):
        counts[pairs[p, 0]] += 1.0
        counts[pairs[p, 1]] += 1.0
    out = np.zeros((n, DIM))
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        dz = points[j, 2] - points[i, 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        theta = alpha = phi = 0.0
        if dist > 1e-12:
            inv = 1.0 / max(dist, 1e-12)
            dx *= inv
            dy *= inv
            dz *= inv
            ns0, ns1, ns2 = normals[i, 0], normals[i, 1], normals[i, 2]
            nt0, nt1, nt2 = normals[j, 0], normals[j, 1], normals[j, 2]
            a1 = ns0 * dx + ns1 * dy + ns2 * dz
            a2 = nt0 * dx + nt1 * dy + nt2 * dz
            if abs(a2) > abs(a1) + 1e-9:  # the frame's origin: see features._pair_features
                n10, n11, n12, n20, n21, n22 = nt0, nt1, nt2, ns0, ns1, ns2
                dx, dy, dz = -dx, -dy, -dz
                ph = -a2
            else:
                n10, n11, n12, n20, n21, n22 = ns0, ns1, ns2, nt0, nt1, nt2
                ph = a1
            v0 = dy * n12 - dz * n11
            v1 = dz * n10 - dx * n12
            v2 = dx * n11 - dy * n10
            vnorm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if vnorm > 1e-9:
                s = 1.0 / max(vnorm, 1e-12)
                v0 *= s
                v1 *= s
                v2 *= s
                w0 = n11 * v2 - n12 * v1
                w1 = n12 * v0 - n10 * v2
                w2 = n10 * v1 - n11 * v0
                alpha = v0 * n20 + v1 * n21 + v2 * n22
                theta = math.atan2(w0 * n20 + w1 * n21 + w2 * n22, n10 * n20 + n11 * n21 + n12 * n22)
                if theta > math.pi - 1e-6:
                    theta = -math.pi
                phi = ph
        b0 = _bin(theta, -math.pi, math.pi)
        b1 = _bin(alpha, -1.0, 1.0) + BINS
        b2 = _bin(phi, -1.0, 1.0) + 2 * BINS
        for end in (i, j):
            inc = 100.0 / max(counts[end], 1.0)
            out[end, b0] += inc
            out[end, b1] += inc
            out[end, b2] += inc
    return out


@numba.njit(cache=True, nogil=True)
def fpfh(points, pairs, table, rows, query):  # pragma: no cover - compiled
    """FPFH of ``points[query]`` (``rows[query[r]] == r``, -1 elsewhere): 1/d^2-weighted
    neighbour SPFH sums, normalised to 100 per sub-histogram, plus the point's own SPFH.
    Returns (len(query), 33) float64."""
    n_query = query.shape[0]
    acc = np.zeros((n_query, DIM))
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        ri = rows[i]
        rj = rows[j]
        if ri < 0 and rj < 0:
            continue
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        dz = points[j, 2] - points[i, 2]
        d2 = dx * dx + dy * dy + dz * dz
        w = 1.0 / max(d2, 1e-12) if d2 > 0 else 0.0
        if ri >= 0:
            for b in range(DIM):
                acc[ri, b] += w * table[j, b]
        if rj >= 0:
            for b in range(DIM):
                acc[rj, b] += w * table[i, b]
    out = np.empty((n_query, DIM))
    for r in range(n_query):
        k = query[r]
        for h in range(3):
            sub = 0.0
            for b in range(h * BINS, (h + 1) * BINS):
                sub += acc[r, b]
            scale = 100.0 / max(sub, 1e-12) if sub > 0 else 0.0
            for b in range(h * BINS, (h + 1) * BINS):
                out[r, b] = acc[r, b] * scale + table[k, b]
    return out


@numba.njit(cache=True, nogil=True)
def count_inliers(transforms, src, tgt, threshold):  # pragma: no cover - compiled
    """Per hypothesis (H, 4, 4): correspondences (src[n] -> tgt[n]) landing within ``threshold``."""
    h_count = transforms.shape[0]
    out = np.zeros(h_count, np.int64)
    t2 = threshold * threshold
    for h in range(h_count):
        r = transforms[h]
        c = 0
        for n in range(src.shape[0]):
            x, y, z = src[n, 0], src[n, 1], src[n, 2]
            dx = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + r[0, 3] - tgt[n, 0]
            dy = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + r[1, 3] - tgt[n, 1]
            dz = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + r[2, 3] - tgt[n, 2]
            if dx * dx + dy * dy + dz * dz < t2:
                c += 1
        out[h] = c
    return out


@numba.njit(cache=True, nogil=True)
def length_compatibility(src, tgt, threshold):  # pragma: no cover - compiled
    """(M, M) float32: 1 where correspondences a and b keep their length within ``threshold``
    (a rigid motion keeps every distance), 0 elsewhere and on the diagonal."""
    m = src.shape[0]
    out = np.zeros((m, m), np.float32)
    for a in range(m):
        for b in range(a + 1, m):
            ds = math.sqrt((src[a, 0] - src[b, 0]) ** 2 + (src[a, 1] - src[b, 1]) ** 2
                           + (src[a, 2] - src[b, 2]) ** 2)
            dt = math.sqrt((tgt[a, 0] - tgt[b, 0]) ** 2 + (tgt[a, 1] - tgt[b, 1]) ** 2
                           + (tgt[a, 2] - tgt[b, 2]) ** 2)
            if abs(ds - dt) < threshold:
                out[a, b] = 1.0
                out[b, a] = 1.0
    return out
