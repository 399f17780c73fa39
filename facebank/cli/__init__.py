"""The ``facebank`` command line: a thin layer over the library.

Each sub-command lives in its own module ``facebank/cli/cmd_<name>.py`` exposing
``register(subparsers)``; the module adds its parser and sets ``func`` to a handler ``(args) -> int``.
User errors (``FacebankError``) print one line and exit with 2; no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings

from ..errors import FacebankError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facebank",
        description="Retarget tracked facial markers onto an artist's expression bank.")
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"facebank {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"{__name__}.{info.name}").register(sub)
    return parser


def _print_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # a user reads one line per warning, not a source location
    print(f"warning: {message}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    show = warnings.showwarning
    warnings.showwarning = _print_warning
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _print_warning
            return int(args.func(args) or 0)
    except FacebankError as exc:
        print(f"facebank {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facebank {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `facebank ... | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return 0
    finally:
        warnings.showwarning = show


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
