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
        # the twelve entries as locals: the compiler then keeps them in registers
        r00, r01, r02, r03 = transforms[h, 0, 0], transforms[h, 0, 1], transforms[h, 0, 2], transforms[h, 0, 3]
        r10, r11, r12, r13 = transforms[h, 1, 0], transforms[h, 1, 1], transforms[h, 1, 2], transforms[h, 1, 3]
        r20, r21, r22, r23 = transforms[h, 2, 0], transforms[h, 2, 1], transforms[h, 2, 2], transforms[h, 2, 3]
        c = 0
        for n in range(src.shape[0]):
            x, y, z = src[n, 0], src[n, 1], src[n, 2]
            dx = r00 * x + r01 * y + r02 * z + r03 - tgt[n, 0]
            dy = r10 * x + r11 * y + r12 * z + r13 - tgt[n, 1]
            dz = r20 * x + r21 * y + r22 * z + r23 - tgt[n, 2]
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


@numba.njit(cache=True, nogil=True)
def mutual_nn(gram, na, nb):  # pragma: no cover - compiled
    """Nearest neighbours both ways in one pass over the (A, B) float32 squared distances
    ``(na[a] + nb[b]) - 2 gram[a, b]``, the same float32 arithmetic as
    :func:`global_align._mutual_matches_numpy` (``x + x`` is ``2 x`` exactly, and keeps float32
    where a ``2.0`` literal would widen to float64).

    Returns (ab (A,) int64, best (A,) float32, second (A,) float32, ba (B,) int64): each row's
    first minimum, its value, the least value elsewhere in the row (inf for one column), and
    each column's first minimum, as ``np.argmin`` breaks ties.
    """
    n_a, n_b = gram.shape
    ab = np.zeros(n_a, np.int64)
    best = np.full(n_a, np.inf, np.float32)
    second = np.full(n_a, np.inf, np.float32)
    ba = np.zeros(n_b, np.int64)
    col = np.full(n_b, np.inf, np.float32)
    for a in range(n_a):
        bst = np.float32(np.inf)
        snd = np.float32(np.inf)
        arg = 0
        for b in range(n_b):
            g = gram[a, b]
            v = (na[a] + nb[b]) - (g + g)
            if v < bst:
                snd = bst
                bst = v
                arg = b
            elif v < snd:
                snd = v
            if v < col[b]:
                col[b] = v
                ba[b] = a
        ab[a] = arg
        best[a] = bst
        second[a] = snd
    return ab, best, second, ba


@numba.njit(cache=True, nogil=True)
def grid_index(points, origin, cell, dims):  # pragma: no cover - compiled
    """A dense cell grid over ``points`` (N, 3): points sorted by cell, and each cell's start.

    Cell (x, y, z) = floor((p - origin) / cell), flattened as (x * dims[1] + y) * dims[2] + z;
    returns (order (N,) int64, start (cells + 1,) int64): cell c holds
    ``points[order[start[c]:start[c + 1]]]``.
    """
    n = points.shape[0]
    n_cells = dims[0] * dims[1] * dims[2]
    key = np.empty(n, np.int64)
    start = np.zeros(n_cells + 1, np.int64)
    for p in range(n):
        cx = int(math.floor((points[p, 0] - origin[0]) / cell))
        cy = int(math.floor((points[p, 1] - origin[1]) / cell))
        cz = int(math.floor((points[p, 2] - origin[2]) / cell))
        k = (cx * dims[1] + cy) * dims[2] + cz
        key[p] = k
        start[k + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for p in range(n):
        order[fill[key[p]]] = p
        fill[key[p]] += 1
    return order, start


@numba.njit(cache=True, nogil=True)
def grid_nearest(points, order, start, origin, cell, dims, queries, bound):  # pragma: no cover
    """Distance from each query (Q, 3) to its nearest point of a :func:`grid_index` grid, inf
    where none is closer than ``bound``, as ``cKDTree.query(k=1, distance_upper_bound=bound)``
    answers. Cells are at least ``2 * bound`` wide, so the cube of half-side ``bound`` around a
    query, which holds every point that can count, overlaps at most 2 cells an axis (8 cells,
    where 1-bound cells would need 27 and a grid 8x the size).
    """
    n_q = queries.shape[0]
    out = np.full(n_q, np.inf)
    b2 = bound * bound
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for q in range(n_q):
        empty = False
        for a in range(3):
            # Clipped before the integer cast: a query far off the grid has no cell to visit.
            u0 = min(max((queries[q, a] - bound - origin[a]) / cell, -1.0), dims[a] + 0.0)
            u1 = min(max((queries[q, a] + bound - origin[a]) / cell, -1.0), dims[a] + 0.0)
            lo[a] = max(int(math.floor(u0)), 0)
            hi[a] = min(int(math.floor(u1)), dims[a] - 1)
            if lo[a] > hi[a]:
                empty = True
        if empty:
            continue
        x, y, z = queries[q, 0], queries[q, 1], queries[q, 2]
        best = np.inf
        for ix in range(lo[0], hi[0] + 1):
            for iy in range(lo[1], hi[1] + 1):
                base = (ix * dims[1] + iy) * dims[2]
                for iz in range(lo[2], hi[2] + 1):
                    c = base + iz
                    for s in range(start[c], start[c + 1]):
                        p = order[s]
                        dx = x - points[p, 0]
                        dy = y - points[p, 1]
                        dz = z - points[p, 2]
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < best:
                            best = d2
        if best < b2:
            out[q] = math.sqrt(best)
    return out


@numba.njit(cache=True, nogil=True)
def crop_range(points, min_r2, max_r2):  # pragma: no cover - compiled
    """The rows of ``points`` (N, 3) with ``min_r2 <= |p|^2 <= max_r2``, in order, as (M, 3)
    float64: one pass instead of a norm, two masks and a boolean gather of the numpy form."""
    n = points.shape[0]
    keep = np.empty(n, np.bool_)
    m = 0
    for p in range(n):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        r2 = x * x + y * y + z * z
        k = r2 >= min_r2 and r2 <= max_r2
        keep[p] = k
        m += k
    out = np.empty((m, 3))
    r = 0
    for p in range(n):
        if keep[p]:
            out[r, 0] = points[p, 0]
            out[r, 1] = points[p, 1]
            out[r, 2] = points[p, 2]
            r += 1
    return out


@numba.njit(cache=True, nogil=True)
def moments_eigh(mean, m2):  # pragma: no cover - compiled
    """Per point: the eigenvalues (ascending) of the covariance ``m2 - mean mean^T`` (the
    :func:`neighbour_moments` layout) and the unit eigenvector of the smallest.

    Cyclic Jacobi rotations on each 3x3 matrix, ~3x faster than ``np.linalg.eigh``'s per-matrix
    LAPACK calls on a scan's few thousand points; eigenvalues agree with LAPACK to ~1e-15 of the
    largest, eigenvectors wherever the two smallest eigenvalues are apart (where they nearly
    tie, as on a pole, the normal is not defined by the data and either answer is arbitrary).
    """
    n = mean.shape[0]
    evals = np.empty((n, 3))
    evec = np.empty((n, 3))
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for k in range(n):
        a[0, 0] = m2[k, 0] - mean[k, 0] * mean[k, 0]
        a[0, 1] = m2[k, 1] - mean[k, 0] * mean[k, 1]
        a[0, 2] = m2[k, 2] - mean[k, 0] * mean[k, 2]
        a[1, 1] = m2[k, 3] - mean[k, 1] * mean[k, 1]
        a[1, 2] = m2[k, 4] - mean[k, 1] * mean[k, 2]
        a[2, 2] = m2[k, 5] - mean[k, 2] * mean[k, 2]
        a[1, 0] = a[0, 1]
        a[2, 0] = a[0, 2]
        a[2, 1] = a[1, 2]
        for i in range(3):
            for j in range(3):
                v[i, j] = 1.0 if i == j else 0.0
        for _sweep in range(30):  # converges in 3-5 sweeps
            off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
            diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
            if off <= 1e-30 * diag or off == 0.0:  # off-diagonal at ~1e-15 of the diagonal
                break
            for p in range(2):
                for q in range(p + 1, 3):
                    apq = a[p, q]
                    if apq == 0.0:
                        continue
                    theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                    c = 1.0 / math.sqrt(t * t + 1.0)
                    s = t * c
                    for r in range(3):
                        arp = a[r, p]
                        arq = a[r, q]
                        a[r, p] = c * arp - s * arq
                        a[r, q] = s * arp + c * arq
                    for r in range(3):
                        apr = a[p, r]
                        aqr = a[q, r]
                        a[p, r] = c * apr - s * aqr
                        a[q, r] = s * apr + c * aqr
                    for r in range(3):
                        vrp = v[r, p]
                        vrq = v[r, q]
                        v[r, p] = c * vrp - s * vrq
                        v[r, q] = s * vrp + c * vrq
        d0, d1, d2 = a[0, 0], a[1, 1], a[2, 2]
        i0, i1, i2 = 0, 1, 2  # a three-element sort, ascending
        if d0 > d1:
            d0, d1 = d1, d0
            i0, i1 = i1, i0
        if d1 > d2:
            d1, d2 = d2, d1
            i1, i2 = i2, i1
        if d0 > d1:
            d0, d1 = d1, d0
            i0, i1 = i1, i0
        evals[k, 0] = d0
        evals[k, 1] = d1
        evals[k, 2] = d2
        for r in range(3):
            evec[k, r] = v[r, i0]
    return evals, evec


_VOXEL_INVALID = np.iinfo(np.int64).max


@numba.njit(cache=True, nogil=True)
def voxel_keys(points, inv_leaf):  # pragma: no cover - compiled
    """small_gicp's voxel key of each point: floor(p * inv_leaf) + 2^20 per axis, 21 bits each
    as x | y << 21 | z << 42 (so sorting the keys orders voxels by z, y, x as it does); a
    coordinate outside the 21-bit range gets the largest int64 (small_gicp drops those)."""
    n = points.shape[0]
    keys = np.empty(n, np.int64)
    mask = (1 << 21) - 1
    off = 1 << 20
    for p in range(n):
        fx = math.floor(points[p, 0] * inv_leaf)
        fy = math.floor(points[p, 1] * inv_leaf)
        fz = math.floor(points[p, 2] * inv_leaf)
        if (abs(fx) > 2.0 * off) or (abs(fy) > 2.0 * off) or (abs(fz) > 2.0 * off):
            keys[p] = _VOXEL_INVALID
            continue
        cx = int(fx) + off
        cy = int(fy) + off
        cz = int(fz) + off
        if cx < 0 or cy < 0 or cz < 0 or cx > mask or cy > mask or cz > mask:
            keys[p] = _VOXEL_INVALID
        else:
            keys[p] = cx | (cy << 21) | (cz << 42)
    return keys


@numba.njit(cache=True, nogil=True)
def voxel_means(points, keys, order):  # pragma: no cover - compiled
    """Mean of the points of each run of equal keys along ``order`` (the keys' stable argsort),
    voxels in key order, invalid keys (sorted last) left out: (M, 3) float64."""
    n = order.shape[0]
    out = np.empty((n, 3))
    m = 0
    i = 0
    while i < n:
        k = keys[order[i]]
        if k == _VOXEL_INVALID:
            break
        sx = 0.0
        sy = 0.0
        sz = 0.0
        c = 0
        while i < n and keys[order[i]] == k:
            p = order[i]
            sx += points[p, 0]
            sy += points[p, 1]
            sz += points[p, 2]
            c += 1
            i += 1
        out[m, 0] = sx / c
        out[m, 1] = sy / c
        out[m, 2] = sz / c
        m += 1
    return out[:m]
