"""Readers and writers: bytes <-> domain objects, nothing else.

``read_take`` picks the reader from the file's extension: .trc, .c3d, .csv, .fbrec (a recorded live
session).
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import FacebankError
from ..take import Take

__all__ = ["read_take", "TAKE_FORMATS"]

TAKE_FORMATS = (".trc", ".c3d", ".csv", ".fbrec")


def read_take(path: str | os.PathLike, **options) -> Take:
    """Read a take from a TRC, C3D, CSV or recorded-session file (chosen by extension)."""
    from ._paths import kind

    path = Path(path)
    ext = path.suffix.lower()
    found = kind(path, "take")
    if found is None:
        raise FacebankError(f"{path}: no such file")
    if found != "file":
        raise FacebankError(f"{path}: not a regular file (a folder or a device), expected a take file")
    if ext == ".trc":
        from .trc import read_trc

        return read_trc(path)
    if ext == ".c3d":
        from .c3d import read_c3d

        return read_c3d(path)
    if ext == ".csv":
        from .csvtake import read_csv_take

        return read_csv_take(path, **options)
    if ext == ".fbrec":
        from .fbrec import read_recording

        return read_recording(path).take
    raise FacebankError(f"{path}: unknown take format {ext!r}, expected one of {', '.join(TAKE_FORMATS)}")
