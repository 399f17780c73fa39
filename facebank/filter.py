"""Filters on marker trajectories and on weight sequences.

Offline, ``lowpass`` runs a zero-phase Butterworth over each contiguous valid run of a take (gaps stay
gaps), at one cutoff or one a marker. Live, ``OneEuro`` and ``ConstantVelocityKalman`` filter one frame at
a time, predict the next one and bridge short occlusions by prediction, optionally with a per-marker
speed (per-shape timing, ``facebank.timing``). For weight curves (T, N) there are post-filters
(``smooth_weights``), seeded controlled noise (``add_noise``) and the metrics ``jitter`` and ``lag``.
Filters compute in float64; takes are stored as float32.
"""

from __future__ import annotations

import math
from typing import Literal, Sequence

import numpy as np
from scipy import signal
from scipy.ndimage import gaussian_filter1d

from .errors import FacebankError
from .take import Take

__all__ = ["lowpass", "lowpass_curves", "valid_runs", "OneEuro", "ConstantVelocityKalman", "make_causal", "filter_take",
           "measured_lag", "smooth_weights", "add_noise", "jitter", "lag", "CAUSAL"]

#: the causal filters by name (a character's ``[filter] causal``, ``facebank live --filter``)
CAUSAL = ("none", "kalman", "one-euro")


# --------------------------------------------------------------------------------------------------
# offline zero-phase low-pass
# --------------------------------------------------------------------------------------------------

def valid_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a 1-D mask as (start, stop) pairs."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist()))


def lowpass(take: Take, cutoff_hz: float | np.ndarray, *, order: int = 2) -> Take:
    """Zero-phase Butterworth low-pass of every marker trajectory, gaps respected.

    The filter (``scipy.signal.sosfiltfilt``: forward then backward, so no phase lag) runs over each
    contiguous run of valid frames of each marker; gaps are not filled. ``cutoff_hz`` is the -3 dB point of
    one pass, so the zero-phase response is 0.5 (-6 dB) there and the effective order is 2 x ``order``.
    A run too short for the default padding is padded less; a run of one frame is kept as is.

    Parameters
    ----------
    take : Take, positions (T, K, D)
    cutoff_hz : float, or ndarray of shape (K,) (one cutoff a marker: per-shape timing), each in
        (0, take.rate / 2)
    order : int >= 1

    Returns
    -------
    Take with the same names, rate and units; positions (T, K, D) float32.
    """
    nyq = take.rate / 2
    t, k, d = take.positions.shape
    cut = np.broadcast_to(np.asarray(cutoff_hz, dtype=np.float64), (k,))
    bad = ~(np.isfinite(cut) & (cut > 0) & (cut < nyq))
    if bad.any():
        c = cut[bad][0]
        raise FacebankError(f"lowpass: cutoff {c:g} Hz must lie in (0, {nyq:g}) for a {take.rate:g} Hz take")
    if int(order) != order or order < 1:
        raise FacebankError(f"lowpass: order must be an integer >= 1, got {order}")
    pos = take.positions.astype(np.float64)
    flat = pos.reshape(t, k * d)
    out = flat.copy()
    valid = np.isfinite(pos).all(axis=2)
    # markers sharing a run and a cutoff are filtered together (one call for a take without gaps)
    groups: dict[tuple[int, int, float], list[int]] = {}
    for j in range(k):
        for a, b in valid_runs(valid[:, j]):
            groups.setdefault((a, b, float(cut[j])), []).append(j)
    for (a, b, c), markers in groups.items():
        if b - a < 2:
            continue
        cols = (np.asarray(markers)[:, None] * d + np.arange(d)).ravel()
        out[a:b, cols] = _zero_phase(flat[a:b, cols], c, take.rate, int(order))
    return take.with_positions(out.reshape(t, k, d).astype(np.float32))


def lowpass_curves(x: np.ndarray, cutoff_hz: float | np.ndarray, rate: float, *, order: int = 2) -> np.ndarray:
    """``lowpass`` for finite curves without gaps (weight curves): x (T, C), one cutoff or (C,) -> (T, C) float64.

    Cutoffs must lie in (0, rate / 2) (callers check them against their own fields); a curve of fewer
    than 2 samples is returned as is.
    """
    x = np.asarray(x, dtype=np.float64)
    cut = np.broadcast_to(np.asarray(cutoff_hz, dtype=np.float64), (x.shape[1],))
    out = x.copy()
    if len(x) < 2:
        return out
    for c in np.unique(cut):
        cols = np.nonzero(cut == c)[0]
        out[:, cols] = _zero_phase(x[:, cols], float(c), rate, order)
    return out


def _zero_phase(x: np.ndarray, cutoff_hz: float, rate: float, order: int) -> np.ndarray:
    """The forward-backward Butterworth of ``lowpass`` over the rows of x (T >= 2, C)."""
    sos = signal.butter(order, cutoff_hz, btype="low", fs=rate, output="sos")
    default_pad = 3 * (2 * len(sos) + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum()))
    return signal.sosfiltfilt(sos, x, axis=0, padlen=min(default_pad, len(x) - 1))


# --------------------------------------------------------------------------------------------------
# causal filters with prediction
# --------------------------------------------------------------------------------------------------

class _Causal:
    """Shared state handling: NaN gaps bridged by prediction for up to ``max_gap`` frames."""

    max_gap: int

    def __init__(self, shape: tuple[int, int], max_gap: int, speed: np.ndarray | None = None):
        if len(shape) != 2:
            raise FacebankError(f"causal filter: shape must be (K, D), got {shape}")
        if int(max_gap) != max_gap or max_gap < 0:
            raise FacebankError(f"causal filter: max_gap must be an integer >= 0, got {max_gap}")
        self.shape = tuple(int(s) for s in shape)
        self.max_gap = int(max_gap)
        if speed is None:
            self.speed = np.ones(self.shape[0])
        else:
            self.speed = np.array(np.broadcast_to(np.asarray(speed, dtype=np.float64), (self.shape[0],)))
            if not (np.isfinite(self.speed) & (self.speed > 0)).all():
                raise FacebankError(f"causal filter: speed must be numbers > 0, one a marker, got {speed!r}")
        self.reset()

    def reset(self) -> None:
        k, d = self.shape
        self._x = np.zeros((k, d))           # filtered position at the marker's last update
        self._v = np.zeros((k, d))           # velocity estimate (units / s)
        self._t_upd = np.full(k, np.nan)     # time of the marker's last update
        self._alive = np.zeros(k, bool)      # has state
        self._missed = np.zeros(k, np.int64)  # consecutive missing frames
        self._t = np.nan

    def _check(self, x: np.ndarray, t: float) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != self.shape:
            raise FacebankError(f"causal filter: a frame must have shape {self.shape}, got {x.shape}")
        if np.isfinite(self._t) and not t > self._t:
            raise FacebankError(f"causal filter: time {t} does not increase (last {self._t})")
        return x

    def predict(self, t: float) -> np.ndarray:
        """Predicted positions at time ``t`` (K, D), float64; NaN for markers without state."""
        dt = (t - self._t_upd)[:, None]
        p = self._x + self._v * dt
        p[~self._alive] = np.nan
        return p

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        """Filter one frame.

        Parameters
        ----------
        x : ndarray of shape (K, D), NaN where a marker is missing
        t : float, seconds, increasing

        Returns
        -------
        ndarray of shape (K, D), float64: filtered positions; a missing marker gets its prediction for up to
        ``max_gap`` consecutive frames, then NaN (and restarts from its next sample).
        """
        x = self._check(x, t)
        seen = np.isfinite(x).all(axis=1)
        fresh = seen & ~self._alive
        if fresh.any():
            self._x[fresh] = x[fresh]
            self._v[fresh] = 0.0
            self._t_upd[fresh] = t
            self._alive[fresh] = True
            self._init(fresh)
        upd = seen & ~fresh
        if upd.any():
            self._update(upd, x, t)
        self._missed[seen] = 0
        self._missed[~seen] += 1
        out = self._x.copy()
        gone = ~seen
        if gone.any():
            bridge = gone & self._alive & (self._missed <= self.max_gap)
            out[gone] = np.nan
            if bridge.any():
                out[bridge] = self.predict(t)[bridge]
            drop = gone & (self._missed > self.max_gap)
            self._alive[drop] = False
        self._t = t
        return out

    def run(self, positions: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Filter a whole sequence causally: positions (T, K, D) at times (T,) -> (T, K, D) float64."""
        self.reset()
        out = np.empty(np.shape(positions), dtype=np.float64)
        for i in range(len(times)):
            out[i] = self.step(positions[i], float(times[i]))
        return out

    def _init(self, idx: np.ndarray) -> None:  # pragma: no cover - overridden
        pass

    def _update(self, idx: np.ndarray, x: np.ndarray, t: float) -> None:  # pragma: no cover
        raise NotImplementedError


class OneEuro(_Causal):
    """The One-Euro filter (Casiez, Roussel & Vogel, CHI 2012) on K markers of D coordinates.

    An adaptive first-order low-pass: its cutoff is ``min_cutoff + beta * |v|`` (Hz), with |v| the
    low-passed speed of the marker (units/s; the norm over D, so the filter is isotropic). Slow motion is
    smoothed hard, fast motion follows with little lag. The next frame is predicted from the filtered
    position and the low-passed velocity.

    Parameters
    ----------
    shape : (K, D)
    min_cutoff : float, Hz
    beta : float, s/unit (speed coefficient)
    d_cutoff : float, Hz, cutoff of the velocity low-pass
    max_gap : int, frames a missing marker is bridged by prediction
    speed : ndarray of shape (K,), optional
        Per-marker factor s_k > 0 on the filter's time scale (per-shape timing): marker k runs with
        min_cutoff s_k and d_cutoff s_k, so a motion s_k times faster is filtered as the base filter
        filters the slower one (beta needs no factor: the speed |v| it multiplies scales by s_k itself).
    """

    def __init__(self, shape: tuple[int, int], *, min_cutoff: float = 1.0, beta: float = 0.0,
                 d_cutoff: float = 1.0, max_gap: int = 10, speed: np.ndarray | None = None):
        for label, v in (("min_cutoff", min_cutoff), ("d_cutoff", d_cutoff)):
            if not (np.isfinite(v) and v > 0):
                raise FacebankError(f"OneEuro: {label} must be > 0 Hz, got {v}")
        if not (np.isfinite(beta) and beta >= 0):
            raise FacebankError(f"OneEuro: beta must be >= 0, got {beta}")
        self.min_cutoff, self.beta, self.d_cutoff = float(min_cutoff), float(beta), float(d_cutoff)
        super().__init__(shape, max_gap, speed)
        self._min_cutoffs = self.min_cutoff * self.speed  # (K,) the kernels' per-marker cutoffs, Hz
        self._d_cutoffs = self.d_cutoff * self.speed

    @staticmethod
    def _alpha(cutoff: np.ndarray | float, dt: np.ndarray) -> np.ndarray:
        tau = 1.0 / (2 * np.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def _update(self, idx: np.ndarray, x: np.ndarray, t: float) -> None:
        dt = (t - self._t_upd[idx])[:, None]
        xo = self._x[idx]
        raw_v = (x[idx] - xo) / dt
        a_d = self._alpha(self._d_cutoffs[idx, None], dt)
        v = self._v[idx] + a_d * (raw_v - self._v[idx])
        speed = np.linalg.norm(v, axis=1, keepdims=True)
        a = self._alpha(self._min_cutoffs[idx, None] + self.beta * speed, dt)
        self._x[idx] = xo + a * (x[idx] - xo)
        self._v[idx] = v
        self._t_upd[idx] = t

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        """Filter one frame (see ``_Causal.step``); compiled: a few microseconds for 100 markers (the
        array expressions of ``step_numpy``, the same arithmetic, cost ~100 us a frame in numpy calls)."""
        x = self._check(x, t)
        out = np.empty(self.shape)
        _kernel(_one_euro_step)(x, float(t), self._x, self._v, self._t_upd, self._alive, self._missed,
                                self._min_cutoffs, self.beta, self._d_cutoffs, self.max_gap, out)
        self._t = t
        return out

    def step_numpy(self, x: np.ndarray, t: float) -> np.ndarray:
        """``step`` as numpy array expressions over the markers (the reference the compiled step equals)."""
        return _Causal.step(self, x, t)

    def lag_frames(self, rate: float) -> float:
        """Lag of the filtered position behind a slow signal, in frames at ``rate`` Hz.

        At low speed the filter is a first-order low-pass with alpha = 1 / (1 + tau * rate), whose delay at
        low frequency is (1 - alpha) / alpha = tau * rate frames, tau = 1 / (2 pi min_cutoff). Faster motion
        raises the cutoff and lowers the lag; ``measured_lag`` measures it on a given signal.
        """
        return float(rate / (2 * np.pi * self.min_cutoff))


class ConstantVelocityKalman(_Causal):
    """A constant-velocity Kalman filter per marker coordinate (state: position, velocity).

    Motion model: white acceleration of standard deviation ``accel_std`` (units/s^2), i.e. process noise
    Q = accel_std^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]; measurements of standard deviation ``noise_std``
    (units). The ratio sets the smoothing: a ramp is followed without steady-state lag, a change of
    velocity with a lag that grows with noise_std / accel_std. ``predict(t)`` extrapolates the state.

    Parameters
    ----------
    shape : (K, D)
    accel_std : float, units / s^2
    noise_std : float, units
    max_gap : int, frames a missing marker is bridged by prediction
    speed : ndarray of shape (K,), optional
        Per-marker factor s_k > 0 on the filter's time scale (per-shape timing): marker k runs with
        accel_std s_k^2, which multiplies the steady-state filter's natural frequency (q / r)^(1/4) by s_k
        (a motion s_k times faster has s_k^2 times the acceleration).
    """

    def __init__(self, shape: tuple[int, int], *, accel_std: float = 500.0, noise_std: float = 0.5,
                 max_gap: int = 10, speed: np.ndarray | None = None):
        for label, v in (("accel_std", accel_std), ("noise_std", noise_std)):
            if not (np.isfinite(v) and v > 0):
                raise FacebankError(f"ConstantVelocityKalman: {label} must be > 0, got {v}")
        self.q = float(accel_std) ** 2
        self.r = float(noise_std) ** 2
        super().__init__(shape, max_gap, speed)
        self._qs = self.q * self.speed ** 4  # (K,) the kernel's per-marker process noise

    def reset(self) -> None:
        super().reset()
        k, d = self.shape
        self._p11 = np.zeros((k, d))
        self._p12 = np.zeros((k, d))
        self._p22 = np.zeros((k, d))

    def step(self, x: np.ndarray, t: float) -> np.ndarray:
        """Filter one frame (see ``_Causal.step``); compiled: a few microseconds for 100 markers."""
        x = self._check(x, t)
        out = np.empty(self.shape)
        _kernel(_kalman_step)(x, float(t), self._x, self._v, self._t_upd, self._alive, self._missed, self._p11,
                              self._p12, self._p22, self._qs, self.r, self.max_gap, out)
        self._t = t
        return out

    def lag_frames(self, rate: float, *, hz: float = 1.0) -> float:
        """Lag behind a sine of ``hz`` Hz sampled at ``rate``, in frames (measured; a ramp has none)."""
        return measured_lag(ConstantVelocityKalman((1, 1), accel_std=np.sqrt(self.q), noise_std=np.sqrt(self.r)),
                            rate, hz=hz)


def _kalman_step(z, t, x, v, t_upd, alive, missed, p11, p12, p22, q, r, max_gap, out):  # pragma: no cover
    """One frame of the constant-velocity Kalman filter, marker by marker, in place (compiled).

    z, x, v, p11, p12, p22, out: (K, D); t_upd, q (K,); alive (K,) bool; missed (K,) int. F = [[1, dt], [0, 1]],
    Q = q_k [[dt^3/3, dt^2/2], [dt^2/2, dt]], R = r; a marker first seen starts at its sample, velocity unknown.
    """
    k, d = z.shape
    for i in range(k):
        qi = q[i]
        seen = True
        for j in range(d):
            if not math.isfinite(z[i, j]):
                seen = False
        if seen and not alive[i]:
            for j in range(d):
                x[i, j] = z[i, j]
                v[i, j] = 0.0
                p11[i, j] = r
                p12[i, j] = 0.0
                p22[i, j] = 1e6 * r
            t_upd[i] = t
            alive[i] = True
        elif seen:
            dt = t - t_upd[i]
            for j in range(d):
                a11 = p11[i, j] + dt * (2 * p12[i, j] + dt * p22[i, j]) + qi * dt ** 3 / 3
                a12 = p12[i, j] + dt * p22[i, j] + qi * dt ** 2 / 2
                a22 = p22[i, j] + qi * dt
                xp = x[i, j] + v[i, j] * dt
                s = a11 + r
                k1 = a11 / s
                k2 = a12 / s
                y = z[i, j] - xp
                x[i, j] = xp + k1 * y
                v[i, j] = v[i, j] + k2 * y
                p11[i, j] = (1 - k1) * a11
                p12[i, j] = (1 - k1) * a12
                p22[i, j] = a22 - k2 * a12
            t_upd[i] = t
        if seen:
            missed[i] = 0
            for j in range(d):
                out[i, j] = x[i, j]
        else:
            missed[i] += 1
            if alive[i] and missed[i] <= max_gap:
                dt = t - t_upd[i]
                for j in range(d):
                    out[i, j] = x[i, j] + v[i, j] * dt
            else:
                for j in range(d):
                    out[i, j] = math.nan
                if missed[i] > max_gap:
                    alive[i] = False


def _one_euro_step(z, t, x, v, t_upd, alive, missed, min_cutoff, beta, d_cutoff, max_gap,
                   out):  # pragma: no cover
    """One frame of the One-Euro filter, marker by marker, in place (compiled); ``OneEuro.step_numpy``
    term by term: alpha(c) = 1 / (1 + tau / dt), tau = 1 / (2 pi c); the velocity low-passed at d_cutoff,
    the position at min_cutoff + beta |v| (min_cutoff, d_cutoff (K,): one a marker); a marker first seen
    starts at its sample with velocity 0."""
    k, d = z.shape
    for i in range(k):
        tau_d = 1.0 / (2 * np.pi * d_cutoff[i])
        seen = True
        for j in range(d):
            if not math.isfinite(z[i, j]):
                seen = False
        if seen and not alive[i]:
            for j in range(d):
                x[i, j] = z[i, j]
                v[i, j] = 0.0
            t_upd[i] = t
            alive[i] = True
        elif seen:
            dt = t - t_upd[i]
            a_d = 1.0 / (1.0 + tau_d / dt)
            ss = 0.0
            for j in range(d):
                raw = (z[i, j] - x[i, j]) / dt
                vj = v[i, j] + a_d * (raw - v[i, j])
                v[i, j] = vj
                ss += vj * vj
            tau = 1.0 / (2 * np.pi * (min_cutoff[i] + beta * np.sqrt(ss)))
            a = 1.0 / (1.0 + tau / dt)
            for j in range(d):
                x[i, j] = x[i, j] + a * (z[i, j] - x[i, j])
            t_upd[i] = t
        if seen:
            missed[i] = 0
            for j in range(d):
                out[i, j] = x[i, j]
        else:
            missed[i] += 1
            if alive[i] and missed[i] <= max_gap:
                dt = t - t_upd[i]
                for j in range(d):
                    out[i, j] = x[i, j] + v[i, j] * dt
            else:
                for j in range(d):
                    out[i, j] = math.nan
                if missed[i] > max_gap:
                    alive[i] = False


_KERNELS: dict = {}


def _kernel(step):
    """``step`` compiled on first use (numba, cached with facebank's kernels); the Python loop, exact
    too, where numba is missing or fails."""
    if step not in _KERNELS:
        try:
            import numba

            from . import _setup_numba_cache

            _setup_numba_cache()
            _KERNELS[step] = numba.njit(cache=True, nogil=True)(step)
        except Exception:  # noqa: BLE001 - numba missing or failing: the Python loop is exact too
            _KERNELS[step] = step
    return _KERNELS[step]


def make_causal(kind: str | None, shape: tuple[int, int], *, max_gap: int = 8, speed: np.ndarray | None = None,
                **params: float):
    """The causal filter ``kind`` ("kalman", "one-euro" or "none" -> None) for (K, D) frames.

    ``params`` are the filter's own (``OneEuro``: min_cutoff, beta, d_cutoff; ``ConstantVelocityKalman``:
    accel_std, noise_std); ``max_gap`` in ``params`` wins over the keyword; ``speed`` (K,) is the
    per-marker time-scale factor of per-shape timing (see the filters).
    """
    max_gap = int(params.pop("max_gap", max_gap))
    if kind in (None, "none"):
        if params:
            raise FacebankError(f"causal filter: parameters {sorted(params)} given without a filter")
        return None
    allowed = {"kalman": ("accel_std", "noise_std"), "one-euro": ("min_cutoff", "beta", "d_cutoff")}
    if kind not in allowed:
        raise FacebankError(f"causal filter: unknown filter {kind!r}, expected one of {', '.join(CAUSAL)}")
    bad = [k for k in params if k not in allowed[kind]]
    if bad:
        raise FacebankError(f"causal filter: {bad[0]!r} is not a parameter of {kind} "
                            f"(its parameters: {', '.join(allowed[kind])})")
    cls = ConstantVelocityKalman if kind == "kalman" else OneEuro
    return cls(shape, max_gap=max_gap, speed=speed, **params)


def filter_take(take: Take, filt: _Causal) -> Take:
    """Run a causal filter over a take, frame by frame as it would run live (positions float32)."""
    if filt.shape != (take.n_markers, take.dims):
        raise FacebankError(f"filter_take: the filter has shape {filt.shape}, the take ({take.n_markers}, {take.dims})")
    return take.with_positions(filt.run(take.positions, take.times).astype(np.float32))


def measured_lag(filt: _Causal, rate: float, *, hz: float = 1.0, seconds: float = 20.0,
                 amplitude: float = 10.0) -> float:
    """Lag in frames of a (1, 1) causal filter behind a sine of ``hz`` Hz, by cross-correlation."""
    t = np.arange(int(seconds * rate)) / rate
    x = amplitude * np.sin(2 * np.pi * hz * t)
    y = filt.run(x[:, None, None], t)[:, 0, 0]
    skip = len(t) // 5  # leave out the start-up transient
    return lag(x[skip:], y[skip:])


# --------------------------------------------------------------------------------------------------
# weight sequences
# --------------------------------------------------------------------------------------------------

def _weights_2d(weights: np.ndarray, where: str) -> np.ndarray:
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2:
        raise FacebankError(f"{where}: weights must have shape (T, N), got {w.shape}")
    if not np.isfinite(w).all():
        raise FacebankError(f"{where}: weights contain NaN or infinite values")
    return w


def _clip(w: np.ndarray, lo, hi) -> np.ndarray:
    if lo is None and hi is None:
        return w
    return np.clip(w, -np.inf if lo is None else np.asarray(lo, dtype=np.float64),
                   np.inf if hi is None else np.asarray(hi, dtype=np.float64))


def smooth_weights(weights: np.ndarray, *, kernel: Literal["gaussian", "savgol"] = "gaussian",
                   sigma_frames: float = 2.0, window: int = 9, polyorder: int = 3,
                   lo: float | np.ndarray | None = None, hi: float | np.ndarray | None = None) -> np.ndarray:
    """Post-filter weight curves along time, then clip to [lo, hi].

    Parameters
    ----------
    weights : ndarray of shape (T, N)
    kernel : "gaussian" (``sigma_frames``, zero phase) or "savgol" (Savitzky-Golay, odd ``window`` frames,
        ``polyorder``; keeps peaks better for the same smoothing).
    lo, hi : float or ndarray of shape (N,), optional bounds (e.g. the bank's).

    Returns
    -------
    ndarray of shape (T, N), float64
    """
    w = _weights_2d(weights, "smooth_weights")
    if kernel == "gaussian":
        if not (np.isfinite(sigma_frames) and sigma_frames > 0):
            raise FacebankError(f"smooth_weights: sigma_frames must be > 0, got {sigma_frames}")
        out = gaussian_filter1d(w, sigma_frames, axis=0, mode="nearest")
    elif kernel == "savgol":
        if int(window) != window or window < 3 or window % 2 == 0:
            raise FacebankError(f"smooth_weights: window must be an odd integer >= 3, got {window}")
        if not 0 <= polyorder < window:
            raise FacebankError(f"smooth_weights: polyorder must be in 0..{window - 1}, got {polyorder}")
        if len(w) < window:
            raise FacebankError(f"smooth_weights: {len(w)} frames, fewer than the window of {window}")
        out = signal.savgol_filter(w, int(window), int(polyorder), axis=0, mode="interp")
    else:
        raise FacebankError(f"smooth_weights: kernel must be 'gaussian' or 'savgol', got {kernel!r}")
    return _clip(out, lo, hi)


def add_noise(weights: np.ndarray, *, shapes: Sequence[int] | None = None, amplitude: float = 0.02,
              cutoff: float | None = None, rate: float = 60.0, seed: int = 0,
              lo: float | np.ndarray | None = None, hi: float | np.ndarray | None = None) -> np.ndarray:
    """Re-introduce controlled noise on chosen shapes (a filtered solve can look too still).

    Gaussian noise of standard deviation ``amplitude`` (weight units), optionally band-limited by a
    zero-phase Butterworth low-pass at ``cutoff`` Hz (for a ``rate`` Hz sequence) and rescaled to that
    standard deviation, is added to the columns ``shapes`` (all when None), then clipped to [lo, hi].
    The same ``seed`` gives the same noise.

    weights : ndarray of shape (T, N) -> ndarray of shape (T, N), float64
    """
    w = _weights_2d(weights, "add_noise").copy()
    t, n = w.shape
    cols = np.arange(n) if shapes is None else np.asarray(list(shapes), dtype=np.int64)
    if cols.size and (cols.min() < -n or cols.max() >= n):
        raise FacebankError(f"add_noise: shape index out of range 0..{n - 1}: {cols.tolist()}")
    if not (np.isfinite(amplitude) and amplitude >= 0):
        raise FacebankError(f"add_noise: amplitude must be >= 0, got {amplitude}")
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((t, cols.size))
    if cutoff is not None:
        if not (0 < cutoff < rate / 2):
            raise FacebankError(f"add_noise: cutoff {cutoff} Hz must lie in (0, {rate / 2:g}) at {rate:g} Hz")
        if t > 12:
            sos = signal.butter(2, cutoff, fs=rate, output="sos")
            noise = signal.sosfiltfilt(sos, noise, axis=0)
            noise /= np.maximum(noise.std(axis=0, keepdims=True), 1e-12)
    w[:, cols] += amplitude * noise
    return _clip(w, lo, hi)


def jitter(weights: np.ndarray, axis: int | None = None) -> float | np.ndarray:
    """Mean |second difference| along time: mean_t |w_{t+1} - 2 w_t + w_{t-1}| (T, N) -> float.

    With ``axis=0`` the mean is per shape (N,). NaN samples are left out.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape[0] < 3:
        raise FacebankError(f"jitter: needs at least 3 frames, got {w.shape[0]}")
    d2 = np.abs(w[2:] - 2 * w[1:-1] + w[:-2])
    return np.nanmean(d2, axis=axis) if axis is not None else float(np.nanmean(d2))


def lag(x: np.ndarray, y: np.ndarray, *, max_lag: int | None = None) -> float:
    """Frames by which ``y`` trails ``x`` (positive: y is late), from the peak of their correlation.

    x, y : ndarray of shape (T,) or (T, C); columns are pooled into one correlation. For every integer
    lag k in [-max_lag, max_lag] the Pearson correlation of y[n] with x[n - k] is taken over the same
    window n in [max_lag, T - max_lag), so neither the window length nor the gain of a filter biases the
    peak; it is refined to a fraction of a frame by a parabola through its neighbours. A periodic
    signal's peaks repeat: the one nearest 0 is kept. NaN samples count as the column mean.
    ``max_lag`` defaults to T // 4.
    """
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    y = np.asarray(y, dtype=np.float64).reshape(len(y), -1)
    if x.shape != y.shape:
        raise FacebankError(f"lag: x and y must have the same shape, got {x.shape} and {y.shape}")
    t = len(x)
    if t < 8:
        raise FacebankError(f"lag: needs at least 8 samples, got {t}")
    m = int(max_lag) if max_lag is not None else max(t // 4, 1)
    if not 1 <= m < t // 2:
        raise FacebankError(f"lag: max_lag must be in 1..{t // 2 - 1}, got {m}")
    x = np.nan_to_num(x - np.nanmean(x, axis=0))
    y = np.nan_to_num(y - np.nanmean(y, axis=0))
    L = t - 2 * m
    yw = y[m:m + L]
    yw = yw - yw.mean(axis=0)
    # sum_n x[n - k] yw[n] for k = -m..m: a 'valid' correlation of x with the window
    xy = signal.fftconvolve(x[::-1], yw, mode="valid", axes=0)[::-1].sum(axis=1)  # index j: x start j
    cs = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    cs2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x * x, axis=0)])
    starts = np.arange(2 * m + 1)  # x window x[j : j + L], j = m - k
    sx = cs[starts + L] - cs[starts]
    vx = ((cs2[starts + L] - cs2[starts]) - sx * sx / L).sum(axis=1)
    vy = float((yw * yw).sum())
    rho = xy / np.sqrt(np.maximum(vx * vy, 1e-300))
    lags = m - starts  # lag k of each start j
    order = np.argsort(lags)
    lags, rho = lags[order], rho[order]
    inner = (rho[1:-1] >= rho[:-2]) & (rho[1:-1] >= rho[2:])
    peaks = np.nonzero(inner)[0] + 1
    if len(peaks) == 0:
        peaks = np.array([int(np.argmax(rho))])
    top = rho[peaks].max()
    spread = top - np.median(rho)
    near = peaks[rho[peaks] >= top - 0.05 * max(spread, 1e-12)]
    i = int(near[np.argmin(np.abs(lags[near]))])
    best = float(lags[i])
    if 0 < i < len(lags) - 1:
        a, b, cc = rho[i - 1], rho[i], rho[i + 1]
        den = a - 2 * b + cc
        if den < 0:
            best += 0.5 * (a - cc) / den
    return best
