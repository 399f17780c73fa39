"""TRC (track row column) marker files, as written by motion-capture software.

Tab-separated text: a ``PathFileType`` line, a header of keys and values (rate, frame and marker counts,
units), a line of marker names (each over three columns), a line of X1 Y1 Z1 ..., then one row a frame:
``frame  time  x y z ...``. Blank or NaN cells are gaps (occluded markers).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ..take import UNITS, Take

__all__ = ["read_trc", "write_trc"]


def read_trc(path: str | os.PathLike) -> Take:
    """Read a TRC file into a Take (positions in the file's units, gaps as NaN)."""
    path = Path(path)
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise FacebankError(f"{path}: not a TRC file (expected a first line starting with 'PathFileType')")
    keys = lines[1].split("\t")
    vals = lines[2].split("\t")
    header = {k.strip(): v.strip() for k, v in zip(keys, vals)}
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header:
            raise FacebankError(f"{path}: header line 2 lacks {key}")
    try:
        rate = float(header["DataRate"])
        n_markers = int(header["NumMarkers"])
    except ValueError:
        raise FacebankError(f"{path}: header DataRate/NumMarkers must be numbers, got "
                            f"{header['DataRate']!r}/{header['NumMarkers']!r}") from None
    units = header["Units"]
    if units not in UNITS:
        raise FacebankError(f"{path}: header Units {units!r} is not one of {', '.join(UNITS)}")
    name_cells = lines[3].split("\t")[2:]
    names = [c.strip() for c in name_cells if c.strip()]
    if len(names) != n_markers:
        raise FacebankError(f"{path}: line 4 names {len(names)} markers, the header declares {n_markers}")
    ncol = 2 + 3 * n_markers
    rows = []
    frame_numbers = []
    first_data = 5
    for lineno in range(first_data, len(lines)):
        line = lines[lineno]
        if not line.strip():
            continue
        cells = line.split("\t")
        if len(cells) > ncol and any(c.strip() for c in cells[ncol:]):
            raise FacebankError(f"{path}: line {lineno + 1} has {(len(cells) - 2) / 3:.4g} markers' columns, "
                                f"the header declares {n_markers}")
        if len(cells) < ncol:
            if len(cells) < 2 or (len(cells) - 2) % 3:
                raise FacebankError(f"{path}: line {lineno + 1} has {len(cells)} columns, expected {ncol}")
            cells = cells + [""] * (ncol - len(cells))
        try:
            row = [float(c) if c.strip() else np.nan for c in cells[1:ncol]]
        except ValueError:
            for j, c in enumerate(cells[1:ncol]):
                try:
                    float(c) if c.strip() else None
                except ValueError:
                    what = "Time" if j == 0 else f"marker {names[(j - 1) // 3]} {'XYZ'[(j - 1) % 3]}"
                    raise FacebankError(
                        f"{path}: line {lineno + 1}, column {j + 2} ({what}): {c!r} is not a number") from None
            raise
        frame_numbers.append(cells[0])
        rows.append(row)
    if not rows:
        raise FacebankError(f"{path}: no frames after the header")
    data = np.asarray(rows, dtype=np.float64)
    times = data[:, 0]
    if np.isnan(times).any():
        times = np.arange(len(rows)) / rate
    pos = data[:, 1:].reshape(len(rows), n_markers, 3)
    bad = np.isnan(pos).any(axis=2)
    pos[bad] = np.nan
    allnan = np.nonzero(bad.all(axis=0))[0]
    if len(allnan):
        raise FacebankError(f"{path}: marker {names[allnan[0]]} has no valid sample in any frame")
    return Take(names=tuple(names), positions=pos, rate=rate, units=units, times=times, source=str(path))


def write_trc(path: str | os.PathLike, take: Take) -> Path:
    """Write a 3D take as TRC (gaps as empty cells)."""
    path = Path(path)
    if take.dims != 3:
        raise FacebankError(f"{path}: TRC holds 3D markers; this take has {take.dims}D positions")
    t, k = take.n_frames, take.n_markers
    out = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
           "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
           f"{take.rate:.2f}\t{take.rate:.2f}\t{t}\t{k}\t{take.units}\t{take.rate:.2f}\t1\t{t}",
           "Frame#\tTime\t" + "".join(f"{n}\t\t\t" for n in take.names),
           "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(k)),
           ""]
    cells = np.char.mod("%.5f", take.positions.reshape(t, -1).astype(np.float64))
    cells[np.isnan(take.positions.reshape(t, -1))] = ""
    for i in range(t):
        out.append(f"{i + 1}\t{take.times[i]:.6f}\t" + "\t".join(cells[i]))
    path.write_text("\n".join(out) + "\n")
    return path
