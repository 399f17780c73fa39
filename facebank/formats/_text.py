"""Text decoding shared by the text readers (TRC, CSV takes)."""

from __future__ import annotations

import warnings
from pathlib import Path


def decode_text(raw: bytes, path: Path) -> str:
    """UTF-8 text; other bytes (an exporter's Latin-1 or cp1252 marker names) read as Latin-1, with a
    warning, so that a name keeps its letters instead of a replacement character."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        warnings.warn(f"{path}: byte {exc.start} is not UTF-8; the file is read as Latin-1", stacklevel=4)
        return raw.decode("latin-1")
