"""Compiled kernels of the bounded least-squares solve (see ``facebank.solve`` for the public API).

One call solves one frame on the precomputed normal equations H = (WA)^T (WA) + mu^2 I:
block principal pivoting (Kim & Park's backup rule) warm-started from the previous frame's active set,
a primal active-set method as the guaranteed finish, and a KKT check at exit. Missing rows downdate H.
The kernels trust their inputs: ``facebank.solve.Solver`` validates and packs them.

Memory layout (all float64 / int64, C order). ``S``/``SI`` are read-only problem data, ``fw``/``iw`` the
per-thread state and workspace (warm start, cached Cholesky factor, masked H); offsets are in ``_layout``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# LLVM fast-math without 'nnan'/'ninf': NaN tests on the input must survive.
_FM = {"reassoc", "contract", "nsz", "arcp"}

# status codes of one frame
OPTIMAL = 0
MAXITER = 1
NODATA = 2
NEED_LSQ = -1  # the caller must solve this frame on the lsq path
BADINPUT = -2  # an infinite displacement

# SI header: M, m, n, N, nfixed
# S header (floats): mu2, hscale (|H| * |bounds|), xscale (bound range), spare
_SH = 4


@njit(cache=True)
def _layout(SI):
    M = SI[0]
    m = SI[1]
    n = SI[2]
    N = SI[3]
    nf = SI[4]
    return M, m, n, N, nf


@njit(cache=True)
def s_size(M, m, n, N, nf):
    return _SH + m * n + n * n + M + M + 3 * n + nf


@njit(cache=True)
def fw_size(M, m, n):
    # x, wprev, g, t, rhs, z, L, Hm, we, scale slots
    return 6 * n + 2 * n * n + m + 8


@njit(cache=True)
def iw_size(M, m, n):
    # flag, fidx, cache_idx, mask, misc(16)
    return 3 * n + m + 16


@njit(cache=True, fastmath=_FM)
def _chol(H, idx, f, L):
    """Cholesky of H[idx[:f], idx[:f]] into L[:f, :f] (lower). False when a pivot is negligible."""
    for j in range(f):
        jj = idx[j]
        s = H[jj, jj]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 1e-11 * H[jj, jj]) or not (s > 0.0):
            return False
        d = np.sqrt(s)
        L[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, f):
            t = H[idx[i], jj]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t * inv
    return True


@njit(cache=True, fastmath=_FM)
def _cholsolve(L, f, b):
    """Solve (L L^T) z = b in place, b of length >= f."""
    for i in range(f):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]
    for i in range(f - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, f):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]


@njit(cache=True, fastmath=_FM)
def _subsolve(H, g, lo, hi, flag, x, t, rhs, L, fidx, cidx, misc, n, hkey):
    """Fix bound variables (flag 1: lo, 2: hi), solve the free ones exactly into x.

    Also leaves t = H x (for all n). Returns False when the free block is singular.
    The Cholesky factor of the free block is cached between calls (misc[0] count, misc[1] key).
    """
    f = 0
    for j in range(n):
        if flag[j] == 0:
            fidx[f] = j
            f += 1
    for j in range(n):
        t[j] = 0.0
    for j in range(n):
        fl = flag[j]
        if fl != 0:
            v = lo[j] if fl == 1 else hi[j]
            x[j] = v
            if v != 0.0:
                for i in range(n):
                    t[i] += v * H[j, i]
    if f > 0:
        same = misc[0] == f and misc[1] == hkey
        if same:
            for k in range(f):
                if cidx[k] != fidx[k]:
                    same = False
                    break
        if not same:
            misc[0] = -1
            if not _chol(H, fidx, f, L):
                return False
            for k in range(f):
                cidx[k] = fidx[k]
            misc[0] = f
            misc[1] = hkey
        for k in range(f):
            j = fidx[k]
            rhs[k] = g[j] - t[j]
        _cholsolve(L, f, rhs)
        for k in range(f):
            j = fidx[k]
            v = rhs[k]
            x[j] = v
            if v != 0.0:
                for i in range(n):
                    t[i] += v * H[j, i]
    return True


@njit(cache=True)
def _infeasible(x, t, g, lo, hi, flag, n, xtol, ytol):
    """Count KKT violations; returns (count, largest violating index)."""
    cnt = 0
    last = -1
    for j in range(n):
        fl = flag[j]
        bad = False
        if fl == 0:
            bad = x[j] < lo[j] - xtol or x[j] > hi[j] + xtol
        elif fl == 1:
            bad = t[j] - g[j] < -ytol
        else:
            bad = t[j] - g[j] > ytol
        if bad:
            cnt += 1
            last = j
    return cnt, last


@njit(cache=True)
def _exchange(x, lo, hi, flag, j):
    fl = flag[j]
    if fl == 0:
        flag[j] = 1 if x[j] < lo[j] else 2
    else:
        flag[j] = 0


@njit(cache=True, fastmath=_FM)
def _bpp(H, g, lo, hi, flag, x, t, rhs, L, fidx, cidx, misc, n, hkey, xtol, ytol, maxit):
    """Block principal pivoting; returns (status, iterations). status -1: singular block, 1: no convergence."""
    best = n + 1
    ninf = 3
    for it in range(1, maxit + 1):
        if not _subsolve(H, g, lo, hi, flag, x, t, rhs, L, fidx, cidx, misc, n, hkey):
            return -1, it
        cnt, last = _infeasible(x, t, g, lo, hi, flag, n, xtol, ytol)
        if cnt == 0:
            return 0, it
        if cnt < best:
            best = cnt
            ninf = 3
            full = True
        elif ninf > 0:
            ninf -= 1
            full = True
        else:
            full = False
        if full:
            for j in range(n):
                fl = flag[j]
                if fl == 0:
                    if x[j] < lo[j] - xtol or x[j] > hi[j] + xtol:
                        _exchange(x, lo, hi, flag, j)
                elif fl == 1:
                    if t[j] - g[j] < -ytol:
                        flag[j] = 0
                elif t[j] - g[j] > ytol:
                    flag[j] = 0
        else:
            _exchange(x, lo, hi, flag, last)
    return 1, maxit


@njit(cache=True, fastmath=_FM)
def _primal(H, g, lo, hi, flag, x, t, z, rhs, L, fidx, cidx, misc, n, hkey, ytol, maxit):
    """Primal active-set method from a feasible x (the guaranteed finish). Returns (status, iterations)."""
    for j in range(n):
        if x[j] <= lo[j]:
            x[j] = lo[j]
            flag[j] = 1
        elif x[j] >= hi[j]:
            x[j] = hi[j]
            flag[j] = 2
        else:
            flag[j] = 0
    for it in range(1, maxit + 1):
        for j in range(n):
            z[j] = x[j]
        if not _subsolve(H, g, lo, hi, flag, z, t, rhs, L, fidx, cidx, misc, n, hkey):
            return -1, it
        alpha = 1.0
        block = -1
        side = 0
        for j in range(n):
            if flag[j] == 0:
                d = z[j] - x[j]
                if z[j] < lo[j]:
                    a = (lo[j] - x[j]) / d
                    if a < alpha:
                        alpha = a
                        block = j
                        side = 1
                elif z[j] > hi[j]:
                    a = (hi[j] - x[j]) / d
                    if a < alpha:
                        alpha = a
                        block = j
                        side = 2
        if block >= 0:
            if alpha < 0.0:
                alpha = 0.0
            for j in range(n):
                if flag[j] == 0:
                    x[j] += alpha * (z[j] - x[j])
            flag[block] = side
            x[block] = lo[block] if side == 1 else hi[block]
            continue
        for j in range(n):
            x[j] = z[j]
        # x optimal on the current face: free the bound variable with the worst multiplier
        worst = ytol
        wj = -1
        for j in range(n):
            fl = flag[j]
            if fl == 1:
                v = -(t[j] - g[j])
            elif fl == 2:
                v = t[j] - g[j]
            else:
                continue
            if v > worst:
                worst = v
                wj = j
        if wj < 0:
            return 0, it
        flag[wj] = 0
    return 1, maxit


@njit(cache=True, fastmath=_FM)
def _matvec_t(H, x, t, n):
    for i in range(n):
        t[i] = 0.0
    for j in range(n):
        v = x[j]
        if v != 0.0:
            for i in range(n):
                t[i] += v * H[j, i]


@njit(cache=True, fastmath=_FM)
def frame(e, out, S, SI, fw, iw):
    """Solve one frame: e (M,) displacements (NaN = missing row), out (N,) full weights.

    Returns (status, iterations, objective). status NEED_LSQ asks the caller to use the lsq path.
    """
    M, m, n, N, nf = _layout(SI)
    mu2 = S[0]
    hscale = S[1]
    o = _SH
    Aw = S[o:o + m * n].reshape((m, n))
    o += m * n
    H = S[o:o + n * n].reshape((n, n))
    o += n * n
    rw = S[o:o + M]
    o += M
    c = S[o:o + M]
    o += M
    lo = S[o:o + n]
    o += n
    hi = S[o:o + n]
    o += n
    rest = S[o:o + n]
    o += n
    fvals = S[o:o + nf]
    oi = 5
    rows = SI[oi:oi + m]
    oi += m
    idc = SI[oi:oi + n]
    oi += n
    fixed = SI[oi:oi + nf]

    x = fw[0:n]
    wprev = fw[n:2 * n]
    g = fw[2 * n:3 * n]
    t = fw[3 * n:4 * n]
    rhs = fw[4 * n:5 * n]
    z = fw[5 * n:6 * n]
    o = 6 * n
    L = fw[o:o + n * n].reshape((n, n))
    o += n * n
    Hm = fw[o:o + n * n].reshape((n, n))
    o += n * n
    we = fw[o:o + m]

    flag = iw[0:n]
    fidx = iw[n:2 * n]
    cidx = iw[2 * n:3 * n]
    mask = iw[3 * n:3 * n + m]
    misc = iw[3 * n + m:3 * n + m + 16]
    # misc: 0 cache count, 1 cache key, 2 masked-H valid, 3 mask version

    # weighted targets; constant of the objective over all present rows
    const = 0.0
    for i in range(M):
        ei = e[i]
        if ei == ei:
            if ei - ei != 0.0:
                return BADINPUT, 0, 0.0
            r = rw[i] * (ei - c[i])
            const += r * r
    nvalid = 0
    for k in range(m):
        ei = e[rows[k]]
        if ei == ei:
            we[k] = rw[rows[k]] * (ei - c[rows[k]])
            nvalid += 1
        else:
            we[k] = np.nan

    for j in range(nf):
        out[fixed[j]] = fvals[j]

    if n == 0:
        return OPTIMAL, 0, const  # every weight is fixed or unidentifiable: nothing to solve
    if nvalid == 0:
        # nothing observed: hold the rest values; warm start and w_prev are kept for the next frame
        q = const
        for j in range(n):
            out[idc[j]] = rest[j]
            d = rest[j] - wprev[j]
            q += mu2 * d * d
        return NODATA, 0, q

    for j in range(n):
        g[j] = mu2 * wprev[j]
    if nvalid == m:
        Hs = H
        hkey = 0
        for k in range(m):
            v = we[k]
            if v != 0.0:
                for j in range(n):
                    g[j] += v * Aw[k, j]
    else:
        if nvalid < n and mu2 == 0.0:
            return NEED_LSQ, 0, 0.0
        same = misc[2] == 1
        if same:
            for k in range(m):
                valid = 1 if we[k] == we[k] else 0
                if mask[k] != valid:
                    same = False
                    break
        if not same:
            misc[2] = 0
            misc[3] += 1
            for k in range(m):
                mask[k] = 1 if we[k] == we[k] else 0
            if 2 * nvalid >= m:
                for i in range(n):
                    for j in range(n):
                        Hm[i, j] = H[i, j]
                for k in range(m):
                    if mask[k] == 0:
                        for i in range(n):
                            a = Aw[k, i]
                            if a != 0.0:
                                for j in range(n):
                                    Hm[i, j] -= a * Aw[k, j]
            else:
                for i in range(n):
                    for j in range(n):
                        Hm[i, j] = 0.0
                    Hm[i, i] = mu2
                for k in range(m):
                    if mask[k] == 1:
                        for i in range(n):
                            a = Aw[k, i]
                            if a != 0.0:
                                for j in range(n):
                                    Hm[i, j] += a * Aw[k, j]
            # a column the remaining rows barely see makes the system singular: lsq path
            for i in range(n):
                if not (Hm[i, i] > 1e-10 * H[i, i]):
                    return NEED_LSQ, 0, 0.0
            misc[2] = 1
        Hs = Hm
        hkey = 1 + misc[3]
        for k in range(m):
            v = we[k]
            if v == v and v != 0.0:
                for j in range(n):
                    g[j] += v * Aw[k, j]

    gmax = 0.0
    for j in range(n):
        a = abs(g[j])
        if a > gmax:
            gmax = a
    ytol = 1e-11 * (gmax + hscale)
    xtol = 1e-11 * S[2]
    maxit = 3 * n + 10
    status, iters = _bpp(Hs, g, lo, hi, flag, x, t, rhs, L, fidx, cidx, misc, n, hkey, xtol, ytol, maxit)
    if status == -1:
        return NEED_LSQ, iters, 0.0
    ok = False
    if status == 0:
        # clip tiny excursions and confirm KKT on the clipped point
        moved = False
        for j in range(n):
            if x[j] < lo[j]:
                x[j] = lo[j]
                moved = True
            elif x[j] > hi[j]:
                x[j] = hi[j]
                moved = True
        if moved:
            _matvec_t(Hs, x, t, n)
        ok = True
        ktol = 10.0 * ytol
        for j in range(n):
            y = t[j] - g[j]
            if x[j] > lo[j] and x[j] < hi[j]:
                if abs(y) > ktol:
                    ok = False
            elif x[j] <= lo[j]:
                if y < -ktol:
                    ok = False
            elif y > ktol:
                ok = False
    if not ok:
        for j in range(n):
            x[j] = min(max(x[j], lo[j]), hi[j])
        status, it2 = _primal(Hs, g, lo, hi, flag, x, t, z, rhs, L, fidx, cidx, misc, n, hkey, ytol,
                              20 * n + 50)
        iters += it2
        if status == -1:
            return NEED_LSQ, iters, 0.0
        for j in range(n):
            x[j] = min(max(x[j], lo[j]), hi[j])
        _matvec_t(Hs, x, t, n)

    # objective: ||W(Ax - e)||^2 + mu^2 ||x - wprev||^2 = const + mu2 |wprev|^2 + x.Hx - 2 g.x
    q = 0.0
    for j in range(n):
        q += x[j] * (t[j] - 2.0 * g[j]) + mu2 * wprev[j] * wprev[j]
    obj = const + q
    if obj < 1e-7 * const or obj < 0.0:
        # cancellation: evaluate the residual directly
        obj = const
        for k in range(m):
            v = we[k]
            if v == v:
                obj -= v * v
                s = -v
                for j in range(n):
                    s += Aw[k, j] * x[j]
                obj += s * s
        for j in range(n):
            d = x[j] - wprev[j]
            obj += mu2 * d * d
        if obj < 0.0:
            obj = 0.0
    for j in range(n):
        out[idc[j]] = x[j]
        wprev[j] = x[j]
    return status, iters, obj


@njit(cache=True, parallel=True)
def take(E, W, status, obj, iters, S, SI, fw0, iw0, nchunk, fw_last, iw_last):
    """Solve T frames in ``nchunk`` chunks in parallel; each chunk warm-starts sequentially from (fw0, iw0).

    The state after the last frame is copied to (fw_last, iw_last).
    """
    T = E.shape[0]
    for ch in prange(nchunk):
        fw = fw0.copy()
        iw = iw0.copy()
        t0 = ch * T // nchunk
        t1 = (ch + 1) * T // nchunk
        for f in range(t0, t1):
            st, it, ob = frame(E[f], W[f], S, SI, fw, iw)
            status[f] = st
            iters[f] = it
            obj[f] = ob
        if ch == nchunk - 1:
            fw_last[:] = fw
            iw_last[:] = iw
