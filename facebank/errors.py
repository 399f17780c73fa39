"""User-facing errors.

Every mistake in a user's input (a file, a field, a packet) is raised as ``FacebankError`` with one line
that names the thing, what was expected and what was found. The CLI prints that line and exits with 2.
"""

from __future__ import annotations

import difflib
from typing import Iterable

__all__ = ["FacebankError", "CoverageError", "did_you_mean"]


class FacebankError(ValueError):
    """Bad user input: the message names the file or field, what was expected and what was found."""


class CoverageError(FacebankError):
    """A take that carries too few of a map's markers to solve (a take of another performer or marker set;
    ``allow_partial`` goes on anyway when it carries some): ``facebank batch`` leaves that pair out."""


def did_you_mean(name: object, pool: Iterable[object], *, n: int = 1) -> str:
    """The hint appended to an unknown-name message: ``' (did you mean "smile"?)'``, or "" when nothing is close."""
    near = difflib.get_close_matches(str(name), [str(p) for p in pool], n=n)
    if not near:
        return ""
    return " (did you mean " + " or ".join(f'"{x}"' for x in near) + "?)"
