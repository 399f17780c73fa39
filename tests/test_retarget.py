"""The offline pipeline on synthetic banks: known weights in, the same weights out."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from facebank import Bank, Binding, FacebankError, MarkerEntry, MarkerMap, Take, retarget


def _bank(n=6, v=60, seed=0):
    rng = np.random.default_rng(seed)
    neutral = rng.normal(size=(v, 3)) * 5
    deltas = rng.normal(size=(n, v, 3)) * (rng.random((n, v, 1)) < 0.5)
    faces = np.arange(v - v % 3).reshape(-1, 3)
    return Bank(names=tuple(f"e{i}" for i in range(n)), neutral=neutral, deltas=deltas,
                face_sizes=np.full(len(faces), 3), face_vertices=faces.ravel())


def _map(bank, k=25, seed=1):
    rng = np.random.default_rng(seed)
    verts = rng.choice(bank.n_vertices, size=k, replace=False)
    return MarkerMap(markers=tuple(MarkerEntry(f"m{i}", vertex=int(v)) for i, v in enumerate(verts)), units="cm")


def _take(bank, mmap, weights, *, units="mm", dims=3, rate=30.0):
    b = mmap.bind(bank)
    p0 = b.points(bank.neutral)
    pos = p0[None] + np.einsum("tn,nkd->tkd", weights, b.points(bank.deltas))
    scale = {"mm": 10.0, "cm": 1.0}[units]
    return Take(names=b.names, positions=(pos * scale)[:, :, :dims], rate=rate, units=units)


def test_recovers_weights_through_unit_conversion():
    bank = _bank()
    mmap = _map(bank)
    rng = np.random.default_rng(3)
    w = np.clip(rng.normal(0.3, 0.4, size=(50, bank.n_expressions)), 0, 1)
    w[0] = 0  # neutral frame
    res = retarget(bank, mmap, _take(bank, mmap, w))
    np.testing.assert_allclose(res.weights, w, atol=1e-6)  # float32 take storage (measured 1.0e-7)
    assert res.solve.path == "normal" and (res.solve.status == 0).all()
    assert np.nanmax(res.marker_residuals(bank)) < 1e-5  # measured 1.4e-6


def test_2d_take_solves_on_x_and_y():
    bank = _bank()
    mmap = _map(bank, k=30)
    w = np.zeros((10, bank.n_expressions))
    w[1:, 2] = np.linspace(0, 1, 9)
    res = retarget(bank, mmap, _take(bank, mmap, w, dims=2))
    assert res.displacements.shape[2] == 2
    np.testing.assert_allclose(res.weights, w, atol=1e-6)  # measured 9.5e-8


def test_missing_markers_are_reported_and_gaps_solve():
    bank = _bank()
    mmap = _map(bank)
    w = np.full((8, bank.n_expressions), 0.5)
    w[0] = 0
    take = _take(bank, mmap, w)
    pos = take.positions.copy()
    pos[3, :5] = np.nan
    take = Take(names=take.names[:-2], positions=pos[:, :-2], rate=take.rate, units="mm")
    with pytest.warns(UserWarning, match="2 map markers are not in the take"):
        res = retarget(bank, mmap, take)
    assert res.missing == ("m23", "m24")
    np.testing.assert_allclose(res.weights[3], w[3], atol=1e-6)  # measured 1.2e-7
    assert np.isnan(res.marker_residuals(bank)[3, :5]).all()


def test_neutral_frame_choice():
    bank = _bank()
    mmap = _map(bank)
    w = np.zeros((6, bank.n_expressions))
    w[:, 1] = [0.5, 0.5, 0.5, 0.0, 0.5, 1.0]
    res = retarget(bank, mmap, _take(bank, mmap, w), neutral=3)
    np.testing.assert_allclose(res.weights[:, 1], w[:, 1], atol=1e-6)  # measured 1.2e-8


def test_no_common_markers_is_an_error():
    bank = _bank()
    mmap = _map(bank)
    take = Take(names=("other",), positions=np.zeros((3, 1, 3)), rate=60, units="mm", source="t.trc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(FacebankError, match=r"t\.trc: none of the map's markers are in the take"):
            retarget(bank, mmap, take)


def test_binding_input_and_weights():
    bank = _bank()
    b = Binding.from_vertices(np.arange(20), weights=np.linspace(0.5, 2, 20))
    w = np.full((4, bank.n_expressions), 0.25)
    w[0] = 0
    mmap = MarkerMap(markers=tuple(MarkerEntry(n, vertex=i) for i, n in enumerate(b.names)))
    take = _take(bank, mmap, w, units="cm")
    res = retarget(bank, b, take)
    np.testing.assert_allclose(res.weights, w, atol=1e-6)  # measured 4.5e-8


def test_temporal_option_smooths_and_keeps_bounds():
    bank = _bank()
    mmap = _map(bank)
    rng = np.random.default_rng(5)
    t = np.linspace(0, 1, 60)[:, None]
    w = np.clip(0.5 + 0.4 * np.sin(2 * np.pi * (t + np.arange(bank.n_expressions) / 7)), 0, 1)
    w[0] = 0
    take = _take(bank, mmap, w)
    noisy = Take(names=take.names, positions=take.positions + rng.normal(scale=0.5, size=take.positions.shape),
                 rate=take.rate, units="mm")
    per_frame = retarget(bank, mmap, noisy)
    smooth = retarget(bank, mmap, noisy, temporal=(2.0, 10.0))
    jit = lambda x: np.abs(np.diff(x[3:], 2, axis=0)).mean()  # noqa: E731  (frame 0 is the neutral)
    assert jit(smooth.weights) < 0.5 * jit(per_frame.weights)
    err = lambda x: np.abs(x[3:] - w[3:]).mean()  # noqa: E731
    assert err(smooth.weights) < err(per_frame.weights)  # smoother and closer to the truth
    assert smooth.weights.min() >= 0 and smooth.weights.max() <= 1
