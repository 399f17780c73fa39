"""TRC (track row column) marker files, as written by motion-capture software.

Tab-separated text: a ``PathFileType`` line, a header of keys and values (rate, frame and marker counts,
units), a line of marker names (each over three columns), a line of X1 Y1 Z1 ..., then one row a frame:
``frame  time  x y z ...``. Blank or NaN cells are gaps (occluded markers).

Dialects read: header values padded with extra tabs or spaces, comma-separated files, a blank line or
none between the axis line and the data, units spelt out (``millimeters``). Damage is refused, never
absorbed: a row with a broken marker triple, fewer rows than ``NumFrames``, times that are not finite
and increasing, a frame column that is not whole numbers each above the last. A row that stops early by
whole markers (writers that trim trailing gaps) reads those markers as gaps, with a warning; a marker
never valid stays a gap, with a warning. Warned: a last line cut off by a write that stopped (dropped),
frame numbers that skip rows, a ``DataRate`` the Time column does not step at (the Time column's rate is
used). Header values are matched to their keys by position, so an empty value never shifts the others.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ..take import UNITS, Take
from ._text import RATE_MAX as _RATE_MAX, RATE_MIN as _RATE_MIN, check_frames, cut_reason, decode_text, rate_of_times, warn_cut

__all__ = ["read_trc", "write_trc"]

_UNIT_ALIASES = {"millimeters": "mm", "millimetres": "mm", "centimeters": "cm", "centimetres": "cm",
                 "meters": "m", "metres": "m", "inches": "in", "feet": "ft"}


def _split(line: str) -> list[str]:
    """Header cells split on tabs or commas (on spaces when there are neither), stripped, empty ones kept."""
    parts = re.split(r"[\t,]", line) if re.search(r"[\t,]", line) else line.split()
    return [c.strip() for c in parts]


def _header(path: Path, keys_line: str, vals_line: str) -> dict[str, str]:
    """Header keys (line 2) -> values (line 3).

    Cells are matched by position when the values line has a cell for every key (and only empty ones
    after them), so that an empty value stays that key's; otherwise the empty cells are taken as padding
    (files that pad the values with extra tabs) and the non-empty ones matched in order."""
    keys, vals = _split(keys_line), _split(vals_line)
    while keys and not keys[-1]:
        keys.pop()
    if all(keys) and len(vals) >= len(keys) and not any(vals[len(keys):]):
        return dict(zip(keys, vals))
    keys, vals = [k for k in keys if k], [v for v in vals if v]
    if len(keys) != len(vals):
        raise FacebankError(f"{path}: header line 2 has {len(keys)} keys, line 3 has {len(vals)} values, "
                            "expected one value a key")
    return dict(zip(keys, vals))


def read_trc(path: str | os.PathLike) -> Take:
    """Read a TRC file into a Take (positions in the file's units, gaps as NaN).

    Raises FacebankError naming the file, the line and the field on damaged input (see the module
    docstring for what is read and what is refused)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    lines = decode_text(raw, path).splitlines()
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise FacebankError(f"{path}: not a TRC file (expected a first line starting with 'PathFileType' "
                            "and at least 5 lines)")
    header = _header(path, lines[1], lines[2])
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header:
            raise FacebankError(f"{path}: header line 2 lacks {key}")
        if not header[key]:
            raise FacebankError(f"{path}: header {key} is empty (line 3, below {key}), expected a value")
    try:
        rate = float(header["DataRate"])
        n_markers = int(header["NumMarkers"])
    except ValueError:
        raise FacebankError(f"{path}: header DataRate/NumMarkers must be numbers, got "
                            f"{header['DataRate']!r}/{header['NumMarkers']!r}") from None
    if not (np.isfinite(rate) and _RATE_MIN <= rate <= _RATE_MAX):
        raise FacebankError(f"{path}: header DataRate is {rate:g}, expected a frame rate between "
                            f"{_RATE_MIN:g} and {_RATE_MAX:g} Hz")
    if not 1 <= n_markers <= 100_000:
        raise FacebankError(f"{path}: header NumMarkers is {n_markers}, expected at least 1 marker")
    n_frames = None
    if header.get("NumFrames", "") != "":
        try:
            n_frames = int(header["NumFrames"])
        except ValueError:
            raise FacebankError(f"{path}: header NumFrames must be a whole number, got "
                                f"{header['NumFrames']!r}") from None
    units = header["Units"]
    units = _UNIT_ALIASES.get(units.lower(), units)
    if units not in UNITS:
        raise FacebankError(f"{path}: header Units {header['Units']!r} is not one of {', '.join(UNITS)}")

    delim = "\t" if "\t" in lines[3] else ("," if "," in lines[3] else None)
    name_cells = (lines[3].split(delim) if delim else lines[3].split())[2:]
    names = [c.strip() for c in name_cells if c.strip()]
    if len(names) != n_markers:
        raise FacebankError(f"{path}: line 4 names {len(names)} markers, the header declares {n_markers}")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FacebankError(f"{path}: line 4: marker name {dup!r} appears twice, expected unique names")
    ncol = 2 + 3 * n_markers
    data_lines = [(i + 1, (lines[i].split(delim) if delim else lines[i].split()))
                  for i in range(5, len(lines)) if lines[i].strip()]
    if data_lines:
        cut = cut_reason(raw, data_lines[-1][1], [c for _, c in data_lines[-50:-1]])
        if cut:
            warn_cut(path, data_lines[-1][0], cut)
            data_lines.pop()
    rows: list[list[float]] = []
    short: list[int] = []
    for lineno, cells in data_lines:
        lineno -= 1
        if len(cells) > ncol and any(c.strip() for c in cells[ncol:]):
            raise FacebankError(f"{path}: line {lineno + 1} has {(len(cells) - 2) / 3:.4g} markers' columns, "
                                f"the header declares {n_markers}")
        if len(cells) < ncol:
            if len(cells) < 2 or (len(cells) - 2) % 3:
                raise FacebankError(f"{path}: line {lineno + 1} has {len(cells)} columns, expected {ncol} "
                                    f"(frame, time and 3 for each of {n_markers} markers)")
            short.append(lineno + 1)
            cells = cells + [""] * (ncol - len(cells))
        row = []
        for j, c in enumerate(cells[1:ncol]):
            c = c.strip()
            try:
                row.append(float(c) if c else np.nan)
            except ValueError:
                what = "Time" if j == 0 else f"marker {names[(j - 1) // 3]} {'XYZ'[(j - 1) % 3]}"
                raise FacebankError(
                    f"{path}: line {lineno + 1}, column {j + 2} ({what}): {c!r} is not a number") from None
        rows.append(row)
    if not rows:
        raise FacebankError(f"{path}: no frames after the header")
    if n_frames is not None and len(rows) < n_frames:
        raise FacebankError(f"{path}: header NumFrames declares {n_frames} frames, the file has "
                            f"{len(rows)} rows (truncated?)")
    if n_frames is not None and len(rows) > n_frames:
        warnings.warn(f"{path}: header NumFrames declares {n_frames} frames, the file has {len(rows)} rows; "
                      "all rows are read", stacklevel=2)
    if short:
        warnings.warn(f"{path}: {len(short)} row(s) stop before the last marker (first: line {short[0]}); "
                      "the missing markers read as gaps", stacklevel=2)
    frames = check_frames(path, [c[0] for _, c in data_lines], [n for n, _ in data_lines], "Frame#")
    data = np.asarray(rows, dtype=np.float64)
    times = data[:, 0]
    if np.isnan(times).all():
        times = (frames - frames[0]) / rate
    elif not np.isfinite(times).all():
        i = int(np.argmax(~np.isfinite(times)))
        raise FacebankError(f"{path}: row {i + 1} (Time): {times[i]}, expected a finite time")
    elif len(times) > 1 and not (np.diff(times) > 0).all():
        i = int(np.argmax(~(np.diff(times) > 0))) + 1
        raise FacebankError(f"{path}: row {i + 1} (Time): {times[i]:g} s does not follow {times[i - 1]:g} s, "
                            "expected increasing times")
    else:
        rate = rate_of_times(path, "header DataRate", rate, times, frames)
    pos = data[:, 1:].reshape(len(rows), n_markers, 3)
    if np.isinf(pos).any():
        f, m = (int(x[0]) for x in np.nonzero(np.isinf(pos).any(axis=2)))
        raise FacebankError(f"{path}: row {f + 1}, marker {names[m]}: infinite coordinate, expected a number "
                            "or an empty cell")
    bad = np.isnan(pos).any(axis=2)
    pos[bad] = np.nan
    allnan = np.nonzero(bad.all(axis=0))[0]
    if len(allnan):
        warnings.warn(f"{path}: {len(allnan)} marker(s) have no valid sample in any frame (first: "
                      f"{names[allnan[0]]}); kept as gaps", stacklevel=2)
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
