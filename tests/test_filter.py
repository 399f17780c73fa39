"""Filters: zero-phase low-pass, causal filters (lag, prediction, bridging), weight post-filters, metrics."""

from __future__ import annotations

import numpy as np
import pytest

from facebank.errors import FacebankError
from facebank.filter import (ConstantVelocityKalman, OneEuro, add_noise, filter_take, jitter, lag, lowpass,
                             measured_lag, smooth_weights, valid_runs)
from facebank.take import Take

RATE = 60.0


def _sine_take(hz, t=600, k=2, amplitude=10.0):
    times = np.arange(t) / RATE
    s = amplitude * np.sin(2 * np.pi * hz * times)
    pos = np.zeros((t, k, 3))
    pos[:, :, 0] = s[:, None]
    pos[:, :, 1] = 100.0
    return Take(names=tuple(f"m{i}" for i in range(k)), positions=pos, rate=RATE)


def test_lowpass_passes_below_and_stops_above_cutoff():
    low = _sine_take(0.5)
    out = lowpass(low, 6.0)
    mid = slice(60, -60)
    np.testing.assert_allclose(out.positions[mid, :, 0], low.positions[mid, :, 0], atol=0.01)
    np.testing.assert_allclose(out.positions[:, :, 1], 100.0, rtol=1e-6)  # DC kept
    assert abs(lag(low.positions[:, 0, 0], out.positions[:, 0, 0])) < 0.05  # zero phase
    high = _sine_take(20.0)
    out = lowpass(high, 3.0)
    assert np.abs(out.positions[mid, :, 0]).max() < 0.05 * 10.0


def test_lowpass_respects_gaps_and_short_runs():
    take = _sine_take(0.5, t=200)
    pos = take.positions.copy()
    pos[50:60, 0] = np.nan  # a gap
    pos[100, 0] = np.nan
    pos[102, 0] = np.nan  # leaves a run of one frame (101)
    pos[104:107, 0] = np.nan  # and another of one frame (103)
    take = take.with_positions(pos)
    out = lowpass(take, 5.0)
    np.testing.assert_array_equal(np.isnan(out.positions), np.isnan(pos))
    assert out.positions[101, 0, 0] == pos[101, 0, 0]  # a one-frame run is kept as is
    assert np.isfinite(out.positions[60:100, 0]).all()
    np.testing.assert_allclose(out.positions[:, 1], lowpass(take.select(["m1"]), 5.0).positions[:, 0])


def test_valid_runs():
    assert valid_runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]
    assert valid_runs(np.zeros(3, bool)) == []


def test_lowpass_rejects_bad_cutoff():
    with pytest.raises(FacebankError, match=r"cutoff 40 Hz must lie in \(0, 30\)"):
        lowpass(_sine_take(1.0), 40)


@pytest.mark.parametrize("cls, kw", [(OneEuro, dict(min_cutoff=1.0)), (ConstantVelocityKalman, dict(noise_std=2.0, accel_std=50.0))])
def test_causal_filters_lag_behind_and_smooth(cls, kw):
    rng = np.random.default_rng(0)
    take = _sine_take(0.5, t=1200)
    noisy = take.with_positions(take.positions + rng.normal(0, 0.5, take.positions.shape))
    f = cls((2, 3), **kw)
    out = filter_take(noisy, f)
    x, y = take.positions[200:, 0, 0], out.positions[200:, 0, 0]
    d = lag(x, y)
    assert d > 0.1  # a causal filter can only be late
    assert jitter(y[:, None]) < 0.5 * jitter(noisy.positions[200:, 0, :1])
    assert measured_lag(cls((1, 1), **kw), RATE, hz=0.5) > 0


def test_one_euro_lag_formula_at_low_speed():
    f = OneEuro((1, 1), min_cutoff=1.0, beta=0.0)
    expected = f.lag_frames(RATE)
    assert expected == pytest.approx(RATE / (2 * np.pi))
    # on a slow sine the first-order low-pass delay approaches the formula
    assert measured_lag(f, RATE, hz=0.1, seconds=100) == pytest.approx(expected, rel=0.1)
    faster = OneEuro((1, 1), min_cutoff=1.0, beta=1.0)
    assert measured_lag(faster, RATE, hz=1.0) < measured_lag(f, RATE, hz=1.0)


def test_kalman_tracks_a_ramp_without_lag_and_predicts():
    times = np.arange(120) / RATE
    x = (3.0 + 20.0 * times)[:, None, None] * np.ones((1, 1, 2))
    f = ConstantVelocityKalman((1, 2), accel_std=10.0, noise_std=1.0)
    out = f.run(x, times)
    np.testing.assert_allclose(out[-10:], x[-10:], atol=1e-3)
    nxt = times[-1] + 1 / RATE
    np.testing.assert_allclose(f.predict(nxt), 3.0 + 20.0 * nxt, atol=1e-3)


@pytest.mark.parametrize("cls", [OneEuro, ConstantVelocityKalman])
def test_bridging_by_prediction_then_nan(cls):
    times = np.arange(60) / RATE
    x = np.zeros((60, 2, 3))
    x[:, :, 0] = (10.0 * times)[:, None]
    x[30:45, 0] = np.nan  # 15 missing frames for marker 0
    f = cls((2, 3), max_gap=5)
    out = f.run(x, times)
    assert np.isfinite(out[30:35, 0]).all()  # bridged
    assert np.isnan(out[35:45, 0]).all()  # then NaN
    assert np.isfinite(out[45:, 0]).all()  # restarts at the next sample
    assert np.isfinite(out[:, 1]).all()
    assert (np.diff(out[30:35, 0, 0]) > 0).all()  # the bridge keeps moving with the velocity estimate


def test_causal_filter_input_checks():
    f = OneEuro((2, 3))
    with pytest.raises(FacebankError, match=r"shape \(2, 3\)"):
        f.step(np.zeros((3, 3)), 0.0)
    f.step(np.zeros((2, 3)), 0.0)
    with pytest.raises(FacebankError, match="does not increase"):
        f.step(np.zeros((2, 3)), 0.0)
    with pytest.raises(FacebankError, match="min_cutoff"):
        OneEuro((1, 1), min_cutoff=0)


def test_all_nan_marker_stays_nan():
    take = _sine_take(1.0, t=50)
    pos = take.positions.copy()
    pos[:, 1] = np.nan
    take = take.with_positions(pos)
    assert np.isnan(lowpass(take, 5.0).positions[:, 1]).all()
    assert np.isnan(filter_take(take, OneEuro((2, 3))).positions[:, 1]).all()


def test_smooth_weights_kernels_and_bounds():
    rng = np.random.default_rng(1)
    t = np.arange(300)
    clean = np.stack([0.5 + 0.5 * np.sin(t / 20), np.clip(np.sin(t / 30), 0, 1)], 1)
    noisy = clean + rng.normal(0, 0.05, clean.shape)
    for kernel in ("gaussian", "savgol"):
        out = smooth_weights(noisy, kernel=kernel, sigma_frames=3, window=15, lo=0.0, hi=1.0)
        assert out.shape == noisy.shape
        assert out.min() >= 0.0 and out.max() <= 1.0
        assert jitter(out) < 0.3 * jitter(noisy)
        assert np.abs(out - clean).mean() < np.abs(noisy - clean).mean()
    with pytest.raises(FacebankError, match="odd integer"):
        smooth_weights(noisy, kernel="savgol", window=8)
    with pytest.raises(FacebankError, match="kernel must be"):
        smooth_weights(noisy, kernel="box")  # type: ignore[arg-type]


def test_add_noise_is_seeded_and_targeted():
    w = np.full((500, 3), 0.5)
    a = add_noise(w, shapes=[1], amplitude=0.05, cutoff=4.0, rate=RATE, seed=7)
    b = add_noise(w, shapes=[1], amplitude=0.05, cutoff=4.0, rate=RATE, seed=7)
    c = add_noise(w, shapes=[1], amplitude=0.05, cutoff=4.0, rate=RATE, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(a[:, [0, 2]], 0.5)
    assert a[:, 1].std() == pytest.approx(0.05, rel=0.1)
    white = add_noise(w, shapes=[1], amplitude=0.05, seed=7)
    assert jitter(a[:, 1:2]) < 0.3 * jitter(white[:, 1:2])  # band-limited noise is smoother
    clipped = add_noise(w, amplitude=1.0, seed=0, lo=0.0, hi=1.0)
    assert clipped.min() >= 0 and clipped.max() <= 1


def test_jitter_and_lag_known_answers():
    w = np.zeros((10, 2))
    w[:, 0] = np.arange(10) ** 2  # second difference 2 everywhere
    assert jitter(w, axis=0).tolist() == [2.0, 0.0]
    assert jitter(w) == 1.0
    t = np.arange(400) / RATE
    x = np.sin(2 * np.pi * 0.8 * t)
    assert lag(x, np.interp(t - 3.0 / RATE, t, x)) == pytest.approx(3.0, abs=0.1)
    assert lag(x, np.interp(t + 2.0 / RATE, t, x)) == pytest.approx(-2.0, abs=0.1)


@pytest.mark.parametrize("dims, beta, max_gap", [(3, 0.0, 10), (3, 0.4, 3), (2, 1.5, 0)])
def test_one_euro_compiled_step_equals_the_array_step(dims, beta, max_gap):
    # the compiled step against the numpy expressions it replaced, through gaps longer and shorter than
    # max_gap, markers that appear late, and an irregular clock
    rng = np.random.default_rng(dims + max_gap)
    t, k = 400, 12
    pos = np.cumsum(rng.normal(scale=2.0, size=(t, k, dims)), axis=0)
    pos[rng.random((t, k)) < 0.08] = np.nan
    pos[50:70, 2] = np.nan
    pos[:30, 5] = np.nan
    times = np.cumsum(rng.uniform(0.5, 1.5, t)) / RATE
    a = OneEuro((k, dims), min_cutoff=1.2, beta=beta, d_cutoff=2.0, max_gap=max_gap)
    b = OneEuro((k, dims), min_cutoff=1.2, beta=beta, d_cutoff=2.0, max_gap=max_gap)
    got = np.array([a.step(p, s) for p, s in zip(pos, times)])
    ref = np.array([b.step_numpy(p, s) for p, s in zip(pos, times)])
    assert np.isnan(ref).any() and np.isfinite(ref).any()
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=0)  # NaNs in the same places
    np.testing.assert_allclose(a.predict(times[-1] + 0.01), b.predict(times[-1] + 0.01), rtol=1e-13)
