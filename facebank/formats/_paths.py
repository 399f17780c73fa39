"""Paths named inside files (a manifest's takes, a character's bank and map): a length the system refuses
is a FacebankError naming the field, before any lookup raises a bare OSError."""

from __future__ import annotations

import os
from pathlib import Path

#: the longest file name (bytes) and path (bytes) POSIX file systems take (NAME_MAX, PATH_MAX)
NAME_MAX, PATH_MAX = 255, 4096


def too_long(path: str | os.PathLike) -> str | None:
    """Why ``path`` is too long to look up, or None."""
    raw = os.fsencode(path)
    if len(raw) >= PATH_MAX:
        return f"the path is {len(raw)} bytes, at most {PATH_MAX - 1}"
    for part in Path(os.fsdecode(raw)).parts:
        n = len(os.fsencode(part))
        if n > NAME_MAX:
            return f"a name in it is {n} bytes ({part[:24]}...), at most {NAME_MAX}"
    return None


def kind(path: Path, where: str) -> str | None:
    """``"file"``, ``"dir"``, ``"other"`` or None (nothing there). Raises FacebankError, naming ``where`` and
    the path, for a path the system will not look up (too long, not permitted)."""
    from ..errors import FacebankError

    why = too_long(path)
    if why:
        raise FacebankError(f"{where}: {str(path)[:80]}...: {why}")
    try:
        st = path.stat()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as exc:
        raise FacebankError(f"{where}: {path}: cannot look it up ({exc.strerror or exc})") from None
    import stat

    return "file" if stat.S_ISREG(st.st_mode) else "dir" if stat.S_ISDIR(st.st_mode) else "other"
