"""Whole frames for the interchange formats (FBX, USD): a take's times as frame numbers at one rate.

FBX and USD key animation on frames of a scene rate; a take's times (seconds) land on whole frames when
they are regular and their rate is a whole number of frames per second (or an NTSC rate, n / 1.001).
Otherwise the take is resampled — weights linearly, the head rotation by slerp — onto the whole frames of
the nearest whole rate (of the mean rate, for jittered live timestamps), from the frame nearest its first
time to the frame nearest its last, and ``FrameTiming.note`` says so. Frame numbers are absolute (frame = time x
rate), so a take that starts at 2.5 s at 60 /s starts at frame 150, as its weights CSV's times say.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FacebankError

__all__ = ["FrameTiming", "frame_timing", "resample_weights", "resample_poses", "SINGLE_FRAME_FPS"]

#: the scene rate given to a take of one frame (it has no rate of its own)
SINGLE_FRAME_FPS = 60
_RATE_TOL = 1e-4   # relative: a rate this close to n (or n / 1.001) is that rate
_FRAME_TOL = 0.01  # frames: a time this close to a whole frame is on it


@dataclass(frozen=True, eq=False)
class FrameTiming:
    """The frames a take is written on.

    Attributes
    ----------
    fps : int
        Blender's ``render.fps``; with ``fps_base`` the scene rate is ``fps / fps_base`` frames a second.
    fps_base : float
        1.0, or 1.001 for the NTSC rates.
    frames : ndarray of shape (F,), int64
        Whole frame numbers, consecutive (F = T when the take is not resampled).
    resampled : bool
        The take's samples were interpolated onto ``frames`` (irregular times, or a rate that is not whole).
    note : str
        One line saying what was done (empty when the take lands on whole frames as it is).
    """

    fps: int
    fps_base: float
    frames: np.ndarray
    resampled: bool
    note: str

    @property
    def rate(self) -> float:
        """Frames per second (``fps / fps_base``)."""
        return self.fps / self.fps_base

    @property
    def times(self) -> np.ndarray:
        """The frames' times, seconds, shape (F,)."""
        return self.frames / self.rate


def frame_timing(times: np.ndarray) -> FrameTiming:
    """The frames a take of ``times`` (T,) seconds, strictly increasing, is written on."""
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(t) == 0 or not np.isfinite(t).all() or (len(t) > 1 and (np.diff(t) <= 0).any()):
        raise FacebankError("times: expected at least one finite time, strictly increasing")
    if len(t) == 1:
        f = int(round(t[0] * SINGLE_FRAME_FPS))
        return FrameTiming(SINGLE_FRAME_FPS, 1.0, np.array([f], dtype=np.int64), False, "")
    dt = (t[-1] - t[0]) / (len(t) - 1)
    regular = np.abs(t - (t[0] + dt * np.arange(len(t)))).max() < _FRAME_TOL * dt
    rate = 1.0 / dt  # the mean rate: live timestamps jitter about it
    fps, base, whole = max(1, int(round(rate))), 1.0, False
    if abs(rate - fps) <= _RATE_TOL * rate:
        whole = True
    else:
        n = int(round(rate * 1.001))
        if n >= 1 and abs(rate - n / 1.001) <= _RATE_TOL * rate:
            fps, base, whole = n, 1.001, True
    f = t * (fps / base)
    fr = np.round(f).astype(np.int64)
    if whole and regular and np.abs(f - fr).max() < _FRAME_TOL and (np.diff(fr) == 1).all():
        return FrameTiming(fps, base, fr, False, "")
    # the nearest whole frames to the take's ends (values are held past them: at most half a frame)
    first, last = int(np.round(f[0])), int(np.round(f[-1]))
    frames = np.arange(first, last + 1, dtype=np.int64)
    why = ("its times are irregular" if not regular else
           f"its rate {rate:.6g} /s is not a whole number of frames a second" if not whole else
           "its times fall between whole frames")
    note = (f"resampled the take ({len(t)} samples; {why}) onto {len(frames)} whole frames at "
            f"{fps / base:.6g} fps")
    return FrameTiming(fps, base, frames, True, note)


def resample_weights(times: np.ndarray, weights: np.ndarray, timing: FrameTiming) -> np.ndarray:
    """Weights (T, N) at ``times`` -> (F, N) float64 on ``timing.frames``, linear (held past the ends)."""
    w = np.asarray(weights, dtype=np.float64)
    if not timing.resampled:
        return w
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    at = timing.times
    out = np.empty((len(at), w.shape[1]))
    for j in range(w.shape[1]):
        out[:, j] = np.interp(at, t, w[:, j])
    return out


def resample_poses(times: np.ndarray, poses: np.ndarray, timing: FrameTiming) -> np.ndarray:
    """Rigid poses (T, 4, 4) -> (F, 4, 4) on ``timing.frames``: translation linear, rotation slerp."""
    p = np.asarray(poses, dtype=np.float64)
    if not timing.resampled:
        return p
    from scipy.spatial.transform import Rotation, Slerp

    t = np.asarray(times, dtype=np.float64).reshape(-1)
    at = np.clip(timing.times, t[0], t[-1])
    out = np.tile(np.eye(4), (len(at), 1, 1))
    for k in range(3):
        out[:, k, 3] = np.interp(at, t, p[:, k, 3])
    if len(t) == 1:
        out[:, :3, :3] = p[0, :3, :3]
    else:
        out[:, :3, :3] = Slerp(t, Rotation.from_matrix(p[:, :3, :3]))(at).as_matrix()
    return out
