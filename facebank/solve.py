"""The solve: expression weights from marker displacements, one frame or a whole take.

Per frame::

    minimize  ||W (A w - e)||^2 + mu^2 ||w - w_prev||^2   subject to  lo <= w <= hi

A (M, N) holds the bank's deltas at the bound points (M = K*D rows, marker-major: x, y[, z] of marker 0,
then marker 1 ...), e (M,) the markers' displacements from the take's neutral frame (a delta, model
units), W = diag(row_weights) the marker importances. Everything is solved in float64.

Two paths, chosen once per ``Solver`` (``Solver.path``) and reported on every result:

* ``"normal"``: the normal equations H = (WA)^T (WA) + mu^2 I are built once; each frame costs one pass
  over A for g = (WA)^T W e and a warm-started block-principal-pivoting active set on H (``_bvls``).
  Used when the system is over-determined and cond(H) <= ``COND_LIMIT`` (1e10): with cond(H) = k the
  normal equations lose about log10(k) digits, so 1e10 keeps ~6 of float64's 16.
* ``"lsq"``: bounded least squares on the original system W A (BVLS with QR/lstsq of the free columns,
  via ``scipy.optimize.lsq_linear``), numerically stable at any conditioning, far slower (milliseconds).
  Used when N exceeds the usable rows or cond(H) > ``COND_LIMIT``. A normal-path frame whose missing
  rows leave too few rows or a singular system falls back to it for that frame (``result.path``).

Columns the markers cannot see (W-weighted norm <= 1e-12 of the largest) are *unidentifiable*: held at
their rest value, listed in ``Solver.unidentifiable`` and warned about once. Rows of zeros are removed.
In a frame whose gaps hide every marker that sees an expression, that expression keeps its previous
weight (the objective is flat along it). A frame with no usable row at all returns the rest values
(status 2). Warm start and w_prev are the previous *solved* frame's weights.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from typing import Literal, Sequence, get_args

import numpy as np

from . import _bvls
from .errors import FacebankError

__all__ = ["Method", "SolveResult", "TakeSolveResult", "Solver", "solve_bounded", "COND_LIMIT"]

Method = Literal["auto", "normal", "lsq"]
_METHODS = get_args(Method)

#: cond(H) above which ``method="auto"`` solves on the original system instead of the normal equations.
COND_LIMIT = 1e10
#: a column whose W-weighted norm is at most this fraction of the largest is unidentifiable.
ZERO_COLUMN = 1e-12

MESSAGES = {
    0: "optimum found (KKT conditions hold)",
    1: "iteration limit reached; the best feasible point found is returned",
    2: "no usable data in this frame; rest values returned",
}


@dataclass(frozen=True)
class SolveResult:
    """The solve of one frame.

    Attributes
    ----------
    weights : ndarray of shape (N,), float64
        Expression weights w, within [lo, hi]; unidentifiable expressions at their rest value.
    status : int
        0 optimum found; 1 iteration limit (best feasible point returned); 2 no usable data (rest values).
    message : str
        ``MESSAGES[status]``.
    path : str
        ``"normal"``, ``"lsq"`` or ``"rest"`` (status 2): which path produced the weights.
    iterations : int
        Active-set iterations.
    objective : float
        ||W (A w - e)||^2 (+ mu^2 ||w - w_prev||^2) at ``weights``, over the rows present in this frame.
    unidentifiable : tuple of int
        Expression indices held at rest because no marker sees them.
    """

    weights: np.ndarray
    status: int
    message: str
    path: str
    iterations: int
    objective: float
    unidentifiable: tuple[int, ...]

    @property
    def success(self) -> bool:
        return self.status == 0


@dataclass(frozen=True)
class TakeSolveResult:
    """The solve of a whole take of T frames.

    Attributes
    ----------
    weights : ndarray of shape (T, N), float64
    status : ndarray of shape (T,), int8
        Per-frame status, as ``SolveResult.status``.
    objective : ndarray of shape (T,), float64
    iterations : ndarray of shape (T,), int64
    path : str
        The solver's path; ``message`` counts frames that fell back to the lsq path.
    unidentifiable : tuple of int
    message : str
        A summary: frames per status and frames solved on the lsq path.
    """

    weights: np.ndarray
    status: np.ndarray
    objective: np.ndarray
    iterations: np.ndarray
    path: str
    unidentifiable: tuple[int, ...]
    message: str

    @property
    def success(self) -> bool:
        return bool(np.all(self.status == 0))


def _result(weights, status, path, iterations, objective, unid) -> SolveResult:
    # frozen-dataclass __init__ costs ~2 us through object.__setattr__; this is the per-frame hot path
    r = object.__new__(SolveResult)
    r.__dict__.update(weights=weights, status=status, message=MESSAGES[status], path=path,
                      iterations=iterations, objective=objective, unidentifiable=unid)
    return r


def _vector(value, n: int, label: str, default: float) -> np.ndarray:
    if value is None:
        return np.full(n, default, dtype=np.float64)
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise FacebankError(f"solve: {label} must have shape ({n},), got {arr.shape}")
    return arr.copy()


def _check_method(method) -> str:
    if method not in _METHODS:
        raise FacebankError(f"solve: unknown method {method!r}, expected one of {', '.join(_METHODS)}")
    return method


class Solver:
    """Prepared bounded least squares for many frames of one marker layout.

    ``minimize ||W (A w - e)||^2 + mu^2 ||w - w_prev||^2  subject to  lo <= w <= hi``

    Parameters
    ----------
    A : ndarray of shape (M, N), float64
        Design: deltas at the bound points, M = K*D rows marker-major, N expressions; model units.
    row_weights : ndarray of shape (M,), optional
        Diagonal of W (multiplies residual rows), >= 0; default ones.
    lo, hi : ndarray of shape (N,), optional
        Bounds of the weights; default [0, 1]. ``lo == hi`` fixes a weight.
    rest : ndarray of shape (N,), optional
        Value held by unidentifiable expressions, within [lo, hi]; default lo clipped to 0.
    names : sequence of N str, optional
        Expression names, for warnings.
    method : {"auto", "normal", "lsq"}
        Force a path, or let ``"auto"`` choose (see the module docstring).
    smoothness : float
        mu >= 0; ties each frame to the previous call's weights.
    """

    def __init__(self, A, *, row_weights=None, lo=None, hi=None, rest=None,
                 names: Sequence[str] | None = None, method: Method = "auto",
                 smoothness: float = 0.0) -> None:
        _check_method(method)
        A = np.asarray(A, dtype=np.float64)
        if A.ndim != 2:
            raise FacebankError(f"solve: A must be a 2-D array (M rows, N expressions), got shape {A.shape}")
        M, N = A.shape
        if N == 0:
            raise FacebankError("solve: A has no columns (N = 0 expressions)")
        if not np.isfinite(A).all():
            r, col = np.argwhere(~np.isfinite(A))[0]
            raise FacebankError(f"solve: A has a non-finite entry at row {r}, column {col}")
        rw = _vector(row_weights, M, "row_weights", 1.0)
        if not (np.isfinite(rw).all() and (rw >= 0).all()):
            raise FacebankError("solve: row_weights must be finite and >= 0")
        lo = _vector(lo, N, "lo", 0.0)
        hi = _vector(hi, N, "hi", 1.0)
        if np.isnan(lo).any() or np.isnan(hi).any():
            raise FacebankError("solve: lo and hi must not be NaN")
        if np.any(lo > hi):
            j = int(np.nonzero(lo > hi)[0][0])
            raise FacebankError(f"solve: lo > hi for expression {j}: lo {lo[j]} > hi {hi[j]}")
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise FacebankError("solve: lo must be < inf and hi > -inf")
        rest = np.clip(0.0, lo, hi) if rest is None else _vector(rest, N, "rest", 0.0)
        if not np.isfinite(rest).all() or np.any(rest < lo) or np.any(rest > hi):
            j = int(np.nonzero(~((rest >= lo) & (rest <= hi)))[0][0])
            raise FacebankError(f"solve: rest {rest[j]} of expression {j} is outside [{lo[j]}, {hi[j]}]")
        if names is None:
            names = tuple(f"w{j}" for j in range(N))
        names = tuple(str(s) for s in names)
        if len(names) != N:
            raise FacebankError(f"solve: names has {len(names)} entries, A has {N} columns")
        mu = float(smoothness)
        if not (np.isfinite(mu) and mu >= 0):
            raise FacebankError(f"solve: smoothness must be a finite number >= 0, got {smoothness}")

        WA = rw[:, None] * A
        norms = np.sqrt((WA * WA).sum(axis=0))
        top = norms.max()
        unid = norms <= ZERO_COLUMN * top
        fixed = unid | (lo == hi)
        fvals = np.where(unid, rest, lo)
        idc = np.nonzero(~fixed)[0]
        fixed_idx = np.nonzero(fixed)[0]
        rows = np.nonzero((rw > 0) & np.any(A[:, idc] != 0, axis=1))[0]
        Aw = np.ascontiguousarray(WA[np.ix_(rows, idc)])
        m, n = Aw.shape
        c = A[:, fixed_idx] @ fvals[fixed_idx] if len(fixed_idx) else np.zeros(M)
        mu2 = mu * mu
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            H = Aw.T @ Aw + mu2 * np.eye(n)
            if n == 0:
                cond = 1.0
            elif m < n and mu2 == 0:
                cond = np.inf
            else:
                s = np.linalg.svd(H, compute_uv=False)
                cond = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
        if method == "auto":
            path = "lsq" if ((m < n and mu2 == 0) or cond > COND_LIMIT) else "normal"
        else:
            path = method

        self._A = A
        self._M, self._N = M, N
        self._rw = rw
        self._lo, self._hi, self._rest = lo, hi, rest
        for arr in (lo, hi, rest):
            arr.flags.writeable = False
        self._names = names
        self._mu2 = mu2
        self._unid = tuple(int(j) for j in np.nonzero(unid)[0])
        self._path = path
        self._method = method
        self._cond = cond
        self._idc, self._fixed, self._fvals = idc, fixed_idx, fvals[fixed_idx]
        self._rows, self._Aw, self._c, self._H = rows, Aw, c, H
        self._lo_r, self._hi_r, self._rest_r = lo[idc].copy(), hi[idc].copy(), rest[idc].copy()

        finite = np.concatenate([np.abs(self._lo_r[np.isfinite(self._lo_r)]),
                                 np.abs(self._hi_r[np.isfinite(self._hi_r)]), [1.0]])
        rng = self._hi_r - self._lo_r
        rng = rng[np.isfinite(rng)]
        # g = (WA)^T W e by columns of nonzeros when the deltas at the markers are sparse
        nz = Aw != 0
        sparse = n > 0 and nz.mean() < 0.3
        colptr = np.concatenate([[0], np.cumsum(nz.sum(axis=0))]).astype(np.int64)
        rowidx = np.concatenate([np.nonzero(nz[:, j])[0] for j in range(n)] + [np.zeros(0, int)])
        vals = np.concatenate([Aw[nz[:, j], j] for j in range(n)] + [np.zeros(0)])
        S = np.zeros(_bvls.s_size(M, m, n, N, len(fixed_idx), len(vals)))
        S[0] = mu2
        S[1] = (np.abs(H).max() if n else 0.0) * finite.max()
        S[2] = max(1.0, rng.max() if len(rng) else 1.0)
        S[_bvls._SH:] = np.concatenate([Aw.ravel(), H.ravel(), rw, c, self._lo_r, self._hi_r,
                                        self._rest_r, self._fvals, vals])
        SI = np.concatenate([[M, m, n, N, len(fixed_idx), len(vals), int(sparse), 0], rows, idc, fixed_idx,
                             colptr, rowidx]).astype(np.int64)
        self._S, self._SI = S, SI
        self._fw = np.zeros(_bvls.fw_size(M, m, n))
        self._iw = np.zeros(_bvls.iw_size(M, m, n), dtype=np.int64)
        self.reset()
        if self._unid:
            listed = ", ".join(names[j] for j in self._unid)
            warnings.warn(f"solve: {len(self._unid)} expression(s) are unidentifiable (no marker sees "
                          f"them) and held at rest: {listed}", UserWarning, stacklevel=2)

    @classmethod
    def from_binding(cls, bank, binding, *, dims: int = 3, method: Method = "auto",
                     smoothness: float = 0.0, lo=None, hi=None) -> "Solver":
        """A solver for ``binding``'s markers on ``bank``: A = binding.design(bank, dims).

        Row weights are the markers' importances; bounds and rest values come from the bank
        unless ``lo``/``hi`` are given. ``dims`` 3 uses x, y, z per marker; 2 uses x and y.
        """
        _check_method(method)
        if dims not in (2, 3):
            raise FacebankError(f"solve: dims must be 2 or 3, got {dims}")
        lo = bank.lo if lo is None else lo
        hi = bank.hi if hi is None else hi
        rest = np.clip(bank.rest, _vector(lo, bank.n_expressions, "lo", 0.0),
                       _vector(hi, bank.n_expressions, "hi", 1.0))
        return cls(binding.design(bank, dims), row_weights=binding.row_weights(dims), lo=lo, hi=hi,
                   rest=rest, names=bank.names, method=method, smoothness=smoothness)

    # ---- read-only attributes
    n_rows = property(lambda self: self._M, doc="M, rows of A.")
    n_expressions = property(lambda self: self._N, doc="N, expressions (columns of A).")
    path = property(lambda self: self._path, doc='"normal" or "lsq": the path frames take.')
    condition = property(lambda self: self._cond, doc="cond(H) of the normal equations (inf if singular).")
    unidentifiable = property(lambda self: self._unid, doc="Expression indices held at rest.")
    names = property(lambda self: self._names, doc="Expression names.")
    lo = property(lambda self: self._lo, doc="Lower bounds, shape (N,).")
    hi = property(lambda self: self._hi, doc="Upper bounds, shape (N,).")
    rest = property(lambda self: self._rest, doc="Rest values, shape (N,).")

    def with_bounds(self, lo=None, hi=None) -> "Solver":
        """A new solver for the same design with other bounds (rest values clipped into them)."""
        lo = self._lo if lo is None else _vector(lo, self._N, "lo", 0.0)
        hi = self._hi if hi is None else _vector(hi, self._N, "hi", 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the unidentifiable ones were reported already
            return Solver(self._A, row_weights=self._rw, lo=lo, hi=hi, rest=np.clip(self._rest, lo, hi),
                          names=self._names, method=self._method, smoothness=float(np.sqrt(self._mu2)))

    def reset(self) -> None:
        """Forget the warm start and the previous weights (the next frame starts cold from rest)."""
        n, m = len(self._idc), len(self._rows)
        self._fw[:] = 0.0
        self._iw[:] = 0
        _bvls.reset_state(self._iw, m, n)
        self._set_state(self._rest_r)

    def _set_state(self, x_r: np.ndarray) -> None:
        n = len(self._idc)
        self._fw[0:n] = x_r
        self._fw[n:2 * n] = x_r
        flag = self._iw[0:n]
        flag[:] = 0
        flag[x_r <= self._lo_r] = 1
        flag[x_r >= self._hi_r] = 2

    # ---- solving
    def solve(self, e, *, x0=None) -> SolveResult:
        """Solve one frame.

        Parameters
        ----------
        e : ndarray of shape (M,), float64
            Marker displacements (deltas, model units), rows as A. NaN drops that row for this frame.
        x0 : ndarray of shape (N,), optional
            Warm start and w_prev of the smoothness term, instead of the previous call's weights.
        """
        e = np.asarray(e, dtype=np.float64)
        if e.shape != (self._M,):
            raise FacebankError(f"solve: e must have shape ({self._M},), got {e.shape}")
        if x0 is not None:
            x0 = _vector(x0, self._N, "x0", 0.0)
            self._set_state(np.clip(x0[self._idc], self._lo_r, self._hi_r))
        out = np.empty(self._N)
        if self._path == "normal":
            status, iters, obj = _bvls.frame(e, out, self._S, self._SI, self._fw, self._iw)
            if status >= 0:
                return _result(out, status, "normal" if status != 2 else "rest", iters, obj, self._unid)
            if status == -2:
                self._raise_inf(e)
        elif np.isinf(e).any():
            self._raise_inf(e)
        return self._solve_lsq(e)

    def _raise_inf(self, e):
        i = int(np.nonzero(np.isinf(e))[0][0])
        raise FacebankError(f"solve: e[{i}] is {e[i]}; displacements must be finite (NaN for missing)")

    def _solve_lsq(self, e: np.ndarray) -> SolveResult:
        from scipy.optimize import lsq_linear
        from threadpoolctl import threadpool_limits

        n = len(self._idc)
        fw = self._fw
        wprev = fw[n:2 * n].copy()
        r = self._rw * (e - self._c)
        other = ~np.isnan(r)
        other[self._rows] = False
        const = float(np.sum(r[other] ** 2))  # rows that no solved expression touches
        erow = e[self._rows]
        valid = ~np.isnan(erow)
        out = np.empty(self._N)
        out[self._fixed] = self._fvals
        if n == 0:
            return _result(out, 0, "lsq", 0, float(np.nansum(r ** 2)), self._unid)
        if not valid.any():
            out[self._idc] = self._rest_r
            obj = const + self._mu2 * float(np.sum((self._rest_r - wprev) ** 2))
            return _result(out, 2, "rest", 0, obj, self._unid)
        Av = self._Aw[valid]
        bv = r[self._rows][valid]
        x = wprev.copy()
        # columns this frame's rows cannot see are held at rest (the optimum is not unique in them)
        seen = np.abs(Av).sum(axis=0) > 0 if self._mu2 == 0 else np.ones(n, bool)
        cols = np.nonzero(seen)[0]
        Av = Av[:, cols]
        if self._mu2 > 0:
            mu = np.sqrt(self._mu2)
            Av = np.vstack([Av, mu * np.eye(len(cols))])
            bv = np.concatenate([bv, mu * wprev[cols]])
        status, iters = 0, 0
        if len(cols):
            with threadpool_limits(1):
                res = lsq_linear(Av, bv, bounds=(self._lo_r[cols], self._hi_r[cols]), method="bvls",
                                 tol=1e-12, max_iter=max(100, 20 * n))
            lo_c, hi_c = self._lo_r[cols], self._hi_r[cols]
            xc = np.clip(res.x, lo_c, hi_c)
            # bvls leaves round-off (1e-17) off a bound it means: snap it, so the active set is exact
            span = np.where(np.isfinite(hi_c - lo_c), hi_c - lo_c, 1.0)
            xc[np.abs(xc - lo_c) <= 1e-12 * span] = lo_c[np.abs(xc - lo_c) <= 1e-12 * span]
            xc[np.abs(hi_c - xc) <= 1e-12 * span] = hi_c[np.abs(hi_c - xc) <= 1e-12 * span]
            x[cols] = xc
            status, iters = (0 if res.status > 0 else 1), int(res.nit)
        resid = Av @ x[cols] - bv
        obj = const + float(resid @ resid)
        if self._mu2 > 0:
            unseen = np.setdiff1d(np.arange(n), cols)
            obj += self._mu2 * float(np.sum((x[unseen] - wprev[unseen]) ** 2))
        out[self._idc] = x
        self._set_state(x)
        return _result(out, status, "lsq", iters, max(obj, 0.0), self._unid)

    def solve_take(self, E, *, progress: bool = False) -> TakeSolveResult:
        """Solve T frames; frames warm-start from their predecessor.

        Parameters
        ----------
        E : ndarray of shape (T, M), float64
            Displacements per frame; NaN drops a row for that frame.
        progress : bool
            Print a progress line to stderr.

        On the normal path without smoothness the take is cut into chunks solved in parallel (each chunk
        warm-starts sequentially; the results equal per-frame solves, only iteration counts differ).
        With smoothness, or on the lsq path, frames run one after another. The solver's state afterwards
        is that after the last frame.
        """
        E = np.ascontiguousarray(E, dtype=np.float64)
        if E.ndim != 2 or E.shape[1] != self._M:
            raise FacebankError(f"solve: E must have shape (T, {self._M}), got {E.shape}")
        if np.isinf(E).any():
            t, i = np.argwhere(np.isinf(E))[0]
            raise FacebankError(f"solve: frame {t} row {i} is {E[t, i]}; displacements must be finite")
        T = E.shape[0]
        W = np.empty((T, self._N))
        status = np.zeros(T, dtype=np.int64)
        obj = np.zeros(T)
        iters = np.zeros(T, dtype=np.int64)
        paths = np.zeros(T, dtype=np.int8)  # 0 path, 1 lsq fallback
        if self._path == "normal" and self._mu2 == 0.0:
            import numba

            fw0_start = self._fw[len(self._idc):2 * len(self._idc)].copy()  # w_prev at the start
            block = T if not progress else max(1, min(T, 20000))
            for b0 in range(0, T, block):
                b1 = min(T, b0 + block)
                nchunk = max(1, min((b1 - b0) // 64, 4 * numba.get_num_threads()))
                fw_last, iw_last = self._fw.copy(), self._iw.copy()
                _bvls.take(E[b0:b1], W[b0:b1], status[b0:b1], obj[b0:b1], iters[b0:b1], self._S,
                           self._SI, self._fw, self._iw, nchunk, fw_last, iw_last)
                self._fw[:], self._iw[:] = fw_last, iw_last
                if progress:
                    sys.stderr.write(f"\rsolve: {b1}/{T} frames")
            fallback = np.nonzero(status < 0)[0]
            if len(fallback):
                fw_end, iw_end = self._fw.copy(), self._iw.copy()
                for t in fallback:
                    # as if solved in sequence: the previous frame's weights are the held values
                    self._set_state(W[t - 1, self._idc] if t > 0 else fw0_start)
                    r = self._solve_lsq(E[t])
                    W[t], status[t], obj[t], iters[t], paths[t] = (r.weights, r.status, r.objective,
                                                                   r.iterations, 1)
                self._fw[:], self._iw[:] = fw_end, iw_end
        else:
            for t in range(T):
                r = self.solve(E[t])
                W[t], status[t], obj[t], iters[t] = r.weights, r.status, r.objective, r.iterations
                paths[t] = r.path == "lsq" and self._path == "normal"
                if progress and (t % 1000 == 0 or t == T - 1):
                    sys.stderr.write(f"\rsolve: {t + 1}/{T} frames")
        if progress:
            sys.stderr.write("\n")
        counts = np.bincount(status, minlength=3)
        msg = (f"{T} frames: {counts[0]} optimal, {counts[1]} at the iteration limit, "
               f"{counts[2]} without data")
        if self._path == "normal":
            msg += f"; {int(paths.sum())} solved on the lsq path"
        return TakeSolveResult(weights=W, status=status.astype(np.int8), objective=obj, iterations=iters,
                               path=self._path, unidentifiable=self._unid, message=msg)


def solve_bounded(A, e, *, row_weights=None, lo=None, hi=None, method: Method = "auto") -> SolveResult:
    """One-shot ``minimize ||W (A w - e)||^2  subject to  lo <= w <= hi`` (see ``Solver``).

    A (M, N), e (M,), row_weights (M,), lo/hi (N,) default [0, 1].
    """
    _check_method(method)
    return Solver(A, row_weights=row_weights, lo=lo, hi=hi, method=method).solve(e)
