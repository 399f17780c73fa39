"""A take: tracked marker positions over time, as read from a mocap file or recorded live.

Readers (``facebank.formats``) turn files into a ``Take``; units are converted once, at that boundary,
with ``Take.to_units``. A gap (an occluded marker) is NaN in ``positions``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .errors import FacebankError

__all__ = ["Take", "UNITS", "unit_scale"]

#: metres per unit
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048}


def unit_scale(src: str, dst: str, *, where: str = "units") -> float:
    """Factor that converts a length in ``src`` units to ``dst`` units."""
    for u in (src, dst):
        if u not in UNITS:
            raise FacebankError(f"{where}: unknown units {u!r}, expected one of {', '.join(UNITS)}")
    return UNITS[src] / UNITS[dst]


@dataclass(frozen=True, eq=False)
class Take:
    """Marker trajectories.

    Attributes
    ----------
    names : tuple of str, length K
        Marker labels.
    positions : ndarray of shape (T, K, D), float32
        Marker positions (D = 3, or 2 for image-space tracking); NaN where a marker is missing.
    rate : float
        Frames per second.
    units : str
        Length units of ``positions`` (see ``UNITS``); "px" allowed for 2D tracking.
    times : ndarray of shape (T,), float64
        Time of each frame in seconds.
    source : str
        Where the take came from, for messages.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    rate: float
    units: str = "mm"
    times: np.ndarray | None = None
    source: str = "<memory>"

    def __post_init__(self) -> None:
        pos = np.ascontiguousarray(self.positions, dtype=np.float32)
        names = tuple(str(n) for n in self.names)
        if pos.ndim != 3 or pos.shape[2] not in (2, 3):
            raise FacebankError(f"{self.source}: positions must have shape (T, K, 2|3), got {pos.shape}")
        if pos.shape[1] != len(names):
            raise FacebankError(f"{self.source}: {pos.shape[1]} marker columns but {len(names)} names")
        if pos.shape[0] == 0:
            raise FacebankError(f"{self.source}: the take has no frames")
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise FacebankError(f"{self.source}: marker name {dup!r} appears twice")
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise FacebankError(f"{self.source}: frame rate must be > 0, got {self.rate}")
        if np.isinf(pos).any():
            raise FacebankError(f"{self.source}: positions contain infinite values")
        times = (np.arange(pos.shape[0]) / float(self.rate) if self.times is None
                 else np.asarray(self.times, dtype=np.float64))
        if times.shape != (pos.shape[0],):
            raise FacebankError(f"{self.source}: {len(times)} times for {pos.shape[0]} frames")
        pos.flags.writeable = False
        times.flags.writeable = False
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "rate", float(self.rate))

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def n_markers(self) -> int:
        return self.positions.shape[1]

    @property
    def dims(self) -> int:
        return self.positions.shape[2]

    @property
    def mask(self) -> np.ndarray:
        """Valid samples, shape (T, K), bool."""
        return np.isfinite(self.positions).all(axis=2)

    def to_units(self, units: str) -> "Take":
        """The same take in other length units."""
        if units == self.units:
            return self
        s = unit_scale(self.units, units, where=f"{self.source}: units")
        return dataclasses.replace(self, positions=self.positions * np.float32(s), units=units)

    def select(self, names) -> "Take":
        """Only the named markers, in the given order."""
        missing = [n for n in names if n not in self.names]
        if missing:
            raise FacebankError(f"{self.source}: markers {missing} are not in the take")
        idx = [self.names.index(n) for n in names]
        return dataclasses.replace(self, names=tuple(names), positions=self.positions[:, idx])

    def frames(self, start: int = 0, stop: int | None = None) -> "Take":
        """Frames start..stop-1."""
        return dataclasses.replace(self, positions=self.positions[start:stop], times=self.times[start:stop])

    def with_positions(self, positions: np.ndarray) -> "Take":
        """The same take with new positions (T, K, D)."""
        return dataclasses.replace(self, positions=positions)
