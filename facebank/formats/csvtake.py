"""The facebank CSV take layout: one row a frame, three (or two) columns a marker.

```
# units=mm rate=60
frame,time,Chin_x,Chin_y,Chin_z,Brow_L_x,Brow_L_y,Brow_L_z
0,0.0,1.2,3.4,5.6,...
```
The first line (a comment) declares the units and, optionally, the rate (else taken from the times; a
declared rate the times do not step at is a warning, and the times' rate is used). Columns end in ``_x``,
``_y`` (and ``_z`` for 3D). Empty or ``nan`` cells are gaps. The frame column holds whole numbers, each
above the last (a jump is a warning: rows missing); a last line cut off by a write that stopped is dropped
with a warning.
"""

from __future__ import annotations

import csv
import io
import os
import re
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ..take import UNITS, Take
from ._text import RATE_MAX as _RATE_MAX, RATE_MIN as _RATE_MIN, check_frames, cut_reason, decode_text, rate_of_times, warn_cut

__all__ = ["read_csv_take", "write_csv_take"]

_UNITS_LINE = re.compile(r"^#.*?units\s*=\s*(\w+)(?:.*?rate\s*=\s*(\S+))?")


def _rate_value(text: str, path: Path) -> float:
    try:
        rate = float(text)
    except ValueError:
        raise FacebankError(f"{path}: line 1: rate={text!r} is not a number, expected e.g. rate=60") from None
    if not (np.isfinite(rate) and _RATE_MIN <= rate <= _RATE_MAX):
        raise FacebankError(f"{path}: line 1: rate={text}, expected a frame rate between {_RATE_MIN:g} "
                            f"and {_RATE_MAX:g} Hz")
    return rate


def read_csv_take(path: str | os.PathLike, *, units: str | None = None, rate: float | None = None) -> Take:
    """Read the facebank CSV take layout (see module docstring).

    Raises FacebankError naming the file, the line and the column for bad input: unknown units or rate,
    a header that is not ``frame,time,<name>_x,...``, a row of another width, a cell that is not a
    number, times that are not finite and increasing."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    text = decode_text(raw, path)
    lines = text.splitlines()
    meta_units, meta_rate = None, None
    skipped = 0
    while lines and lines[0].startswith("#"):
        m = _UNITS_LINE.match(lines[0])
        if m:
            meta_units = m.group(1)
            meta_rate = _rate_value(m.group(2), path) if m.group(2) else None
        lines = lines[1:]
        skipped += 1
    units = units or meta_units
    if units is None:
        raise FacebankError(f"{path}: units unknown; start the file with '# units=mm rate=60' or pass units")
    if units not in UNITS and units != "px":
        raise FacebankError(f"{path}: units {units!r} is not one of {', '.join(UNITS)}, px")
    try:
        rows = list(csv.reader(io.StringIO("\n".join(lines))))
    except csv.Error as exc:
        raise FacebankError(f"{path}: not a readable CSV file ({exc})") from None
    if len(rows) < 2:
        raise FacebankError(f"{path}: expected a header row and at least one frame")
    header = [h.strip() for h in rows[0]]
    if header[:2] != ["frame", "time"]:
        raise FacebankError(f"{path}: header must start with 'frame,time', got {','.join(header[:2])!r}")
    cols = header[2:]
    dims = 3 if any(c.endswith("_z") for c in cols) else 2
    if len(cols) % dims or not cols:
        raise FacebankError(f"{path}: {len(cols)} marker columns is not a multiple of {dims}")
    names = []
    for i in range(0, len(cols), dims):
        stem = cols[i][:-2]
        want = [f"{stem}_{a}" for a in "xyz"[:dims]]
        if cols[i:i + dims] != want:
            raise FacebankError(f"{path}: header columns {cols[i:i + dims]} should be {want}")
        names.append(stem)
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FacebankError(f"{path}: header: marker {dup!r} appears twice, expected unique names")
    ncol = len(header)
    body = [(r + 2 + skipped, row) for r, row in enumerate(rows[1:])]
    cut = cut_reason(raw, body[-1][1], [row for _, row in body[-50:-1]])
    if cut:
        warn_cut(path, body[-1][0], cut)
        body.pop()
        if not body:
            raise FacebankError(f"{path}: no frames after the header (the only row is cut off)")
    data = np.empty((len(body), ncol - 1))
    for r, (lineno, row) in enumerate(body):
        if len(row) != ncol:
            raise FacebankError(f"{path}: line {lineno} has {len(row)} columns, the header has {ncol}")
        for j, cell in enumerate(row[1:]):
            c = cell.strip()
            try:
                data[r, j] = float(c) if c else np.nan
            except ValueError:
                raise FacebankError(f"{path}: line {lineno}, column {header[j + 1]!r}: {c!r} is not a number") from None
            if np.isinf(data[r, j]) or (j == 0 and np.isnan(data[r, j])):
                raise FacebankError(f"{path}: line {lineno}, column {header[j + 1]!r}: {c!r}, expected a "
                                    f"finite number{'' if j == 0 else ' or an empty cell (a gap)'}")
    frames = check_frames(path, [row[0] for _, row in body], [n for n, _ in body])
    times = data[:, 0]
    if len(times) > 1 and not (np.diff(times) > 0).all():
        i = int(np.argmax(~(np.diff(times) > 0))) + 1
        raise FacebankError(f"{path}: line {body[i][0]}, column 'time': {times[i]:g} s does not follow "
                            f"{times[i - 1]:g} s, expected increasing times")
    if rate is None and meta_rate is not None:
        rate = rate_of_times(path, "line 1: rate=", meta_rate, times, frames)
    if rate is None:
        dt = np.diff(times)
        if len(dt) == 0:
            raise FacebankError(f"{path}: cannot infer the rate from one frame; declare rate= in the first line")
        rate = 1.0 / float(np.median(dt))
    pos = data[:, 1:].reshape(len(data), len(names), dims)
    pos[np.isnan(pos).any(axis=2)] = np.nan
    return Take(names=tuple(names), positions=pos, rate=rate, units=units, times=times, source=str(path))


def write_csv_take(path: str | os.PathLike, take: Take) -> Path:
    """Write a take in the facebank CSV layout."""
    path = Path(path)
    axes = "xyz"[: take.dims]
    header = ["frame", "time"] + [f"{n}_{a}" for n in take.names for a in axes]
    flat = take.positions.reshape(take.n_frames, -1).astype(np.float64)
    cells = np.char.mod("%.6g", flat)
    cells[np.isnan(flat)] = ""
    out = [f"# units={take.units} rate={take.rate:g}", ",".join(header)]
    for i in range(take.n_frames):
        out.append(f"{i},{take.times[i]:.6f}," + ",".join(cells[i]))
    path.write_text("\n".join(out) + "\n")
    return path
