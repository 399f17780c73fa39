"""Per-shape timing: how fast each expression may move, in Hz, set per shape or glob (``[filter.shapes]``).

One cutoff for every marker makes a choice for all shapes at once: a low-pass that calms the mouth also
softens a 100-150 ms blink. ``ShapeTiming`` turns a table {shape or glob: Hz} into the two filter stages
around the solve, prepared once per pipeline from the bank's deltas at the bound points:

- before the solve, each real marker k is filtered at c_k = the highest cutoff of the shapes that move it
  noticeably (|A_jk| >= ``NOTICEABLE`` x shape j's largest motion at a marker), so a fast shape's motion
  reaches the solve through its markers;
- after the solve, each shape j whose markers let faster motion through than it wants
  (f_j < max c_k over its markers) has its weight curve smoothed at f_j, so shapes that share a fast
  marker (a squint on the lid markers) stay as smooth as before and slow shapes (visemes) get theirs.

Shapes not in the table get the base cutoff (``lowpass_hz``); with an empty table the two stages are
exactly the global low-pass. Offline both stages are zero-phase Butterworths (``filter.lowpass``,
``filter.lowpass_curves``); live, the causal marker filter runs with a per-marker time-scale factor
c_k / base (``filter.OneEuro``/``ConstantVelocityKalman`` ``speed``) and the smoothed weight curves go
through a first-order causal low-pass at f_j. Cutoffs in Hz, float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from fnmatch import fnmatchcase
from typing import Sequence

import numpy as np

from .errors import FacebankError, did_you_mean

__all__ = ["ShapeTiming", "match_shapes", "NOTICEABLE"]

#: a shape moves a marker noticeably when its delta there is at least this share of its largest one
NOTICEABLE = 0.1

_GLOB = set("*?[")


def _matches(pattern: str, name: str) -> bool:
    # a sub-bank's "<region>.<expression>" matches on the expression too
    return fnmatchcase(name, pattern) or ("." in name and fnmatchcase(name.split(".", 1)[1], pattern))


def match_shapes(table: Sequence[tuple[str, float]], names: Sequence[str], *,
                 where: str = "options: shape_hz") -> np.ndarray:
    """Each expression's cutoff from a table of (name or glob, Hz): (N,) float64, NaN where none matches.

    An exact name wins over globs; among globs the longest pattern wins. Raises FacebankError, with
    ``where`` and the entry in front (``hero.toml: filter.shapes."eyeBlnk_*"``), for an entry that
    matches no expression, a non-positive or non-finite cutoff, or a name two globs of the same length
    give different cutoffs.
    """
    names = list(names)
    out = np.full(len(names), np.nan)
    rank = np.full(len(names), -1)  # the length of the winning pattern (exact names: above any glob)
    owner: list[str | None] = [None] * len(names)
    for pattern, hz in table:
        at = f'{where}."{pattern}"'
        if not (isinstance(hz, (int, float)) and not isinstance(hz, bool) and np.isfinite(hz) and hz > 0):
            raise FacebankError(f"{at}: the cutoff must be a number > 0 (Hz), got {hz!r}")
        glob = bool(_GLOB & set(pattern))
        hit = [i for i, n in enumerate(names) if (_matches(pattern, n) if glob else
                                                 n == pattern or n.split(".", 1)[-1] == pattern)]
        if not hit:
            what = "matches no expression" if glob else "unknown expression"
            hint = "" if glob else did_you_mean(pattern, names)
            if not hint:
                hint = f" (the expressions: {', '.join(names[:6])}{', ...' if len(names) > 6 else ''})"
            raise FacebankError(f"{at}: {what}{hint}")
        r = 10 ** 6 if not glob else len(pattern)
        for i in hit:
            if r > rank[i]:
                out[i], rank[i], owner[i] = float(hz), r, pattern
            elif r == rank[i] and float(hz) != out[i]:
                raise FacebankError(f'{at}: {names[i]} is matched by "{owner[i]}" ({out[i]:g} Hz) and "{pattern}" '
                                    f"({float(hz):g} Hz) alike; give {names[i]} its own entry")
    return out


@dataclass(frozen=True, eq=False)
class ShapeTiming:
    """Per-shape cutoffs resolved against one solve (``ShapeTiming.prepare``).

    Attributes
    ----------
    names : tuple of str, length N — the solved expressions
    shape_hz : ndarray of shape (N,), Hz — each shape's cutoff: its table entry, else ``base_hz``
    marker_hz : ndarray of shape (K,), Hz — each real marker's: the highest ``shape_hz`` of the shapes
        that move it noticeably (``base_hz`` for a marker none moves)
    smooth : ndarray of shape (N,), bool — shapes whose weight curve is smoothed at ``shape_hz`` after
        the solve (their markers pass faster motion than they want)
    base_hz : float — the cutoff of the shapes not listed, and the live filter's reference
    table : tuple of (str, float) — the entries as given
    """

    names: tuple[str, ...]
    shape_hz: np.ndarray
    marker_hz: np.ndarray
    smooth: np.ndarray
    base_hz: float
    table: tuple[tuple[str, float], ...]

    @classmethod
    def prepare(cls, table: Sequence[tuple[str, float]], names: Sequence[str], design: np.ndarray, dims: int,
                base_hz: float, *, where: str = "options: shape_hz") -> "ShapeTiming":
        """Resolve ``table`` for a solve whose design at the K real markers is ``design`` (K*D, N), rows
        marker-major (``Binding.design``), ``dims`` = D; ``base_hz`` > 0 for the shapes not listed."""
        names = tuple(names)
        n = len(names)
        assert design.shape[1] == n and design.shape[0] % dims == 0
        hz = match_shapes(table, names, where=where)
        shape_hz = np.where(np.isnan(hz), float(base_hz), hz)
        k = design.shape[0] // dims
        motion = np.linalg.norm(design.T.reshape(n, k, dims), axis=2)  # (N, K) model units
        top = motion.max(axis=1, keepdims=True)
        moves = (motion > 0) & (motion >= NOTICEABLE * top)  # (N, K)
        marker_hz = np.where(moves, shape_hz[:, None], -np.inf).max(axis=0, initial=-np.inf)
        marker_hz = np.where(np.isfinite(marker_hz), marker_hz, float(base_hz))
        fastest = np.where(moves, marker_hz[None, :], -np.inf).max(axis=1, initial=-np.inf)
        smooth = shape_hz < fastest
        return cls(names=names, shape_hz=shape_hz, marker_hz=marker_hz, smooth=smooth, base_hz=float(base_hz),
                   table=tuple((str(p), float(h)) for p, h in table))

    @property
    def marker_speed(self) -> np.ndarray:
        """(K,) the live causal filter's per-marker time-scale factor c_k / base."""
        return self.marker_hz / self.base_hz

    def check_rate(self, rate: float, where: str) -> None:
        """Every cutoff in use must lie below the Nyquist frequency of a ``rate`` Hz take."""
        nyq = rate / 2
        for pattern, hz in self.table:
            if hz >= nyq:
                raise FacebankError(f'{where}: shape_hz "{pattern}" = {hz:g} Hz must lie below {nyq:g} Hz, '
                                    f"half the take's {rate:g} Hz")

    def take_cutoffs(self, take_names: Sequence[str], marker_names: Sequence[str]) -> np.ndarray:
        """The offline low-pass cutoff of each marker of a take (K_take,): the bound ones' ``marker_hz``
        (``marker_names`` in solve order), the base for the others (stable-only markers)."""
        idx = {m: i for i, m in enumerate(marker_names)}
        return np.array([self.marker_hz[idx[m]] if m in idx else self.base_hz for m in take_names])

    def smooth_take(self, weights: np.ndarray, rate: float, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Offline: the ``smooth`` columns of weights (T, N) low-passed zero-phase at their cutoffs, then
        clipped to [lo, hi] (N,); (T, N) float64."""
        from .filter import lowpass_curves

        w = np.array(weights, dtype=np.float64)
        cols = np.nonzero(self.smooth)[0]
        if cols.size:
            w[:, cols] = np.clip(lowpass_curves(w[:, cols], self.shape_hz[cols], rate), lo[cols], hi[cols])
        return w

    def weight_filter(self):
        """Live: a causal first-order low-pass for the ``smooth`` columns, one (n_smooth, 1) ``OneEuro`` with
        beta 0 and min_cutoff the shapes' cutoffs (a one-pole low-pass at f_j), or None with none to smooth."""
        from .filter import OneEuro

        cols = np.nonzero(self.smooth)[0]
        if not cols.size:
            return None
        return OneEuro((cols.size, 1), min_cutoff=1.0, beta=0.0, d_cutoff=1.0, max_gap=0,
                       speed=self.shape_hz[cols])
