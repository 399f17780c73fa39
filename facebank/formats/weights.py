"""Expression weights on disk: CSV ``frame,time,<expression names>``, one row a frame."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FacebankError

__all__ = ["write_weights_csv", "read_weights_csv"]


def write_weights_csv(path: str | os.PathLike, names: Sequence[str], times: np.ndarray,
                      weights: np.ndarray, *, precision: int = 6) -> Path:
    """Write weights (T, N) with their times (T,) as CSV; returns the path."""
    path = Path(path)
    w = np.asarray(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names) or len(t) != len(w):
        raise FacebankError(f"{path}: weights {w.shape} do not match {len(names)} names and {len(t)} times")
    cells = np.char.mod(f"%.{precision}f", w)
    out = ["frame,time," + ",".join(names)]
    out += [f"{i},{t[i]:.6f}," + ",".join(cells[i]) for i in range(len(w))]
    path.write_text("\n".join(out) + "\n")
    return path


def read_weights_csv(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Read a weights CSV: returns (names, times (T,), weights (T, N))."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    if not lines:
        raise FacebankError(f"{path}: empty file, expected a 'frame,time,<names>' header")
    header = lines[0].split(",")
    if header[:2] != ["frame", "time"] or len(header) < 3:
        raise FacebankError(f"{path}: header must be 'frame,time,<expression names>', got {lines[0][:60]!r}")
    names = tuple(h.strip() for h in header[2:])
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(header):
            raise FacebankError(f"{path}: line {i} has {len(cells)} columns, the header has {len(header)}")
        try:
            rows.append([float(c) for c in cells[1:]])
        except ValueError:
            raise FacebankError(f"{path}: line {i} has a non-numeric cell") from None
    if not rows:
        raise FacebankError(f"{path}: no frames after the header")
    data = np.asarray(rows)
    return names, data[:, 0], data[:, 1:]
