"""Eyelids: the lid follows the measured opening, not the solve (seed §4.3).

A blink is fast and its markers are close together, so a least-squares solve tends to under-shoot it
and leak it into neighbouring shapes. The eyelid control measures the opening directly — the distance
between the top and bottom eyelid markers, normalised between the calibrated open and closed values —

    o = clip((d - d_closed) / (d_open - d_closed), 0, 1)

and maps o piecewise-linearly into a small eyelid bank of in-betweens: shapes s_0 .. s_{S-1} (2 to 5)
at openings a_0 < a_1 < ... (the closed shape at 0, the open end at 1; an entry without an expression is
the neutral). Between keys a_m <= o <= a_{m+1} the two shapes get weights (a_{m+1} - o)/(a_{m+1} - a_m) and
(o - a_m)/(a_{m+1} - a_m). The result overrides the blink weights of the solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import FacebankError

__all__ = ["EyelidShape", "Eyelid", "opening", "inbetween_weights"]


@dataclass(frozen=True)
class EyelidShape:
    """One key of the eyelid bank: ``expression`` (None: the neutral) reached at opening ``at``."""

    at: float
    expression: str | None = None


def opening(distance: np.ndarray, closed: float, open_: float) -> np.ndarray:
    """Opening factor o in [0, 1] from lid distances (any shape); NaN stays NaN."""
    d = np.asarray(distance, dtype=np.float64)
    return np.clip((d - closed) / (open_ - closed), 0.0, 1.0)


def inbetween_weights(o: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Piecewise-linear ("hat") weights of S keys at openings o.

    o : ndarray of shape (...,), in [0, 1]
    keys : ndarray of shape (S,), increasing, keys[0] = 0, keys[-1] = 1
    -> ndarray of shape (..., S), float64, rows summing to 1 (NaN rows where o is NaN)
    """
    o = np.asarray(o, dtype=np.float64)
    keys = np.asarray(keys, dtype=np.float64)
    s = len(keys)
    m = np.clip(np.searchsorted(keys, o, side="right") - 1, 0, s - 2)
    oc = np.where(np.isfinite(o), o, 0.0)
    t = (oc - keys[m]) / (keys[m + 1] - keys[m])
    out = np.zeros(o.shape + (s,))
    np.put_along_axis(out, m[..., None], (1.0 - t)[..., None], axis=-1)
    np.put_along_axis(out, (m + 1)[..., None], t[..., None], axis=-1)
    out[~np.isfinite(o)] = np.nan
    return out


@dataclass(frozen=True, eq=False)
class Eyelid:
    """One eye's lid control.

    Attributes
    ----------
    name : str
        "left", "right", ...
    top, bottom : str
        The eyelid markers.
    closed, open : float
        Calibrated lid distances, model units (closed < open).
    shapes : tuple of EyelidShape
        2 to 5 keys with ``at`` strictly increasing from 0 to 1.
    overrides : tuple of str
        Face expressions whose solved weights the control replaces (default: the shapes' expressions);
        those not among the shapes are set to 0.
    """

    name: str
    top: str
    bottom: str
    closed: float
    open: float
    shapes: tuple[EyelidShape, ...]
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        where = f"eyelids.{self.name}"
        if not 2 <= len(self.shapes) <= 5:
            raise FacebankError(f"{where}.shapes: expected 2 to 5 shapes, got {len(self.shapes)}")
        keys = [s.at for s in self.shapes]
        if keys[0] != 0.0 or keys[-1] != 1.0 or any(b <= a for a, b in zip(keys, keys[1:])):
            raise FacebankError(f"{where}.shapes: openings must rise strictly from 0 to 1, got {keys}")
        if not (np.isfinite(self.closed) and np.isfinite(self.open) and self.open > self.closed >= 0):
            raise FacebankError(f"{where}: expected 0 <= closed < open, got closed {self.closed}, open {self.open}")
        if self.top == self.bottom:
            raise FacebankError(f"{where}: top and bottom are the same marker {self.top!r}")
        if not self.overrides:
            object.__setattr__(self, "overrides",
                               tuple(s.expression for s in self.shapes if s.expression is not None))

    @property
    def keys(self) -> np.ndarray:
        return np.array([s.at for s in self.shapes])

    def factor(self, top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
        """Opening from lid marker positions top, bottom (..., 3), model units -> (...,) in [0, 1]."""
        d = np.linalg.norm(np.asarray(top, dtype=np.float64) - np.asarray(bottom, dtype=np.float64), axis=-1)
        return opening(d, self.closed, self.open)

    def weights(self, o: np.ndarray) -> dict[str, np.ndarray]:
        """Override values per expression for openings o (...,): {expression: (...,)}; NaN where o is NaN."""
        hat = inbetween_weights(o, self.keys)
        out = {name: np.zeros(np.shape(o)) + np.where(np.isfinite(o), 0.0, np.nan) for name in self.overrides}
        for m, s in enumerate(self.shapes):
            if s.expression is not None:
                out[s.expression] = hat[..., m]
        return out

    def apply(self, face: np.ndarray, names: Sequence[str], o: np.ndarray) -> np.ndarray:
        """Face weights (..., N) with the overridden expressions replaced; frames where o is NaN keep the solve."""
        face = np.array(face, dtype=np.float64, copy=True)
        pos = {n: i for i, n in enumerate(names)}
        for name, val in self.weights(o).items():
            i = pos[name]
            face[..., i] = np.where(np.isfinite(val), val, face[..., i])
        return face
