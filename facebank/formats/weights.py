"""Expression weights on disk: CSV ``frame,time,<expression names>``, one row a frame, and JSON.

The CSV's frame column holds whole numbers, each above the last (a jump is a warning: rows missing); a
last line cut off by a write that stopped is dropped with a warning.

JSON layout (``write_weights_json``)::

    {"format": "facebank.weights", "version": 1,
     "names": ["eyeBlink_L", ...],          # N expression names
     "times": [0.0, 0.0167, ...],           # T times in seconds
     "weights": [[0.0, 0.12, ...], ...]}    # T rows of N weights

Writers take ``arkit=True`` to rename the columns through ``facebank.names``: the file then holds the
52 ARKit names in Apple's order (``eyeBlink_L`` -> ``eyeBlinkLeft``; ``browInnerUp`` = mean of
``browInnerUp_L/_R``; ARKit shapes the bank lacks are 0; shapes ARKit lacks are dropped).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import FacebankError
from ._text import check_frames, cut_reason, warn_cut

__all__ = ["write_weights_csv", "read_weights_csv", "write_weights_json", "read_weights_json",
           "read_weights", "arkit_weights"]


def arkit_weights(names: Sequence[str], weights: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    """Weights (T, N) named ``names`` renamed to the 52 ARKit names: (names (52,), weights (T, 52))."""
    from ..names import arkit_names, map_weights

    return arkit_names(), map_weights(list(names), np.asarray(weights, dtype=np.float64), arkit_names())


def write_weights_csv(path: str | os.PathLike, names: Sequence[str], times: np.ndarray,
                      weights: np.ndarray, *, precision: int = 6, arkit: bool = False) -> Path:
    """Write weights (T, N) with their times (T,) as CSV; returns the path.

    ``arkit=True`` writes the 52 ARKit names instead (see the module docstring)."""
    path = Path(path)
    if arkit:
        names, weights = arkit_weights(names, weights)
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
    raw = _raw(path)
    lines = _decode(path, raw).splitlines()
    if not lines:
        raise FacebankError(f"{path}: empty file, expected a 'frame,time,<names>' header")
    header = lines[0].split(",")
    if header[:2] != ["frame", "time"] or len(header) < 3:
        raise FacebankError(f"{path}: header must be 'frame,time,<expression names>', got {lines[0][:60]!r}")
    names = tuple(h.strip() for h in header[2:])
    body = [(i, line.split(",")) for i, line in enumerate(lines[1:], start=2) if line.strip()]
    if body:
        cut = cut_reason(raw, body[-1][1], [c for _, c in body[-50:-1]])
        if cut:
            warn_cut(path, body[-1][0], cut)
            body.pop()
    rows = []
    for i, cells in body:
        if len(cells) != len(header):
            raise FacebankError(f"{path}: line {i} has {len(cells)} columns, the header has {len(header)}")
        try:
            rows.append([float(c) for c in cells[1:]])
        except ValueError:
            j = next(j for j, c in enumerate(cells[1:]) if not _is_number(c))
            raise FacebankError(f"{path}: line {i}, column {header[j + 1].strip()!r}: {cells[j + 1]!r} is "
                                "not a number") from None
    if not rows:
        raise FacebankError(f"{path}: no frames after the header")
    check_frames(path, [c[0] for _, c in body], [i for i, _ in body])
    data = np.asarray(rows)
    _check_values(path, names, data[:, 0], data[:, 1:])
    return names, data[:, 0], data[:, 1:]


def _is_number(c: str) -> bool:
    try:
        float(c)
    except ValueError:
        return False
    return True


def _raw(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None


def _decode(path: Path, raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FacebankError(f"{path}: byte {exc.start} is not UTF-8 text, expected a UTF-8 weights file") from None


def _check_values(path: Path, names: tuple[str, ...], t: np.ndarray, w: np.ndarray) -> None:
    """Times finite and strictly increasing, weights finite: a weights file is solver output, so any
    other value is damage."""
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise FacebankError(f"{path}: names: expression {dup!r} appears twice, expected unique names")
    if not np.isfinite(t).all():
        i = int(np.argmax(~np.isfinite(t)))
        raise FacebankError(f"{path}: frame {i}: time {t[i]}, expected a finite time")
    if len(t) > 1 and not (np.diff(t) > 0).all():
        i = int(np.argmax(~(np.diff(t) > 0))) + 1
        raise FacebankError(f"{path}: frame {i}: time {t[i]:g} s does not follow {t[i - 1]:g} s, "
                            "expected increasing times")
    if not np.isfinite(w).all():
        f, j = (int(x[0]) for x in np.nonzero(~np.isfinite(w)))
        raise FacebankError(f"{path}: frame {f}: weight {names[j]!r} is {w[f, j]}, expected a finite number")


def write_weights_json(path: str | os.PathLike, names: Sequence[str], times: np.ndarray,
                       weights: np.ndarray, *, precision: int = 6, arkit: bool = False,
                       meta: dict | None = None) -> Path:
    """Write weights (T, N) with their times (T,) as JSON (layout in the module docstring).

    ``meta`` (a JSON-able dict: source take, rate, solver) is stored under ``"meta"``; ``arkit=True``
    writes the 52 ARKit names."""
    import json

    path = Path(path)
    if arkit:
        names, weights = arkit_weights(names, weights)
    w = np.asarray(weights, dtype=np.float64)
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    if w.ndim != 2 or w.shape[1] != len(names) or len(t) != len(w):
        raise FacebankError(f"{path}: weights {w.shape} do not match {len(names)} names and {len(t)} times")
    if not np.isfinite(w).all():
        raise FacebankError(f"{path}: weights contain NaN or infinite values")
    doc = {"format": "facebank.weights", "version": 1, "names": list(map(str, names)),
           "times": np.round(t, 6).tolist(), "weights": np.round(w, precision).tolist()}
    if meta:
        doc["meta"] = meta
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return path


def read_weights_json(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Read a weights JSON: returns (names, times (T,), weights (T, N))."""
    import json

    path = Path(path)
    try:
        doc = json.loads(_decode(path, _raw(path)))
    except json.JSONDecodeError as exc:
        raise FacebankError(f"{path}: not JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise FacebankError(f"{path}: not a weights file (JSON nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("format") != "facebank.weights":
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise FacebankError(f"{path}: format must be 'facebank.weights', got {got!r}")
    for key in ("names", "times", "weights"):
        if not isinstance(doc.get(key), list):
            raise FacebankError(f"{path}: field {key!r} must be a list, got {type(doc.get(key)).__name__}")
    if not all(isinstance(n, str) for n in doc["names"]):
        raise FacebankError(f"{path}: field 'names' must hold strings")
    names = tuple(doc["names"])
    try:
        t = np.asarray(doc["times"], dtype=np.float64).reshape(-1)
        w = np.asarray(doc["weights"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise FacebankError(f"{path}: 'times' and 'weights' must hold numbers, one row of "
                            f"{len(names)} per frame") from None
    if len(t) == 0:
        raise FacebankError(f"{path}: no frames ('times' is empty)")
    if w.shape != (len(t), len(names)):
        raise FacebankError(f"{path}: 'weights' has shape {w.shape}, expected ({len(t)}, {len(names)}) "
                            f"for {len(t)} times and {len(names)} names")
    _check_values(path, names, t, w)
    return names, t, w


def read_weights(path: str | os.PathLike) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Read a weights file chosen by extension (.csv or .json): (names, times (T,), weights (T, N))."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".csv":
        return read_weights_csv(path)
    if ext == ".json":
        return read_weights_json(path)
    raise FacebankError(f"{path}: unknown weights format {ext!r}, expected .csv or .json")
