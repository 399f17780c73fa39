"""Compiled kernels of the bounded least-squares solve (see ``facebank.solve`` for the public API).

One call solves one frame on the precomputed normal equations H = (WA)^T (WA) + mu^2 I (the variables
are the free expression weights, then any unbounded nuisance columns, which get no mu^2):
block principal pivoting (Kim & Park's backup rule, an iteration cap) warm-started from the previous
frame's active set, then a primal active-set method as the guaranteed finish when BPP does not end on a
KKT point. The free block is solved through a *stable* block S1 (variables well inside their bounds,
factor kept across frames) plus a small Schur complement for the variables that come and go (see
``_subsolve``). Missing rows downdate H (or rebuild it from the present rows when most are missing).
The L1 prior enters as a linear term: a shift of g for a weight whose box lies on one side of 0, and for
a weight with lo < 0 < hi a sign state sigma (its box is [0, hi] or [lo, 0], its linear term
-sigma*beta/2) that flips when the weight sits at 0 with a subgradient outside [-beta/2, beta/2] -- the
split lambda = p - q without the singular p/q pair. The kernels work on these *effective* bounds.
The kernels trust their inputs: ``facebank.solve.Solver`` validates and packs them.

Memory layout (float64 / int64, C order): ``S``/``SI`` hold the read-only problem, ``fw``/``iw`` the
per-thread state (warm start, factors, masked H, L1 sign states, effective bounds) and workspace; the
offsets are written out in ``_frame``.
Few array arguments and helpers inlined on purpose: numba's dispatcher costs ~0.1 us per array
argument, and a non-inlined helper taking arrays costs as much per call inside a loop. ``_subsolve``,
called a few times a frame, is the exception: a real call measured no slower, and inlined into every
caller it made each frame kernel take ~35 s (CPU) to compile instead of ~13 s. ``Solver.solve`` calls the
frame kernel's compiled entry point (``compiled``), not the dispatcher: no typing of its arguments.
One frame kernel serves the live and the batch path (``ge``: g's data term when the caller formed it),
so a process compiles one large function, whatever it solves: ``frame`` (``frame_kinks`` with L1 kink
variables), ~7 s on this machine, then ``take`` around it, ~2 s (most of it LLVM optimising the linked
frame kernel again). Its two copies come from one body with ``KINKS`` a compile-time global
(``_variant``) rather than through an inlined function taking it as an argument: numba's inlining pass
and the typing of the inlined copy were ~4 s of the compile. Helpers called only from compiled code
build no Python or C wrappers. Each entry point compiles on first use (no eager signatures).
The frame kernels and their helpers compile without NRT (``_nrt=False``): they allocate nothing, and
with it every view (a slice of S, fw, iw) cost an atomic reference count up and down -- 15% of a K=100
frame in perf. Loops over the free/bound pattern append and test without branches (it is data: a branch
on it mispredicts), and the factors keep reciprocal diagonals (a multiply on the triangular solves'
dependency chains).
"""

from __future__ import annotations

import types

import numpy as np

from . import _setup_numba_cache

_setup_numba_cache()  # before the decorators below: where their cache lives

from numba import njit  # noqa: E402

# LLVM fast-math without 'nnan'/'ninf': NaN tests on the input must survive.
_FM = {"reassoc", "contract", "nsz", "arcp"}

OPTIMAL = 0
MAXITER = 1
NODATA = 2
NEED_LSQ = -1  # the caller must solve this frame on the lsq path
BADINPUT = -2  # an infinite displacement

_SH = 6  # S header: mu2, hscale (|H| * |bounds|), xscale (bound range), L1 of the fixed weights,
#          1 if an L1 prior is on, 1 if a variable has an L1 kink (lo < 0 < hi)
_IH = 8  # SI header: M, m, n, N, nfixed, nnz, sparse, nl (weights first, then nuisance columns)
_MISC = 16
# misc slots: 0 |S1|, 1 key of H the S1 factor belongs to (-1 invalid), 2 masked H valid, 3 mask version,
#             4 |F2| of the cached Schur factor, 5 S1 version of that factor (-1 invalid), 6 S1 version,
#             7 how many variables the last frame held (their flags are in ``hl``), 8 S1 version + 1 of the
#             cached z1 (0 none), 9 version of z1 (bumped at each fresh z1)
_PIV = 1e-11  # a pivot below _PIV * H_jj is singular
# helpers called only from compiled code: no Python or C wrapper to build (boxing their many array
# arguments was a good part of each helper's compile)
_HELPER = dict(no_cpython_wrapper=True, no_cfunc_wrapper=True)


def s_size(M, m, n, N, nf, nnz):
    return _SH + 2 * m * n + n * n + 2 * M + 5 * n + nf + nnz


def fw_size(M, m, n):
    return 16 * n + 6 * n * n + m


def iw_size(M, m, n):
    return 8 * n + m + _MISC


def eb_offset(m, n):
    """Offset in fw of the effective bounds (lo (n,), then hi (n,))."""
    return 7 * n + 6 * n * n + m


def iw_offsets(m, n):
    """(flag, misc, sign, held) offsets in iw."""
    o = 6 * n + m
    return 0, o, o + _MISC, o + _MISC + n


def reset_state(iw, m, n):
    """Invalidate the factor and the masked-H cache (flags are set by the caller)."""
    iw[n:] = 0
    misc = iw[6 * n + m:]
    misc[1] = -1
    misc[5] = -1


# ---------------------------------------------------------------- Cholesky factor of the free block

@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _chol(H, idx, f, L, dinv):
    """H[idx[:f], idx[:f]] = L L^T into L[:f, :f] (left-looking: row dot products vectorise), dinv[:f] the
    reciprocals of its diagonal.

    False when a pivot is negligible (below _PIV * H_jj).
    """
    for j in range(f):
        jj = idx[j]
        s = H[jj, jj]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > _PIV * H[jj, jj]) or not (s > 0.0):
            return False
        d = np.sqrt(s)
        L[j, j] = d
        inv = 1.0 / d
        dinv[j] = inv
        # the rows below, four at a time: each load of row j serves four sums held in registers (one
        # row at a time was 1.35x slower for 18-40 variables)
        i = j + 1
        while i + 4 <= f:
            t0 = H[idx[i], jj]
            t1 = H[idx[i + 1], jj]
            t2 = H[idx[i + 2], jj]
            t3 = H[idx[i + 3], jj]
            for k in range(j):
                v = L[j, k]
                t0 -= L[i, k] * v
                t1 -= L[i + 1, k] * v
                t2 -= L[i + 2, k] * v
                t3 -= L[i + 3, k] * v
            L[i, j] = t0 * inv
            L[i + 1, j] = t1 * inv
            L[i + 2, j] = t2 * inv
            L[i + 3, j] = t3 * inv
            i += 4
        while i < f:
            t = H[idx[i], jj]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t * inv
            i += 1
    return True


# ---------------------------------------------------------------- active-set machinery
# flag: 0 free, 1 at lo, 2 at hi, 3 held at hold[j] (a column no present row sees this frame)

@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _subsolve(H, g, lo, hi, hold, flag, x, t, rhs, Fk, ib, tmp, misc, n, hkey, zc):
    """Fix the bound variables, solve exactly for the free ones into x. False if the free block is singular.

    Leaves t[j] = (H x)_j for every bound j (free entries of t are scratch).

    The free set is split into a *stable* block S1 (free and well inside the bounds when it was chosen)
    whose factor L11 is kept across iterations and frames, and the rest F2 (the few variables that
    come and go): with W = L11^-1 H[S1, F2] (columns cached per variable), the Schur complement
    H22 - W^T W is small and cheap to factor. S1 is rebuilt only when one of its members leaves the
    free set, or H changes (missing rows).

    ``zc`` (5n,) caches the forward solve across the rounds of a frame: z1 = L11^-1 b1 and, per F2
    variable j, y_j = b_j - W_j.z1, each with the right-hand side it was computed from (reused only when
    that is bitwise the same, so the result is the same as computed afresh). Within a frame g is fixed
    and b = g - (pull of the bound variables) changes only when a variable at a non-zero bound comes or
    goes, so rounds after the first skip them (the synthetic K=100 frames: ~40% of a round's flops).
    """
    L11 = Fk[0]
    Wc = Fk[1]
    L22 = Fk[2]
    Cs = Fk[3]  # Schur complement entries H_ij - W_i.W_j of the variables with a W row, computed on
    Cv = Fk[4]  # first use: valid where Cv[i, j] == S1 version + 1 (a float holding a small integer)
    sidx = ib[0]
    f2 = ib[1]
    c2 = ib[2]
    insel = ib[3]  # 1 in S1, 2 Wc row computed, 0 neither (3: placed in F2, only while F2 is built)
    bl = ib[4]  # the bound variables (scratch)
    Z1 = zc[0:n]
    B1 = zc[n:2 * n]  # b1 that Z1 solves (by S1 position); valid while misc[8] == S1 version + 1
    Y = zc[2 * n:3 * n]
    BJ = zc[3 * n:4 * n]  # b_j that Y[j] was formed from; valid where YV[j] == misc[9] (z1's version)
    YV = zc[4 * n:5 * n]
    # 1 / diagonal of L11 and of L22: a multiply, not a divide, on the triangular solves' dependency chains
    d11 = zc[5 * n:6 * n]
    d22 = zc[6 * n:7 * n]
    p = misc[0]
    rebuild = misc[1] != hkey
    if not rebuild:
        for a in range(p):
            if flag[sidx[a]] != 0:
                rebuild = True
                break
    if rebuild:
        misc[1] = -1
        misc[5] = -1
        misc[6] += 1
        p = 0
        for j in range(n):
            insel[j] = 0
            if flag[j] == 0:
                # 2% of the box from either bound (K=100 kernel: 0% 11.2 us, 1-2% 8.6-8.7, 5% 8.7, 10% 9.8;
                # with the occluded set changing every frame 14.8 at 1-2% against 15.2 at 5%)
                d = 0.02 * (hi[j] - lo[j])
                # (a nuisance column, unbounded, is always stable)
                if (x[j] > lo[j] + d and x[j] < hi[j] - d) or d == np.inf:
                    sidx[p] = j
                    insel[j] = 1
                    p += 1
        misc[0] = 0
        if not _chol(H, sidx, p, L11, d11):
            return False
        misc[0] = p
        misc[1] = hkey
    # F2: the other free variables; W rows computed on first use (forward substitution, row dots). F2 keeps
    # the order of the cached Schur factor (c2) for the members still free, new ones at the end: the
    # factor's rows before the first member that left stay valid (a left-looking factor's row c depends
    # on rows 0..c only), so a round that only adds variables, or drops recent ones, refactors the tail.
    qo = misc[4] if misc[5] == misc[6] else 0
    c0 = 0
    while c0 < qo and flag[c2[c0]] == 0:
        c0 += 1
    q = 0
    for c in range(qo):
        j = c2[c]
        if flag[j] == 0:
            f2[q] = j
            insel[j] = 3  # placed (reset to 2 below)
            q += 1
    # (appends without branches: the free/bound pattern is data, a branch on it mispredicts often)
    qn = q
    nb = 0
    for j in range(n):
        fr = flag[j] == 0
        sj = insel[j]
        if q < n:  # (once F2 holds every variable the write would land past its end)
            f2[q] = j
        q += fr & (sj != 1) & (sj != 3)
        bl[nb] = j
        nb += not fr
        insel[j] = 2 if sj == 3 else sj
    # new W rows, all at once with the row loop outside: each row's forward substitution is a chain of
    # dependent dots, and side by side the rows' chains overlap (c2 lists them: new members mean the
    # factor is refactored below, which rewrites c2)
    nw = 0
    for c in range(qn, q):
        j = f2[c]
        if insel[j] == 0:
            c2[nw] = j
            nw += 1
            insel[j] = 2
    for a in range(p):
        ia = sidx[a]
        da = d11[a]
        for r in range(nw):
            j = c2[r]
            s = H[ia, j]
            for k in range(a):
                s -= L11[a, k] * Wc[j, k]
            Wc[j, a] = s * da
    if c0 < q or q != qo:
        misc[5] = -1
        # rows c0.. of the Schur complement's factor; its entries from the cache, each pair computed once
        # per S1 (the set F2 changes within a frame)
        ver = float(misc[6] + 1)
        for c in range(c0, q):
            jc = f2[c]
            for d in range(c + 1):
                jd = f2[d]
                if Cv[jc, jd] != ver:
                    s = H[jc, jd]
                    for k in range(p):
                        s -= Wc[jc, k] * Wc[jd, k]
                    Cs[jc, jd] = s
                    Cs[jd, jc] = s
                    Cv[jc, jd] = ver
                    Cv[jd, jc] = ver
                L22[c, d] = Cs[jc, jd]
        # then factored column by column as ``_chol``: a column's entries in the rows below are independent
        # dots, four at a time; the chain runs through the diagonal only (bordered row by row, each row's
        # forward substitution was one chain of dependent dots, 1.4x slower)
        for d in range(q):
            if d >= c0:
                s = L22[d, d]
                for k in range(d):
                    s -= L22[d, k] * L22[d, k]
                jd = f2[d]
                if not (s > _PIV * H[jd, jd]) or not (s > 0.0):
                    return False
                L22[d, d] = np.sqrt(s)
                d22[d] = 1.0 / L22[d, d]
            dd = d22[d]
            c = max(c0, d + 1)
            while c + 4 <= q:
                s0 = L22[c, d]
                s1 = L22[c + 1, d]
                s2 = L22[c + 2, d]
                s3 = L22[c + 3, d]
                for k in range(d):
                    v = L22[d, k]
                    s0 -= L22[c, k] * v
                    s1 -= L22[c + 1, k] * v
                    s2 -= L22[c + 2, k] * v
                    s3 -= L22[c + 3, k] * v
                L22[c, d] = s0 * dd
                L22[c + 1, d] = s1 * dd
                L22[c + 2, d] = s2 * dd
                L22[c + 3, d] = s3 * dd
                c += 4
            while c < q:
                s2 = L22[c, d]
                for k in range(d):
                    s2 -= L22[c, k] * L22[d, k]
                L22[c, d] = s2 * dd
                c += 1
        for c in range(q):
            c2[c] = f2[c]
        misc[4] = q
        misc[5] = misc[6]
    # bound values and their pull on the free rows
    for i in range(n):
        t[i] = 0.0
    for b in range(nb):
        j = bl[b]
        fl = flag[j]
        v = lo[j] if fl == 1 else (hi[j] if fl == 2 else hold[j])
        x[j] = v
        if v != 0.0:
            for i in range(n):
                t[i] += v * H[j, i]
    # block forward solve: L11 z1 = b1; z2 = L22^-1 (b2 - W^T z1), z1 and b2 - W^T z1 from the cache
    zv = misc[8] == misc[6] + 1
    if zv:
        for a in range(p):
            j = sidx[a]
            if g[j] - t[j] != B1[a]:
                zv = False
                break
    if not zv:
        for a in range(p):
            j = sidx[a]
            s = g[j] - t[j]
            B1[a] = s
            for k in range(a):
                s -= L11[a, k] * Z1[k]
            Z1[a] = s * d11[a]
        misc[8] = misc[6] + 1
        misc[9] += 1
    for a in range(p):
        rhs[a] = Z1[a]
    yver = float(misc[9])
    for c in range(q):
        jc = f2[c]
        b = g[jc] - t[jc]
        if YV[jc] == yver and BJ[jc] == b:
            s = Y[jc]
        else:
            s = b
            for k in range(p):
                s -= Wc[jc, k] * Z1[k]
            Y[jc] = s
            BJ[jc] = b
            YV[jc] = yver
        for k in range(c):
            s -= L22[c, k] * tmp[k]
        tmp[c] = s * d22[c]
    # block back solve: L22^T x2 = z2; L11^T x1 = z1 - W x2
    for c in range(q - 1, -1, -1):
        v = tmp[c] * d22[c]
        tmp[c] = v
        for k in range(c):
            tmp[k] -= v * L22[c, k]
    for c in range(q):
        v = tmp[c]
        x[f2[c]] = v
        if v != 0.0:
            jc = f2[c]
            for k in range(p):
                rhs[k] -= v * Wc[jc, k]
    for a in range(p - 1, -1, -1):
        v = rhs[a] * d11[a]
        rhs[a] = v
        x[sidx[a]] = v
        if v != 0.0:
            for k in range(a):
                rhs[k] -= v * L11[a, k]
    # multipliers of the bound variables need (H x)_j: row dots, four rows at a time against x (each x
    # load serves four sums held in registers: one row at a time was 1.7x slower on the real take, with more
    # bound than free variables)
    b = 0
    while b + 4 <= nb:
        j0 = bl[b]
        j1 = bl[b + 1]
        j2 = bl[b + 2]
        j3 = bl[b + 3]
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        for i in range(n):
            v = x[i]
            s0 += H[j0, i] * v
            s1 += H[j1, i] * v
            s2 += H[j2, i] * v
            s3 += H[j3, i] * v
        t[j0] = s0
        t[j1] = s1
        t[j2] = s2
        t[j3] = s3
        b += 4
    while b < nb:
        j = bl[b]
        s = 0.0
        for i in range(n):
            s += H[j, i] * x[i]
        t[j] = s
        b += 1
    return True


@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _kink_flip(j, t, g, bk, sg, ytol):
    """An L1 kink variable at 0 whose subgradient leaves [-beta/2, beta/2] (it belongs on the other side)."""
    if bk[j] > 0.0:
        y = t[j] - g[j]
        if sg[j] > 0:
            return y > 2.0 * bk[j] + ytol
        return y < -2.0 * bk[j] - ytol
    return False


@njit(cache=True, fastmath=_FM, inline="always", error_model="numpy")
def _bpp(H, g, lo, hi, blo, bhi, bk, sg, kinks, hold, flag, x, t, rhs, Fk, ib, tmp, misc, n, hkey, xtol,
         ytol, maxit, zc):
    """Block principal pivoting with Kim & Park's backup rule on the effective bounds (lo, hi). Returns
    (status, iterations); status -1: singular block, 1: no convergence within maxit.

    ``kinks``: some variable has an L1 kink at 0; one sitting at 0 whose subgradient leaves
    [-beta/2, beta/2] is a violation too, fixed by moving it to the other side of 0 (free there). The
    kink passes are separate loops behind ``kinks``, a compile-time False in ``frame``: folded into the
    plain loops, or tested at run time, they cost the plain solve 5-100% (LLVM then optimises the loop
    worse).
    """
    best = n + 1
    ninf = 3
    for it in range(1, maxit + 1):
        if not _subsolve(H, g, lo, hi, hold, flag, x, t, rhs, Fk, ib, tmp, misc, n, hkey, zc):
            return -1, it
        # violations: a free variable outside its bounds, a bound one whose multiplier has the wrong sign
        # (without branches on the flags: they mispredict)
        cnt = 0
        last = -1
        for j in range(n):
            fl = flag[j]
            y = t[j] - g[j]
            bad = (((fl == 0) & ((x[j] < lo[j] - xtol) | (x[j] > hi[j] + xtol))) | ((fl == 1) & (y < -ytol))
                   | ((fl == 2) & (y > ytol)))
            cnt += bad
            last = j if bad else last
        if kinks:
            # at 0 on the positive side the box is [0, hi] (flag 1), on the negative side [lo, 0] (flag 2)
            for j in range(n):
                fl = flag[j]
                if ((fl == 1 and sg[j] > 0) or (fl == 2 and sg[j] < 0)) and _kink_flip(j, t, g, bk, sg, ytol):
                    cnt += 1
                    last = j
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
            if kinks:  # first: the plain pass below must not see a variable it has just bound
                for j in range(n):
                    fl = flag[j]
                    if ((fl == 1 and sg[j] > 0) or (fl == 2 and sg[j] < 0)) and _kink_flip(j, t, g, bk, sg,
                                                                                             ytol):
                        _to_other_side(j, g, lo, hi, blo, bhi, bk, sg)
                        flag[j] = 0
            for j in range(n):
                fl = flag[j]
                y = t[j] - g[j]
                f0 = 1 if x[j] < lo[j] - xtol else (2 if x[j] > hi[j] + xtol else 0)
                f1 = 0 if y < -ytol else 1
                f2 = 0 if y > ytol else 2
                flag[j] = f0 if fl == 0 else (f1 if fl == 1 else (f2 if fl == 2 else fl))
        elif flag[last] == 0:
            flag[last] = 1 if x[last] < lo[last] else 2
        else:
            if kinks and _kink_flip(last, t, g, bk, sg, ytol) and ((flag[last] == 1) == (sg[last] > 0)):
                _to_other_side(last, g, lo, hi, blo, bhi, bk, sg)
            flag[last] = 0
    return 1, maxit


@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _to_other_side(j, g, lo, hi, blo, bhi, bk, sg):
    """Move an L1 kink variable at 0 to the other side: its box and its linear term -sigma*beta/2 change."""
    if sg[j] > 0:
        g[j] += 2.0 * bk[j]
        sg[j] = -1
        lo[j] = blo[j]
        hi[j] = 0.0
    else:
        g[j] -= 2.0 * bk[j]
        sg[j] = 1
        lo[j] = 0.0
        hi[j] = bhi[j]


@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _primal(H, g, lo, hi, blo, bhi, bk, sg, kinks, hold, flag, x, t, z, rhs, Fk, ib, tmp, misc, n, hkey, ytol,
            maxit, zc):
    """Primal active-set method from the feasible x (the guaranteed finish). Returns (status, iterations)."""
    for j in range(n):
        if flag[j] == 3:
            continue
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
        if not _subsolve(H, g, lo, hi, hold, flag, z, t, rhs, Fk, ib, tmp, misc, n, hkey, zc):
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
                        alpha, block, side = a, j, 1
                elif z[j] > hi[j]:
                    a = (hi[j] - x[j]) / d
                    if a < alpha:
                        alpha, block, side = a, j, 2
        if block >= 0:
            alpha = max(alpha, 0.0)
            for j in range(n):
                if flag[j] == 0:
                    x[j] += alpha * (z[j] - x[j])
            flag[block] = side
            x[block] = lo[block] if side == 1 else hi[block]
            continue
        for j in range(n):
            x[j] = z[j]
        worst = ytol
        wj = -1
        wflip = False
        for j in range(n):
            fl = flag[j]
            if fl == 1:
                v = g[j] - t[j]
                f = False
                if kinks and bk[j] > 0.0 and sg[j] > 0 and (t[j] - g[j]) - 2.0 * bk[j] > v:
                    v = (t[j] - g[j]) - 2.0 * bk[j]
                    f = True
            elif fl == 2:
                v = t[j] - g[j]
                f = False
                if kinks and bk[j] > 0.0 and sg[j] < 0 and (g[j] - t[j]) - 2.0 * bk[j] > v:
                    v = (g[j] - t[j]) - 2.0 * bk[j]
                    f = True
            else:
                continue
            if v > worst:
                worst = v
                wj = j
                wflip = f
        if wj < 0:
            return 0, it
        if wflip:
            _to_other_side(wj, g, lo, hi, blo, bhi, bk, sg)
        flag[wj] = 0
    return 1, maxit


@njit(cache=True, fastmath=_FM, _nrt=False, error_model="numpy", **_HELPER)
def _matvec(H, x, t, n):
    for i in range(n):
        t[i] = 0.0
    for j in range(n):
        v = x[j]
        if v != 0.0:
            for i in range(n):
                t[i] += v * H[j, i]


@njit(cache=True, _nrt=False, **_HELPER)
def _kkt_ok(x, t, g, lo, hi, bk, sg, kinks, flag, n, tol):
    for j in range(n):
        if flag[j] == 3:
            continue
        y = t[j] - g[j]
        if x[j] > lo[j] and x[j] < hi[j]:
            if abs(y) > tol:
                return False
        elif x[j] <= lo[j]:
            if y < -tol:
                return False
            if kinks and bk[j] > 0.0 and sg[j] > 0 and y > 2.0 * bk[j] + tol:
                return False
        else:
            if y > tol:
                return False
            if kinks and bk[j] > 0.0 and sg[j] < 0 and y < -2.0 * bk[j] - tol:
                return False
    return True


# ---------------------------------------------------------------- one frame

def _frame(e, out, S, SI, fw, iw, ge):
    """Solve one frame: e (M,) displacements (NaN = missing row) -> out (N + nuisance,) full weights, then
    the nuisance coefficients; ge (n,) the data term of g, (WA)^T W (e - c) over the present rows, when
    the caller formed it (the batch path: one matrix product for a block of frames), else empty (the
    kernel forms it). Returns (status, iterations, objective); status NEED_LSQ asks the caller for the
    lsq path. ``misc[7]`` and ``hl`` say which variables were held at their previous value.

    Compiled twice from this one body (``frame``, ``frame_kinks``) with the global ``KINKS`` a
    compile-time constant (see the end of the module).
    """
    kinks = KINKS
    M = SI[0]
    m = SI[1]
    n = SI[2]
    nf = SI[4]
    nnz = SI[5]
    sparse = SI[6] == 1
    nl = SI[7]
    mu2 = S[0]
    o = _SH
    Aw = S[o:o + m * n].reshape((m, n))
    o += m * n
    H = S[o:o + n * n].reshape((n, n))
    o += n * n
    rw = S[o:o + M]
    o += M
    c = S[o:o + M]
    o += M
    blo = S[o:o + n]
    o += n
    bhi = S[o:o + n]
    o += n
    rest = S[o:o + n]
    o += n
    gsh = S[o:o + n]
    o += n
    bk = S[o:o + n]
    o += n
    fvals = S[o:o + nf]
    o += nf
    vals = S[o:o + nnz]
    o += nnz
    AwT = S[o:o + m * n].reshape((n, m))  # (W A)^T: g's data term as dot products of its rows
    oi = _IH
    rows = SI[oi:oi + m]
    oi += m
    idc = SI[oi:oi + n]
    oi += n
    fixed = SI[oi:oi + nf]
    oi += nf
    colptr = SI[oi:oi + n + 1]
    oi += n + 1
    rowidx = SI[oi:oi + nnz]
    oi += nnz
    rptr = SI[oi:oi + m + 1]  # the nonzeros of Aw by rows: columns rcol[rptr[k]:rptr[k + 1]] of row k
    oi += m + 1
    rcol = SI[oi:oi + nnz]

    x = fw[0:n]
    wprev = fw[n:2 * n]
    g = fw[2 * n:3 * n]
    t = fw[3 * n:4 * n]
    rhs = fw[4 * n:5 * n]
    z = fw[5 * n:6 * n]
    tmp = fw[6 * n:7 * n]
    o = 7 * n
    Fk = fw[o:o + 5 * n * n].reshape((5, n, n))
    o += 5 * n * n
    Hm = fw[o:o + n * n].reshape((n, n))
    o += n * n
    we = fw[o:o + m]
    o += m
    lo = fw[o:o + n]  # effective bounds: (blo, bhi), or one side of 0 for an L1 kink variable
    hi = fw[o + n:o + 2 * n]
    o += 2 * n
    zc = fw[o:o + 7 * n]  # the forward solve's cache, 1 / the factors' diagonals (see _subsolve)

    flag = iw[0:n]
    ib = iw[n:6 * n].reshape((5, n))
    mask = iw[6 * n:6 * n + m]
    misc = iw[6 * n + m:6 * n + m + _MISC]
    oi = 6 * n + m + _MISC
    sg = iw[oi:oi + n]
    hl = iw[oi + n:oi + 2 * n]
    misc[7] = 0

    # (no branches in these loops: the sum then vectorises; an infinite e_i makes ei - ei NaN, a
    # missing one is NaN itself. The counts are float sums: an integer sum of the tests kept both loops
    # scalar, 1.4x slower)
    const = 0.0
    ninf = 0.0
    for i in range(M):
        ei = e[i]
        ok = ei == ei
        ninf += 1.0 if ok & (ei - ei != 0.0) else 0.0
        r = rw[i] * (ei - c[i])
        const += r * r if ok else 0.0
    if ninf != 0.0:
        return BADINPUT, 0, 0.0
    const += S[3]
    nv = 0.0
    for k in range(m):
        ei = e[rows[k]]
        ok = ei == ei
        nv += 1.0 if ok else 0.0
        we[k] = rw[rows[k]] * (ei - c[rows[k]]) if ok else 0.0
    nvalid = int(nv)

    for j in range(nf):
        out[fixed[j]] = fvals[j]
    if n == 0:
        return OPTIMAL, 0, const
    if nvalid == 0:
        # nothing observed: hold the rest values; the warm start and w_prev stay for the next frame
        q = const
        for j in range(n):
            out[idc[j]] = rest[j]
            if j < nl:
                d = rest[j] - wprev[j]
                q += mu2 * d * d
            q += 2.0 * (abs(gsh[j]) + bk[j]) * abs(rest[j])
        return NODATA, 0, q

    if kinks:
        for j in range(n):
            g[j] = gsh[j] - sg[j] * bk[j]
    elif S[4] != 0.0:
        for j in range(n):
            g[j] = gsh[j]
    else:
        for j in range(n):
            g[j] = 0.0
    if mu2 != 0.0:
        for j in range(nl):
            g[j] += mu2 * wprev[j]
    if ge.shape[0] != 0:
        for j in range(n):
            g[j] += ge[j]
    elif sparse:
        for j in range(n):
            s = g[j]
            for p in range(colptr[j], colptr[j + 1]):
                s += vals[p] * we[rowidx[p]]
            g[j] = s
    else:
        # four rows of (W A)^T at a time against we: four sums held in registers (the column-axpy form
        # stored g back every row: 2-3x slower)
        j = 0
        while j + 4 <= n:
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for k in range(m):
                v = we[k]
                s0 += AwT[j, k] * v
                s1 += AwT[j + 1, k] * v
                s2 += AwT[j + 2, k] * v
                s3 += AwT[j + 3, k] * v
            g[j] += s0
            g[j + 1] += s1
            g[j + 2] += s2
            g[j + 3] += s3
            j += 4
        while j < n:
            s0 = 0.0
            for k in range(m):
                s0 += AwT[j, k] * we[k]
            g[j] += s0
            j += 1
    nheld = 0
    if nvalid == m:
        Hs = H
        hkey = 0
    else:
        same = misc[2] == 1
        if same:
            for k in range(m):
                valid = 1 if e[rows[k]] == e[rows[k]] else 0
                if mask[k] != valid:
                    same = False
                    break
        if not same:
            misc[2] = 0
            misc[3] += 1
            for k in range(m):
                mask[k] = 1 if e[rows[k]] == e[rows[k]] else 0
            if 2 * nvalid >= m:
                for i in range(n):
                    for j in range(n):
                        Hm[i, j] = H[i, j]
                # a missing row's outer product touches only its nonzeros' rows; along a row, all n
                # columns (a contiguous, vectorised axpy beats the gather of the nonzeros' columns)
                for k in range(m):
                    if mask[k] == 0:
                        ak = Aw[k]
                        for pa in range(rptr[k], rptr[k + 1]):
                            i = rcol[pa]
                            a = ak[i]
                            hrow = Hm[i]
                            for j in range(n):
                                hrow[j] -= a * ak[j]
            else:
                for i in range(n):
                    for j in range(n):
                        Hm[i, j] = 0.0
                    Hm[i, i] = mu2 if i < nl else 0.0
                for k in range(m):
                    if mask[k] == 1:
                        for pa in range(rptr[k], rptr[k + 1]):
                            i = rcol[pa]
                            a = Aw[k, i]
                            for pb in range(rptr[k], rptr[k + 1]):
                                j = rcol[pb]
                                Hm[i, j] += a * Aw[k, j]
            misc[2] = 1
        Hs = Hm
        hkey = 1 + misc[3]
        # a column no present row sees keeps its previous value (the optimum is flat along it, up to
        # the constant of its L1 term: its sign state follows the held value)
        for i in range(n):
            if not (Hm[i, i] > 1e-10 * H[i, i]):
                flag[i] = 3
                x[i] = wprev[i]
                if bk[i] > 0.0:
                    if sg[i] > 0 and wprev[i] < 0.0:
                        g[i] += 2.0 * bk[i]
                        sg[i] = -1
                        lo[i] = blo[i]
                        hi[i] = 0.0
                    elif sg[i] < 0 and wprev[i] > 0.0:
                        g[i] -= 2.0 * bk[i]
                        sg[i] = 1
                        lo[i] = 0.0
                        hi[i] = bhi[i]
                hl[i] = 1
                nheld += 1
            else:
                hl[i] = 0
        misc[7] = nheld
        if nvalid < n - nheld and mu2 == 0.0:
            _unhold(x, lo, hi, flag, n)
            return NEED_LSQ, 0, 0.0

    gmax = 0.0
    for j in range(n):
        a = abs(g[j])
        if a > gmax:
            gmax = a
    ytol = 1e-11 * (gmax + S[1])
    xtol = 1e-11 * S[2]
    status, iters = _bpp(Hs, g, lo, hi, blo, bhi, bk, sg, kinks, wprev, flag, x, t, rhs, Fk, ib, tmp, misc,
                         n, hkey, xtol, ytol, 3 * n + 10, zc)
    if status == -1:
        _unhold(x, lo, hi, flag, n)
        return NEED_LSQ, iters, 0.0
    ok = False
    if status == 0:
        # BPP stopped on a KKT point: free variables feasible (within xtol), bound multipliers of the
        # right sign, free stationarity by the exact solve of the free block. If clipping the xtol
        # excursions moved x, the KKT conditions are checked again on a fresh H x.
        moved = False
        for j in range(n):
            v = min(max(x[j], lo[j]), hi[j])
            if v != x[j]:
                x[j] = v
                moved = True
        if moved:
            _matvec(Hs, x, t, n)
            ok = _kkt_ok(x, t, g, lo, hi, bk, sg, kinks, flag, n, 10.0 * ytol)
        else:
            for j in range(n):
                if flag[j] == 0:
                    t[j] = g[j]
            ok = True
    if not ok:
        # the guaranteed finish, on a fresh factorisation
        misc[1] = -1
        for j in range(n):
            x[j] = min(max(x[j], lo[j]), hi[j])
        status, it2 = _primal(Hs, g, lo, hi, blo, bhi, bk, sg, kinks, wprev, flag, x, t, z, rhs, Fk, ib, tmp,
                              misc, n, hkey, ytol, 20 * n + 50, zc)
        iters += it2
        if status == -1:
            _unhold(x, lo, hi, flag, n)
            return NEED_LSQ, iters, 0.0
        for j in range(n):
            x[j] = min(max(x[j], lo[j]), hi[j])
        _matvec(Hs, x, t, n)

    # ||W(Ax - e)||^2 + mu^2 ||x - wprev||^2 + beta |x| = const + mu^2 |wprev|^2 + x.Hx - 2 g.x
    # (g holds the L1 term as -beta/2 sign(x): x.g picks up beta |x| / 2)
    q = 0.0
    for j in range(n):
        q += x[j] * (t[j] - 2.0 * g[j])
    if mu2 != 0.0:
        for j in range(nl):
            q += mu2 * wprev[j] * wprev[j]
    obj = const + q
    if obj < 1e-7 * const or obj < 0.0:
        # cancellation: evaluate the residual directly
        obj = const
        for k in range(m):
            obj -= we[k] * we[k]
        if sparse:
            # residual in place of we (not needed after this), one pass over the nonzeros
            for j in range(n):
                v = x[j]
                if v != 0.0:
                    for p in range(colptr[j], colptr[j + 1]):
                        we[rowidx[p]] -= vals[p] * v
            for k in range(m):
                if mask_ok(e, rows, k):
                    obj += we[k] * we[k]
        else:
            for k in range(m):
                if mask_ok(e, rows, k):
                    s = -we[k]
                    for j in range(n):
                        s += Aw[k, j] * x[j]
                    obj += s * s
        for j in range(n):
            if j < nl:
                d = x[j] - wprev[j]
                obj += mu2 * d * d
            obj += 2.0 * (abs(gsh[j]) + bk[j]) * abs(x[j])
        obj = max(obj, 0.0)
    _unhold(x, lo, hi, flag, n)
    for j in range(n):
        out[idc[j]] = x[j]
        wprev[j] = x[j]
    # too many free variables outside the stable block: choose it afresh next frame
    if misc[4] > 6 and misc[4] > misc[0]:
        misc[1] = -1
    return status, iters, obj


@njit(cache=True, _nrt=False, **_HELPER)
def mask_ok(e, rows, k):
    v = e[rows[k]]
    return v == v


@njit(cache=True, _nrt=False, **_HELPER)
def _unhold(x, lo, hi, flag, n):
    for j in range(n):
        if flag[j] == 3:
            flag[j] = 1 if x[j] <= lo[j] else (2 if x[j] >= hi[j] else 0)


def _variant(fn, name, **consts):
    """``fn`` as a new function ``name`` whose globals ``consts`` override the module's. numba freezes a
    global's value at compile time, so a branch on one is folded away as one on a literal argument of an
    inlined helper would be, without the front end's inlining pass (that pass and the typing of the
    inlined copy were ~4 s of each frame kernel's compile). Its own name: numba's on-disk cache is keyed
    by the qualified name."""
    g = dict(fn.__globals__)
    g.update(consts)
    f = types.FunctionType(fn.__code__.replace(co_name=name, co_qualname=name), g, name)
    f.__qualname__ = name
    f.__doc__ = fn.__doc__
    return f


KINKS = False  # (read by _frame; each compiled copy has its own value)
_FRAME_OPTS = dict(cache=True, fastmath=_FM, _nrt=False, error_model="numpy")
#: the frame kernel for problems without an L1 kink variable (S[5] == 0), the live and the batch path
frame = njit(**_FRAME_OPTS)(_variant(_frame, "frame", KINKS=False))
#: the frame kernel for problems with L1 kink variables (a weight with lo < 0 < hi under an L1 prior)
frame_kinks = njit(**_FRAME_OPTS)(_variant(_frame, "frame_kinks", KINKS=True))


def compiled(kernel):
    """The compiled entry point of ``frame`` or ``frame_kinks`` for the arguments ``Solver.solve`` passes
    (1-D C-contiguous arrays: e, out, S, SI, fw, iw, ge; SI and iw int64, the others float64), loaded from
    the cache or compiled on first use. The batch path calls the same specialisation. Called directly it
    skips the dispatcher's typing of seven arguments (~0.13 us a call); the caller guarantees the types."""
    from numba import types as nt

    f1, i1 = nt.float64[::1], nt.int64[::1]
    return kernel.compile((f1, f1, f1, i1, f1, i1, f1))


#: frames per block of the batch path's matrix product
BLOCK = 64


@njit(cache=True, fastmath=_FM, inline="always", error_model="numpy")
def _take_chunk(E, W, status, obj, iters, nh, held, S, SI, fw, iw, t0, t1, kinks):
    """Frames t0..t1 in sequence on the state (fw, iw): the data term of g for ``BLOCK`` frames at a
    time by one matrix product (the present rows' W (e - c), missing ones 0, times W A), then the
    pivoting frame by frame."""
    M = SI[0]
    m = SI[1]
    n = SI[2]
    om = 6 * n + m
    oh = om + _MISC + n
    Aw = S[_SH:_SH + m * n].reshape((m, n))
    rw = S[_SH + m * n + n * n:_SH + m * n + n * n + M]
    c = S[_SH + m * n + n * n + M:_SH + m * n + n * n + 2 * M]
    rows = SI[_IH:_IH + m]
    Ew = np.empty((BLOCK, m))
    G = np.empty((BLOCK, n))
    for b0 in range(t0, t1, BLOCK):
        nb = min(t1, b0 + BLOCK) - b0
        for f in range(nb):
            e = E[b0 + f]
            for k in range(m):
                r = rows[k]
                v = e[r]
                Ew[f, k] = rw[r] * (v - c[r]) if v == v else 0.0
        if n > 0 and m > 0:
            np.dot(Ew[:nb], Aw, G[:nb])
        for i in range(nb):
            f = b0 + i
            if kinks:
                st, it, ob = frame_kinks(E[f], W[f], S, SI, fw, iw, G[i])
            else:
                st, it, ob = frame(E[f], W[f], S, SI, fw, iw, G[i])
            status[f] = st
            iters[f] = it
            obj[f] = ob
            k = iw[om + 7]
            nh[f] = k
            if k > 0:
                for j in range(n):
                    held[f, j] = iw[oh + j]


@njit(cache=True, nogil=True)
def take(E, W, status, obj, iters, nh, held, S, SI, fw, iw, t0, t1):
    """Solve frames t0..t1 of E in sequence from the state (fw, iw) (updated in place), writing rows
    t0..t1 of the outputs; without the GIL, so that threads run chunks of a take side by side. For
    problems without an L1 kink variable; ``take_kinks`` for the others (each compiles only its own
    frame kernel).

    g's data term is formed ``BLOCK`` frames at a time by one matrix product (``_take_chunk``).
    A frame that holds variables (no present row sees them) records them in nh[f], held[f]: their
    values are those of the chunk's own history, which ``fill_held`` then replaces by the take's.
    """
    _take_chunk(E, W, status, obj, iters, nh, held, S, SI, fw, iw, t0, t1, False)


@njit(cache=True, nogil=True)
def take_kinks(E, W, status, obj, iters, nh, held, S, SI, fw, iw, t0, t1):
    """``take`` for problems with L1 kink variables."""
    _take_chunk(E, W, status, obj, iters, nh, held, S, SI, fw, iw, t0, t1, True)


@njit(cache=True)
def fill_held(W, obj, status, nh, held, idc, beta, start, t0, last):
    """Give held variables the value they have in sequence: that of the last frame before with data
    (``last``; -1: ``start``, the state before the take), and the objective its L1 constant
    (beta (n,)). Walks frames t0.. and stops at the first frame that needs the lsq path, returning
    (that frame or T, last)."""
    T = W.shape[0]
    n = len(idc)
    for f in range(t0, T):
        st = status[f]
        if st < 0:
            return f, last
        if st == NODATA:
            continue
        if nh[f] > 0:
            for j in range(n):
                if held[f, j] != 0:
                    v = start[j] if last < 0 else W[last, idc[j]]
                    obj[f] += beta[j] * (abs(v) - abs(W[f, idc[j]]))
                    W[f, idc[j]] = v
        last = f
    return T, last
