"""The solve's speed paths against scipy's BVLS and against each other: the batch path's blocked product
(``_bvls.take``: g for a block of frames by one matrix product, then per-frame pivoting, chunks in parallel),
the warm start across an occlusion set that changes every frame (the masked H from the rows' nonzeros, the
cached Schur complement of the variables outside the stable block), and the per-call path."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from facebank import _bvls
from facebank.errors import FacebankError
from facebank.solve import Solver

RTOL = 1e-9


def bank(seed, K=40, N=24, T=300):
    """Sparse bank-like deltas at K markers (3 rows each), smooth weights half at 0, marker noise."""
    rng = np.random.default_rng(seed)
    markers = rng.normal(size=(K, 3))
    centers = markers[rng.integers(0, K, N)]
    fall = np.clip(1 - (np.linalg.norm(markers[None] - centers[:, None], axis=2) / 1.2) ** 2, 0, None)
    A = (fall[:, :, None] * (rng.normal(size=(N, 1, 3)) + 0.3 * rng.normal(size=(N, K, 3)))).reshape(N, 3 * K).T
    t = np.arange(T)[:, None] / 60.0
    W = np.clip(0.9 * np.sin(2 * np.pi * rng.uniform(0.2, 1.5, N) * t + rng.uniform(0, 6.3, N)), 0, 1)
    E = W @ A.T + 0.005 * rng.normal(size=(T, 3 * K))
    rw = np.repeat(rng.uniform(0.5, 2.0, K), 3)
    return np.ascontiguousarray(A), rw, E


def occlude_every_frame(E, K, n_gone, seed=1):
    rng = np.random.default_rng(seed)
    E = E.copy()
    for f in range(len(E)):
        for k in rng.choice(K, n_gone, replace=False):
            E[f, 3 * k:3 * k + 3] = np.nan
    return E


def scipy_objective(A, rw, e, lo, hi):
    ok = ~np.isnan(e)
    B, b = (rw[:, None] * A)[ok], (rw * e)[ok]
    x = lsq_linear(B, b, bounds=(lo, hi), method="bvls", tol=1e-12).x
    r = B @ x - b
    return float(r @ r)


def objective(A, rw, e, w):
    ok = ~np.isnan(e)
    r = (rw * (A @ w - e))[ok]
    return float(r @ r)


@pytest.mark.parametrize("n_gone", [0, 3, 25])  # none; a few (H downdated); most (H rebuilt from the rest)
def test_warm_start_across_changing_occlusion_matches_scipy(n_gone):
    A, rw, E = bank(n_gone, T=120)
    E = occlude_every_frame(E, 40, n_gone)
    N = A.shape[1]
    lo, hi = np.zeros(N), np.ones(N)
    s = Solver(A, row_weights=rw)
    cold = Solver(A, row_weights=rw)
    assert s.path == "normal"
    for e in E:
        r = s.solve(e)  # warm: the previous frame's active set, factor and cached Schur entries
        cold.reset()
        rc = cold.solve(e)
        ref = scipy_objective(A, rw, e, lo, hi)
        got = objective(A, rw, e, r.weights)
        assert got <= ref * (1 + RTOL) + 1e-14, (got, ref)
        assert abs(r.objective - got) <= RTOL * max(got, 1e-12)
        assert abs(objective(A, rw, e, rc.weights) - got) <= RTOL * max(got, 1e-12)


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_blocks_equal_per_call(threads):
    import numba

    A, rw, E = bank(7, T=2 * _bvls.BLOCK * 3 + 17)  # blocks that do not divide the chunks
    E = occlude_every_frame(E, 40, 2)
    E[40] = np.nan  # a frame without data
    N = A.shape[1]
    lo = np.zeros(N)
    lo[3] = -0.5  # an L1 kink variable
    s = Solver(A, row_weights=rw, lo=lo, l1=0.01)
    prev = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        take = s.solve_take(E)
    finally:
        numba.set_num_threads(prev)
    s.reset()
    seq = [s.solve(e) for e in E]
    np.testing.assert_allclose(take.weights, np.array([r.weights for r in seq]), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(take.status, [r.status for r in seq])
    np.testing.assert_allclose(take.objective, [r.objective for r in seq], rtol=1e-10, atol=1e-14)
    assert (take.status[np.arange(len(E)) != 40] == 0).all() and take.status[40] == 2


def test_batch_matches_scipy_objective():
    A, rw, E = bank(3, T=200)
    N = A.shape[1]
    s = Solver(A, row_weights=rw)
    take = s.solve_take(E)
    lo, hi = np.zeros(N), np.ones(N)
    for f in range(0, len(E), 9):
        ref = scipy_objective(A, rw, E[f], lo, hi)
        got = objective(A, rw, E[f], take.weights[f])
        assert got <= ref * (1 + RTOL) + 1e-14
        assert abs(take.objective[f] - got) <= RTOL * max(got, 1e-12)


def test_frame_with_given_data_term_equals_frame():
    # the frame kernel given g's data term formed outside (the batch path) equals it forming the term itself
    A, rw, E = bank(11, T=60)
    E = occlude_every_frame(E, 40, 4)
    a, b = Solver(A, row_weights=rw), Solver(A, row_weights=rw)
    m, n = a._SI[1], a._SI[2]
    rows = a._SI[_bvls._IH:_bvls._IH + m]
    for e in E:
        we = np.where(np.isnan(e[rows]), 0.0, rw[rows] * e[rows])
        out_a, out_b = np.empty(n), np.empty(n)
        ra = _bvls.frame(e, out_a, a._S, a._SI, a._fw, a._iw, np.zeros(0))
        rb = _bvls.frame(e, out_b, b._S, b._SI, b._fw, b._iw, we @ a._Aw)
        assert ra[0] == rb[0] == 0
        np.testing.assert_allclose(out_b, out_a, rtol=0, atol=1e-12)
        # the objective is const + x.Hx - 2 g.x: round-off relative to ||W e||^2
        assert abs(ra[2] - rb[2]) <= 1e-12 * np.nansum((rw * e) ** 2)


def test_live_and_batch_paths_share_one_frame_kernel():
    # the large kernel compiles once per process: a live solve and the batch path call the same
    # specialisation, read-only, strided, float32 and list input included
    A, rw, E = bank(13, T=80)
    a, b = Solver(A, row_weights=rw), Solver(A, row_weights=rw)
    Er = E.copy()
    Er.flags.writeable = False
    take = a.solve_take(Er)
    strided = np.repeat(E, 2, axis=1)[:, ::2]
    for f in range(len(E)):
        for x in (E[f], strided[f], Er[f], E[f].tolist()):
            np.testing.assert_allclose(b.solve(x).weights, take.weights[f], rtol=0, atol=1e-9)
    assert len(_bvls.frame.overloads) == 1, list(_bvls.frame.overloads)
    assert len(_bvls.take.overloads) == 1, list(_bvls.take.overloads)


def test_solve_rejects_bad_frames_on_the_fast_path():
    A, rw, E = bank(14, T=5)
    s = Solver(A, row_weights=rw)
    s.solve(E[0])  # the compiled entry is in use from here on
    with pytest.raises(FacebankError, match=r"e must have shape \(120,\), got \(\)"):
        s.solve(1.0)
    with pytest.raises(FacebankError, match=r"e must have shape \(120,\), got \(1, 120\)"):
        s.solve(E[:1])
    with pytest.raises(FacebankError, match=r"e\[7\] is inf"):
        s.solve(np.where(np.arange(120) == 7, np.inf, E[1]))
    r = s.solve(E[1].astype(np.float32))
    assert r.status == 0 and r.weights.dtype == np.float64
