"""Generalized ICP on the clouds' own normals, compiled (numba, no GIL).

small_gicp's GICP (the reference, :func:`registration.fine_align.fine_align` with
``backend="small_gicp"``) spends more than half of a verification's fine step *before* it
iterates: a k-nearest-neighbour search and an eigen-decomposition per point, on both clouds, to
get covariances that it then throws away but for their smallest eigenvector, replacing the
eigenvalues by (1e-3, 1, 1). A :class:`~registration.features.RegCloud` already holds that
eigenvector, its normal (PCA of the same voxel points, radius neighbourhoods), so the covariance
is ``I - (1 - 1e-3) n n^T`` at no cost and the map's entries need no search at all. The target's
correspondences come from the cell grid of :mod:`registration.nearest`.

The optimiser is small_gicp's Levenberg-Marquardt on ``T <- T exp(delta)`` with the residual
``q - T s`` under ``(C_q + R C_s R^T)^-1``, lambda from 1e-3, scaled by 10, a step kept only
where the error does not rise, converged when a step turns less than 0.1 degree and moves less
than 1 mm; three changes make it cheaper, each measured on the KITTI pairs of
``bench/registration.py`` (most passes of small_gicp's schedule were rejected steps at the
optimum):

- a trial transform's error and its linearisation come from one pass over the points (small_gicp
  makes two), so an accepted step costs one pass;
- a converged step is taken without a pass to check it;
- lambda scales H's diagonal (Marquardt), and a rejected step under 0.1 degree and 1 cm ends
  the loop: at the optimum the correspondences switch back and forth and nudge the error up.

``tests/registration/test_gicp.py`` holds the poses equal to small_gicp's within millimetres on
real KITTI pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from registration.features import RegCloud
from registration.grid import cell_grid

# small_gicp's constants (GICP covariance regularisation, LM schedule, convergence)
PLANE_EPS = 1e-3
_INIT_LAMBDA = 1e-3
_LAMBDA_FACTOR = 10.0
_MAX_INNER = 10
ROTATION_EPS = 0.1 * math.pi / 180.0
TRANSLATION_EPS = 1e-3
# metres: a rejected step shorter than this (and under ROTATION_EPS) ends the loop (see _gicp_lm)
STALL_TRANSLATION = 1e-2


@dataclass(frozen=True)
class GicpResult:
    """``transform`` (4x4 float64, source -> target), LM iterations, converged, and the
    correspondences (source points with a target point within the bound) at the end."""

    transform: np.ndarray
    iterations: int
    converged: bool
    correspondences: int


def gicp(
    source: RegCloud,
    target: RegCloud,
    init: np.ndarray,
    *,
    max_correspondence_distance: float,
    max_iterations: int = 20,
) -> GicpResult | None:
    """Refine ``init`` (source -> target) by GICP with normal-derived covariances.

    Args:
        source, target: prepared clouds (their ``points`` and ``normals`` are used); the
            target's cell grid for the bound is built once and cached on it.
        init: 4x4 initial transform.
        max_correspondence_distance: metres, positive; farther pairs are not used.
        max_iterations: LM iterations at most (small_gicp's meaning: outer iterations).

    Returns:
        A :class:`GicpResult` (with no correspondence at all, ``init`` unchanged), or None
        where the target is too wide for a dense cell grid (:func:`registration.nearest.grid_for`).
    """
    bound = float(max_correspondence_distance)
    if not bound > 0:
        raise ValueError(f"max_correspondence_distance must be positive, got {bound}")
    grid = _target_grid(target, bound)
    if grid is None:  # a cloud too wide for a dense grid: the caller falls back to small_gicp
        return None
    pts, normals, _, start, lo, cell, dims = grid
    src, src_normals = _by_cell(source, cell)
    t, iters, converged, n = _gicp_lm(
        src, src_normals, pts, normals, start, lo, cell, dims,
        np.ascontiguousarray(init, dtype=np.float64), bound, int(max_iterations),
    )
    return GicpResult(t, int(iters), bool(converged), int(n))


def prepare_gicp_target(cloud: RegCloud, max_correspondence_distance: float) -> None:
    """Build the target's cell grid now (before threads share it)."""
    _target_grid(cloud, float(max_correspondence_distance))


# A grid over a 120 m x 120 m x 30 m scan at 1 m cells is ~0.43 M cells (3.5 MB of starts);
# past this many cells the caller uses small_gicp's k-d tree instead.
_MAX_CELLS = 4_000_000


def _target_grid(cloud: RegCloud, bound: float):
    """Cells half the bound wide, the target's points and normals stored cell by cell (so a
    search reads them in order), cached on the cloud; None where the grid would be too big.

    Half-bound cells: a point's nearest neighbour closer than one cell lies in the 3x3x3 cells
    around it, and one within the bound in the 5x5x5 ones, so the common case (a converging
    alignment, pairs well under a cell apart) reads ~27 sparse cells, not 8 cells 4x as wide.
    """
    key = f"gicp-grid:{float(bound)!r}"
    if key in cloud._cache:
        return cloud._cache[key]
    pts = np.ascontiguousarray(cloud.points, dtype=np.float64)
    cell = 0.5 * float(bound) * (1.0 + 1e-6)
    cells = cell_grid(pts, cell, _MAX_CELLS)
    if cells is None:
        grid = None
    else:
        order, start, lo, dims = cells
        normals = np.asarray(cloud.normals, dtype=np.float64)
        grid = (np.ascontiguousarray(pts[order]), np.ascontiguousarray(normals[order]), order,
                start, lo, cell, dims)
    cloud._cache[key] = grid
    return grid


def _by_cell(cloud: RegCloud, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The source's points and normals (float64) in the order of a grid of ``cell``-wide cells
    over them: a rigid motion keeps neighbours neighbours, so consecutive points look up
    neighbouring target cells and the pass stays in cache (measured: half the time of the
    stored voxel order, which is a hash's)."""
    pts = np.ascontiguousarray(cloud.points, dtype=np.float64)
    cells = cell_grid(pts, cell, _MAX_CELLS)
    if cells is None:
        return pts, np.ascontiguousarray(cloud.normals, dtype=np.float64)
    order = cells[0]
    return np.ascontiguousarray(pts[order]), np.asarray(cloud.normals, dtype=np.float64)[order]


@numba.njit(cache=True, nogil=True)
def _nearest(tgt, start, origin, cell, dims, px, py, pz, b2, lo, hi):  # pragma: no cover
    """Row of ``tgt`` (stored cell by cell) nearest (px, py, pz) with squared distance under
    ``b2`` (cells half the bound wide), or -1: the 3x3x3 cells first, and the 5x5x5 shell only
    when nothing within one cell was found there."""
    best = b2
    j = -1
    c = (px, py, pz)
    for ring in range(1, 3):
        empty = False
        for a in range(3):
            u = (c[a] - origin[a]) / cell
            u = min(max(u, -3.0), dims[a] + 2.0)  # clipped before the cast: far off the grid
            k = int(math.floor(u))
            lo[a] = max(k - ring, 0)
            hi[a] = min(k + ring, dims[a] - 1)
            if lo[a] > hi[a]:
                empty = True
        if not empty:
            for ix in range(lo[0], hi[0] + 1):
                for iy in range(lo[1], hi[1] + 1):
                    base = (ix * dims[1] + iy) * dims[2]
                    for iz in range(lo[2], hi[2] + 1):
                        cc = base + iz
                        for p in range(start[cc], start[cc + 1]):
                            dx = px - tgt[p, 0]
                            dy = py - tgt[p, 1]
                            dz = pz - tgt[p, 2]
                            d2 = dx * dx + dy * dy + dz * dz
                            if d2 < best:
                                best = d2
                                j = p
        if best <= cell * cell:
            break  # nothing outside the 3x3x3 cells can be nearer than one cell
    return j


@numba.njit(cache=True, nogil=True)
def _linearize(src, src_n, tgt, tgt_n, start, origin, cell, dims, t, bound, h, g):  # pragma: no cover
    """At transform ``t``: H (6x6) and g (6) accumulated into ``h``, ``g``; returns (error,
    correspondences). Residual ``q - T s``, Jacobian ``[R [s]x, -R]`` (small_gicp's GICPFactor),
    weight ``(C_q + R C_s R^T)^-1`` with ``C = I - (1 - eps) n n^T``."""
    h[:] = 0.0
    g[:] = 0.0
    err = 0.0
    count = 0
    b2 = bound * bound
    k = 1.0 - PLANE_EPS
    r00, r01, r02 = t[0, 0], t[0, 1], t[0, 2]
    r10, r11, r12 = t[1, 0], t[1, 1], t[1, 2]
    r20, r21, r22 = t[2, 0], t[2, 1], t[2, 2]
    tx, ty, tz = t[0, 3], t[1, 3], t[2, 3]
    cx0 = np.empty(3, np.int64)
    cx1 = np.empty(3, np.int64)
    jac = np.empty((3, 6))
    mj = np.empty((3, 6))
    for i in range(src.shape[0]):
        sx, sy, sz = src[i, 0], src[i, 1], src[i, 2]
        px = r00 * sx + r01 * sy + r02 * sz + tx
        py = r10 * sx + r11 * sy + r12 * sz + ty
        pz = r20 * sx + r21 * sy + r22 * sz + tz
        # nearest target point within the bound (cells of half the bound, points stored by cell)
        j = _nearest(tgt, start, origin, cell, dims, px, py, pz, b2, cx0, cx1)
        if j < 0:
            continue
        count += 1
        # RCR = C_q + R C_s R^T = 2 I - k (m m^T + w w^T), m the target normal, w = R n_s
        mx, my, mz = tgt_n[j, 0], tgt_n[j, 1], tgt_n[j, 2]
        nx, ny, nz = src_n[i, 0], src_n[i, 1], src_n[i, 2]
        wx = r00 * nx + r01 * ny + r02 * nz
        wy = r10 * nx + r11 * ny + r12 * nz
        wz = r20 * nx + r21 * ny + r22 * nz
        a00 = 2.0 - k * (mx * mx + wx * wx)
        a01 = -k * (mx * my + wx * wy)
        a02 = -k * (mx * mz + wx * wz)
        a11 = 2.0 - k * (my * my + wy * wy)
        a12 = -k * (my * mz + wy * wz)
        a22 = 2.0 - k * (mz * mz + wz * wz)
        # symmetric 3x3 inverse by cofactors
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        det = a00 * c00 + a01 * c01 + a02 * c02
        if not det > 1e-300:
            continue
        inv = 1.0 / det
        m00 = c00 * inv
        m01 = c01 * inv
        m02 = c02 * inv
        m11 = (a00 * a22 - a02 * a02) * inv
        m12 = (a01 * a02 - a00 * a12) * inv
        m22 = (a00 * a11 - a01 * a01) * inv
        ex = tgt[j, 0] - px
        ey = tgt[j, 1] - py
        ez = tgt[j, 2] - pz
        me0 = m00 * ex + m01 * ey + m02 * ez
        me1 = m01 * ex + m11 * ey + m12 * ez
        me2 = m02 * ex + m12 * ey + m22 * ez
        err += 0.5 * (ex * me0 + ey * me1 + ez * me2)
        # J = [R [s]x, -R]; R [s]x columns: R (e_c x ... ) written out
        jac[0, 0] = r01 * sz - r02 * sy
        jac[0, 1] = r02 * sx - r00 * sz
        jac[0, 2] = r00 * sy - r01 * sx
        jac[1, 0] = r11 * sz - r12 * sy
        jac[1, 1] = r12 * sx - r10 * sz
        jac[1, 2] = r10 * sy - r11 * sx
        jac[2, 0] = r21 * sz - r22 * sy
        jac[2, 1] = r22 * sx - r20 * sz
        jac[2, 2] = r20 * sy - r21 * sx
        jac[0, 3], jac[0, 4], jac[0, 5] = -r00, -r01, -r02
        jac[1, 3], jac[1, 4], jac[1, 5] = -r10, -r11, -r12
        jac[2, 3], jac[2, 4], jac[2, 5] = -r20, -r21, -r22
        for c in range(6):
            j0, j1, j2 = jac[0, c], jac[1, c], jac[2, c]
            mj[0, c] = m00 * j0 + m01 * j1 + m02 * j2
            mj[1, c] = m01 * j0 + m11 * j1 + m12 * j2
            mj[2, c] = m02 * j0 + m12 * j1 + m22 * j2
        for r in range(6):
            j0, j1, j2 = jac[0, r], jac[1, r], jac[2, r]
            g[r] += j0 * me0 + j1 * me1 + j2 * me2
            for c in range(r, 6):
                h[r, c] += j0 * mj[0, c] + j1 * mj[1, c] + j2 * mj[2, c]
    for r in range(6):
        for c in range(r):
            h[r, c] = h[c, r]
    return err, count


@numba.njit(cache=True, nogil=True)
def _solve_damped(h, g, lam, out):  # pragma: no cover - compiled
    """``out = (h + lam diag(h))^-1 (-g)`` by Cholesky (h is symmetric positive
    semi-definite); False where the damped matrix is not positive definite. Marquardt's
    scaling by the diagonal, not small_gicp's ``lam I``: with H ~ 1e4, an absolute lambda
    shortens a rejected step only after five or six tenfold raises, a pass each."""
    a = np.empty((6, 6))
    for r in range(6):
        for c in range(6):
            a[r, c] = h[r, c]
        a[r, r] += lam * max(h[r, r], 1e-12)
    for c in range(6):
        s = a[c, c]
        for q in range(c):
            s -= a[c, q] * a[c, q]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        a[c, c] = d
        for r in range(c + 1, 6):
            s = a[r, c]
            for q in range(c):
                s -= a[r, q] * a[c, q]
            a[r, c] = s / d
    y = np.empty(6)
    for r in range(6):
        s = -g[r]
        for q in range(r):
            s -= a[r, q] * y[q]
        y[r] = s / a[r, r]
    for r in range(5, -1, -1):
        s = y[r]
        for q in range(r + 1, 6):
            s -= a[q, r] * out[q]
        out[r] = s / a[r, r]
    return True


@numba.njit(cache=True, nogil=True)
def se3_exp(delta):  # pragma: no cover - compiled
    """The 4x4 exponential of a twist ``delta = (omega, v)`` (rotation first, as small_gicp)."""
    wx, wy, wz = delta[0], delta[1], delta[2]
    th2 = wx * wx + wy * wy + wz * wz
    th = math.sqrt(th2)
    if th < 1e-10:
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
        c = (th - math.sin(th)) / (th2 * th)
    w = np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])
    w2 = w @ w
    out = np.eye(4)  # rotation I + a W + b W^2 (Rodrigues), translation V v
    v = np.array([delta[3], delta[4], delta[5]])
    for r in range(3):
        for q in range(3):
            out[r, q] += a * w[r, q] + b * w2[r, q]
        out[r, 3] = v[r] + b * (w[r, 0] * v[0] + w[r, 1] * v[1] + w[r, 2] * v[2]) \
            + c * (w2[r, 0] * v[0] + w2[r, 1] * v[1] + w2[r, 2] * v[2])
    return out


@numba.njit(cache=True, nogil=True)
def _gicp_lm(src, src_n, tgt, tgt_n, start, origin, cell, dims, t0, bound,
             max_iterations):  # pragma: no cover - compiled
    """small_gicp's Levenberg-Marquardt loop; returns (T, iterations, converged, corr.)."""
    t = t0.copy()
    h = np.zeros((6, 6))
    g = np.zeros(6)
    h_new = np.zeros((6, 6))
    g_new = np.zeros(6)
    delta = np.zeros(6)
    err, count = _linearize(src, src_n, tgt, tgt_n, start, origin, cell, dims, t, bound, h, g)
    if count == 0:
        return t, 0, False, 0
    lam = _INIT_LAMBDA
    converged = False
    it = 0
    while it < max_iterations and not converged:
        success = False
        for _ in range(_MAX_INNER):
            if not _solve_damped(h, g, lam, delta):
                lam *= _LAMBDA_FACTOR
                continue
            rot = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
            tra = math.sqrt(delta[3] ** 2 + delta[4] ** 2 + delta[5] ** 2)
            t_new = t @ se3_exp(delta)
            if rot < ROTATION_EPS and tra < TRANSLATION_EPS:
                # Converged: a step this small is taken without a pass to check it. small_gicp
                # checks it, and near the optimum rounding and a changed correspondence or two
                # often reject it ten times over (each rejection a full pass, ~60% of the
                # passes measured), to end within these bounds of the same transform anyway.
                t = t_new
                converged = True
                success = True
                break
            e_new, c_new = _linearize(src, src_n, tgt, tgt_n, start, origin, cell, dims,
                                      t_new, bound, h_new, g_new)
            if c_new > 0 and e_new <= err:
                t = t_new
                err, count = e_new, c_new
                h[:, :] = h_new
                g[:] = g_new
                lam /= _LAMBDA_FACTOR
                success = True
                break
            if rot < ROTATION_EPS and tra < STALL_TRANSLATION:
                # A step this small that raises the error is the correspondences switching
                # back and forth at the optimum, not a bad step: stop here. Raising lambda (an
                # absolute one, against an H of ~1e4) would take six more passes to shorten it.
                converged = True
                break
            lam *= _LAMBDA_FACTOR
        it += 1
        if not success or converged:
            break
    return t, it, converged, count
