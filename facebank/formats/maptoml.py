"""Marker maps as TOML: the file a user writes to bind tracked markers to model points.

```toml
units = "cm"                 # units of the bank model; a take declares its own
[stabilise]
markers = ["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"]   # optional, for head stabilisation
[markers.Chin]
vertex = 1234
weight = 1.0                 # importance of this marker, optional
[markers.Mouth_Lend]
triangle = [10, 11, 12]      # or: face = 345 (a polygon index of the mesh)
barycentric = [0.2, 0.3, 0.5]
gain = [1.0, 1.0, 1.0]       # per-axis scale of this marker's displacement, optional
[markers.lidR]               # a relative marker: the vector from vertex 5678 (or the mean of two) to 1234
vertex = 1234
minus = [5678]
span = true                  # an opening that closes (an eyelid): read as a share of the neutral opening
only = ["!eyeLook*"]         # the expressions this marker measures (names or globs, !glob: all but; default: all)
```
The map may also give ``axis_weights = [1, 1, 0.3]``: the rows of each axis are weighted so (a monocular
tracker's depth is a guess, weaker than its image-plane x and y).
Tables other than ``markers`` are kept in ``MarkerMap.extra`` for the stages that read them.
"""

from __future__ import annotations

import os
import re
import tomllib
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..binding import MarkerEntry, MarkerMap, check_barycentric
from ..errors import FacebankError
from ..take import UNITS

__all__ = ["read_map", "parse_map", "write_map", "map_to_dict", "read_toml"]

_KEYS = {"vertex", "triangle", "face", "barycentric", "weight", "gain", "minus", "span", "only"}


def read_toml(path: str | os.PathLike) -> dict:
    """A TOML file as data; an unreadable or invalid file is a FacebankError naming it."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise FacebankError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FacebankError(f"{path}: byte {exc.start} is not UTF-8, expected a UTF-8 TOML file") from None
    last = text.rstrip(" \t").rsplit("\n", 1)[-1]
    if text and not text.endswith(("\n", "\r")) and re.search(r"=\s*[-+]?[\d_.]+([eE][-+]?\d*)?$", last):
        # a number is the one TOML value a cut leaves readable: 1234 -> 12, 0.03 -> 0.0
        warnings.warn(f"{path}: the file ends without a line end, in a number ({last.strip()[:40]!r}): "
                      "cut off while writing? It is read as it stands", stacklevel=3)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FacebankError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise FacebankError(f"{path}: not valid TOML (arrays or tables nested too deeply)") from None


def read_map(path: str | os.PathLike) -> MarkerMap:
    """Read a marker map TOML file; errors name the file and the marker."""
    return parse_map(read_toml(path), source=str(path))


def _num(value: Any, where: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FacebankError(f"{where}: {what} must be a number, got {value!r}")
    return float(value)


def _vec(value: Any, n: int, where: str, what: str, *, integer: bool = False) -> tuple:
    if not isinstance(value, list) or len(value) != n:
        raise FacebankError(f"{where}: {what} must be a list of {n} {'integers' if integer else 'numbers'}, got {value!r}")
    if integer:
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in value):
            raise FacebankError(f"{where}: {what} must be a list of {n} integers, got {value!r}")
        return tuple(int(x) for x in value)
    return tuple(_num(x, where, what) for x in value)


def parse_map(data: Mapping[str, Any], *, source: str = "<map>", base: str = "markers") -> MarkerMap:
    """Build a MarkerMap from parsed TOML data (``data[base]`` holds the marker tables)."""
    units = data.get("units", "cm")
    if not isinstance(units, str) or units not in UNITS:
        raise FacebankError(f"{source}: units: unknown units {units!r}, expected one of {', '.join(UNITS)}")
    markers = data.get(base)
    if not isinstance(markers, Mapping) or not markers:
        raise FacebankError(f"{source}: no [{base}.NAME] tables; a map needs at least one marker")
    entries = []
    for name, spec in markers.items():
        where = f"{source}: {base}.{name}"
        if not isinstance(spec, Mapping):
            raise FacebankError(f"{where}: expected a table with vertex or triangle + barycentric")
        unknown = set(spec) - _KEYS
        if unknown:
            raise FacebankError(f"{where}: unknown key {sorted(unknown)[0]!r}, expected {', '.join(sorted(_KEYS))}")
        kinds = [k for k in ("vertex", "triangle", "face") if k in spec]
        if len(kinds) != 1:
            raise FacebankError(f"{where}: give exactly one of vertex, triangle or face (got {kinds or 'none'})")
        vertex = triangle = face = None
        bary = None
        if "vertex" in spec:
            v = spec["vertex"]
            if isinstance(v, bool) or not isinstance(v, int):
                raise FacebankError(f"{where}: vertex must be an integer index, got {v!r}")
            vertex = v
        elif "triangle" in spec:
            triangle = _vec(spec["triangle"], 3, where, "triangle", integer=True)
        else:
            f = spec["face"]
            if isinstance(f, bool) or not isinstance(f, int):
                raise FacebankError(f"{where}: face must be an integer index, got {f!r}")
            face = f
        for what, idx in (("vertex", [vertex]), ("triangle", triangle or ()), ("face", [face])):
            if any(i is not None and i < 0 for i in idx):
                raise FacebankError(f"{where}: {what} {idx if what == 'triangle' else idx[0]}: expected "
                                    "indices >= 0")
        if "barycentric" in spec:
            if vertex is not None:
                raise FacebankError(f"{where}: barycentric goes with triangle or face, not vertex")
            bary = _vec(spec["barycentric"], 3, where, "barycentric")
            check_barycentric(bary, where)
        elif triangle is not None:
            raise FacebankError(f"{where}: triangle needs barycentric = [u, v, w]")
        weight = _num(spec.get("weight", 1.0), where, "weight")
        if not (np.isfinite(weight) and weight >= 0):
            raise FacebankError(f"{where}: weight must be a finite number >= 0, got {weight}")
        gain = _vec(spec.get("gain", [1.0, 1.0, 1.0]), 3, where, "gain")
        if not np.isfinite(gain).all():
            raise FacebankError(f"{where}: gain must be 3 finite numbers, got {list(gain)}")
        minus = None
        if "minus" in spec:
            mv = spec["minus"]
            if not isinstance(mv, list) or not 1 <= len(mv) <= 2:
                raise FacebankError(f"{where}: minus must be a list of one or two vertex indices, got {mv!r}")
            minus = _vec(mv, len(mv), where, "minus", integer=True)
        span = spec.get("span", False)
        if not isinstance(span, bool):
            raise FacebankError(f"{where}: span must be true or false, got {span!r}")
        only = spec.get("only")
        if only is not None and (not isinstance(only, list) or not only or not all(isinstance(x, str) and x for x in only)):
            raise FacebankError(f"{where}: only must be a list of expression names or globs, got {only!r}")
        entries.append(MarkerEntry(name=str(name), vertex=vertex, triangle=triangle, face=face,
                                   barycentric=bary, weight=weight, gain=gain, minus=minus, span=span,
                                   only=tuple(only) if only else None))
    aw = data.get("axis_weights", (1.0, 1.0, 1.0))
    aw = _vec(list(aw) if isinstance(aw, (list, tuple)) else aw, 3, source, "axis_weights")
    if not all(np.isfinite(x) and x > 0 for x in aw):
        raise FacebankError(f"{source}: axis_weights must be 3 numbers > 0 (x, y, z), got {list(aw)}")
    extra = {k: v for k, v in data.items() if k not in ("units", base, "axis_weights")}
    return MarkerMap(markers=tuple(entries), units=units, source=source, extra=extra, axis_weights=aw)


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, Mapping):  # an inline table: [registration] neutral, [calibration] ratios
        return "{ " + ", ".join(f"{_key(str(k))} = {_fmt(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (float, np.floating)):
        return repr(round(float(v), 9))
    if isinstance(v, np.integer):
        return str(int(v))
    if isinstance(v, np.ndarray):
        return _fmt(v.tolist())
    return str(v)


def _key(name: str) -> str:
    return name if all(c.isalnum() or c in "_-" for c in name) else _fmt(name)


def map_to_dict(marker_map: MarkerMap) -> dict:
    """The map as plain data (what ``write_map`` writes)."""
    out: dict[str, Any] = {"units": marker_map.units, **marker_map.extra, "markers": {}}
    if tuple(marker_map.axis_weights) != (1.0, 1.0, 1.0):
        out["axis_weights"] = [float(x) for x in marker_map.axis_weights]
    for m in marker_map.markers:
        d: dict[str, Any] = {}
        if m.vertex is not None:
            d["vertex"] = m.vertex
        elif m.face is not None:
            d["face"] = m.face
        else:
            d["triangle"] = list(m.triangle)  # type: ignore[arg-type]
        if m.barycentric is not None and m.vertex is None:
            d["barycentric"] = [float(x) for x in m.barycentric]
        if m.weight != 1.0:
            d["weight"] = float(m.weight)
        if tuple(m.gain) != (1.0, 1.0, 1.0):
            d["gain"] = [float(x) for x in m.gain]
        if m.minus is not None:
            d["minus"] = list(m.minus)
        if m.span:
            d["span"] = True
        if m.only:
            d["only"] = list(m.only)
        out["markers"][m.name] = d
    return out


def write_map(path: str | os.PathLike, marker_map: MarkerMap, *, header: str = "") -> Path:
    """Write a map as TOML that ``read_map`` reads back to the same map; returns the path."""
    path = Path(path)
    data = map_to_dict(marker_map)
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    lines.append(f"units = {_fmt(data['units'])}")
    for table, body in data.items():
        if table in ("units", "markers"):
            continue
        if isinstance(body, Mapping):
            lines.append(f"\n[{_key(table)}]")
            lines += [f"{_key(k)} = {_fmt(v)}" for k, v in body.items()]
        else:
            lines.insert(1, f"{_key(table)} = {_fmt(body)}")
    for name, d in data["markers"].items():
        lines.append(f"\n[markers.{_key(name)}]")
        lines += [f"{k} = {_fmt(v)}" for k, v in d.items()]
    path.write_text("\n".join(lines) + "\n")
    return path
