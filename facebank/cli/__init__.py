"""The ``facebank`` command line: a thin layer over the library.

Each sub-command lives in its own module ``facebank/cli/cmd_<name>.py`` exposing
``register(subparsers)``; the module adds its parser and sets ``func`` to a handler ``(args) -> int``.
Every user error exits with 2 and one line on stderr, no traceback: a ``FacebankError``, a file that
cannot be read or written (``OSError``), and argparse's own (an unknown flag, a value out of its range:
``_common.OPTION_RANGES``). What a failed command created and left without a file (an output folder) is
removed.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings

from ..errors import FacebankError

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (its default prints the whole usage first)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} -h lists the options)\n")


def build_parser() -> argparse.ArgumentParser:
    from ._common import apply_ranges

    parser = _Parser(
        prog="facebank",
        description="Retarget tracked facial markers onto an artist's expression bank.")
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"facebank {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"{__name__}.{info.name}").register(sub)
    for name, command in sub.choices.items():
        apply_ranges(name, command)
    return parser


def _print_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # a user reads one line per warning, not a source location
    print(f"warning: {message}", flush=True)


def main(argv: list[str] | None = None) -> int:
    from ._common import created_root

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help, --version, or its one-line error
        return exc.code if isinstance(exc.code, int) else 2
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    # what the command creates (its -o folder or file), removed if it fails and leaves it without a file
    made = created_root(args.out) if isinstance(getattr(args, "out", None), str) and args.out else None
    show = warnings.showwarning
    warnings.showwarning = _print_warning
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _print_warning
            return int(args.func(args) or 0)
    except FacebankError as exc:
        return _fail(args, str(exc), made)
    except KeyboardInterrupt:
        print(f"facebank {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `facebank ... | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return 0
    except OSError as exc:  # a file that cannot be read or written: the file and why, in one line
        where = ": ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        return _fail(args, f"{where}: {exc.strerror}" if where and exc.strerror else str(exc), made)
    finally:
        warnings.showwarning = show


def _fail(args: argparse.Namespace, message: str, made) -> int:
    from ._common import remove_if_no_files

    if made is not None:
        remove_if_no_files(made)
    print(f"facebank {args.command}: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
