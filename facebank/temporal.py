"""Whole-take solve: all frames at once, with smoothness terms and exact bounds.

Where the per-frame solver treats frames independently (and a post-filter smooths afterwards, adding
lag), this solves

    minimize  sum_t ||W_t (A w_t + R nu_t - e_t)||^2 + sum_t sum_i beta_i |w_ti|
              + mu1^2 sum_t ||d_t - d_{t-1}||^2 + mu2^2 sum_t ||d_{t+1} - 2 d_t + d_{t-1}||^2
              + sum_(t,i posed) kappa_ti (w_ti - p_ti)^2
    subject to lo <= w_t <= hi  for every frame t,  nu_t free

with d_t = w_t (or d_t = w_t - a_t, the change from an ``anchor`` curve a: an edit smooths what it
adds, not the motion underneath) and soft targets p (an animator's posed weights, ``targets``)

exactly: the per-frame solve's terms (the L1 prior, the free rigid-motion columns R of the bound points,
``solve.rigid_columns``) with difference penalties on the weights across frames. The Hessian is
block-banded in time (block size N + 6, two blocks either side). A primal-dual active-set method
(Hintermueller, Ito & Kunisch 2003) fixes the variables it finds at a bound and solves the rest with a
banded Cholesky factorisation; it stops when the active set repeats, which is the KKT point. The L1 term
is linear on a weight whose box lies on one side of 0; a weight with lo < 0 < hi carries a sign state
per frame (its box [0, hi] or [lo, 0], its linear term +-beta/2), flipped where it sits at 0 with a
gradient outside [-beta/2, beta/2] and solved again, until none is: each flip lowers the convex
objective, so this ends at its optimum. Missing markers (NaN in e_t) drop their rows for that frame.
Float64 throughout.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg as sla

from .errors import FacebankError

__all__ = ["TemporalResult", "solve_temporal", "temporal_solve", "solve_temporal_binding",
           "temporal_objective", "difference_bands", "stacked_system"]

# keeps H positive definite where A is rank-deficient or a shape is unseen for a stretch of frames;
# relative to the mean diagonal, it moves the optimum's objective by far less than 1e-9 relative
_RIDGE = 1e-11


@dataclass(frozen=True, eq=False)
class TemporalResult:
    """Result of a whole-take solve.

    Attributes
    ----------
    weights : ndarray of shape (T, N), float64
    objective : float
        Value of the objective above at ``weights``.
    status : int
        0 converged (the active set repeated: a KKT point); 2 converged after the monotone
        projected-Newton fallback (the active-set iteration cycled); 1 iteration limit hit (the best
        iterate is returned).
    message : str
    iterations : int
        Active-set iterations of the coupled solve.
    unidentifiable : ndarray of shape (N,), bool
        Shapes no marker sees in any frame: held at their rest value.
    rigid : ndarray of shape (T, 6) (2D: (T, 4)) or None
        The rigid nuisance nu_t (``solve.rigid_columns`` units) when the solve had rigid columns.
    """

    weights: np.ndarray
    objective: float
    status: int
    message: str
    iterations: int
    unidentifiable: np.ndarray
    rigid: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return self.status in (0, 2)


def difference_bands(t: int, first: float, second: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bands of S = mu1^2 D1^T D1 + mu2^2 D2^T D2 (T x T): diagonal s0 (T,), s1 (T,) for (t, t+1),
    s2 (T,) for (t, t+2) (the last entries unused)."""
    s0, s1, s2 = np.zeros(t), np.zeros(t), np.zeros(t)
    if first and t >= 2:
        m = first ** 2
        s0[:-1] += m
        s0[1:] += m
        s1[:-1] -= m
    if second and t >= 3:
        m = second ** 2
        c = np.array([1.0, -2.0, 1.0])
        rows = np.arange(t - 2)
        for a in range(3):
            np.add.at(s0, rows + a, m * c[a] ** 2)
        for a in range(2):
            np.add.at(s1, rows + a, m * c[a] * c[a + 1])
        s2[:-2] += m * c[0] * c[2]
    return s0, s1, s2


@numba.njit(cache=True)
def _build_band(Gt, s0, s1, s2, mask, free, ridge):  # pragma: no cover - compiled
    """Upper banded storage of H restricted to the free variables (time-major order); the difference
    bands act on the variables with ``mask`` 1 (the weights, not the rigid nuisance)."""
    T, N = free.shape
    idx = np.full((T, N), -1, np.int64)
    n = 0
    last = np.full(T, -1, np.int64)
    for t in range(T):
        for i in range(N):
            if free[t, i]:
                idx[t, i] = n
                last[t] = n
                n += 1
    u = 0
    for t in range(T):
        for i in range(N):
            r = idx[t, i]
            if r < 0:
                continue
            if last[t] - r > u:
                u = last[t] - r
            if mask[i] == 0.0:
                continue
            if t + 1 < T and s1[t] != 0.0 and idx[t + 1, i] >= 0 and idx[t + 1, i] - r > u:
                u = idx[t + 1, i] - r
            if t + 2 < T and s2[t] != 0.0 and idx[t + 2, i] >= 0 and idx[t + 2, i] - r > u:
                u = idx[t + 2, i] - r
    ab = np.zeros((u + 1, n))
    for t in range(T):
        for i in range(N):
            r = idx[t, i]
            if r < 0:
                continue
            for j in range(i, N):
                c = idx[t, j]
                if c < 0:
                    continue
                v = Gt[t, i, j]
                if j == i:
                    v += s0[t] * mask[i] + ridge
                ab[u + r - c, c] = v
            if mask[i] == 0.0:
                continue
            if t + 1 < T and idx[t + 1, i] >= 0 and s1[t] != 0.0:
                c = idx[t + 1, i]
                ab[u + r - c, c] = s1[t]
            if t + 2 < T and idx[t + 2, i] >= 0 and s2[t] != 0.0:
                c = idx[t + 2, i]
                ab[u + r - c, c] = s2[t]
    return ab, idx, n, u


class _Problem:
    """The quadratic 1/2 x^T H x - b^T x (+ const) of the objective, x of shape (T, N)."""

    def __init__(self, A, E, row_weights, first, second, rest, mask=None, kappa=None, targets=None,
                 anchor=None):
        T, M = E.shape
        N = A.shape[1]
        valid = np.isfinite(E)
        w2 = np.where(valid, (row_weights ** 2)[None, :], 0.0)
        e0 = np.where(valid, E, 0.0)
        # frames sharing a pattern of missing rows share A^T W^2 A
        patterns, inverse = np.unique(valid, axis=0, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        Gp = np.empty((len(patterns), N, N))
        for p, pat in enumerate(patterns):
            Aw = A * np.sqrt(np.where(pat, row_weights ** 2, 0.0))[:, None]
            Gp[p] = Aw.T @ Aw
        self.Gt = np.ascontiguousarray(Gp[inverse])
        self.b = (e0 * w2) @ A  # (T, N)
        self.const = float((w2 * e0 ** 2).sum())
        self.s0, self.s1, self.s2 = difference_bands(T, first, second)
        diag = np.einsum("tii->ti", self.Gt)
        scale = float(diag.mean()) if diag.size and diag.mean() > 0 else 1.0
        self.ridge = _RIDGE * scale
        self.unseen = ~(diag > 0).any(axis=0)  # (N,) never observed
        self.rest = rest
        self.b = self.b + self.ridge * rest[None, :]
        self.scale = scale
        self.T, self.N = T, N
        self.mask = np.ones(N) if mask is None else np.asarray(mask, dtype=np.float64)
        if kappa is not None:  # soft targets: kappa on the diagonal, kappa p in b
            n = kappa.shape[1]
            idx = np.arange(n)
            self.Gt[:, idx, idx] += kappa
            self.b[:, :n] += kappa * targets
            self.const += float((kappa * targets ** 2).sum())
        if anchor is not None:  # the differences act on w - a: S a joins b
            a = np.zeros((T, N))
            a[:, : anchor.shape[1]] = anchor
            self.b = self.b + self._smooth(a)

    def _smooth(self, x):
        """S x, the difference terms' Hessian (on the masked variables)."""
        xm = x * self.mask
        y = self.s0[:, None] * xm
        y[:-1] += self.s1[:-1, None] * xm[1:]
        y[1:] += self.s1[:-1, None] * xm[:-1]
        if self.T >= 3:
            y[:-2] += self.s2[:-2, None] * xm[2:]
            y[2:] += self.s2[:-2, None] * xm[:-2]
        return y

    def hess(self, x, coupled=True):
        y = np.einsum("tij,tj->ti", self.Gt, x) + self.ridge * x
        if coupled:
            y += self._smooth(x)
        return y

    def solve_free(self, free, x, coupled=True):
        """x with its free entries replaced by the minimiser over them (the others held)."""
        xf = np.where(free, 0.0, x)
        rhs = (self.b - self.hess(xf, coupled))[free]
        if rhs.size == 0:
            return xf
        z = np.zeros(self.T)
        s0, s1, s2 = (self.s0, self.s1, self.s2) if coupled else (z, z, z)
        ab, idx, n, u = _build_band(self.Gt, s0, s1, s2, self.mask, free, self.ridge)
        cb = sla.cholesky_banded(ab, lower=False, check_finite=False)
        sol = sla.cho_solve_banded((cb, False), rhs, check_finite=False)
        out = xf.copy()
        out[free] = sol  # idx is time-major, the same order as boolean indexing
        return out


def _pdas(prob: _Problem, x, lo, hi, fixed, coupled, max_iter):
    """Primal-dual active set on the box; returns (x, iterations, converged)."""
    c = prob.scale
    # a hair of tolerance so round-off on a degenerate bound (x at the bound, gradient ~0) cannot
    # flip a variable back and forth
    tol = 1e-12 * (float(np.abs(prob.b).max(initial=0.0)) + c)
    prev = None
    seen: set[bytes] = set()
    for it in range(1, max_iter + 1):
        g = prob.hess(x, coupled) - prob.b
        at_lo = (g - c * (x - lo) > tol) & ~fixed
        at_hi = (-g - c * (hi - x) > tol) & ~fixed & ~at_lo
        key = np.packbits(np.concatenate([at_lo.ravel(), at_hi.ravel()])).tobytes()
        if prev is not None and key == prev:
            return x, it - 1, True
        if key in seen:  # cycling
            return x, it, False
        seen.add(key)
        prev = key
        xb = np.where(at_lo, lo, np.where(at_hi, hi, x))
        xb = np.where(fixed, prob.rest[None, :], xb)
        free = ~(at_lo | at_hi | fixed)
        x = prob.solve_free(free, xb, coupled)
    return x, max_iter, False


def _objective_q(prob: _Problem, x, coupled):
    return 0.5 * float((x * prob.hess(x, coupled)).sum()) - float((prob.b * x).sum())


def _projected_newton(prob: _Problem, x, lo, hi, fixed, coupled, max_iter):
    """Bertsekas' projected Newton with an Armijo search along the projection arc: monotone, so it
    cannot cycle; used when the active-set iteration cycles. Returns (x, iterations)."""
    x = np.where(fixed, prob.rest[None, :], np.clip(x, lo, hi))
    dH = np.einsum("tii->ti", prob.Gt) + prob.ridge + (prob.s0[:, None] * prob.mask if coupled else 0.0)
    f = _objective_q(prob, x, coupled)
    for it in range(1, max_iter + 1):
        g = prob.hess(x, coupled) - prob.b
        g[fixed] = 0.0
        pg = x - np.clip(x - g / dH, lo, hi)
        wnorm = float(np.abs(pg).max())
        if wnorm <= 1e-13 * (1.0 + float(np.abs(x).max())):
            return x, it
        eps = min(1e-3, wnorm)
        bound = ((x <= lo + eps) & (g > 0)) | ((x >= hi - eps) & (g < 0))
        free = ~(bound | fixed)
        d = np.where(bound, -g / dH, 0.0)
        if free.any():
            # Newton on the free set: H_FF d_F = -g_F (solve_free with b := -g, x := 0)
            b_saved = prob.b
            prob.b = np.where(free, -g, 0.0)
            try:
                d_f = prob.solve_free(free, np.zeros_like(x), coupled)
            finally:
                prob.b = b_saved
            d = np.where(free, d_f, d)
        alpha = 1.0
        for _ in range(40):
            xn = np.where(fixed, x, np.clip(x + alpha * d, lo, hi))
            fn = _objective_q(prob, xn, coupled)
            dec = alpha * float((-g[free] * d[free]).sum()) + float((g[bound] * (x[bound] - xn[bound])).sum())
            if f - fn >= 1e-4 * dec:
                break
            alpha *= 0.5
        x, f = xn, fn
    return x, max_iter


def _solve_box(prob: _Problem, x, lo, hi, fixed, coupled, max_iter):
    """Active set first (fast, exact); projected Newton then active set again if it cycles.

    Returns (x, iterations, status) with status 0 (active set), 2 (after projected Newton), 1 (failed).
    """
    x1, it1, ok = _pdas(prob, x, lo, hi, fixed, coupled, max_iter)
    if ok:
        return x1, it1, 0
    x2, it2 = _projected_newton(prob, x, lo, hi, fixed, coupled, min(max_iter, 50))
    x3, it3, ok = _pdas(prob, x2, lo, hi, fixed, coupled, max_iter)
    return (x3, it1 + it2 + it3, 2) if ok else (x2, it1 + it2 + it3, 1)


def _per_frame(A, E, w, lo, hi, rest, fixed, l1, points):
    """The per-frame optimum (the start of the coupled solve), weights then any rigid nuisance: the
    prepared per-frame solver, with the same terms (microseconds a frame)."""
    from .solve import Solver

    n = A.shape[1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unidentifiable shapes are reported by TemporalResult
        res = Solver(A, row_weights=w, lo=lo[:n], hi=hi[:n], rest=rest[:n], l1=l1, rigid=points is not None,
                     points=points).solve_take(E)
    x = np.asarray(res.weights, dtype=np.float64)
    if points is not None:
        x = np.hstack([x, np.asarray(res.rigid, dtype=np.float64)])
    return np.where(fixed, rest[None, :], x), (0 if res.success else 1)


def temporal_objective(A, E, weights, *, row_weights=None, first=0.0, second=0.0, l1=0.0,
                       rigid_points=None, rigid=None, targets=None, target_weight=1.0, anchor=None) -> float:
    """The objective of ``temporal_solve`` at ``weights`` (T, N) (and the rigid nuisance ``rigid``
    (T, 6) with ``rigid_points``, the soft ``targets`` and the ``anchor`` of its differences); NaN rows
    of E are left out."""
    A = np.asarray(A, dtype=np.float64)
    E = np.asarray(E, dtype=np.float64)
    w = np.ones(A.shape[0]) if row_weights is None else np.asarray(row_weights, dtype=np.float64)
    fit = weights @ A.T
    if rigid_points is not None and rigid is not None:
        fit = fit + np.asarray(rigid) @ _rigid_columns(rigid_points, A.shape[0]).T
    r = (fit - E) * w[None]
    val = float(np.nansum(r ** 2))
    d = weights if anchor is None else weights - np.asarray(anchor, dtype=np.float64)
    if first:
        val += first ** 2 * float((np.diff(d, axis=0) ** 2).sum())
    if second and len(weights) >= 3:
        val += second ** 2 * float((np.diff(d, n=2, axis=0) ** 2).sum())
    if targets is not None:
        p = np.asarray(targets, dtype=np.float64)
        k = np.where(np.isfinite(p), np.broadcast_to(np.asarray(target_weight, dtype=np.float64), p.shape), 0.0)
        val += float((k * (weights - np.nan_to_num(p)) ** 2).sum())
    beta = np.broadcast_to(np.asarray(l1, dtype=np.float64), (A.shape[1],))
    return val + float((np.abs(weights) * beta[None, :]).sum())


def _rigid_columns(points, m: int) -> np.ndarray:
    from .solve import rigid_columns

    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or len(P) == 0 or m % len(P) or m // len(P) not in (2, 3) or P.shape[1] < m // len(P):
        raise FacebankError(f"solve_temporal: rigid_points must have shape (K, 3) with K * D = {m} rows of A, "
                            f"got {P.shape}")
    return rigid_columns(P, m // len(P))


def _bounds(v, n, label):
    arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)).copy() if np.ndim(v) == 0 or np.shape(v) == (n,) \
        else None
    if arr is None:
        raise FacebankError(f"solve_temporal: {label} must be a number or have shape ({n},), got {np.shape(v)}")
    return arr


def temporal_solve(A, E, *, row_weights=None, lo=0.0, hi=1.0, rest=None, first: float = 0.0,
                   second: float = 0.0, x0=None, max_iter: int = 200, l1=0.0,
                   rigid_points=None, targets=None, target_weight=1.0, anchor=None) -> TemporalResult:
    """Solve a whole take at once (see the module docstring for the objective).

    Parameters
    ----------
    A : ndarray of shape (M, N)
        Deltas at the bound points, M = K * D rows, marker-major.
    E : ndarray of shape (T, M)
        Marker displacements per frame; NaN drops that row in that frame.
    row_weights : ndarray of shape (M,), optional
        W (multiplies residual rows; default 1).
    lo, hi : float or ndarray of shape (N,)
    rest : float or ndarray of shape (N,), optional
        Value held by shapes that no marker sees (default lo clipped to 0..hi, i.e. 0 for [0, 1]).
    first, second : float
        mu1, mu2 of the first- and second-difference terms (0 turns a term off).
    x0 : ndarray of shape (T, N), optional
        A starting point for the weights (e.g. the per-frame solution); default: the per-frame optimum.
    max_iter : int
        Active-set iterations per stage.
    l1 : float or ndarray of shape (N,)
        beta of the L1 prior, (model units)^2, per shape or one for all.
    rigid_points : ndarray of shape (K, 3), optional
        Bound points of the markers: free rigid-motion columns (``solve.rigid_columns``) per frame.
    targets : ndarray of shape (T, N), optional
        Soft targets p_ti (NaN: none), e.g. the weights an animator posed on some frames.
    target_weight : float or ndarray of shape (T, N)
        kappa_ti >= 0 of each target, in the data term's units ((model units)^2 per unit weight^2).
    anchor : ndarray of shape (T, N), optional
        a_t: the difference terms act on w_t - a_t (an edit of a solved take, a = that solve: the change
        is smooth, the motion underneath is kept).

    Returns
    -------
    TemporalResult
    """
    # LAPACK's banded Cholesky makes many small BLAS-2 calls: multi-threaded BLAS makes it 50-100x
    # slower on a busy machine, so the whole solve runs single-threaded
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _temporal_solve(A, E, row_weights=row_weights, lo=lo, hi=hi, rest=rest, first=first,
                               second=second, x0=x0, max_iter=max_iter, l1=l1, rigid_points=rigid_points,
                               targets=targets, target_weight=target_weight, anchor=anchor)


def _temporal_solve(A, E, *, row_weights, lo, hi, rest, first, second, x0, max_iter, l1,
                    rigid_points, targets=None, target_weight=1.0, anchor=None) -> TemporalResult:
    A = np.asarray(A, dtype=np.float64)
    E = np.asarray(E, dtype=np.float64)
    if A.ndim != 2:
        raise FacebankError(f"solve_temporal: A must have shape (M, N), got {A.shape}")
    m, n = A.shape
    if E.ndim != 2 or E.shape[1] != m:
        raise FacebankError(f"solve_temporal: E must have shape (T, {m}), got {E.shape}")
    if E.shape[0] == 0:
        raise FacebankError("solve_temporal: the take has no frames")
    if not np.isfinite(A).all():
        raise FacebankError("solve_temporal: A has non-finite entries")
    if np.isinf(E).any():
        raise FacebankError("solve_temporal: E has infinite entries (use NaN for missing markers)")
    w = np.ones(m) if row_weights is None else np.asarray(row_weights, dtype=np.float64)
    if w.shape != (m,) or not np.isfinite(w).all() or (w < 0).any():
        raise FacebankError(f"solve_temporal: row_weights must be {m} finite numbers >= 0")
    lo = _bounds(lo, n, "lo")
    hi = _bounds(hi, n, "hi")
    if (lo > hi).any():
        raise FacebankError(f"solve_temporal: lo > hi for shape {int(np.argmax(lo > hi))}")
    rest = np.clip(np.zeros(n) if rest is None else _bounds(rest, n, "rest"), lo, hi)
    for label, v in (("first", first), ("second", second)):
        if not (np.isfinite(v) and v >= 0):
            raise FacebankError(f"solve_temporal: {label} must be a number >= 0, got {v}")
    beta = _bounds(l1, n, "l1")
    if not (np.isfinite(beta).all() and (beta >= 0).all()):
        raise FacebankError("solve_temporal: l1 must be finite numbers >= 0")
    points = None
    Afull = A
    if rigid_points is not None:
        R = _rigid_columns(rigid_points, m)
        points = np.asarray(rigid_points, dtype=np.float64)
        Afull = np.hstack([A, R])
    nr = Afull.shape[1] - n
    inf = np.full(nr, np.inf)
    lo_f, hi_f = np.r_[lo, -inf], np.r_[hi, inf]

    T = E.shape[0]
    kappa = p = a = None
    if targets is not None:
        p = np.asarray(targets, dtype=np.float64)
        if p.shape != (T, n) or np.isinf(p).any():
            raise FacebankError(f"solve_temporal: targets must have shape ({T}, {n}), finite or NaN, got {p.shape}")
        k = np.broadcast_to(np.asarray(target_weight, dtype=np.float64), p.shape) if np.ndim(target_weight) in (0, 2) \
            else None
        if k is None or k.shape != p.shape or not (np.isfinite(k).all() and (k >= 0).all()):
            raise FacebankError(f"solve_temporal: target_weight must be a number >= 0 or have shape ({T}, {n})")
        kappa = np.where(np.isfinite(p), k, 0.0)
        p = np.nan_to_num(p)
    if anchor is not None:
        a = np.asarray(anchor, dtype=np.float64)
        if a.shape != (T, n) or not np.isfinite(a).all():
            raise FacebankError(f"solve_temporal: anchor must have shape ({T}, {n}), finite, got {a.shape}")
    prob = _Problem(Afull, E, w, float(first), float(second), np.r_[rest, np.zeros(nr)],
                    mask=np.r_[np.ones(n), np.zeros(nr)], kappa=kappa, targets=p, anchor=a)
    fixed = np.broadcast_to(prob.unseen[None, :] | (lo_f == hi_f)[None, :], (T, n + nr)).copy()
    rest_full = np.where(lo_f == hi_f, lo_f, prob.rest)
    prob.rest = rest_full
    coupled = bool(first or second)
    st0 = None
    if x0 is None:
        start, st0 = _per_frame(A, E, w, lo_f, hi_f, rest_full, fixed, beta, points)
    else:
        start = np.asarray(x0, dtype=np.float64)
        if start.shape != (T, n):
            raise FacebankError(f"solve_temporal: x0 must have shape ({T}, {n}), got {start.shape}")
        start = np.c_[np.clip(np.nan_to_num(start), lo, hi), np.zeros((T, nr))]
    start = np.where(fixed, rest_full[None, :], start)
    if kappa is not None:
        st0 = None  # the per-frame start ignores the targets: solve with them
    if coupled or st0 is None:
        x, iters, status = _solve_l1(prob, start, lo_f, hi_f, fixed, coupled, max_iter, np.r_[beta, np.zeros(nr)])
    else:
        x, iters, status = start, 0, st0
    message = {0: "converged: the active set repeated (KKT point)",
               2: "converged: projected Newton, then the active set repeated (KKT point)",
               1: "iteration limit reached; best iterate returned"}[status]
    x = np.clip(x, lo_f, hi_f)
    weights, nu = x[:, :n], (x[:, n:] if nr else None)
    return TemporalResult(weights=weights, objective=temporal_objective(
                              A, E, weights, row_weights=w, first=first, second=second, l1=beta,
                              rigid_points=points, rigid=nu, targets=targets, target_weight=target_weight,
                              anchor=anchor),
                          status=status, message=message, iterations=iters, unidentifiable=prob.unseen[:n].copy(),
                          rigid=nu)


def _solve_l1(prob: _Problem, x, lo, hi, fixed, coupled, max_iter, beta):
    """``_solve_box`` with the L1 term: a linear term on one-signed boxes, sign states (box [0, hi] or
    [lo, 0]) for a weight with lo < 0 < hi, flipped where the weight rests at 0 with a gradient outside
    [-beta/2, beta/2] (the half objective's subgradient), until no flip is due."""
    if not beta.any():
        return _solve_box(prob, x, lo, hi, fixed, coupled, max_iter)
    kink = (beta > 0) & (lo < 0) & (hi > 0)
    sign = np.where(kink[None, :], np.where(x >= 0, 1.0, -1.0), np.where(lo >= 0, 1.0, -1.0)[None, :])
    sign = np.where(beta[None, :] > 0, sign, 0.0)
    b0 = prob.b
    iters, status = 0, 0
    try:
        for _ in range(100):
            prob.b = b0 - 0.5 * beta[None, :] * sign
            elo = np.where(kink & (sign > 0), 0.0, lo)
            ehi = np.where(kink & (sign < 0), 0.0, hi)
            x, it, st = _solve_box(prob, np.clip(x, elo, ehi), elo, ehi, fixed, coupled, max_iter)
            iters, status = iters + it, (1 if 1 in (status, st) else max(status, st))
            if not kink.any():
                break
            g0 = prob.hess(x, coupled) - b0  # gradient of the smooth half objective
            tol = 1e-9 * (float(np.abs(b0).max(initial=0.0)) + prob.scale)
            at0 = kink[None, :] & (np.abs(x) <= 1e-15) & ~fixed
            up = at0 & (sign < 0) & (g0 < -0.5 * beta[None, :] - tol)
            down = at0 & (sign > 0) & (g0 > 0.5 * beta[None, :] + tol)
            if not (up.any() or down.any()):
                break
            sign = np.where(up, 1.0, np.where(down, -1.0, sign))
        else:
            status = 1
    finally:
        prob.b = b0
    return x, iters, status


def stacked_system(A, E, row_weights, first, second):
    """The objective as one sparse least-squares system (C, d): ||C x - d||^2 with x = w.ravel().

    Rows: W_t A for each frame (NaN rows dropped), mu1 (w_t - w_{t-1}), mu2 second differences.
    """
    import scipy.sparse as sp

    T, m = E.shape
    n = A.shape[1]
    blocks, rhs = [], []
    WA = A * row_weights[:, None]
    data_rows = []
    for t in range(T):
        ok = np.isfinite(E[t])
        data_rows.append(sp.csr_matrix(WA[ok]))
        rhs.append(E[t, ok] * row_weights[ok])
    blocks.append(sp.block_diag(data_rows, format="csr") if T > 1 else data_rows[0])
    eye = sp.identity(n, format="csr")
    if first and T >= 2:
        D1 = sp.diags([-np.ones(T - 1), np.ones(T - 1)], [0, 1], shape=(T - 1, T))
        blocks.append(first * sp.kron(D1, eye, format="csr"))
        rhs.append(np.zeros((T - 1) * n))
    if second and T >= 3:
        D2 = sp.diags([np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T))
        blocks.append(second * sp.kron(D2, eye, format="csr"))
        rhs.append(np.zeros((T - 2) * n))
    return sp.vstack(blocks, format="csr"), np.concatenate(rhs)


def solve_temporal(A, E, *, row_weights=None, lo=0.0, hi=1.0, first: float = 0.0, second: float = 0.0,
                   rest=None, x0=None) -> np.ndarray:
    """Weights (T, N) of the whole-take solve; see ``temporal_solve`` (which also gives the status).

    A warning is issued when the solve did not converge.
    """
    res = temporal_solve(A, E, row_weights=row_weights, lo=lo, hi=hi, rest=rest, first=first,
                         second=second, x0=x0)
    if not res.success:
        warnings.warn(f"solve_temporal: {res.message}", RuntimeWarning, stacklevel=2)
    return res.weights


def solve_temporal_binding(bank, binding, E, *, first: float = 0.0, second: float = 0.0, dims: int = 3,
                           x0=None) -> TemporalResult:
    """``temporal_solve`` with A, W, bounds and rest values taken from a bank and a binding.

    E : ndarray of shape (T, K * dims) (or (T, K, dims)), the marker displacements (gains applied).
    """
    A = binding.design(bank, dims)
    E = np.asarray(E, dtype=np.float64).reshape(np.shape(E)[0], -1)
    return temporal_solve(A, E, row_weights=binding.row_weights(dims), lo=bank.lo, hi=bank.hi,
                          rest=bank.rest, first=first, second=second, x0=x0)
