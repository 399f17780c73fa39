"""facebank.solve: the L1 prior and the nuisance rigid columns against an exact scipy reference, and the
batch solve equal to the per-frame sequence whatever the thread count."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from facebank import Binding, FacebankError
from facebank.solve import RIGID_COLUMNS, Solver, rigid_columns

RTOL = 1e-9  # objective, relative (the exactness bar)
ROOT = Path(__file__).resolve().parents[1]


# ---- the reference: scipy's BVLS per orthant

def reference(A, e, rw, lo, hi, beta, R=None, held=None):
    """``min ||W(A w + R nu - e)||^2 + sum beta |w|`` over the present rows, lo <= w <= hi, nu free,
    with ``held`` {j: value} fixed: scipy's BVLS on every orthant of the weights with lo < 0 < hi (there
    the L1 term is linear, c = beta*sign, and with B = [WA WR] of full column rank it is absorbed exactly
    into the right-hand side: ||B x - b||^2 + c.x = ||B x - (b - u)||^2 + const, B^T u = c/2).
    Returns (w, nu, objective)."""
    ok = ~np.isnan(e)
    N = A.shape[1]
    lo = np.broadcast_to(lo, N).astype(float)
    hi = np.broadcast_to(hi, N).astype(float)
    beta = np.broadcast_to(beta, N).astype(float)
    held = held or {}
    fx = np.array(sorted(held), dtype=int)
    fv = np.array([held[j] for j in fx], dtype=float)
    free = np.setdiff1d(np.arange(N), fx)
    WA, b = (rw[:, None] * A)[ok], (rw * e)[ok]
    b = b - WA[:, fx] @ fv
    nr = 0 if R is None else R.shape[1]
    B = WA[:, free] if R is None else np.hstack([WA[:, free], (rw[:, None] * R)[ok]])
    assert np.linalg.matrix_rank(B) == B.shape[1], "reference needs full column rank"
    lf, hf, bf = lo[free], hi[free], beta[free]
    kink = np.nonzero((bf > 0) & (lf < 0) & (hf > 0))[0]
    G = np.linalg.inv(B.T @ B)
    best = None
    for signs in itertools.product([1.0, -1.0], repeat=len(kink)):
        ll, hh = lf.copy(), hf.copy()
        sg = np.where(lf >= 0, 1.0, np.where(hf <= 0, -1.0, 0.0))
        for j, s in zip(kink, signs):
            sg[j] = s
            if s > 0:
                ll[j] = 0.0
            else:
                hh[j] = 0.0
        u = B @ (G @ np.concatenate([bf * sg, np.zeros(nr)])) / 2.0
        bounds = (np.concatenate([ll, np.full(nr, -np.inf)]), np.concatenate([hh, np.full(nr, np.inf)]))
        res = lsq_linear(B, b - u, bounds=bounds, method="bvls", tol=1e-13)
        r = B @ res.x - b
        f = float(r @ r + bf @ np.abs(res.x[:len(free)]))
        if best is None or f < best[0]:
            best = (f, res.x)
    f, x = best
    w = np.zeros(N)
    w[free], w[fx] = x[:len(free)], fv
    return w, x[len(free):], f + float(beta[fx] @ np.abs(fv))


def objective(A, e, rw, beta, w, R=None, nu=None):
    ok = ~np.isnan(e)
    pred = A @ w + (R @ nu if R is not None else 0.0)
    r = (rw * (pred - e))[ok]
    return float(r @ r + np.broadcast_to(beta, len(w)) @ np.abs(w))


def problem(seed, K=30, N=10, density=0.6, noise=0.05):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3 * K, N)) * (rng.random((3 * K, N)) < density)
    rw = rng.uniform(0.5, 2.0, 3 * K)
    lo, hi = np.zeros(N), np.ones(N)
    lo[[1, 4, 6]] = [-0.8, -0.5, -1.0]  # shapes allowed below 0
    lo[3], hi[3] = -1.0, 0.0  # one allowed only below 0
    pts = rng.normal(size=(K, 3))
    return rng, A, rw, lo, hi, pts


def frame(rng, A, R=None, noise=0.05, gaps=0.0):
    w = rng.uniform(-0.6, 1.1, A.shape[1])
    e = A @ w + noise * rng.normal(size=len(A))
    if R is not None:
        e += R @ (0.05 * rng.normal(size=R.shape[1]))
    if gaps:
        e[rng.random(len(e)) < gaps] = np.nan
    return e


def assert_exact(res, A, e, rw, lo, hi, beta, R=None, held=None):
    _, _, ref = reference(A, e, rw, lo, hi, beta, R, held)
    got = objective(A, e, rw, beta, res.weights, R, res.rigid)
    assert got <= ref * (1 + RTOL) + 1e-13
    assert res.objective == pytest.approx(ref, rel=RTOL, abs=1e-13)
    assert np.all(res.weights >= lo) and np.all(res.weights <= hi)


# ---- known answers on both paths

class _TermsSuite:
    method = "normal"

    def solver(self, A, **kw):
        s = Solver(A, method=self.method, **kw)
        assert s.path == self.method
        return s

    @pytest.mark.parametrize("beta", [0.05, 0.4, 3.0])
    def test_l1_known_answers(self, beta):
        rng, A, rw, lo, hi, _ = problem(1)
        s = self.solver(A, row_weights=rw, lo=lo, hi=hi, l1=beta)
        for k in range(12):
            e = frame(rng, A)
            res = s.solve(e)
            assert res.status == 0 and res.rigid is None
            assert_exact(res, A, e, rw, lo, hi, beta)

    def test_l1_per_expression_and_rigid(self):
        rng, A, rw, lo, hi, pts = problem(2)
        beta = np.linspace(0.0, 0.8, A.shape[1])
        s = self.solver(A, row_weights=rw, lo=lo, hi=hi, l1=beta, rigid=True, points=pts)
        R = rigid_columns(pts, 3)
        for k in range(12):
            e = frame(rng, A, R, gaps=0.15 if k % 2 else 0.0)
            res = s.solve(e)
            assert res.status == 0 and res.rigid.shape == (6,)
            assert_exact(res, A, e, rw, lo, hi, beta, R)

    def test_large_l1_gives_zero(self):
        rng, A, rw, lo, hi, _ = problem(3)
        e = frame(rng, A)
        res = self.solver(A, row_weights=rw, lo=lo, hi=hi, l1=1e6).solve(e)
        np.testing.assert_array_equal(res.weights, 0.0)
        r = rw * e
        assert res.objective == pytest.approx(r @ r, rel=1e-12)

    def test_l1_zero_is_the_plain_solve(self):
        rng, A, rw, lo, hi, _ = problem(4)
        e = frame(rng, A)
        a = self.solver(A, row_weights=rw, lo=lo, hi=hi, l1=0.0).solve(e)
        b = self.solver(A, row_weights=rw, lo=lo, hi=hi).solve(e)
        np.testing.assert_allclose(a.weights, b.weights, atol=1e-10)
        ref = lsq_linear(rw[:, None] * A, rw * e, bounds=(lo, hi), method="bvls", tol=1e-13).x
        np.testing.assert_allclose(a.weights, ref, atol=1e-8)

    def test_pure_head_motion_is_absorbed(self):
        rng, A, rw, lo, hi, pts = problem(5)
        R = rigid_columns(pts, 3)
        nu = np.array([0.01, -0.02, 0.015, 0.3, -0.1, 0.2])
        s = self.solver(A, row_weights=rw, lo=lo, hi=hi, rigid=True, points=pts, l1=0.01)
        e = R @ nu
        res = s.solve(e)
        np.testing.assert_allclose(res.weights, 0.0, atol=1e-10)
        np.testing.assert_allclose(res.rigid, nu, atol=1e-10)  # radians, then model units
        assert res.objective <= 1e-13 * float((rw * e) @ (rw * e))

    def test_smoothness_with_terms_matches_stacked_system(self):
        rng, A, rw, lo, hi, pts = problem(6)
        mu, beta = 0.6, 0.2
        R = rigid_columns(pts, 3)
        s = self.solver(A, row_weights=rw, lo=lo, hi=hi, l1=beta, rigid=True, points=pts, smoothness=mu)
        wprev = np.clip(rng.uniform(-0.5, 1.0, A.shape[1]), lo, hi)
        for k in range(4):
            e = frame(rng, A, R)
            res = s.solve(e, x0=wprev if k == 0 else None)
            N = A.shape[1]
            As = np.vstack([A, mu * np.eye(N)])
            es = np.concatenate([e, mu * wprev])
            rws = np.concatenate([rw, np.ones(N)])
            Rs = np.vstack([R, np.zeros((N, 6))])
            assert_exact(res, As, es, rws, lo, hi, beta, Rs)
            wprev = res.weights


class TestTermsNormal(_TermsSuite):
    method = "normal"


class TestTermsLsq(_TermsSuite):
    method = "lsq"


# ---- rigid columns

def test_rigid_columns_layout_and_units():
    pts = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [-1.0, -2.0, -3.0]])  # centroid 0
    R = rigid_columns(pts, 3)
    assert R.shape == (12, 6)
    # a small rotation about z by angle a moves (0, 2, 0) by a * (-2, 0, 0)
    np.testing.assert_allclose(R[3:6, 2], [-2.0, 0, 0])
    np.testing.assert_allclose(R[0:3, 1], [0, 0, -1.0])  # e_y x (1, 0, 0) = (0, 0, -1)
    np.testing.assert_allclose(R[:, 3], np.tile([1.0, 0, 0], 4))
    R2 = rigid_columns(pts, 2)
    assert R2.shape == (8, 4)
    np.testing.assert_allclose(R2[2:4], [[-2.0, 0.0, 1, 0], [0.0, 2.0, 0, 1]])


def test_real_small_rotation_recovered_from_positions():
    rng, A, rw, lo, hi, pts = problem(7)
    a = 2e-3  # rad about y, plus a shift
    c, s_ = np.cos(a), np.sin(a)
    Ry = np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])
    cen = pts.mean(axis=0)
    moved = (pts - cen) @ Ry.T + cen + [0.01, 0.02, -0.03]
    s = Solver(A, row_weights=rw, lo=lo, hi=hi, rigid=True, points=pts)
    res = s.solve((moved - pts).ravel())
    np.testing.assert_allclose(res.rigid, [0, a, 0, 0.01, 0.02, -0.03], atol=1e-5)  # first order in a
    assert s.rigid_names == RIGID_COLUMNS[3]


def test_rigid_2d_with_scale():
    rng = np.random.default_rng(8)
    K, N = 25, 6
    A = rng.normal(size=(2 * K, N))
    pts = rng.normal(size=(K, 3))
    s = Solver(A, rigid=True, points=pts, l1=0.02)
    R = rigid_columns(pts, 2)
    nu = np.array([0.01, 0.03, -0.2, 0.1])
    w = np.array([0.5, 0, 0.2, 0, 0.9, 0])
    e = A @ w + R @ nu + 0.01 * rng.normal(size=2 * K)
    res = s.solve(e)
    assert res.rigid.shape == (4,) and s.rigid_names == ("rot_z", "scale", "t_x", "t_y")
    assert_exact(res, A, e, np.ones(2 * K), 0.0, 1.0, 0.02, R)


def test_rigid_columns_are_well_conditioned():
    # a face-sized layout in cm: unscaled rotation columns would be ~10x the deltas
    rng = np.random.default_rng(9)
    K, N = 40, 20
    pts = rng.normal(size=(K, 3)) * [8.0, 10.0, 4.0]
    A = 0.3 * rng.normal(size=(3 * K, N)) * (rng.random((3 * K, N)) < 0.4)
    s = Solver(A, rigid=True, points=pts)
    plain = Solver(A)
    R = rigid_columns(pts, 3)
    H_raw = np.hstack([A, R]).T @ np.hstack([A, R])
    assert s.condition < np.linalg.cond(H_raw) / 10
    assert s.condition < 50 * plain.condition


# ---- missing rows, held values, warm start

def test_gap_hiding_an_expression_keeps_it_under_l1():
    rng, A, rw, lo, hi, pts = problem(10)
    A[:, 2] = 0.0
    A[12:15, 2] = 1.0  # only marker 4 sees expression 2
    for method in ("normal", "lsq"):
        s = Solver(A, row_weights=rw, lo=lo, hi=hi, l1=0.3, rigid=True, points=pts, method=method)
        e = A @ np.full(A.shape[1], 0.6) + 0.01 * rng.normal(size=len(A))
        first = s.solve(e)
        assert first.weights[2] > 0.3
        e2 = frame(rng, A, rigid_columns(pts, 3))
        e2[12:15] = np.nan
        res = s.solve(e2)
        assert res.status == 0 and s.last_held == (2,)
        assert res.weights[2] == first.weights[2]  # held, not pulled to 0 by the prior
        assert_exact(res, A, e2, rw, lo, hi, 0.3, rigid_columns(pts, 3), held={2: first.weights[2]})


def test_with_bounds_keeps_terms():
    rng, A, rw, lo, hi, pts = problem(11)
    s = Solver(A, row_weights=rw, lo=lo, hi=hi, l1=0.2, rigid=True, points=pts)
    lo2 = lo.copy()
    lo2[0] = -0.5
    s2 = s.with_bounds(lo=lo2)
    assert s2.rigid and np.all(s2.l1 == 0.2)
    e = frame(rng, A, rigid_columns(pts, 3))
    assert_exact(s2.solve(e), A, e, rw, lo2, hi, 0.2, rigid_columns(pts, 3))


def test_warm_start_equals_cold_with_terms():
    rng, A, rw, lo, hi, pts = problem(12)
    kw = dict(row_weights=rw, lo=lo, hi=hi, l1=0.25, rigid=True, points=pts)
    warm = Solver(A, **kw)
    for t in range(30):
        e = frame(rng, A, rigid_columns(pts, 3), gaps=0.1 if t % 4 == 0 else 0.0)
        a = warm.solve(e)
        b = Solver(A, **kw).solve(e)
        assert a.objective == pytest.approx(b.objective, rel=1e-10)
        np.testing.assert_allclose(a.weights, b.weights, atol=1e-9)
        np.testing.assert_allclose(a.rigid, b.rigid, atol=1e-9)


from test_solve import tiny_bank  # noqa: E402  (the same random bank as the plain solve's tests)


@pytest.mark.parametrize("dims", [2, 3])
def test_from_binding_with_terms(dims):
    bank = tiny_bank(30)
    binding = Binding.from_vertices(np.arange(0, 40, 2), weights=np.linspace(0.5, 2, 20))
    s = Solver.from_binding(bank, binding, dims=dims, l1=0.05, rigid=True)
    A = binding.design(bank, dims)
    R = rigid_columns(binding.points(bank.neutral), dims)
    rng = np.random.default_rng(0)
    e = A @ np.array([0.0, 0.3, 1.0, 0.0, 0.7, 0.2]) + 0.01 * rng.normal(size=len(A))
    assert_exact(s.solve(e), A, e, binding.row_weights(dims), bank.lo, bank.hi, 0.05, R)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n_markers=st.integers(8, 30), n_expr=st.integers(1, 10),
       sparsity=st.floats(0.0, 0.8), dims=st.sampled_from([2, 3]), beta=st.sampled_from([0.0, 0.01, 0.3]),
       rigid=st.booleans(), neg=st.booleans(), gap=st.booleans(), method=st.sampled_from(["auto", "normal"]))
def test_random_banks_property(seed, n_markers, n_expr, sparsity, dims, beta, rigid, neg, gap, method):
    bank = tiny_bank(seed, V=40, N=n_expr, sparsity=sparsity)
    rng = np.random.default_rng(seed + 1)
    binding = Binding.from_vertices(rng.choice(40, n_markers, replace=False),
                                    weights=rng.uniform(0.1, 2, n_markers))
    A = binding.design(bank, dims)
    rw = binding.row_weights(dims)
    lo = np.where(rng.random(n_expr) < 0.5, -rng.uniform(0.1, 1.0, n_expr), 0.0) if neg else np.zeros(n_expr)
    hi = np.ones(n_expr)
    R = rigid_columns(binding.points(bank.neutral), dims) if rigid else None
    e = A @ rng.uniform(-0.5, 1.3, n_expr) + 0.05 * rng.normal(size=len(A))
    if R is not None:
        e += R @ (0.05 * rng.normal(size=R.shape[1]))
    if gap:
        e[rng.random(len(e)) < 0.2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        s = Solver.from_binding(bank, binding, dims=dims, method=method, l1=beta, rigid=rigid, lo=lo, hi=hi)
    res = s.solve(e)
    if np.isnan(e).all():
        assert res.status == 2
        return
    assert res.status == 0
    got = objective(A, e, rw, beta, res.weights, R, res.rigid)
    assert res.objective == pytest.approx(got, rel=1e-8, abs=1e-12)
    ok = ~np.isnan(e)
    B = np.hstack([A, R])[ok] if rigid else A[ok]
    held = {j: res.weights[j] for j in set(s.unidentifiable) | set(s.last_held)}
    keep = [j for j in range(n_expr) if j not in held]
    if np.linalg.matrix_rank(B[:, keep + list(range(n_expr, B.shape[1]))]) == len(keep) + B.shape[1] - n_expr:
        _, _, ref = reference(A, e, rw, lo, hi, beta, R, held)
        assert got <= ref * (1 + RTOL) + 1e-12
        assert got >= ref * (1 - RTOL) - 1e-12


# ---- errors at the public boundary

def test_term_errors():
    rng, A, rw, lo, hi, pts = problem(40)
    with pytest.raises(FacebankError, match=r"l1 must be finite and >= 0"):
        Solver(A, l1=-0.1)
    with pytest.raises(FacebankError, match=r"l1 must have shape \(10,\), got \(3,\)"):
        Solver(A, l1=[0.1, 0.2, 0.3])
    with pytest.raises(FacebankError, match=r"rigid=True needs points"):
        Solver(A, rigid=True)
    with pytest.raises(FacebankError,
                       match=r"points must have shape \(K, 3\) with K\*D = 90 rows.*got \(7, 3\)"):
        Solver(A, rigid=True, points=np.zeros((7, 3)))
    with pytest.raises(FacebankError, match=r"rigid must be True or False, got 'yes'"):
        Solver(A, rigid="yes")


# ---- the batch solve: per-frame results, whatever the thread count

def _take_problem():
    """1,000 frames; gaps hide expressions across chunk boundaries, an empty frame and lsq frames inside
    a hidden span, a hidden span from frame 0 (its held value is the one from before the take)."""
    rng = np.random.default_rng(0)
    K, N = 24, 9
    A = rng.normal(size=(3 * K, N)) * (rng.random((3 * K, N)) < 0.7)
    A[:, 3] = 0.0
    A[0:3, 3] = [0.5, 1.0, -0.4]  # only marker 0 sees expression 3
    A[:, 6] = 0.0
    A[9:12, 6] = [1.0, 0.3, 0.2]  # only marker 3 sees expression 6
    rw = rng.uniform(0.5, 2.0, 3 * K)
    pts = rng.normal(size=(K, 3))
    T = 1000
    t = np.arange(T)[:, None]
    Wt = np.clip(0.5 + 0.6 * np.sin(2 * np.pi * (t / 150.0 + rng.random(N))), 0, 1)
    E = Wt @ A.T + 0.02 * rng.normal(size=(T, 3 * K))
    E[200:300, 0:3] = np.nan  # expression 3 unseen; chunk edges at 200 and 250 for 1, 2, 4 threads
    E[0:70, 9:12] = np.nan  # expression 6 unseen from the start (edge at 66 with 15 chunks)
    E[480:640, 9:12] = np.nan  # and across 500 / 533 / 600 / 625
    E[260] = np.nan  # a frame without data inside the hidden span
    E[230, 9:] = np.nan  # too few rows: the lsq path, inside the hidden span
    E[610, 6:] = np.nan
    E[rng.random(E.shape) < 0.03] = np.nan
    e_pre = Wt[0] @ A.T + 0.3 * A[:, 3] + 0.4 * A[:, 6]  # the state before the take is not the rest
    return dict(A=A, rw=rw, pts=pts, E=E, e_pre=e_pre)


CONFIGS = {"plain": {}, "l1": {"l1": 0.05}, "l1_rigid": {"l1": 0.05, "rigid": True},
           "neg_l1_rigid": {"l1": 0.1, "rigid": True, "lo": "neg"}}


def _solver(P, cfg):
    kw = dict(CONFIGS[cfg])
    if kw.get("lo") == "neg":
        kw["lo"] = np.where(np.arange(P["A"].shape[1]) % 2 == 0, -0.5, 0.0)
    if kw.get("rigid"):
        kw["points"] = P["pts"]
    return Solver(P["A"], row_weights=P["rw"], method="normal", **kw)


_CHILD = """
import json, sys, numpy as np
sys.path.insert(0, {tests!r})
import numba
from test_solve_terms import _take_problem, _solver, CONFIGS
P = _take_problem()
out = {{"threads": numba.get_num_threads()}}
for cfg in CONFIGS:
    s = _solver(P, cfg)
    s.solve(P["e_pre"])
    r = s.solve_take(P["E"])
    out[cfg] = dict(w=r.weights.tolist(), status=r.status.tolist(), obj=r.objective.tolist(),
                    paths=r.paths.tolist(), held=r.held.tolist(),
                    rigid=None if r.rigid is None else r.rigid.tolist(),
                    after=s.solve(P["E"][-1]).weights.tolist())
np.save({out!r}, np.array(json.dumps(out)))
"""


@pytest.fixture(scope="module")
def sequential():
    P = _take_problem()
    seq = {}
    for cfg in CONFIGS:
        s = _solver(P, cfg)
        s.solve(P["e_pre"])
        seq[cfg] = [s.solve(e) for e in P["E"]]
    return P, seq


def _sequential_held(P, cfg):
    s = _solver(P, cfg)
    s.solve(P["e_pre"])
    held = np.zeros((len(P["E"]), P["A"].shape[1]), bool)
    for t, e in enumerate(P["E"]):
        r = s.solve(e)
        if r.status != 2:
            held[t, list(s.last_held)] = True
    return held


@pytest.mark.parametrize("threads", [1, 2, 4])
def test_solve_take_equals_sequence_for_any_thread_count(threads, sequential, tmp_path):
    P, seq = sequential
    out = tmp_path / "out.npy"
    env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
    code = _CHILD.format(tests=str(ROOT / "tests"), out=str(out))
    subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=ROOT, timeout=600)
    got = json.loads(str(np.load(out)))
    assert got["threads"] == threads
    for cfg, rs in seq.items():
        g = got[cfg]
        W = np.array([r.weights for r in rs])
        np.testing.assert_allclose(np.array(g["w"]), W, rtol=0, atol=1e-12, err_msg=cfg)
        assert g["status"] == [r.status for r in rs], cfg
        assert g["paths"] == [r.path for r in rs], cfg
        # the objective is const + x.(Hx - 2g): round-off of const, whose factorisation differs
        np.testing.assert_allclose(g["obj"], [r.objective for r in rs], rtol=1e-10, err_msg=cfg)
        if CONFIGS[cfg].get("rigid"):
            np.testing.assert_allclose(np.array(g["rigid"]), [r.rigid for r in rs], rtol=0, atol=1e-12)
        else:
            assert g["rigid"] is None
        # the solver's state after the take is that after its last frame
        s = _solver(P, cfg)
        s.solve(P["e_pre"])
        for e in P["E"]:
            s.solve(e)
        np.testing.assert_allclose(g["after"], s.solve(P["E"][-1]).weights, atol=1e-12)
    held = np.array(got["plain"]["held"])
    np.testing.assert_array_equal(held, _sequential_held(P, "plain"))
    assert held[200:300, 3].sum() == 99 and held[0:70, 6].all()  # 260 has no data


def test_take_reports_per_frame_status_and_path():
    P = _take_problem()
    s = _solver(P, "l1_rigid")
    r = s.solve_take(P["E"])
    assert r.status.shape == (1000,) and r.paths.shape == (1000,)
    assert r.status[260] == 2 and r.paths[260] == "rest"
    assert r.paths[230] == "lsq" and r.paths[610] == "lsq" and r.status[230] == 0
    assert (r.paths == "normal").sum() == 997
    assert "2 solved on the lsq path" in r.message and "1 without data" in r.message
    assert r.rigid.shape == (1000, 6) and r.weights.shape == (1000, 9) and r.weights.flags.c_contiguous
    # the held expression keeps the value of the frame before the gap, through the empty frame
    np.testing.assert_array_equal(r.weights[200:300, 3][r.status[200:300] == 0], r.weights[199, 3])
    # sequential paths (smoothness) report the same fields
    s2 = Solver(P["A"], row_weights=P["rw"], smoothness=0.1, l1=0.05, rigid=True, points=P["pts"])
    r2 = s2.solve_take(P["E"][:300])
    assert r2.paths[260] == "rest" and r2.rigid.shape == (300, 6) and r2.held.shape == (300, 9)
    s3 = Solver(P["A"], row_weights=P["rw"], method="lsq", l1=0.05, rigid=True, points=P["pts"])
    r3 = s3.solve(np.full(P["A"].shape[0], np.nan))
    assert r3.status == 2 and r3.weights.shape == (9,) and r3.rigid.shape == (6,)
    r4 = s3.solve_take(P["E"][250:270])
    assert r4.paths[10] == "rest" and (r4.paths[:10] == "lsq").all() and r4.held[0, 3]
