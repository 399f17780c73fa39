"""The solve: expression weights from marker displacements, one frame or a whole take.

Per frame::

    minimize  ||W (A w + R nu - e)||^2 + mu^2 ||w - w_prev||^2 + sum_i beta_i |w_i|
    subject to  lo <= w <= hi,  nu free

A (M, N) holds the bank's deltas at the bound points (M = K*D rows, marker-major: x, y[, z] of marker 0,
then marker 1 ...), e (M,) the markers' displacements from the take's neutral frame (a delta, model
units), W = diag(row_weights) the marker importances. Everything is solved in float64; results are
float64 (callers store and stream float32).

Two optional terms (``Solver(..., l1=, rigid=)``), both exact:

* the L1 prior beta (model units^2 per unit weight, scalar or per expression): for a weight whose box lies
  on one side of 0 it is a shift of the linear term; a weight with lo < 0 < hi is split into its positive
  and negative parts (w = p - q, 0 <= p <= hi, 0 <= q <= -lo), handled in the kernel as a sign state, so
  the bounds stay exact and no singular pair appears.
* nuisance rigid motion R nu (``rigid=True``, needs the bound points): for D = 3 six columns, the small
  rotations about x, y, z through the centroid c of the bound points (column for axis a at point x:
  a x (x - c)) and the translations along x, y, z; for D = 2 four columns: the in-plane rotation, a
  uniform scale about c (a head moving toward a camera), the x and y translations. nu is unbounded; it
  absorbs head motion that stabilisation left. Internally each column is scaled to the median W-norm of
  A's columns (conditioning); results report nu in physical units: rotations in radians, scale as a
  relative change, translations in model units. The rebuilt face uses w only.

Two paths, chosen once per ``Solver`` (``Solver.path``) and reported on every result:

* ``"normal"``: the normal equations H = (WA)^T (WA) + mu^2 I are built once; each frame costs one pass
  over A for g = (WA)^T W e and a warm-started block-principal-pivoting active set on H (``_bvls``).
  Used when the system is over-determined and cond(H) <= ``COND_LIMIT`` (1e10): with cond(H) = k the
  normal equations lose about log10(k) digits, so 1e10 keeps ~6 of float64's 16.
* ``"lsq"``: bounded least squares on the original system W A (BVLS with QR/lstsq of the free columns,
  via ``scipy.optimize.lsq_linear``; with an L1 prior a primal active set with SVD solves of the free
  columns), numerically stable at any conditioning, far slower (milliseconds).
  Used when N exceeds the usable rows or cond(H) > ``COND_LIMIT``. A normal-path frame whose missing
  rows leave too few rows or a singular system falls back to it for that frame (``result.path``).

Columns the markers cannot see (W-weighted norm <= 1e-12 of the largest) are *unidentifiable*: held at
their rest value, listed in ``Solver.unidentifiable`` and warned about once. Rows of zeros are removed.
In a frame whose gaps hide every marker that sees an expression, that expression keeps its previous
weight (the data are flat along it; an L1 prior then adds only a constant) and is listed in ``held``.
A frame with no usable row at all returns the rest values (status 2). Warm start and w_prev are the
previous *solved* frame's weights; ``solve_take`` gives exactly the per-frame sequence, whatever the
number of threads.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from typing import Literal, Sequence, get_args

import numpy as np

from . import _bvls
from ._bvls import OPTIMAL
from .errors import FacebankError

__all__ = ["Method", "SolveResult", "TakeSolveResult", "Solver", "solve_bounded", "rigid_columns",
           "COND_LIMIT", "RIGID_COLUMNS"]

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
        ||W (A w + R nu - e)||^2 (+ mu^2 ||w - w_prev||^2) (+ sum beta_i |w_i|) at the result, over the
        rows present in this frame.
    unidentifiable : tuple of int
        Expression indices held at rest because no marker sees them.
    rigid : ndarray of shape (6,) (D = 3) or (4,) (D = 2), float64, or None
        The nuisance rigid motion nu (see the module docstring for order and units); None without
        ``rigid=True``.
    """

    weights: np.ndarray
    status: int
    message: str
    path: str
    iterations: int
    objective: float
    unidentifiable: tuple[int, ...]
    rigid: np.ndarray | None = None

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
        The solver's path; ``paths`` says per frame which path produced it.
    unidentifiable : tuple of int
    message : str
        A summary: frames per status and frames solved on the lsq path.
    paths : ndarray of shape (T,), str
        Per frame ``"normal"``, ``"lsq"`` or ``"rest"``, as ``SolveResult.path``.
    held : ndarray of shape (T, N), bool
        Expressions that kept their previous weight because the frame's gaps hide every marker that
        sees them (status-2 frames, at rest, are all False).
    rigid : ndarray of shape (T, 6) or (T, 4), float64, or None
        Per-frame nuisance rigid motion, as ``SolveResult.rigid``.
    """

    weights: np.ndarray
    status: np.ndarray
    objective: np.ndarray
    iterations: np.ndarray
    path: str
    unidentifiable: tuple[int, ...]
    message: str
    paths: np.ndarray | None = None
    held: np.ndarray | None = None
    rigid: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return bool(np.all(self.status == 0))


def _result(weights, status, path, iterations, objective, unid, rigid=None) -> SolveResult:
    # frozen-dataclass __init__ costs ~1 us through object.__setattr__; the normal path's common case
    # (``Solver.solve``) fills a copy of a per-solver template instead
    r = _new(SolveResult)
    r.__dict__.update(weights=weights, status=status, message=MESSAGES[status], path=path,
                      iterations=iterations, objective=objective, unidentifiable=unid, rigid=rigid)
    return r


_new = object.__new__
_setattr = object.__setattr__
_NO_GE = np.zeros(0)  # the frame kernel forms g's data term itself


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


#: names of the nuisance columns, by D
RIGID_COLUMNS = {3: ("rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z"), 2: ("rot_z", "scale", "t_x", "t_y")}


def rigid_columns(points, dims: int) -> np.ndarray:
    """The unscaled nuisance columns R of shape (K*D, 6) for D = 3 or (K*D, 4) for D = 2.

    points : ndarray of shape (K, 3) or (K, D), float64 -- the bound points (positions, model units);
        or (K, 4) homogeneous (``Binding.rigid_points``): the 4th column h is 1 for a point and 0 for a
        relative marker's vector, which turns with the head but does not shift (h scales the centroid
        and the translations).
    D = 3: a x (x - c) for a = x, y, z (c the centroid of the points; nu in radians), then unit
    translations. D = 2: in-plane rotation (-y, x), uniform scale (x, y) (both about c), translations.
    """
    P0 = np.asarray(points, dtype=np.float64)
    h = P0[:, 3] if P0.shape[1] == 4 else np.ones(len(P0))
    P = P0[:, :dims]
    c = (h @ P) / h.sum() if h.sum() > 0 else np.zeros(dims)
    p = P - h[:, None] * c
    K = len(P)
    if dims == 3:
        R = np.zeros((K, 3, 6))
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        R[:, 1, 0], R[:, 2, 0] = -pz, py          # e_x x p
        R[:, 0, 1], R[:, 2, 1] = pz, -px          # e_y x p
        R[:, 0, 2], R[:, 1, 2] = -py, px          # e_z x p
        for d in range(3):
            R[:, d, 3 + d] = h
        return R.reshape(3 * K, 6)
    R = np.zeros((K, 2, 4))
    R[:, 0, 0], R[:, 1, 0] = -p[:, 1], p[:, 0]
    R[:, :, 1] = p
    R[:, 0, 2] = h
    R[:, 1, 3] = h
    return R.reshape(2 * K, 4)


class Solver:
    """Prepared bounded least squares for many frames of one marker layout.

    ``minimize ||W (A w + R nu - e)||^2 + mu^2 ||w - w_prev||^2 + sum_i beta_i |w_i|``
    ``subject to lo <= w <= hi, nu free`` (R and beta only when asked for; see the module docstring)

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
        mu >= 0; ties each frame to the previous call's weights (w only, not nu).
    l1 : float or ndarray of shape (N,)
        beta >= 0, the L1 prior in (model units)^2 per unit of weight (e.g. 0.03 cm^2); exact.
    rigid : bool
        Add the nuisance rigid-motion columns R (needs ``points``).
    points : ndarray of shape (K, 3) or (K, D), optional
        The bound points' neutral positions (model units), K = M / D; used only by ``rigid``.
    """

    def __init__(self, A, *, row_weights=None, lo=None, hi=None, rest=None,
                 names: Sequence[str] | None = None, method: Method = "auto",
                 smoothness: float = 0.0, l1=0.0, rigid: bool = False, points=None) -> None:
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
        beta = _vector(l1, N, "l1", 0.0)
        if not (np.isfinite(beta).all() and (beta >= 0).all()):
            raise FacebankError(f"solve: l1 must be finite and >= 0, got {l1}")
        if not isinstance(rigid, (bool, np.bool_)):
            raise FacebankError(f"solve: rigid must be True or False, got {rigid!r}")
        rigid = bool(rigid)
        if rigid:
            if points is None:
                raise FacebankError("solve: rigid=True needs points, the bound points' positions (K, 3)")
            pts = np.asarray(points, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[0] == 0 or M % pts.shape[0] or M // pts.shape[0] not in (2, 3) \
                    or pts.shape[1] < M // pts.shape[0]:
                raise FacebankError(f"solve: points must have shape (K, 3) with K*D = {M} rows (D = 2 or 3), "
                                    f"got {pts.shape}")
            if not np.isfinite(pts).all():
                raise FacebankError("solve: points must be finite")
            points = pts.copy()
        else:
            points = None

        WA = rw[:, None] * A
        norms = np.sqrt((WA * WA).sum(axis=0))
        top = norms.max()
        unid = norms <= ZERO_COLUMN * top
        fixed = unid | (lo == hi)
        fvals = np.where(unid, rest, lo)
        idc = np.nonzero(~fixed)[0]
        fixed_idx = np.nonzero(fixed)[0]
        nl = len(idc)
        if rigid:
            D = M // len(points)
            R = rigid_columns(points, D)
            WR = rw[:, None] * R
            rn = np.sqrt((WR * WR).sum(axis=0))
            seen = norms[~unid]
            tau = float(np.median(seen)) if len(seen) and top > 0 else 1.0
            rscale = np.where(rn > 0, tau / np.where(rn > 0, rn, 1.0), 1.0)
            Aaug = np.hstack([A, R * rscale])
            idc_all = np.concatenate([idc, N + np.arange(R.shape[1])])
        else:
            D = None
            rscale = np.zeros(0)
            Aaug = A
            idc_all = idc
        nr = len(rscale)
        rows = np.nonzero((rw > 0) & np.any(Aaug[:, idc_all] != 0, axis=1))[0]
        Aw = np.ascontiguousarray((rw[:, None] * Aaug)[np.ix_(rows, idc_all)])
        m, n = Aw.shape
        c = A[:, fixed_idx] @ fvals[fixed_idx] if len(fixed_idx) else np.zeros(M)
        mu2 = mu * mu
        mudiag = np.concatenate([np.full(nl, mu2), np.zeros(nr)])
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            H = Aw.T @ Aw + np.diag(mudiag)
            if n == 0:
                cond = 1.0
            elif m < n and mu2 == 0:
                cond = np.inf
            else:
                sv = np.linalg.svd(H, compute_uv=False)
                cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else np.inf
        if method == "auto":
            path = "lsq" if (np.isinf(cond) or cond > COND_LIMIT) else "normal"
        else:
            path = method

        lo_r = np.concatenate([lo[idc], np.full(nr, -np.inf)])
        hi_r = np.concatenate([hi[idc], np.full(nr, np.inf)])
        rest_r = np.concatenate([rest[idc], np.zeros(nr)])
        beta_r = np.concatenate([beta[idc], np.zeros(nr)])
        kink = (beta_r > 0) & (lo_r < 0) & (hi_r > 0)
        gsh = np.where(kink, 0.0, np.where(lo_r >= 0, -0.5 * beta_r, np.where(hi_r <= 0, 0.5 * beta_r, 0.0)))
        bk = np.where(kink, 0.5 * beta_r, 0.0)

        self._A = A
        self._M, self._N = M, N
        self._rw = rw
        self._lo, self._hi, self._rest = lo, hi, rest
        self._beta = beta
        for arr in (lo, hi, rest, beta):
            arr.flags.writeable = False
        self._names = names
        self._mu2 = mu2
        self._unid = tuple(int(j) for j in np.nonzero(unid)[0])
        self._path = path
        self._method = method
        self._cond = cond
        self._rigid, self._points, self._dims, self._rscale, self._nl, self._nr = (rigid, points, D, rscale,
                                                                                   nl, nr)
        self._idc, self._fixed, self._fvals = idc_all, fixed_idx, fvals[fixed_idx]
        self._rows, self._Aw, self._c, self._H = rows, Aw, c, H
        self._lo_r, self._hi_r, self._rest_r = lo_r, hi_r, rest_r
        self._beta_r, self._kink = beta_r, kink
        self._l1const = float(np.sum(beta[fixed_idx] * np.abs(fvals[fixed_idx])))
        self._l1 = bool(np.any(beta_r > 0))

        lo_f, hi_f = lo_r[np.isfinite(lo_r)], hi_r[np.isfinite(hi_r)]
        finite = np.concatenate([np.abs(lo_f), np.abs(hi_f), [1.0]])
        rng = hi_r - lo_r
        rng = rng[np.isfinite(rng)]
        # g = (WA)^T W e by columns of nonzeros when the deltas at the markers are sparse
        nz = Aw != 0
        # (rows of (W A)^T as register-blocked dot products beat the gather of the nonzeros above ~10%)
        sparse = n > 0 and nz.mean() < 0.1
        colptr = np.concatenate([[0], np.cumsum(nz.sum(axis=0))]).astype(np.int64)
        rowidx = np.concatenate([np.nonzero(nz[:, j])[0] for j in range(n)] + [np.zeros(0, int)])
        vals = np.concatenate([Aw[nz[:, j], j] for j in range(n)] + [np.zeros(0)])
        S = np.zeros(_bvls.s_size(M, m, n, N, len(fixed_idx), len(vals)))
        S[0] = mu2
        S[1] = (np.abs(H).max() if n else 0.0) * finite.max()
        S[2] = max(1.0, rng.max() if len(rng) else 1.0)
        S[3] = self._l1const
        S[4] = float(np.any(beta_r > 0))
        S[5] = float(np.any(kink))
        self._frame = _bvls.frame_kinks if S[5] else _bvls.frame
        self._call = None  # the frame kernel's compiled entry, on the first solve
        S[_bvls._SH:] = np.concatenate([Aw.ravel(), H.ravel(), rw, c, lo_r, hi_r, rest_r, gsh, bk,
                                        self._fvals, vals, Aw.T.ravel()])
        rptr = np.concatenate([[0], np.cumsum(nz.sum(axis=1))]).astype(np.int64)
        rcol = np.nonzero(nz)[1]  # row-major: the columns of each row's nonzeros
        SI = np.concatenate([[M, m, n, N, len(fixed_idx), len(vals), int(sparse), nl], rows, idc_all,
                             fixed_idx, colptr, rowidx, rptr, rcol]).astype(np.int64)
        self._S, self._SI = S, SI
        self._fw = np.zeros(_bvls.fw_size(M, m, n))
        self._iw = np.zeros(_bvls.iw_size(M, m, n), dtype=np.int64)
        o = _bvls.eb_offset(m, n)
        self._eb = self._fw[o:o + 2 * n]  # a view: the L1 kink variables' effective bounds
        _, self._o_misc, self._o_sg, self._o_hl = _bvls.iw_offsets(m, n)
        self._eshape = (M,)
        self._nout = N + nr
        self._normal = path == "normal"
        # what a normal-path optimum's result holds besides weights, iterations and objective
        self._r0 = dict(weights=None, status=OPTIMAL, message=MESSAGES[OPTIMAL], path="normal", iterations=0,
                        objective=0.0, unidentifiable=self._unid, rigid=None)
        self.reset()
        if self._unid:
            listed = ", ".join(names[j] for j in self._unid)
            warnings.warn(f"solve: {len(self._unid)} expression(s) are unidentifiable (no marker sees "
                          f"them) and held at rest: {listed}", UserWarning, stacklevel=2)

    @classmethod
    def from_binding(cls, bank, binding, *, dims: int = 3, method: Method = "auto",
                     smoothness: float = 0.0, l1=0.0, rigid: bool = False, lo=None, hi=None) -> "Solver":
        """A solver for ``binding``'s markers on ``bank``: A = binding.design(bank, dims).

        Row weights are the markers' importances; bounds and rest values come from the bank
        unless ``lo``/``hi`` are given. ``dims`` 3 uses x, y, z per marker; 2 uses x and y.
        ``l1`` and ``rigid`` as in ``Solver``; the rigid columns are built on the bound points of the
        bank's neutral.
        """
        _check_method(method)
        if dims not in (2, 3):
            raise FacebankError(f"solve: dims must be 2 or 3, got {dims}")
        lo = bank.lo if lo is None else lo
        hi = bank.hi if hi is None else hi
        rest = np.clip(bank.rest, _vector(lo, bank.n_expressions, "lo", 0.0),
                       _vector(hi, bank.n_expressions, "hi", 1.0))
        points = binding.rigid_points(bank.neutral) if rigid else None
        return cls(binding.design(bank, dims), row_weights=binding.row_weights(dims), lo=lo, hi=hi,
                   rest=rest, names=bank.names, method=method, smoothness=smoothness, l1=l1, rigid=rigid,
                   points=points)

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
    l1 = property(lambda self: self._beta, doc="L1 prior beta per expression, shape (N,), (model units)^2.")
    rigid = property(lambda self: self._rigid, doc="Whether the nuisance rigid-motion columns are in.")
    rigid_names = property(lambda self: RIGID_COLUMNS[self._dims] if self._rigid else (),
                           doc="Names of the entries of ``SolveResult.rigid``.")

    def with_bounds(self, lo=None, hi=None) -> "Solver":
        """A new solver for the same design and terms with other bounds (rest values clipped into them)."""
        lo = self._lo if lo is None else _vector(lo, self._N, "lo", 0.0)
        hi = self._hi if hi is None else _vector(hi, self._N, "hi", 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the unidentifiable ones were reported already
            return Solver(self._A, row_weights=self._rw, lo=lo, hi=hi, rest=np.clip(self._rest, lo, hi),
                          names=self._names, method=self._method, smoothness=float(np.sqrt(self._mu2)),
                          l1=self._beta, rigid=self._rigid, points=self._points)

    def reset(self) -> None:
        """Forget the warm start and the previous weights (the next frame starts cold from rest)."""
        n, m = len(self._idc), len(self._rows)
        self._fw[:] = 0.0
        self._iw[:] = 0
        _bvls.reset_state(self._iw, m, n)
        self._set_state(self._rest_r)

    def _set_state(self, x_r: np.ndarray) -> None:
        """Warm start and w_prev x_r (n,), within the bounds; the L1 sign states and effective bounds."""
        n = len(self._idc)
        fw, iw = self._fw, self._iw
        fw[0:n] = x_r
        fw[n:2 * n] = x_r
        sg = np.where(self._kink & (x_r < 0), -1, 1)
        elo = np.where(self._kink & (sg > 0), 0.0, self._lo_r)
        ehi = np.where(self._kink & (sg < 0), 0.0, self._hi_r)
        self._eb[:n] = elo
        self._eb[n:] = ehi
        iw[self._o_sg:self._o_sg + n] = sg
        flag = iw[0:n]
        flag[:] = 0
        flag[x_r <= elo] = 1
        flag[x_r >= ehi] = 2

    def _state(self) -> np.ndarray:
        n = len(self._idc)
        return self._fw[n:2 * n].copy()

    def _split(self, out: np.ndarray):
        """Full output (N + nuisance,) -> (weights, rigid in physical units or None)."""
        if not self._nr:
            return out, None
        return out[:self._N], out[self._N:] * self._rscale

    # ---- solving
    def solve(self, e, *, x0=None) -> SolveResult:
        """Solve one frame.

        Parameters
        ----------
        e : ndarray of shape (M,), float64
            Marker displacements (deltas, model units), rows as A. NaN drops that row for this frame.
        x0 : ndarray of shape (N,), optional
            Warm start and w_prev of the smoothness term, instead of the previous call's weights (the
            nuisance motion keeps its previous value).
        """
        a = np.ascontiguousarray(e, dtype=np.float64)  # (e itself when it is one: the usual case)
        if a.shape != self._eshape or (a is not e and np.ndim(e) != 1):
            raise FacebankError(f"solve: e must have shape ({self._M},), got {np.shape(e)}")
        e = a
        if x0 is not None:
            x0 = _vector(x0, self._N, "x0", 0.0)
            x_r = self._state()
            x_r[:self._nl] = np.clip(x0[self._idc[:self._nl]], self._lo_r[:self._nl], self._hi_r[:self._nl])
            self._set_state(x_r)
        if self._normal:
            out = np.empty(self._nout)
            call = self._call
            if call is None:
                call = self._call = _bvls.compiled(self._frame)
            status, iters, obj = call(e, out, self._S, self._SI, self._fw, self._iw, _NO_GE)
            if status == OPTIMAL and not self._nr:
                d = self._r0.copy()
                d["weights"] = out
                d["iterations"] = iters
                d["objective"] = obj
                r = _new(SolveResult)
                _setattr(r, "__dict__", d)
                return r
            if status >= 0:
                w, rig = self._split(out)
                return _result(w, status, "normal" if status != 2 else "rest", iters, obj, self._unid, rig)
            if status == -2:
                self._raise_inf(e)
        elif np.isinf(e).any():
            self._raise_inf(e)
        return self._solve_lsq(e)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_call"] = None  # a compiled entry does not pickle; found again on the first solve
        del state["_eb"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        # _eb is a view into fw: a copy of it would leave the kernel reading stale effective bounds
        o = _bvls.eb_offset(len(self._rows), len(self._idc))
        self._eb = self._fw[o:o + 2 * len(self._idc)]

    def _raise_inf(self, e):
        i = int(np.nonzero(np.isinf(e))[0][0])
        raise FacebankError(f"solve: e[{i}] is {e[i]}; displacements must be finite (NaN for missing)")

    def _solve_lsq(self, e: np.ndarray) -> SolveResult:
        from scipy.optimize import lsq_linear
        from threadpoolctl import threadpool_limits

        n, nl = len(self._idc), self._nl
        fw = self._fw
        wprev = fw[n:2 * n].copy()
        r = self._rw * (e - self._c)
        other = ~np.isnan(r)
        other[self._rows] = False
        const = float(np.sum(r[other] ** 2)) + self._l1const  # rows that no solved expression touches
        erow = e[self._rows]
        valid = ~np.isnan(erow)
        out = np.empty(self._N + self._nr)
        out[self._fixed] = self._fvals
        beta = self._beta_r
        iw = self._iw
        iw[self._o_misc + 7] = 0
        if n == 0:
            return _result(out, 0, "lsq", 0, float(np.nansum(r ** 2)) + self._l1const, self._unid)
        if not valid.any():
            out[self._idc] = self._rest_r
            obj = (const + self._mu2 * float(np.sum((self._rest_r[:nl] - wprev[:nl]) ** 2))
                   + float(beta @ np.abs(self._rest_r)))
            w, rig = self._split(out)
            return _result(w, 2, "rest", 0, obj, self._unid, rig)
        Av = self._Aw[valid]
        bv = r[self._rows][valid]
        x = wprev.copy()
        # columns this frame's rows cannot see are held at their previous value (the data are flat there)
        seen = np.abs(Av).sum(axis=0) > 0
        if self._mu2 > 0:
            seen[:nl] = True
        cols = np.nonzero(seen)[0]
        iw[self._o_hl:self._o_hl + n] = ~seen
        iw[self._o_misc + 7] = n - len(cols)
        Av = Av[:, cols]
        lcols = cols[cols < nl]
        if self._mu2 > 0:
            mu = np.sqrt(self._mu2)
            Mu = np.zeros((len(lcols), len(cols)))
            Mu[np.arange(len(lcols)), np.arange(len(lcols))] = mu  # the weights come first in cols
            Av = np.vstack([Av, Mu])
            bv = np.concatenate([bv, mu * wprev[lcols]])
        status, iters = 0, 0
        if len(cols):
            lo_c, hi_c = self._lo_r[cols], self._hi_r[cols]
            if self._l1:
                xc, status, iters = _lsq_l1(Av, bv, beta[cols], lo_c, hi_c, x[cols], max(100, 20 * n))
            else:
                with threadpool_limits(1):
                    res = lsq_linear(Av, bv, bounds=(lo_c, hi_c), method="bvls", tol=1e-12,
                                     max_iter=max(100, 20 * n))
                xc = np.clip(res.x, lo_c, hi_c)
                status, iters = (0 if res.status > 0 else 1), int(res.nit)
            # round-off (1e-17) off a bound that is meant: snap it, so the active set is exact
            span = np.where(np.isfinite(hi_c - lo_c), hi_c - lo_c, 1.0)
            near_lo = np.abs(xc - lo_c) <= 1e-12 * span
            near_hi = np.abs(hi_c - xc) <= 1e-12 * span
            xc[near_lo] = lo_c[near_lo]
            xc[near_hi] = hi_c[near_hi]
            x[cols] = xc
        resid = Av @ x[cols] - bv
        obj = const + float(resid @ resid) + float(beta @ np.abs(x))
        if self._mu2 > 0:
            unseen = np.setdiff1d(np.arange(nl), lcols)
            obj += self._mu2 * float(np.sum((x[unseen] - wprev[unseen]) ** 2))
        out[self._idc] = x
        self._set_state(x)
        w, rig = self._split(out)
        return _result(w, status, "lsq", iters, max(obj, 0.0), self._unid, rig)

    @property
    def last_held(self) -> tuple[int, ...]:
        """Expression indices the last solved frame held at their previous value (its gaps hid them)."""
        n = len(self._idc)
        if self._iw[self._o_misc + 7] == 0:
            return ()
        h = np.nonzero(self._iw[self._o_hl:self._o_hl + n])[0]
        return tuple(int(self._idc[j]) for j in h if j < self._nl)

    def solve_take(self, E, *, progress: bool = False) -> TakeSolveResult:
        """Solve T frames, exactly as T calls of ``solve`` in sequence would.

        Parameters
        ----------
        E : ndarray of shape (T, M), float64
            Displacements per frame; NaN drops a row for that frame.
        progress : bool
            Print a progress line to stderr.

        On the normal path without smoothness the take is cut into chunks solved in parallel; each
        frame's optimum does not depend on the warm start, and the values a frame holds (expressions its
        gaps hide) are then set in one sequential pass to the last value before them in the take, so the
        result equals the per-frame sequence for any thread count (iteration counts differ). With
        smoothness, or on the lsq path, frames run one after another. The solver's state afterwards is
        that after the last frame.
        """
        E = np.ascontiguousarray(E, dtype=np.float64)
        if not (E.flags.writeable and E.flags.aligned):
            E = E.copy()  # (numba types a read-only array apart: the kernels would compile again for it)
        if E.ndim != 2 or E.shape[1] != self._M:
            raise FacebankError(f"solve: E must have shape (T, {self._M}), got {E.shape}")
        if np.isinf(E).any():
            t, i = np.argwhere(np.isinf(E))[0]
            raise FacebankError(f"solve: frame {t} row {i} is {E[t, i]}; displacements must be finite")
        T = E.shape[0]
        N, nr, n = self._N, self._nr, len(self._idc)
        idc = self._idc
        W = np.empty((T, N + nr))
        status = np.zeros(T, dtype=np.int64)
        obj = np.zeros(T)
        iters = np.zeros(T, dtype=np.int64)
        pcode = np.zeros(T, dtype=np.int8)  # 0 normal, 1 lsq, 2 rest
        nh = np.zeros(T, dtype=np.int32)
        held_r = np.zeros((T, n), dtype=np.uint8)
        hl = slice(self._o_hl, self._o_hl + n)
        if self._path == "normal" and self._mu2 == 0.0:
            import numba
            from threadpoolctl import threadpool_limits

            start = self._state()  # w_prev before the take
            take = _bvls.take_kinks if self._S[5] else _bvls.take
            block = T if not progress else max(1, min(T, 20000))
            nthreads = numba.get_num_threads()
            S, SI = self._S, self._SI

            def run(cut):
                # one chunk in sequence from the state before the block (the kernel releases the GIL)
                fw, iw = fw0.copy(), iw0.copy()
                take(E, W, status, obj, iters, nh, held_r, S, SI, fw, iw, cut[0], cut[1])
                return fw, iw

            for b0 in range(0, T, block):
                b1 = min(T, b0 + block)
                nchunk = max(1, min((b1 - b0) // 64, 4 * nthreads))
                edges = [b0 + ch * (b1 - b0) // nchunk for ch in range(nchunk + 1)]
                cuts = list(zip(edges[:-1], edges[1:]))
                fw0, iw0 = self._fw.copy(), self._iw.copy()
                with threadpool_limits(1):  # the BLAS product inside each chunk: one thread
                    if nthreads == 1 or nchunk == 1:
                        states = [run(cut) for cut in cuts]
                    else:
                        from concurrent.futures import ThreadPoolExecutor

                        with ThreadPoolExecutor(min(nthreads, nchunk)) as ex:
                            states = list(ex.map(run, cuts))
                self._fw[:], self._iw[:] = states[-1]
                if progress:
                    sys.stderr.write(f"\rsolve: {b1}/{T} frames")
            # held values and lsq frames in take order; everything else is each frame's own optimum
            t, last = 0, -1
            while True:
                t, last = _bvls.fill_held(W, obj, status, nh, held_r, idc, self._beta_r, start, t, last)
                if t >= T:
                    break
                self._set_state(start if last < 0 else W[last, idc])
                r = self._solve_lsq(E[t])
                W[t, :N] = r.weights
                W[t, idc] = self._state()  # nuisance columns in the kernel's units, as the other frames
                status[t], obj[t], iters[t], pcode[t] = r.status, r.objective, r.iterations, 1
                nh[t] = self._iw[self._o_misc + 7]
                held_r[t] = self._iw[hl]
                last = t
                t += 1
            self._set_state(start if last < 0 else W[last, idc])
            pcode[status == 2] = 2
        else:
            for t in range(T):
                r = self.solve(E[t])
                W[t, :N] = r.weights
                if nr:
                    W[t, N:] = r.rigid / self._rscale
                status[t], obj[t], iters[t] = r.status, r.objective, r.iterations
                pcode[t] = 2 if r.path == "rest" else (1 if r.path == "lsq" else 0)
                if self._iw[self._o_misc + 7] and r.status != 2:
                    nh[t] = 1
                    held_r[t] = self._iw[hl]
                if progress and (t % 1000 == 0 or t == T - 1):
                    sys.stderr.write(f"\rsolve: {t + 1}/{T} frames")
        if progress:
            sys.stderr.write("\n")
        counts = np.bincount(status, minlength=3)
        msg = (f"{T} frames: {counts[0]} optimal, {counts[1]} at the iteration limit, "
               f"{counts[2]} without data")
        if self._path == "normal":
            msg += f"; {int((pcode == 1).sum())} solved on the lsq path"
        held = np.zeros((T, N), dtype=bool)
        some = np.nonzero(nh)[0]
        if len(some):
            lam = np.nonzero(idc < N)[0]
            held[np.ix_(some, idc[lam])] = held_r[np.ix_(some, lam)] != 0
        if nr:
            rigid = W[:, N:] * self._rscale
            W = np.ascontiguousarray(W[:, :N])
        else:
            rigid = None
        return TakeSolveResult(weights=W, status=status.astype(np.int8), objective=obj, iterations=iters,
                               path=self._path, unidentifiable=self._unid, message=msg,
                               paths=_PATH_NAMES[pcode], held=held, rigid=rigid)


_PATH_NAMES = np.array(["normal", "lsq", "rest"])


def _lsq_l1(B, b, beta, lo, hi, x0, maxit):
    """``minimize ||B x - b||^2 + sum beta_j |x_j|  subject to  lo <= x <= hi`` on the original system.

    B (m, n), b (m,), beta (n,) >= 0 (0 where a bound is infinite), x0 (n,) feasible. A weight with
    lo < 0 < hi and beta > 0 is split into p - q (0 <= p <= hi, 0 <= q <= -lo); a primal active set on
    the split variables solves each free block through an SVD of its columns (stable at any
    conditioning; a direction the data cannot see along which the linear term decreases is followed to
    a bound, which also keeps p and q from both being free). Returns (x, status, iterations).
    """
    kink = (beta > 0) & (lo < 0) & (hi > 0)
    src = np.concatenate([np.arange(len(beta)), np.nonzero(kink)[0]])
    sgn = np.concatenate([np.ones(len(beta)), -np.ones(int(kink.sum()))])
    lz = np.where(kink[src], 0.0, np.where(sgn > 0, lo[src], 0.0))
    uz = np.where(kink[src], np.where(sgn > 0, hi[src], -lo[src]), hi[src])
    c = np.where(kink[src], beta[src], np.where(lo[src] >= 0, beta[src], np.where(hi[src] <= 0, -beta[src],
                                                                                  0.0)))
    Bz = B[:, src] * sgn
    z = np.where(kink[src], np.maximum(sgn * x0[src], 0.0), x0[src])
    z = np.clip(z, lz, uz)
    span = np.where(np.isfinite(uz - lz), uz - lz, 1.0)
    xtol = 1e-12 * span
    gscale = 1e-10 * max(1.0, float(np.abs(2.0 * (Bz.T @ b)).max(initial=0.0)),
                         float(np.abs(c).max(initial=0.0)),
                         2.0 * float(np.abs(Bz).max(initial=0.0)) ** 2 * Bz.shape[0]
                         * max(1.0, float(np.abs(z).max(initial=0.0))))
    free = (z > lz) & (z < uz)
    status, it = 1, 0
    for it in range(1, maxit + 1):
        F = np.nonzero(free)[0]
        step_done = True
        if len(F):
            BF = Bz[:, F]
            r = b - Bz[:, ~free] @ z[~free]
            U, s, Vt = np.linalg.svd(BF, full_matrices=True)
            rtol = s[0] * max(BF.shape) * np.finfo(float).eps if len(s) and s[0] > 0 else np.inf
            k = int(np.sum(s > rtol))
            Vr, Vn = Vt[:k].T, Vt[k:].T
            cF = c[F]
            cn = Vn @ (Vn.T @ cF)
            zF = z[F]
            if np.linalg.norm(cn) > 1e-12 * (np.linalg.norm(cF) + 1e-300) and np.linalg.norm(cn) > 0:
                d = -cn  # B d = 0 and c.d < 0: go to the first bound
                with np.errstate(divide="ignore", invalid="ignore"):
                    a = np.where(d < 0, (lz[F] - zF) / d, np.where(d > 0, (uz[F] - zF) / d, np.inf))
                j = int(np.argmin(a))
                zF = zF + max(a[j], 0.0) * d
                z[F] = np.clip(zF, lz[F], uz[F])
                z[F[j]] = lz[F[j]] if d[j] < 0 else uz[F[j]]
                free[F[j]] = False
                continue
            y = (U[:, :k].T @ r) / s[:k] - (Vr.T @ cF) / (2.0 * s[:k] ** 2)
            target = Vr @ y + (zF - Vr @ (Vr.T @ zF))
            lo_F, hi_F = lz[F], uz[F]
            out = (target < lo_F - xtol[F]) | (target > hi_F + xtol[F])
            if out.any():
                d = target - zF
                with np.errstate(divide="ignore", invalid="ignore"):
                    a = np.where(target < lo_F, (lo_F - zF) / d,
                                 np.where(target > hi_F, (hi_F - zF) / d, np.inf))
                j = int(np.argmin(a))
                z[F] = np.clip(zF + max(min(a[j], 1.0), 0.0) * d, lo_F, hi_F)
                z[F[j]] = lo_F[j] if target[j] < lo_F[j] else hi_F[j]
                free[F[j]] = False
                step_done = False
            else:
                z[F] = np.clip(target, lo_F, hi_F)
        if not step_done:
            continue
        grad = 2.0 * (Bz.T @ (Bz @ z - b)) + c
        viol = np.where(free, 0.0, np.where(z <= lz, -grad, np.where(z >= uz, grad, 0.0)))
        j = int(np.argmax(viol))
        if viol[j] <= gscale:
            status = 0
            break
        free[j] = True
    x = np.zeros(len(beta))
    np.add.at(x, src, sgn * z)
    return np.clip(x, lo, hi), status, it


def solve_bounded(A, e, *, row_weights=None, lo=None, hi=None, method: Method = "auto",
                  l1=0.0) -> SolveResult:
    """One-shot ``minimize ||W (A w - e)||^2 + sum beta_i |w_i|  subject to  lo <= w <= hi`` (``Solver``).

    A (M, N), e (M,), row_weights (M,), lo/hi (N,) default [0, 1], l1 scalar or (N,).
    """
    _check_method(method)
    return Solver(A, row_weights=row_weights, lo=lo, hi=hi, method=method, l1=l1).solve(e)
