"""Compiled (numba) loops over neighbour pairs: normals' covariances, SPFH and FPFH sums.

Each is the same arithmetic as the numpy reference in :mod:`registration.features` in one
pass over the pair list, without the (P, 3) temporaries, bincounts and the sparse product that
made a query's features cost ~25 ms; ``tests/registration/test_kernels.py`` holds them equal to
the reference. ``nogil`` lets verification threads run them side by side.

The global step's loops live here too (issue 12): the matching distances
(:func:`distances_and_column_nn`), the whole consensus stage in one call
(:func:`consensus_estimate`: length compatibility, SC^2 by bitsets, consensus sets, Kabsch by
Horn's quaternion, inlier counts and refits), and the ground-plane fit that levels the voxel
grid (:func:`plane_ransac`) with the fused crop + voxel means (:func:`crop_voxel_means`);
``tests/registration/test_fast_paths.py`` holds each equal to its numpy reference.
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
    """Each point's SPFH (N, 33): Open3D's pair features, binned into both ends of each pair.

    The serial composition of :func:`pair_bins` and :func:`spfh_scatter` (what
    :func:`registration.features.compute_fpfh` runs in two halves where it has two threads);
    every row sums its pairs in pair order either way, so the two give the same bits."""
    n = points.shape[0]
    bins = np.empty((pairs.shape[0], 3), np.int8)
    pair_bins(points, normals, pairs, 0, pairs.shape[0], bins)
    out = np.zeros((n, DIM))
    spfh_scatter(pairs, bins, pair_counts(pairs, n), 0, n, out)
    return out


@numba.njit(cache=True, nogil=True)
def pair_counts(pairs, n):  # pragma: no cover - compiled
    """How many pairs each of ``n`` points is an end of, as float64 (the SPFH's weights)."""
    counts = np.zeros(n)
    for p in range(pairs.shape[0]):
        counts[pairs[p, 0]] += 1.0
        counts[pairs[p, 1]] += 1.0
    return counts


@numba.njit(cache=True, nogil=True)
def pair_bins(points, normals, pairs, p0, p1, bins):  # pragma: no cover - compiled
    """Open3D's pair features (theta, alpha, phi) of ``pairs[p0:p1]``, as their bins in the
    three 11-bin sub-histograms, written into ``bins[p0:p1]`` (P, 3) int8 (offsets not added).
    The costly half of the SPFH (a square root, two cross products and an arctangent a pair);
    pair ranges are independent, so two threads can each take one."""
    for p in range(p0, p1):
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
        bins[p, 0] = _bin(theta, -math.pi, math.pi)
        bins[p, 1] = _bin(alpha, -1.0, 1.0)
        bins[p, 2] = _bin(phi, -1.0, 1.0)


@numba.njit(cache=True, nogil=True)
def spfh_scatter(pairs, bins, counts, lo, hi, out):  # pragma: no cover - compiled
    """Add each pair's :func:`pair_bins` into the SPFH rows ``out[lo:hi]`` of those of its ends
    that lie in ``[lo, hi)``, 100 / count a pair. Every pair is read, but only rows in range are
    written, in pair order: disjoint row ranges can be filled by two threads at once and give
    the bits of one pass."""
    for p in range(pairs.shape[0]):
        b0 = bins[p, 0]
        b1 = bins[p, 1] + BINS
        b2 = bins[p, 2] + 2 * BINS
        for end in (pairs[p, 0], pairs[p, 1]):
            if lo <= end < hi:
                inc = 100.0 / max(counts[end], 1.0)
                out[end, b0] += inc
                out[end, b1] += inc
                out[end, b2] += inc


@numba.njit(cache=True, nogil=True)
def grid_pairs(sorted_points, order, start, dims, radius, x0, x1, out):  # pragma: no cover
    """Every unordered pair of points within ``radius`` (``<=``) whose first cell has x index in
    ``[x0, x1)``, written as rows ``(i, j)``, ``i < j`` (indices into the unsorted cloud) into
    ``out`` (C, 2) int64 as far as it holds them; returns how many there are (more than C: call
    again with a bigger ``out``).

    ``sorted_points`` is the cloud in :func:`grid_index` order (``points[order]``) of a grid of
    cells at least ``radius`` wide, so every neighbour lies in the 27 cells around a point's
    own; each pair of cells is visited once (the neighbour cell's flat index not below the
    cell's) and the points of a cell are contiguous. The caller allocates ``out``: allocated
    here, two threads' first writes to fresh pages took turns. The order of the rows is fixed
    by the grid (cells in flat order), so the x ranges of two threads concatenate to one pass.
    """
    r2 = radius * radius
    cap = out.shape[0]
    m = 0
    nx, ny, nz = dims[0], dims[1], dims[2]
    for cx in range(x0, x1):
        for cy in range(ny):
            for cz in range(nz):
                c = (cx * ny + cy) * nz + cz
                if start[c] == start[c + 1]:
                    continue
                for ix in range(max(cx - 1, 0), min(cx + 2, nx)):
                    for iy in range(max(cy - 1, 0), min(cy + 2, ny)):
                        base = (ix * ny + iy) * nz
                        for iz in range(max(cz - 1, 0), min(cz + 2, nz)):
                            d = base + iz
                            if d < c:
                                continue
                            for si in range(start[c], start[c + 1]):
                                x = sorted_points[si, 0]
                                y = sorted_points[si, 1]
                                z = sorted_points[si, 2]
                                s0 = si + 1 if d == c else start[d]
                                for sj in range(s0, start[d + 1]):
                                    dx = sorted_points[sj, 0] - x
                                    dy = sorted_points[sj, 1] - y
                                    dz = sorted_points[sj, 2] - z
                                    if dx * dx + dy * dy + dz * dz <= r2:
                                        if m < cap:
                                            a = order[si]
                                            b = order[sj]
                                            out[m, 0] = min(a, b)
                                            out[m, 1] = max(a, b)
                                        m += 1
    return m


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
def distances_and_column_nn(gram, na, nb):  # pragma: no cover - compiled
    """Overwrite ``gram`` (A, B) float32 with the squared distances ``(na[a] + nb[b]) - 2
    gram[a, b]`` (float32, the arithmetic of :func:`global_align._mutual_matches_numpy`) and
    return each column's first minimum (B,) int64, as ``np.argmin(d, axis=0)``.

    Rows are taken four at a time (a one-row loop with the row minima in the same pass was
    branchy and ~5x slower), so each column's running minimum is loaded and
    stored once per four rows and the per-column compare-selects vectorise; ties keep the
    lower row (``<=`` within a block, ``<`` against earlier blocks). The row minima are then
    numpy's SIMD ``argmin(axis=1)`` over the distances left in ``gram``.
    """
    n_a, n_b = gram.shape
    col = np.full(n_b, np.inf, np.float32)
    ba = np.zeros(n_b, np.int32)
    a = 0
    while a + 4 <= n_a:
        r0 = gram[a]
        r1 = gram[a + 1]
        r2 = gram[a + 2]
        r3 = gram[a + 3]
        n0 = na[a]
        n1 = na[a + 1]
        n2 = na[a + 2]
        n3 = na[a + 3]
        for b in range(n_b):
            x = nb[b]
            g0 = r0[b]
            g1 = r1[b]
            g2 = r2[b]
            g3 = r3[b]
            v0 = (n0 + x) - (g0 + g0)
            v1 = (n1 + x) - (g1 + g1)
            v2 = (n2 + x) - (g2 + g2)
            v3 = (n3 + x) - (g3 + g3)
            r0[b] = v0
            r1[b] = v1
            r2[b] = v2
            r3[b] = v3
            le01 = v0 <= v1
            m01 = v0 if le01 else v1
            i01 = 0 if le01 else 1
            le23 = v2 <= v3
            m23 = v2 if le23 else v3
            i23 = 2 if le23 else 3
            le = m01 <= m23
            m = m01 if le else m23
            i = i01 if le else i23
            c = col[b]
            lt = m < c
            col[b] = m if lt else c
            ba[b] = (a + i) if lt else ba[b]
        a += 4
    while a < n_a:  # the last rows, one at a time
        r0 = gram[a]
        n0 = na[a]
        for b in range(n_b):
            g0 = r0[b]
            v0 = (n0 + nb[b]) - (g0 + g0)
            r0[b] = v0
            if v0 < col[b]:
                col[b] = v0
                ba[b] = a
        a += 1
    return ba.astype(np.int64)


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
    :func:`neighbour_moments` layout) and the unit eigenvector of the smallest: (evals (N, 3),
    evec (N, 3)); :func:`moments_eigh_rows` on all rows."""
    n = mean.shape[0]
    evals = np.empty((n, 3))
    evec = np.empty((n, 3))
    moments_eigh_rows(mean, m2, 0, n, evals, evec)
    return evals, evec


@numba.njit(cache=True, nogil=True)
def moments_eigh_rows(mean, m2, lo, hi, evals, evec):  # pragma: no cover - compiled
    """:func:`moments_eigh` of rows ``[lo, hi)``, written into ``evals`` and ``evec``: rows are
    independent, so two threads can each take a range.

    Cyclic Jacobi rotations on each 3x3 matrix, ~3x faster than ``np.linalg.eigh``'s per-matrix
    LAPACK calls on a scan's few thousand points; eigenvalues agree with LAPACK to ~1e-15 of the
    largest, eigenvectors wherever the two smallest eigenvalues are apart (where they nearly
    tie, as on a pole, the normal is not defined by the data and either answer is arbitrary).
    """
    a = np.empty((3, 3))
    v = np.empty((3, 3))
    for k in range(lo, hi):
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


@numba.njit(cache=True, nogil=True)
def _horn_rotation(h, r):  # pragma: no cover - compiled
    """Write into ``r`` (3x3) the proper rotation maximising trace(R H), the Kabsch solution
    for the cross-covariance ``h`` = sum w (s - cs)(t - ct)^T: Horn's (1987) unit
    quaternion, the eigenvector of the largest eigenvalue of a symmetric 4x4 built from ``h``,
    found by cyclic Jacobi rotations. The same optimum as the SVD with the reflection fix
    (``V diag(1, 1, d) U^T``) wherever that optimum is unique, at a fraction of a LAPACK call's
    cost (which, per 3x3, is ~3 us of workspace queries and copies)."""
    sxx, sxy, sxz = h[0, 0], h[0, 1], h[0, 2]
    syx, syy, syz = h[1, 0], h[1, 1], h[1, 2]
    szx, szy, szz = h[2, 0], h[2, 1], h[2, 2]
    a = np.empty((4, 4))
    a[0, 0] = sxx + syy + szz
    a[0, 1] = syz - szy
    a[0, 2] = szx - sxz
    a[0, 3] = sxy - syx
    a[1, 1] = sxx - syy - szz
    a[1, 2] = sxy + syx
    a[1, 3] = szx + sxz
    a[2, 2] = -sxx + syy - szz
    a[2, 3] = syz + szy
    a[3, 3] = -sxx - syy + szz
    for i in range(4):
        for j in range(i):
            a[i, j] = a[j, i]
    v = np.zeros((4, 4))
    for i in range(4):
        v[i, i] = 1.0
    for _sweep in range(50):  # converges in 4-6 sweeps
        off = 0.0
        diag = 0.0
        for i in range(4):
            diag += a[i, i] * a[i, i]
            for j in range(i + 1, 4):
                off += a[i, j] * a[i, j]
        if off <= 1e-32 * diag or off == 0.0:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = a[p, q]
                if apq == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(4):
                    akp = a[k, p]
                    akq = a[k, q]
                    a[k, p] = c * akp - s * akq
                    a[k, q] = s * akp + c * akq
                for k in range(4):
                    apk = a[p, k]
                    aqk = a[q, k]
                    a[p, k] = c * apk - s * aqk
                    a[q, k] = s * apk + c * aqk
                for k in range(4):
                    vkp = v[k, p]
                    vkq = v[k, q]
                    v[k, p] = c * vkp - s * vkq
                    v[k, q] = s * vkp + c * vkq
    top = 0
    for i in range(1, 4):
        if a[i, i] > a[top, top]:
            top = i
    q0, q1, q2, q3 = v[0, top], v[1, top], v[2, top], v[3, top]
    nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    q0 /= nq
    q1 /= nq
    q2 /= nq
    q3 /= nq
    r[0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    r[0, 1] = 2.0 * (q1 * q2 - q0 * q3)
    r[0, 2] = 2.0 * (q1 * q3 + q0 * q2)
    r[1, 0] = 2.0 * (q1 * q2 + q0 * q3)
    r[1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    r[1, 2] = 2.0 * (q2 * q3 - q0 * q1)
    r[2, 0] = 2.0 * (q1 * q3 - q0 * q2)
    r[2, 1] = 2.0 * (q2 * q3 + q0 * q1)
    r[2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3


@numba.njit(cache=True, nogil=True)
def kabsch_batch(src, tgt, w):  # pragma: no cover - compiled
    """Weighted least-squares rigid transforms of a batch: src, tgt (H, n, 3), w (H, n), all
    float64; returns (H, 4, 4) with ``tgt ~ R @ src + t``, reflections excluded.

    The problem of :func:`global_align._kabsch_einsum` (weights normalised to sum 1, weighted
    centroids, the cross-covariance), its rotation by :func:`_horn_rotation` instead of a
    LAPACK SVD (~3 us each, a few hundred hypotheses a candidate), without the ~20 numpy calls
    a batch, and without the GIL, so verification threads overlap; tested equal to 1e-9.
    """
    n_h = src.shape[0]
    n = src.shape[1]
    out = np.zeros((n_h, 4, 4))
    h = np.empty((3, 3))
    rot = np.empty((3, 3))
    for k in range(n_h):
        tot = 0.0
        for i in range(n):
            tot += w[k, i]
        tot = max(tot, 1e-12)
        cs0 = cs1 = cs2 = ct0 = ct1 = ct2 = 0.0
        for i in range(n):
            wi = w[k, i] / tot
            cs0 += wi * src[k, i, 0]
            cs1 += wi * src[k, i, 1]
            cs2 += wi * src[k, i, 2]
            ct0 += wi * tgt[k, i, 0]
            ct1 += wi * tgt[k, i, 1]
            ct2 += wi * tgt[k, i, 2]
        h[:, :] = 0.0
        for i in range(n):
            wi = w[k, i] / tot
            a0 = (src[k, i, 0] - cs0) * wi
            a1 = (src[k, i, 1] - cs1) * wi
            a2 = (src[k, i, 2] - cs2) * wi
            b0 = tgt[k, i, 0] - ct0
            b1 = tgt[k, i, 1] - ct1
            b2 = tgt[k, i, 2] - ct2
            h[0, 0] += a0 * b0
            h[0, 1] += a0 * b1
            h[0, 2] += a0 * b2
            h[1, 0] += a1 * b0
            h[1, 1] += a1 * b1
            h[1, 2] += a1 * b2
            h[2, 0] += a2 * b0
            h[2, 1] += a2 * b1
            h[2, 2] += a2 * b2
        _horn_rotation(h, rot)
        out[k, :3, :3] = rot
        out[k, 0, 3] = ct0 - (out[k, 0, 0] * cs0 + out[k, 0, 1] * cs1 + out[k, 0, 2] * cs2)
        out[k, 1, 3] = ct1 - (out[k, 1, 0] * cs0 + out[k, 1, 1] * cs1 + out[k, 1, 2] * cs2)
        out[k, 2, 3] = ct2 - (out[k, 2, 0] * cs0 + out[k, 2, 1] * cs1 + out[k, 2, 2] * cs2)
        out[k, 3, 3] = 1.0
    return out


@numba.njit(cache=True, nogil=True)
def _kabsch_indexed(src, tgt, idx, w, out):  # pragma: no cover - compiled
    """:func:`kabsch_batch` for one problem given as rows ``idx`` of src/tgt (M, 3) with
    weights ``w`` (len(idx),), written into ``out`` (4, 4)."""
    n = idx.shape[0]
    tot = 0.0
    for i in range(n):
        tot += w[i]
    tot = max(tot, 1e-12)
    cs0 = cs1 = cs2 = ct0 = ct1 = ct2 = 0.0
    for i in range(n):
        wi = w[i] / tot
        r = idx[i]
        cs0 += wi * src[r, 0]
        cs1 += wi * src[r, 1]
        cs2 += wi * src[r, 2]
        ct0 += wi * tgt[r, 0]
        ct1 += wi * tgt[r, 1]
        ct2 += wi * tgt[r, 2]
    h = np.zeros((3, 3))
    for i in range(n):
        wi = w[i] / tot
        r = idx[i]
        a0 = (src[r, 0] - cs0) * wi
        a1 = (src[r, 1] - cs1) * wi
        a2 = (src[r, 2] - cs2) * wi
        b0 = tgt[r, 0] - ct0
        b1 = tgt[r, 1] - ct1
        b2 = tgt[r, 2] - ct2
        h[0, 0] += a0 * b0
        h[0, 1] += a0 * b1
        h[0, 2] += a0 * b2
        h[1, 0] += a1 * b0
        h[1, 1] += a1 * b1
        h[1, 2] += a1 * b2
        h[2, 0] += a2 * b0
        h[2, 1] += a2 * b1
        h[2, 2] += a2 * b2
    rot = np.empty((3, 3))
    _horn_rotation(h, rot)
    out[:, :] = 0.0
    out[:3, :3] = rot
    out[0, 3] = ct0 - (rot[0, 0] * cs0 + rot[0, 1] * cs1 + rot[0, 2] * cs2)
    out[1, 3] = ct1 - (rot[1, 0] * cs0 + rot[1, 1] * cs1 + rot[1, 2] * cs2)
    out[2, 3] = ct2 - (rot[2, 0] * cs0 + rot[2, 1] * cs1 + rot[2, 2] * cs2)
    out[3, 3] = 1.0


@numba.njit(cache=True, nogil=True)
def _residual_inliers(src, tgt, tr, thr, mask):  # pragma: no cover - compiled
    """mask[n] = |R src[n] + t - tgt[n]| < thr for the 4x4 ``tr``; returns how many."""
    c = 0
    for n in range(src.shape[0]):
        dx = tr[0, 0] * src[n, 0] + tr[0, 1] * src[n, 1] + tr[0, 2] * src[n, 2] + tr[0, 3] - tgt[n, 0]
        dy = tr[1, 0] * src[n, 0] + tr[1, 1] * src[n, 1] + tr[1, 2] * src[n, 2] + tr[1, 3] - tgt[n, 1]
        dz = tr[2, 0] * src[n, 0] + tr[2, 1] * src[n, 1] + tr[2, 2] * src[n, 2] + tr[2, 3] - tgt[n, 2]
        ok = math.sqrt(dx * dx + dy * dy + dz * dz) < thr
        mask[n] = ok
        c += ok
    return c


@numba.njit(cache=True, nogil=True, inline="always")
def _popcount(x):  # pragma: no cover - compiled
    """Set bits of a uint64 (SWAR; numba has no popcount intrinsic)."""
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@numba.njit(cache=True, nogil=True)
def _compat_bits(compat):  # pragma: no cover - compiled
    """Rows of the 0/1 ``compat`` (M, M) as bitsets (M, ceil(M / 64)) uint64."""
    m = compat.shape[0]
    words = (m + 63) // 64
    bits = np.zeros((m, words), np.uint64)
    for a in range(m):
        for b in range(m):
            if compat[a, b] > 0:
                bits[a, b >> 6] |= np.uint64(1) << np.uint64(b & 63)
    return bits


@numba.njit(cache=True, nogil=True)
def sc2_scores(compat):  # pragma: no cover - compiled
    """SC^2 scores: ``(compat * (compat @ compat)).sum(1)`` of a symmetric 0/1 matrix with a
    zero diagonal, and its rows' bitsets. The common compatible neighbours of each compatible
    pair are the popcount of the AND of two bitset rows, so the M^3 product (~0.4 ms at 230
    matches, most of it for the zero entries) becomes ~M^2 * density * M / 64 word operations.
    Integers, exact in float32 as the product's are (below 2^24)."""
    m = compat.shape[0]
    bits = _compat_bits(compat)
    words = bits.shape[1]
    score = np.zeros(m, np.float32)
    for a in range(m):
        for b in range(a + 1, m):
            if compat[a, b] > 0:
                c = np.uint64(0)
                for w in range(words):
                    c += _popcount(bits[a, w] & bits[b, w])
                score[a] += np.float32(c)
                score[b] += np.float32(c)
    return score, bits


@numba.njit(cache=True, nogil=True)
def _sc2_row(compat, bits, r, out):  # pragma: no cover - compiled
    """Row ``r`` of ``compat * (compat @ compat)`` into ``out`` (M,) float32."""
    m = compat.shape[0]
    words = bits.shape[1]
    for b in range(m):
        if compat[r, b] > 0:
            c = np.uint64(0)
            for w in range(words):
                c += _popcount(bits[r, w] & bits[b, w])
            out[b] = np.float32(c)
        else:
            out[b] = np.float32(0.0)


@numba.njit(cache=True, nogil=True)
def _top_stable(row, k, out):  # pragma: no cover - compiled
    """The first ``k`` indices of ``np.argsort(-row, kind="stable")`` for a row of small
    non-negative integers (as float32) into ``out`` (k,): by a count of the values, the
    threshold value, then the larger ones (sorted) and ties at it in index order."""
    m = row.shape[0]
    vmax = 0
    for j in range(m):
        vmax = max(vmax, int(row[j]))
    counts = np.zeros(vmax + 2, np.int64)
    for j in range(m):
        counts[int(row[j])] += 1
    above = 0  # values strictly above the threshold
    thr = vmax
    while thr > 0 and above + counts[thr] < k:
        above += counts[thr]
        thr -= 1
    # the values above thr: fewer than k; order by (-value, index), a stable insertion sort
    n = 0
    for j in range(m):
        v = row[j]
        if int(v) > thr:
            i = n
            while i > 0 and row[out[i - 1]] < v:
                out[i] = out[i - 1]
                i -= 1
            out[i] = j
            n += 1
    for j in range(m):
        if n >= k:
            break
        if int(row[j]) == thr:
            out[n] = j
            n += 1


@numba.njit(cache=True, nogil=True)
def consensus_estimate(s, t, threshold, n_seeds, consensus, tri):  # pragma: no cover - compiled
    """Steps 2-4 of :func:`global_align.estimate` in one call without the GIL: the length
    compatibility, SC^2 ranking, the seeds' consensus sets and the compatible triples of
    ``tri`` (T, 3) as hypotheses, the best by inlier count, refitted twice.

    ``s``, ``t``: (M, 3) float64 matched keypoints, M >= 3. The same steps, orders and ties as
    :func:`global_align._consensus_numpy` (tested equal): stable orders, first maxima, SC^2 as
    exact integers (:func:`sc2_scores` by bitsets, the seeds' rows by :func:`_top_stable`
    instead of full sorts). Returns (transform (4, 4), inliers).
    """
    m = s.shape[0]
    compat = length_compatibility(s, t, threshold)
    score, bits = sc2_scores(compat)  # SC^2 without the M^3 product
    k = min(consensus, m)
    n_s = min(n_seeds, m)
    seeds = np.argsort(-score, kind="mergesort")[:n_s]
    sets = np.empty((n_s, k), np.int64)
    wts = np.empty((n_s, k), np.float32)
    wmax = np.float32(1.0)
    row = np.empty(m, np.float32)
    nb = np.empty(k - 1, np.int64)
    for r in range(n_s):
        _sc2_row(compat, bits, seeds[r], row)
        _top_stable(row, k - 1, nb)
        sets[r, 0] = seeds[r]
        for c in range(k - 1):
            sets[r, c + 1] = nb[c]
            wts[r, c + 1] = row[nb[c]]
            wmax = max(wmax, row[nb[c]])
    for r in range(n_s):
        wts[r, 0] = wmax
        for c in range(k):
            wts[r, c] = max(wts[r, c], np.float32(1e-6))
    n_t = 0
    keep = np.zeros(tri.shape[0], np.bool_)
    for r in range(tri.shape[0]):
        a, b, c = tri[r, 0], tri[r, 1], tri[r, 2]
        if compat[a, b] > 0 and compat[b, c] > 0 and compat[a, c] > 0:
            keep[r] = True
            n_t += 1
    hyps = np.empty((n_s + n_t, 4, 4))
    w64 = np.empty(k)
    for r in range(n_s):
        for c in range(k):
            w64[c] = wts[r, c]
        _kabsch_indexed(s, t, sets[r], w64, hyps[r])
    ones = np.ones(3)
    h = n_s
    for r in range(tri.shape[0]):
        if keep[r]:
            _kabsch_indexed(s, t, tri[r], ones, hyps[h])
            h += 1
    counts = count_inliers(hyps, s, t, threshold)
    best = hyps[np.argmax(counts)].copy()
    mask = np.zeros(m, np.bool_)
    for thr in (threshold, threshold * 2.0 / 3.0):
        if _residual_inliers(s, t, best, thr, mask) >= 3:
            idx = np.nonzero(mask)[0]
            _kabsch_indexed(s, t, idx, np.ones(idx.shape[0]), best)
    return best, _residual_inliers(s, t, best, threshold, mask)


@numba.njit(cache=True, nogil=True)
def _rehash(keys, n_slots, cap):  # pragma: no cover - compiled
    """A fresh open-addressing table of ``cap`` buckets holding slots 0..n_slots-1."""
    table = np.full(cap, -1, np.int64)
    mask_cap = cap - 1
    for s in range(n_slots):
        h = (keys[s] * -7046029254386353131) & mask_cap  # Fibonacci hashing (wraps in int64)
        while table[h] >= 0:
            h = (h + 1) & mask_cap
        table[h] = s
    return table


@numba.njit(cache=True, nogil=True)
def crop_voxel_means(points, min_r2, max_r2, inv_leaf):  # pragma: no cover - compiled
    """:func:`crop_range` then :func:`voxel_keys` / :func:`voxel_means` in one pass, without
    the sort of every point: the same (M, 3) voxel means in the same (key) order, bit for bit.

    Each kept point's key goes into an open-addressing hash table (linear probing, grown to
    keep it at most half full) that hands out voxel slots in first-seen order, and the point is
    summed into its slot right away, so a voxel's points are summed in input order as after the
    stable argsort. A scan's consecutive points mostly share a voxel, so the last key is
    checked first. Only the occupied voxels' keys are sorted at the end (a few thousand).
    Returns (means (M, 3), number of points within the range).
    """
    n = points.shape[0]
    cap = 4096
    table = np.full(cap, -1, np.int64)  # slot of each bucket
    room = cap // 2
    keys = np.empty(room, np.int64)  # key of each slot
    sums = np.zeros((room, 3))
    counts = np.zeros(room, np.int64)
    n_slots = 0
    bits = (1 << 21) - 1
    off = 1 << 20
    last_key = -1
    last_slot = -1
    kept = 0
    for p in range(n):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        r2 = x * x + y * y + z * z
        if not (r2 >= min_r2 and r2 <= max_r2):
            continue
        kept += 1
        fx = math.floor(x * inv_leaf)
        fy = math.floor(y * inv_leaf)
        fz = math.floor(z * inv_leaf)
        if (abs(fx) > 2.0 * off) or (abs(fy) > 2.0 * off) or (abs(fz) > 2.0 * off):
            continue  # outside small_gicp's 21-bit voxel range: dropped, as voxel_means does
        cx = int(fx) + off
        cy = int(fy) + off
        cz = int(fz) + off
        if cx < 0 or cy < 0 or cz < 0 or cx > bits or cy > bits or cz > bits:
            continue
        key = cx | (cy << 21) | (cz << 42)
        if key == last_key:
            s = last_slot
        else:
            mask_cap = cap - 1
            h = (key * -7046029254386353131) & mask_cap
            while True:
                s = table[h]
                if s < 0:
                    if n_slots == room:  # half full: double everything, then probe again
                        cap *= 2
                        room = cap // 2
                        keys2 = np.empty(room, np.int64)
                        keys2[:n_slots] = keys[:n_slots]
                        keys = keys2
                        sums2 = np.zeros((room, 3))
                        sums2[:n_slots] = sums[:n_slots]
                        sums = sums2
                        counts2 = np.zeros(room, np.int64)
                        counts2[:n_slots] = counts[:n_slots]
                        counts = counts2
                        table = _rehash(keys, n_slots, cap)
                        mask_cap = cap - 1
                        h = (key * -7046029254386353131) & mask_cap
                        continue
                    s = n_slots
                    table[h] = s
                    keys[s] = key
                    n_slots += 1
                    break
                if keys[s] == key:
                    break
                h = (h + 1) & mask_cap
            last_key = key
            last_slot = s
        sums[s, 0] += x
        sums[s, 1] += y
        sums[s, 2] += z
        counts[s] += 1
    order = np.argsort(keys[:n_slots])
    out = np.empty((n_slots, 3))
    for r in range(n_slots):
        s = order[r]
        c = counts[s]
        out[r, 0] = sums[s, 0] / c
        out[r, 1] = sums[s, 1] / c
        out[r, 2] = sums[s, 2] / c
    return out, kept


@numba.njit(cache=True, nogil=True)
def plane_ransac(sample, triples, threshold):  # pragma: no cover - compiled
    """The plane (n0, n1, n2, d), unit normal, holding most of ``sample`` (S, 3) within
    ``threshold`` among the planes through ``triples`` (T, 3) of it (first best on ties), then
    refitted twice by least squares (PCA) on its inliers; zeros where no triple spans a plane.
    Returns (plane (4,), inliers)."""
    n_s = sample.shape[0]
    best = np.zeros(4)
    best_count = -1
    for r in range(triples.shape[0]):
        a, b, c = triples[r, 0], triples[r, 1], triples[r, 2]
        ux = sample[b, 0] - sample[a, 0]
        uy = sample[b, 1] - sample[a, 1]
        uz = sample[b, 2] - sample[a, 2]
        vx = sample[c, 0] - sample[a, 0]
        vy = sample[c, 1] - sample[a, 1]
        vz = sample[c, 2] - sample[a, 2]
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn < 1e-9:
            continue
        nx /= nn
        ny /= nn
        nz /= nn
        d = -(nx * sample[a, 0] + ny * sample[a, 1] + nz * sample[a, 2])
        cnt = 0
        for p in range(n_s):
            if abs(nx * sample[p, 0] + ny * sample[p, 1] + nz * sample[p, 2] + d) < threshold:
                cnt += 1
        if cnt > best_count:
            best_count = cnt
            best[0], best[1], best[2], best[3] = nx, ny, nz, d
    if best_count < 3:
        return np.zeros(4), 0
    mean = np.zeros(3)
    m2 = np.zeros(6)
    for _refit in range(2):
        cnt = 0
        s0 = s1 = s2 = 0.0
        for p in range(n_s):
            if abs(best[0] * sample[p, 0] + best[1] * sample[p, 1] + best[2] * sample[p, 2]
                   + best[3]) < threshold:
                s0 += sample[p, 0]
                s1 += sample[p, 1]
                s2 += sample[p, 2]
                cnt += 1
        if cnt < 3:
            break
        mean[0], mean[1], mean[2] = s0 / cnt, s1 / cnt, s2 / cnt
        m2[:] = 0.0
        for p in range(n_s):
            if abs(best[0] * sample[p, 0] + best[1] * sample[p, 1] + best[2] * sample[p, 2]
                   + best[3]) < threshold:
                dx = sample[p, 0] - mean[0]
                dy = sample[p, 1] - mean[1]
                dz = sample[p, 2] - mean[2]
                m2[0] += dx * dx
                m2[1] += dx * dy
                m2[2] += dx * dz
                m2[3] += dy * dy
                m2[4] += dy * dz
                m2[5] += dz * dz
        for k in range(6):
            m2[k] /= cnt
        _, vec = moments_eigh(np.zeros((1, 3)), m2.reshape(1, 6))
        nx, ny, nz = vec[0, 0], vec[0, 1], vec[0, 2]
        if nx * best[0] + ny * best[1] + nz * best[2] < 0:
            nx, ny, nz = -nx, -ny, -nz
        best[0], best[1], best[2] = nx, ny, nz
        best[3] = -(nx * mean[0] + ny * mean[1] + nz * mean[2])
    count = 0
    for p in range(n_s):
        if abs(best[0] * sample[p, 0] + best[1] * sample[p, 1] + best[2] * sample[p, 2]
               + best[3]) < threshold:
            count += 1
    return best, count
