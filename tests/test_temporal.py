"""Whole-take solve: the optimum against scipy lsq_linear on the stacked system, bounds, gaps, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear

from facebank.errors import FacebankError
from facebank.temporal import (difference_bands, solve_temporal, stacked_system, temporal_objective,
                               temporal_solve)


def _problem(seed, t=25, m=18, n=8, gaps=True, ill=True):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, n))
    if ill:
        A[:, 1] = A[:, 0] + 1e-3 * rng.standard_normal(m)  # two nearly identical shapes
    truth = np.clip(rng.normal(0.4, 0.5, (t, n)), 0, 1)
    E = truth @ A.T + rng.normal(0, 0.3, (t, m))
    if gaps:
        E[3, :3] = np.nan
        E[10:13, 6:9] = np.nan
    w = rng.uniform(0.5, 2.0, m)
    return A, E, w


def _scipy(A, E, w, first, second, lo=0.0, hi=1.0):
    C, d = stacked_system(A, E, w, first, second)
    res = lsq_linear(C.toarray(), d, bounds=(lo, hi), method="bvls", tol=1e-12, max_iter=5000)
    x = res.x.reshape(E.shape[0], A.shape[1])
    return x, temporal_objective(A, E, x, row_weights=w, first=first, second=second)


@pytest.mark.parametrize("first, second", [(0.0, 0.0), (1.0, 0.0), (0.0, 2.0), (0.5, 1.5), (5.0, 5.0)])
def test_matches_scipy_on_the_stacked_system(first, second):
    A, E, w = _problem(0)
    res = temporal_solve(A, E, row_weights=w, first=first, second=second)
    assert res.success, res.message
    _, f_ref = _scipy(A, E, w, first, second)
    assert res.objective <= f_ref * (1 + 1e-7)
    assert res.objective == pytest.approx(f_ref, rel=1e-7)
    assert res.weights.min() >= 0.0 and res.weights.max() <= 1.0


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), first=st.sampled_from([0.0, 0.3, 2.0]),
       second=st.sampled_from([0.0, 0.5, 3.0]))
def test_property_objective_not_above_scipy(seed, first, second):
    A, E, w = _problem(seed, t=12, m=12, n=6)
    res = temporal_solve(A, E, row_weights=w, first=first, second=second)
    _, f_ref = _scipy(A, E, w, first, second)
    assert res.success
    assert res.objective <= f_ref * (1 + 1e-7) + 1e-12


def test_kkt_conditions_hold():
    A, E, w = _problem(1)
    first, second = 0.7, 0.4
    res = temporal_solve(A, E, row_weights=w, first=first, second=second)
    x = res.weights
    # gradient of the objective, from its stacked form
    C, d = stacked_system(A, E, w, first, second)
    g = (2 * C.T @ (C @ x.ravel() - d)).reshape(x.shape)
    scale = np.abs(g).max()
    tol = 1e-7 * scale
    at_lo, at_hi = x <= 1e-12, x >= 1 - 1e-12
    inside = ~(at_lo | at_hi)
    assert np.abs(g[inside]).max(initial=0) < tol
    assert (g[at_lo] > -tol).all() and (g[at_hi] < tol).all()


def test_per_shape_bounds_are_exact():
    A, E, w = _problem(2, gaps=False)
    lo = np.array([0, 0, -1, 0.2, 0, 0, 0, 0.0])
    hi = np.array([1, 0.3, 1, 0.2, 1, 1, 2, 0.5])
    res = temporal_solve(A, E * 3, row_weights=w, lo=lo, hi=hi, first=0.5)
    assert (res.weights >= lo).all() and (res.weights <= hi).all()
    np.testing.assert_array_equal(res.weights[:, 3], 0.2)  # lo == hi fixes the shape
    assert (np.isclose(res.weights, hi) | np.isclose(res.weights, lo)).any()  # some bounds are active
    # scipy on the same problem with the fixed shape substituted (BVLS stalls on lo == hi)
    keep = [0, 1, 2, 4, 5, 6, 7]
    E3 = E * 3 - 0.2 * A[:, 3][None]
    C, d = stacked_system(A[:, keep], E3, w, 0.5, 0.0)
    t = E.shape[0]
    ref = lsq_linear(C.toarray(), d, bounds=(np.tile(lo[keep], t), np.tile(hi[keep], t)), method="bvls",
                     tol=1e-12, max_iter=5000)
    f_ref = temporal_objective(A[:, keep], E3, ref.x.reshape(t, 7), row_weights=w, first=0.5)
    assert res.objective == pytest.approx(f_ref, rel=1e-7)


def test_smoothness_reduces_jitter_and_unseen_shapes_rest():
    from facebank.filter import jitter

    A, E, w = _problem(3, t=60)
    A[:, 5] = 0.0  # a shape no marker sees
    plain = temporal_solve(A, E, row_weights=w, rest=0.25)
    smooth = temporal_solve(A, E, row_weights=w, rest=0.25, first=1.0, second=2.0)
    assert jitter(smooth.weights) < 0.5 * jitter(plain.weights)
    assert smooth.unidentifiable.tolist() == [False] * 5 + [True] + [False] * 2
    np.testing.assert_array_equal(smooth.weights[:, 5], 0.25)
    np.testing.assert_array_equal(plain.weights[:, 5], 0.25)


def test_a_frame_with_every_marker_missing_is_bridged_by_smoothness():
    A, E, w = _problem(4, gaps=False)
    E[7] = np.nan
    res = temporal_solve(A, E, row_weights=w, first=1.0)
    assert np.isfinite(res.weights).all()
    between = 0.5 * (res.weights[6] + res.weights[8])
    assert np.abs(res.weights[7] - between).max() < 1e-6  # the first-difference term interpolates
    _, f_ref = _scipy(A, E, w, 1.0, 0.0)
    assert res.objective == pytest.approx(f_ref, rel=1e-7)


def test_warm_start_and_wrapper():
    A, E, w = _problem(5)
    cold = temporal_solve(A, E, row_weights=w, first=0.5)
    warm = temporal_solve(A, E, row_weights=w, first=0.5, x0=cold.weights)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-10)
    assert warm.iterations <= 2
    np.testing.assert_allclose(solve_temporal(A, E, row_weights=w, first=0.5), cold.weights, atol=1e-9)


def test_difference_bands_match_dense_operators():
    t = 7
    s0, s1, s2 = difference_bands(t, 0.5, 2.0)
    D1 = np.diff(np.eye(t), axis=0)
    D2 = np.diff(np.eye(t), n=2, axis=0)
    S = 0.25 * D1.T @ D1 + 4.0 * D2.T @ D2
    np.testing.assert_allclose(np.diag(S), s0)
    np.testing.assert_allclose(np.diag(S, 1), s1[:-1])
    np.testing.assert_allclose(np.diag(S, 2), s2[:-2])


def test_binding_convenience_on_a_bank():
    from facebank.bank import Bank
    from facebank.binding import Binding
    from facebank.temporal import solve_temporal_binding

    rng = np.random.default_rng(6)
    v, n = 30, 5
    bank = Bank(names=tuple(f"e{i}" for i in range(n)), neutral=rng.standard_normal((v, 3)),
                deltas=rng.standard_normal((n, v, 3)), face_sizes=[3], face_vertices=[0, 1, 2])
    binding = Binding.from_vertices(np.arange(0, 30, 3))
    truth = np.clip(rng.normal(0.4, 0.3, (40, n)), 0, 1)
    E = truth @ binding.design(bank).T
    res = solve_temporal_binding(bank, binding, E, first=0.0)
    np.testing.assert_allclose(res.weights, truth, atol=1e-6)


def test_errors():
    A, E, w = _problem(7)
    with pytest.raises(FacebankError, match=r"E must have shape \(T, 18\)"):
        temporal_solve(A, E[:, :5])
    with pytest.raises(FacebankError, match="no frames"):
        temporal_solve(A, E[:0])
    with pytest.raises(FacebankError, match="first must be a number >= 0"):
        temporal_solve(A, E, first=-1.0)
    with pytest.raises(FacebankError, match="lo > hi"):
        temporal_solve(A, E, lo=1.0, hi=0.0)
    bad = E.copy()
    bad[0, 0] = np.inf
    with pytest.raises(FacebankError, match="infinite"):
        temporal_solve(A, bad)


# ---- the per-frame solve's terms: the L1 prior and free rigid-motion columns

def _rigid_problem(seed, t=14, k=7, n=5):
    rng = np.random.default_rng(seed)
    points = rng.normal(0, 3.0, (k, 3))
    A = rng.standard_normal((3 * k, n))
    truth = np.clip(rng.normal(0.3, 0.4, (t, n)), 0, 1)
    from facebank.solve import rigid_columns

    R = rigid_columns(points, 3)
    E = truth @ A.T + rng.normal(0, 0.02, (t, 6)) @ R.T + rng.normal(0, 0.2, (t, 3 * k))
    E[4, :3] = np.nan
    return A, E, rng.uniform(0.5, 2.0, 3 * k), points, R


def _stacked_terms(A, R, E, w, first, second):
    """The objective's smooth part as one dense least-squares system over x_t = (w_t, nu_t): data rows
    W (A w_t + R nu_t - e_t), difference rows on the weights only."""
    T, n, nr = len(E), A.shape[1], R.shape[1]
    B = np.hstack([A, R]) * w[:, None]
    rows, rhs = [], []
    for t in range(T):
        ok = np.isfinite(E[t])
        blk = np.zeros((ok.sum(), T * (n + nr)))
        blk[:, t * (n + nr):(t + 1) * (n + nr)] = B[ok]
        rows.append(blk)
        rhs.append(E[t, ok] * w[ok])
    sel = np.hstack([np.eye(n), np.zeros((n, nr))])
    for mu, D in ((first, np.diff(np.eye(T), axis=0)), (second, np.diff(np.eye(T), n=2, axis=0))):
        if mu and len(D):
            rows.append(mu * np.kron(D, sel))
            rhs.append(np.zeros(len(D) * n))
    return np.vstack(rows), np.concatenate(rhs)


@pytest.mark.parametrize("first, second, beta", [(0.0, 0.0, 0.3), (1.0, 0.0, 0.3), (0.5, 2.0, 0.3),
                                                 (2.0, 1.0, 0.0), (0.7, 0.7, 1.5)])
def test_l1_and_rigid_columns_match_scipy(first, second, beta):
    """One-signed boxes: the L1 term is linear, so ||C x - d||^2 + c.x is ||C x - d'||^2 + const with
    d' = d - C (C^T C)^-1 c / 2, which scipy's bvls solves exactly."""
    A, E, w, points, R = _rigid_problem(2)
    T, n, nr = len(E), A.shape[1], R.shape[1]
    res = temporal_solve(A, E, row_weights=w, first=first, second=second, l1=beta, rigid_points=points)
    assert res.success, res.message
    assert res.rigid.shape == (T, nr)
    C, d = _stacked_terms(A, R, E, w, first, second)
    c = np.tile(np.r_[np.full(n, beta), np.zeros(nr)], T)
    dp = d - C @ np.linalg.solve(C.T @ C, c / 2)
    lo = np.tile(np.r_[np.zeros(n), np.full(nr, -np.inf)], T)
    hi = np.tile(np.r_[np.ones(n), np.full(nr, np.inf)], T)
    x = lsq_linear(C, dp, bounds=(lo, hi), method="bvls", tol=1e-13, max_iter=5000).x
    f_ref = float(np.sum((C @ x - d) ** 2) + c @ x)
    assert res.objective == pytest.approx(f_ref, rel=1e-9)
    assert res.objective <= f_ref * (1 + 1e-9)
    xs = x.reshape(T, n + nr)
    np.testing.assert_allclose(res.weights, xs[:, :n], atol=1e-6)
    ours = np.c_[res.weights, res.rigid].ravel()
    assert float(np.sum((C @ ours - d) ** 2) + c @ ours) == pytest.approx(res.objective, rel=1e-12)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), first=st.sampled_from([0.0, 0.4, 2.0]),
       beta=st.sampled_from([0.05, 0.5, 2.0]))
def test_property_a_weight_below_zero_meets_the_kkt_conditions(seed, first, beta):
    """A weight with lo < 0 < hi (the L1 kink at 0) on random problems: the result is a KKT point of the
    convex objective (a certificate of the optimum): every free weight's gradient is -beta sign(w), one
    resting at 0 has |gradient| <= beta, one at a bound pushes outward, the rigid nuisance has none."""
    A, E, w, points, R = _rigid_problem(seed)
    T, n, nr = len(E), A.shape[1], R.shape[1]
    lo = np.zeros(n)
    lo[[1, 3]] = -0.6
    res = temporal_solve(A, E, row_weights=w, lo=lo, first=first, second=0.3, l1=beta, rigid_points=points)
    assert res.success, res.message
    C, d = _stacked_terms(A, R, E, w, first, 0.3)
    x = np.c_[res.weights, res.rigid]
    g = (2 * C.T @ (C @ x.ravel() - d)).reshape(T, n + nr)
    gw, gn = g[:, :n], g[:, n:]
    tol = 1e-7 * (np.abs(g).max() + beta)
    assert np.abs(gn).max() < tol
    W = res.weights
    at_lo, at_hi, at0 = W <= lo + 1e-12, W >= 1 - 1e-12, np.abs(W) <= 1e-12
    inside = ~(at_lo | at_hi | at0)
    assert np.abs(gw + beta * np.sign(W))[inside].max(initial=0) < tol
    kink0 = at0 & (lo < 0)[None, :]
    assert (np.abs(gw[kink0]) <= beta + tol).all()
    assert (gw[at0 & ~kink0] + beta >= -tol).all()           # at lo = 0: moving up must not help
    assert (gw[at_lo & (lo < 0)[None, :]] - beta >= -tol).all()
    assert (gw[at_hi] + beta <= tol).all()
    assert (W[:, [1, 3]] < -1e-6).any() or (W >= -1e-12).all()  # the negative side is reachable


def test_l1_rigid_without_smoothing_is_the_per_frame_solve():
    from facebank.solve import Solver

    A, E, w, points, _ = _rigid_problem(4)
    lo = np.r_[-0.5, np.zeros(A.shape[1] - 1)]
    res = temporal_solve(A, E, row_weights=w, lo=lo, l1=0.2, rigid_points=points)
    ref = Solver(A, row_weights=w, lo=lo, l1=0.2, rigid=True, points=points).solve_take(E)
    np.testing.assert_allclose(res.weights, ref.weights, atol=1e-9)
    np.testing.assert_allclose(res.rigid, ref.rigid, atol=1e-9)
    # started from elsewhere, the same optimum
    res2 = temporal_solve(A, E, row_weights=w, lo=lo, l1=0.2, rigid_points=points, x0=np.zeros_like(ref.weights))
    assert res2.objective == pytest.approx(res.objective, rel=1e-9)
    with pytest.raises(FacebankError, match="rigid_points must have shape"):
        temporal_solve(A, E, row_weights=w, rigid_points=points[:4])
    with pytest.raises(FacebankError, match="l1 must be finite numbers >= 0"):
        temporal_solve(A, E, row_weights=w, l1=-1.0)
