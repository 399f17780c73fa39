"""User-facing errors.

Every mistake in a user's input (a file, a field, a packet) is raised as ``FacebankError`` with one line
that names the thing, what was expected and what was found. The CLI prints that line and exits with 2.
"""

from __future__ import annotations

__all__ = ["FacebankError"]


class FacebankError(ValueError):
    """Bad user input: the message names the file or field, what was expected and what was found."""
