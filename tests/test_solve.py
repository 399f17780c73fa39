"""facebank.solve: known answers against scipy's BVLS, KKT properties on random banks, edge paths."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from facebank import Bank, Binding, FacebankError
from facebank.solve import Solver, SolveResult, TakeSolveResult, solve_bounded

RTOL = 1e-9  # objective, relative (the exactness bar)


def problem(seed, M=90, N=12, density=0.6, noise=0.02, frac_zero=0.5):
    """A random bank-like system: sparse deltas, weights half at 0, noisy targets."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(M, N)) * (rng.random((M, N)) < density)
    w = rng.uniform(0, 1.2, N) * (rng.random(N) > frac_zero)
    e = A @ np.clip(w, 0, 1) + noise * rng.normal(size=M)
    rw = rng.uniform(0.5, 2.0, M)
    return A, e, rw


def reference(A, e, rw=None, lo=0.0, hi=1.0):
    """scipy's BVLS on the weighted system over the present rows: (weights, objective)."""
    rw = np.ones(len(e)) if rw is None else rw
    ok = ~np.isnan(e)
    WA, We = (rw[:, None] * A)[ok], (rw * e)[ok]
    lo = np.broadcast_to(lo, A.shape[1]).astype(float)
    hi = np.broadcast_to(hi, A.shape[1]).astype(float)
    res = lsq_linear(WA, We, bounds=(lo, hi), method="bvls", tol=1e-12)
    r = WA @ res.x - We
    return res.x, float(r @ r)


def objective(A, e, rw, w):
    ok = ~np.isnan(e)
    r = (rw * (A @ w - e))[ok]
    return float(r @ r)


def assert_kkt(A, e, rw, lo, hi, w, tol=1e-7):
    ok = ~np.isnan(e)
    WA = (rw[:, None] * A)[ok]
    y = WA.T @ (WA @ w - (rw * e)[ok])  # half the gradient
    scale = tol * (1 + np.abs(WA.T @ (rw * e)[ok]).max() + np.abs(WA.T @ WA).max())
    assert np.all(w >= lo) and np.all(w <= hi)
    free = (w > lo) & (w < hi)
    assert np.all(np.abs(y[free]) <= scale)
    assert np.all(y[w <= lo] >= -scale)
    assert np.all(y[w >= hi] <= scale)


def assert_matches(res, A, e, rw, lo=0.0, hi=1.0, unique=True):
    ref_w, ref_obj = reference(A, e, rw, lo, hi)
    got = objective(A, e, rw, res.weights)
    assert got <= ref_obj * (1 + RTOL) + 1e-14
    assert res.objective == pytest.approx(ref_obj, rel=RTOL, abs=1e-13)
    if unique:
        np.testing.assert_allclose(res.weights, ref_w, atol=1e-7)


class _MethodSuite:
    """Known answers for one path; subclasses set ``method``."""

    method = "auto"

    def solver(self, A, **kw):
        s = Solver(A, method=self.method, **kw)
        assert s.path == self.method
        return s

    @pytest.mark.parametrize("seed", range(6))
    def test_known_answers(self, seed):
        A, e, rw = problem(seed)
        res = self.solver(A, row_weights=rw).solve(e)
        assert isinstance(res, SolveResult)
        assert res.success and res.status == 0 and res.path == self.method
        assert_matches(res, A, e, rw)

    def test_general_bounds(self):
        A, e, rw = problem(10, N=10)
        lo = np.linspace(-1, 0.2, 10)
        hi = lo + np.linspace(0.1, 2.0, 10)
        res = self.solver(A, row_weights=rw, lo=lo, hi=hi).solve(3 * e)
        assert_matches(res, A, 3 * e, rw, lo, hi)

    def test_nan_rows(self):
        A, e, rw = problem(11, M=120)
        s = self.solver(A, row_weights=rw)
        for drop in ([0, 1, 2], list(range(30, 60)), list(range(0, 120, 2))):
            e2 = e.copy()
            e2[drop] = np.nan
            res = s.solve(e2)
            assert res.status == 0
            assert_matches(res, A, e2, rw)
        # a frame without gaps after gapped ones
        assert_matches(s.solve(e), A, e, rw)

    def test_warm_start_equals_cold(self):
        A, e, rw = problem(12)
        rng = np.random.default_rng(0)
        frames = [e + 0.3 * np.sin(0.2 * t) * A[:, t % A.shape[1]] + 0.01 * rng.normal(size=len(e))
                  for t in range(25)]
        warm = self.solver(A, row_weights=rw)
        for f in frames:
            a = warm.solve(f)
            cold = self.solver(A, row_weights=rw).solve(f)
            assert a.objective == pytest.approx(cold.objective, rel=RTOL, abs=1e-13)
            np.testing.assert_allclose(a.weights, cold.weights, atol=1e-8)

    def test_solve_take_equals_per_frame(self):
        A, e, rw = problem(13)
        rng = np.random.default_rng(1)
        E = e + 0.2 * rng.normal(size=(300, len(e))) @ np.diag(rng.random(len(e)))
        E[5, :9] = np.nan
        E[7] = np.nan
        s = self.solver(A, row_weights=rw)
        take = s.solve_take(E)
        assert isinstance(take, TakeSolveResult)
        assert take.weights.shape == (300, A.shape[1]) and take.status.dtype == np.int8
        assert take.status[7] == 2 and (np.delete(take.status, 7) == 0).all()
        s.reset()
        for t in range(len(E)):
            r = s.solve(E[t])
            np.testing.assert_allclose(take.weights[t], r.weights, atol=1e-8)
            assert take.objective[t] == pytest.approx(r.objective, rel=RTOL, abs=1e-13)

    def test_smoothness_matches_stacked_system(self):
        A, e, rw = problem(14)
        mu = 0.7
        s = self.solver(A, row_weights=rw, smoothness=mu)
        w_prev = np.clip(np.random.default_rng(2).uniform(-0.2, 1.2, A.shape[1]), 0, 1)
        for k in range(3):
            res = s.solve(e * (1 + 0.1 * k), x0=w_prev if k == 0 else None)
            ek = e * (1 + 0.1 * k)
            stacked_A = np.vstack([rw[:, None] * A, mu * np.eye(A.shape[1])])
            stacked_e = np.concatenate([rw * ek, mu * w_prev])
            ref = lsq_linear(stacked_A, stacked_e, bounds=(0, 1), method="bvls", tol=1e-12)
            r = stacked_A @ ref.x - stacked_e
            assert res.objective == pytest.approx(r @ r, rel=RTOL)
            np.testing.assert_allclose(res.weights, ref.x, atol=1e-7)
            w_prev = res.weights

    def test_all_nan_frame_is_status_2(self):
        A, e, rw = problem(15)
        s = Solver(A, row_weights=rw, rest=np.full(A.shape[1], 0.25), method=self.method)
        res = s.solve(np.full(len(e), np.nan))
        assert res.status == 2 and not res.success and res.path == "rest"
        assert "no usable data" in res.message
        np.testing.assert_array_equal(res.weights, 0.25)


class TestNormalPath(_MethodSuite):
    method = "normal"


class TestLsqPath(_MethodSuite):
    method = "lsq"


def test_auto_picks_normal_when_well_posed():
    A, e, rw = problem(20, M=300, N=52)
    s = Solver(A, row_weights=rw)
    assert s.path == "normal" and s.condition < 1e10
    assert_matches(s.solve(e), A, e, rw)


def test_underdetermined_uses_lsq():
    A, e, rw = problem(21, M=9, N=20)
    s = Solver(A, row_weights=rw)
    assert s.path == "lsq" and s.condition == np.inf
    res = s.solve(e)
    assert res.path == "lsq" and res.status == 0
    assert_matches(res, A, e, rw, unique=False)


def test_ill_conditioned_uses_lsq():
    A, e, rw = problem(22, M=60, N=8, density=1.0)
    A[:, 7] = A[:, 6] + 1e-7 * np.random.default_rng(0).normal(size=60)
    s = Solver(A, row_weights=rw)
    assert s.condition > 1e10 and s.path == "lsq"
    assert_matches(s.solve(e), A, e, rw, unique=False)


def test_normal_path_frame_falls_back_when_rows_missing():
    A, e, rw = problem(23, M=40, N=12)
    s = Solver(A, row_weights=rw, method="normal")
    e2 = e.copy()
    e2[5:] = np.nan  # 5 rows for 12 unknowns
    res = s.solve(e2)
    assert res.path == "lsq"
    assert_matches(res, A, e2, rw, unique=False)


def test_zero_columns_are_unidentifiable():
    A, e, rw = problem(24, M=60, N=8)
    A[:, [2, 5]] = 0.0
    A[10] = 0.0  # a zero row is dropped silently
    rest = np.full(8, 0.5)
    with pytest.warns(UserWarning, match=r"2 expression\(s\) are unidentifiable.*b2, b5"):
        s = Solver(A, row_weights=rw, rest=rest, names=[f"b{j}" for j in range(8)])
    assert s.unidentifiable == (2, 5)
    res = s.solve(e)
    assert res.unidentifiable == (2, 5)
    assert res.weights[2] == 0.5 and res.weights[5] == 0.5
    assert_matches(res, A, e, rw, unique=False)
    keep = [0, 1, 3, 4, 6, 7]
    ref_w, _ = reference(A[:, keep], e, rw)
    np.testing.assert_allclose(res.weights[keep], ref_w, atol=1e-7)


def test_no_warning_when_all_identifiable():
    A, e, rw = problem(25)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Solver(A, row_weights=rw)


def test_solve_bounded_one_shot():
    A, e, rw = problem(26)
    res = solve_bounded(A, e, row_weights=rw)
    assert_matches(res, A, e, rw)
    assert solve_bounded(A, e, row_weights=rw, method="lsq").path == "lsq"


def tiny_bank(seed, V=40, N=6, sparsity=0.5):
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(V, 3))
    deltas = rng.normal(scale=0.3, size=(N, V, 3)) * (rng.random((N, V, 1)) > sparsity)
    faces = np.array([[i, i + 1, i + 2] for i in range(V - 2)])
    return Bank(names=tuple(f"e{j}" for j in range(N)), neutral=neutral, deltas=deltas,
                face_sizes=np.full(len(faces), 3), face_vertices=faces.ravel())


@pytest.mark.parametrize("dims", [2, 3])
def test_from_binding(dims):
    bank = tiny_bank(30)
    binding = Binding.from_vertices(np.arange(0, 40, 2), weights=np.linspace(0.5, 2, 20))
    s = Solver.from_binding(bank, binding, dims=dims)
    A = binding.design(bank, dims)
    assert s.n_rows == 20 * dims and s.n_expressions == 6 and s.names == bank.names
    w = np.array([0.0, 0.3, 1.0, 0.0, 0.7, 0.2])
    e = A @ w + 0.01 * np.random.default_rng(0).normal(size=len(A))
    res = s.solve(e)
    rw = binding.row_weights(dims)
    assert_matches(res, A, e, rw, unique=np.linalg.matrix_rank(A) == 6)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n_markers=st.integers(3, 30), n_expr=st.integers(1, 14),
       sparsity=st.floats(0.0, 0.9), dims=st.sampled_from([2, 3]), method=st.sampled_from(["auto", "normal"]),
       gap=st.booleans())
def test_random_banks_property(seed, n_markers, n_expr, sparsity, dims, method, gap):
    bank = tiny_bank(seed, V=40, N=n_expr, sparsity=sparsity)
    rng = np.random.default_rng(seed + 1)
    binding = Binding.from_vertices(rng.choice(40, n_markers, replace=False),
                                    weights=rng.uniform(0.1, 2, n_markers))
    A = binding.design(bank, dims)
    rw = binding.row_weights(dims)
    w = rng.uniform(-0.3, 1.3, n_expr)
    e = A @ w + 0.05 * rng.normal(size=len(A))
    if gap:
        e[rng.random(len(e)) < 0.2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        s = Solver.from_binding(bank, binding, dims=dims, method=method)
    res = s.solve(e)
    if np.isnan(e).all():
        assert res.status == 2
        return
    assert res.status == 0
    assert_kkt(A, e, rw, bank.lo, bank.hi, res.weights) if not s.unidentifiable else None
    _, ref_obj = reference(A, e, rw)
    got = objective(A, e, rw, res.weights)
    assert got <= ref_obj * (1 + RTOL) + 1e-12
    assert res.objective == pytest.approx(got, rel=1e-8, abs=1e-12)


# ---- errors at the public boundary

def test_error_messages():
    A, e, rw = problem(40, M=30, N=5)
    with pytest.raises(FacebankError, match=r"unknown method 'fast', expected one of auto, normal, lsq"):
        Solver(A, method="fast")
    with pytest.raises(FacebankError, match=r"unknown method"):
        solve_bounded(A, e, method="qp")
    with pytest.raises(FacebankError, match=r"A must be a 2-D array.*got shape \(30,\)"):
        Solver(A[:, 0])
    bad = A.copy()
    bad[3, 2] = np.nan
    with pytest.raises(FacebankError, match=r"non-finite entry at row 3, column 2"):
        Solver(bad)
    with pytest.raises(FacebankError, match=r"lo > hi for expression 1: lo 2.0 > hi 1.0"):
        Solver(A, lo=[0, 2, 0, 0, 0])
    with pytest.raises(FacebankError, match=r"lo must have shape \(5,\), got \(4,\)"):
        Solver(A, lo=np.zeros(4))
    with pytest.raises(FacebankError, match=r"row_weights must have shape \(30,\), got \(29,\)"):
        Solver(A, row_weights=np.ones(29))
    with pytest.raises(FacebankError, match=r"row_weights must be finite and >= 0"):
        Solver(A, row_weights=-np.ones(30))
    with pytest.raises(FacebankError, match=r"rest 2.0 of expression 0 is outside \[0.0, 1.0\]"):
        Solver(A, rest=[2, 0, 0, 0, 0])
    with pytest.raises(FacebankError, match=r"smoothness must be a finite number >= 0, got -1"):
        Solver(A, smoothness=-1)
    s = Solver(A)
    with pytest.raises(FacebankError, match=r"e must have shape \(30,\), got \(31,\)"):
        s.solve(np.zeros(31))
    e2 = e.copy()
    e2[4] = np.inf
    with pytest.raises(FacebankError, match=r"e\[4\] is inf"):
        s.solve(e2)
    with pytest.raises(FacebankError, match=r"E must have shape \(T, 30\), got \(3, 29\)"):
        s.solve_take(np.zeros((3, 29)))
    with pytest.raises(FacebankError, match=r"x0 must have shape \(5,\)"):
        s.solve(e, x0=np.zeros(3))
    with pytest.raises(FacebankError, match=r"dims must be 2 or 3, got 4"):
        Solver.from_binding(tiny_bank(0), Binding.from_vertices([0, 1, 2]), dims=4)


def test_gap_hiding_an_expression_keeps_its_previous_weight():
    A, e, rw = problem(27, M=90, N=10, density=1.0)
    A[:, 4] = 0.0
    A[60:66, 4] = 1.0  # only rows 60..65 see expression 4
    s = Solver(A, row_weights=rw, method="normal")
    first = s.solve(e)
    e2 = e.copy()
    e2[60:66] = np.nan
    res = s.solve(e2)
    assert res.status == 0 and res.path == "normal"
    assert res.weights[4] == first.weights[4]
    assert_matches(res, A, e2, rw, unique=False)
    # the lsq path does the same
    s2 = Solver(A, row_weights=rw, method="lsq")
    s2.solve(e)
    assert s2.solve(e2).weights[4] == first.weights[4]


def test_take_progress_line(capsys):
    A, e, rw = problem(29)
    take = Solver(A, row_weights=rw).solve_take(np.tile(e, (5, 1)), progress=True)
    assert take.success
    assert "solve: 5/5 frames" in capsys.readouterr().err


def test_take_with_gaps_and_fallback_frames():
    A, e, rw = problem(28, M=60, N=12)
    rng = np.random.default_rng(3)
    E = e + 0.1 * rng.normal(size=(400, 60))
    E[rng.random(E.shape) < 0.05] = np.nan
    E[100:110, 8:] = np.nan  # 8 rows for 12 unknowns: these frames take the lsq path
    s = Solver(A, row_weights=rw)
    take = s.solve_take(E, progress=False)
    assert "10 solved on the lsq path" in take.message
    for t in (0, 50, 105, 399):
        assert_matches(SolveResult(take.weights[t], 0, "", "", 0, take.objective[t], ()), A, E[t], rw,
                       unique=t < 100 or t >= 110)


def test_a_pickled_or_copied_solver_solves_as_the_original():
    # its state arrays hold views (the effective bounds in fw): a copy must rebind them, not detach them
    import copy
    import pickle

    rng = np.random.default_rng(3)
    A = np.abs(rng.normal(size=(60, 20))) * (rng.random((60, 20)) < 0.3)
    E = rng.normal(size=(6, 60))
    s = Solver(A, lo=np.full(20, -1.0), l1=0.05)
    s.solve(E[0])
    for c in (pickle.loads(pickle.dumps(s)), copy.deepcopy(s)):
        c.reset()
        s.reset()
        for e in E:
            np.testing.assert_allclose(c.solve(e).weights, s.solve(e).weights, rtol=0, atol=1e-12)
