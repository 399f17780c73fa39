"""Writing a character file: what ``register`` and ``transfer`` leave beside the map they write.

A written file names its bank and map by paths relative to its own folder (as ``load_character`` reads
them, whatever the working folder), and carries the solve's tables: a template character's own
``[bounds]``/``[filter]``/``[solve]``/``[neutral]`` when there is one, else the marker protocol
(``options.PROTOCOL_CM``) in the map's units.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..errors import FacebankError

__all__ = ["CARRIED_TABLES", "protocol_tables", "template_tables", "table_lines", "write_character",
           "relative_path"]

#: the tables a new character takes from its template (how it is solved, not what it binds)
CARRIED_TABLES = ("bounds", "filter", "solve", "neutral")


def protocol_tables(units: str = "cm") -> dict[str, dict[str, Any]]:
    """The marker protocol (``options.protocol(units)``) as ``[filter]``, ``[solve]``, ``[neutral]`` data."""
    from ..options import protocol

    o = protocol(units)
    return {"filter": {"lowpass_hz": o.lowpass_hz, "causal": o.causal},
            "solve": {"l1": round(o.l1, 12), "rigid": o.rigid, "smoothness": round(o.smoothness, 12)},
            "neutral": {"method": o.neutral_method, "bandwidth_mm": o.neutral_bandwidth}}


def template_tables(path: str | os.PathLike) -> dict[str, Any]:
    """A character file's ``CARRIED_TABLES`` as written (the tables it has; paths inside them none)."""
    from ..formats.maptoml import read_toml

    data = read_toml(path)
    return {k: data[k] for k in CARRIED_TABLES if k in data}


def table_lines(tables: Mapping[str, Mapping[str, Any]] | None, where: str = "character") -> list[str]:
    """``tables`` (some of ``CARRIED_TABLES``) as TOML lines; a nested table is written inline."""
    from ..formats.maptoml import _fmt, _key

    unknown = [k for k in (tables or {}) if k not in CARRIED_TABLES]
    if unknown:
        raise FacebankError(f"{where}: cannot write table [{unknown[0]}]; expected some of {', '.join(CARRIED_TABLES)}")
    lines: list[str] = []
    for table, body in (tables or {}).items():
        lines.append(f"\n[{table}]")
        lines += [f"{_key(str(k))} = {_fmt(v)}" for k, v in body.items()]
    return lines


def relative_path(target: str | os.PathLike, folder: str | os.PathLike) -> str:
    """``target`` as a path relative to ``folder`` (posix separators) when the two share a folder below
    the root, else absolute (a relative path up to ``/`` and down again says nothing a reader can use)."""
    t, f = os.path.abspath(target), os.path.abspath(folder)
    try:
        common = os.path.commonpath([t, f])
    except ValueError:  # another drive
        return Path(t).as_posix()
    if common == os.path.dirname(common):  # the root
        return Path(t).as_posix()
    return Path(os.path.relpath(t, f)).as_posix()


def write_character(path: str | os.PathLike, *, bank: str | os.PathLike, map: str | os.PathLike,
                    neutral: str = "neutral", mesh: Sequence = (), leave_out: Sequence[str] = (),
                    tables: Mapping[str, Mapping[str, Any]] | None = None, name: str | None = None,
                    header: str = "") -> Path:
    """Write a character file at ``path`` for ``bank`` (folder of OBJs or .glb) and the map file ``map``
    (both paths as the caller sees them; written relative to the character's folder) with ``tables``
    (``[bounds]``, ``[filter]``, ``[solve]``, ``[neutral]``; default: none). Returns the path."""
    from ..formats.maptoml import _fmt

    path = Path(path)
    folder = path.parent
    lines = [f"# {line}" for line in header.splitlines()] if header else []
    lines += [f"name = {_fmt(name or path.stem)}", f"map = {_fmt(relative_path(map, folder))}", "", "[bank]",
              f"source = {_fmt(relative_path(bank, folder))}", f"neutral = {_fmt(neutral)}"]
    if mesh:
        lines.append(f"mesh = {_fmt(list(mesh))}")
    if leave_out:
        lines.append(f"leave_out = {_fmt(list(leave_out))}")
    lines += table_lines(tables, str(path))
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
