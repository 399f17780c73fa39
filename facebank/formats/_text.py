"""What the text readers (TRC, CSV takes, weights CSV) share: decoding, and the checks of a table's rows
against each other: a last line cut off while writing, the frame column, a declared rate against the
times."""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FacebankError

#: a declared rate and the Time column's agree to within this share (printed times round the step)
RATE_TOLERANCE = 0.01
#: frame rates (Hz) taken as real
RATE_MIN, RATE_MAX = 0.01, 1e6

_NUMBER = re.compile(r"^[+-]?(\d*)(?:\.(\d*))?(?:[eE][+-]?(\d+))?$")

def decode_text(raw: bytes, path: Path) -> str:
    """UTF-8 text; other bytes (an exporter's Latin-1 or cp1252 marker names) read as Latin-1, with a
    warning, so that a name keeps its letters instead of a replacement character."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        warnings.warn(f"{path}: byte {exc.start} is not UTF-8; the file is read as Latin-1", stacklevel=3)
        return raw.decode("latin-1")


def _shape(cell: str) -> tuple[int, int, int | None] | None:
    """(significant digits, digits after the point, exponent digits or None) of a number as written, None
    for anything else."""
    m = _NUMBER.match(cell.strip())
    if m is None or not (m.group(1) or m.group(2)):
        return None
    whole, frac = m.group(1) or "", m.group(2) or ""
    return len((whole + frac).lstrip("0")) or 1, len(frac), None if m.group(3) is None else len(m.group(3))


def cut_reason(raw: bytes, last: Sequence[str], others: Sequence[Sequence[str]]) -> str | None:
    """Why the last data row may be cut off by a write that stopped, or None when it is whole.

    Only a file that does not end with a line end is suspect (every writer ends its rows with one). Its
    last row is whole when it has the columns of the rows before it and its last number as many digits
    as that column's other rows: as many after the point when they all have the same (``%.5f``), else as
    many significant digits as the most they have (``%.6g`` drops trailing zeros); a cut only ever
    shortens a number. With no other row, the row's own numbers (but the frame's) stand for the column."""
    if not raw or raw.endswith((b"\n", b"\r")):
        return None
    width = max((len(r) for r in others), default=len(last))
    if len(last) < width:
        return f"it has {len(last)} of the {width} columns of the rows before it"
    j = len(last) - 1
    cell = last[j].strip()
    if not cell:
        return "it ends in an empty cell"
    got = _shape(cell)
    column = [r[j] for r in others if len(r) > j] if others else list(last[1:j])
    seen = [s for s in (_shape(c) for c in column if c.strip()) if s is not None]
    if got is None or not seen:
        return None  # not a number: the row's own check refuses it
    if got[2] is not None and got[2] < 2:
        return f"its last number {cell!r} ends in a one-digit exponent"
    decimals = {s[1] for s in seen}
    if len(decimals) == 1 and min(decimals) > 0:
        dec = decimals.pop()
        if got[1] < dec:
            return f"its last number {cell!r} has {got[1]} digits after the point, that column's other rows {dec}"
        return None
    sig = max(s[0] for s in seen)
    if got[0] < sig:
        return f"its last number {cell!r} has {got[0]} significant digits, that column's other rows up to {sig}"
    return None


def warn_cut(path: Path, lineno: int, reason: str) -> None:
    warnings.warn(f"{path}: line {lineno} (the last) is cut off: the file ends without a line end and "
                  f"{reason}; the line is dropped", stacklevel=3)


def check_frames(path: Path, cells: Sequence[str], linenos: Sequence[int], column: str = "frame") -> np.ndarray:
    """The frame column (T,) as whole numbers, each above the one before; a jump (rows missing between
    two frames) is a warning. Raises FacebankError naming the line for anything else."""
    frames = np.empty(len(cells), np.int64)
    for i, (c, lineno) in enumerate(zip(cells, linenos)):
        c = c.strip()
        try:
            v = float(c)
        except ValueError:
            v = np.nan
        if not (np.isfinite(v) and v == int(v) and abs(v) < 2 ** 53):
            raise FacebankError(f"{path}: line {lineno}, column {column!r}: {c!r}, expected a whole frame number")
        frames[i] = int(v)
        if i and frames[i] <= frames[i - 1]:
            raise FacebankError(f"{path}: line {lineno}, column {column!r}: frame {frames[i]} does not follow "
                                f"frame {frames[i - 1]}, expected increasing frame numbers")
    step = np.diff(frames)
    jumps = np.nonzero(step > 1)[0]
    if len(jumps):
        i = int(jumps[0])
        warnings.warn(f"{path}: column {column!r}: the frame numbers skip {int((step[jumps] - 1).sum())} "
                      f"frame(s) in {len(jumps)} place(s) (first: line {linenos[i + 1]}, frame {frames[i + 1]} "
                      f"after frame {frames[i]}): rows missing?", stacklevel=3)
    return frames


def rate_of_times(path: Path, field: str, declared: float, times: np.ndarray, frames: np.ndarray | None = None) -> float:
    """The frame rate: ``declared`` when the Time column steps at it (within ``RATE_TOLERANCE``), else the
    Time column's own rate (its median step per frame number), with a warning naming ``field``."""
    if len(times) < 2:
        return declared
    step = np.diff(times)
    if frames is not None:
        step = step / np.diff(frames)
    dt = float(np.median(step))
    measured = 1.0 / dt
    if abs(measured - declared) <= RATE_TOLERANCE * declared:
        return declared
    n = (frames[-1] - frames[0]) if frames is not None else len(times) - 1
    span = n / float(times[-1] - times[0])  # over the whole take: finer than one printed step
    if abs(span - measured) <= RATE_TOLERANCE * measured:
        measured = span
    if not RATE_MIN <= measured <= RATE_MAX:
        raise FacebankError(f"{path}: {field} declares {declared:g} Hz, the Time column steps at {measured:.4g} Hz "
                            f"(median step {dt:.6g} s), expected a frame rate between {RATE_MIN:g} and "
                            f"{RATE_MAX:g} Hz")
    warnings.warn(f"{path}: {field} declares {declared:g} Hz, the Time column steps at {measured:.4g} Hz "
                  f"(median step {dt:.6g} s); the take is read at the Time column's {measured:.4g} Hz",
                  stacklevel=3)
    return measured
