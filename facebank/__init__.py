"""facebank: performance-driven facial animation on an artist's expression bank.

The path of one frame: a take (markers) -> binding (marker -> model point) -> solve (bounded least
squares for the expression weights) -> rebuild (E0 + sum w_i xi_i) -> export / publish, run by one
prepared ``FramePipeline`` (``facebank.pipeline``) for every face: offline, replay, viewer and live.

>>> import facebank
>>> bank = facebank.load_bank("ict-facekit", neutral="generic_neutral_mesh")
>>> mmap = facebank.read_map("map.toml")
>>> take = facebank.read_take("CheeksMoCap.c3d")
>>> result = facebank.retarget(bank, mmap, take)      # result.weights: (T, N)
"""

from __future__ import annotations

__version__ = "0.1.0"

from .bank import Bank
from .binding import Binding, MarkerEntry, MarkerMap
from .errors import FacebankError
from .formats import read_take
from .formats.maptoml import read_map, write_map
from .formats.obj import load_bank, read_obj, write_obj
from .formats.weights import read_weights_csv, write_weights_csv
from .options import SolveOptions
from .pipeline import FramePipeline, FrameResult, TakeResult
from .retarget import Retarget, retarget, retarget_character
from .take import Take

__all__ = [
    "Bank", "Binding", "MarkerEntry", "MarkerMap", "FacebankError", "Take", "Retarget", "TakeResult",
    "FrameResult", "FramePipeline", "SolveOptions",
    "load_bank", "read_obj", "write_obj", "read_map", "write_map", "read_take",
    "read_weights_csv", "write_weights_csv", "retarget", "retarget_character", "__version__",
    # loaded on first use
    "Solver", "SolveResult", "TakeSolveResult", "solve_bounded", "Rebuilder", "rebuild",
    "Character", "load_character", "diagnose",
]


_NUMBA_CACHE_SET = False


def numba_cache_dir():
    """Where facebank's compiled kernels are cached (a ``pathlib.Path``): ``$NUMBA_CACHE_DIR`` when set
    (numba's own rule then applies, the package's path mirrored below it), else ``$FACEBANK_CACHE/numba``,
    else the user cache folder ``$XDG_CACHE_HOME/facebank/numba`` (default ``~/.cache/facebank/numba``;
    on Windows ``%LOCALAPPDATA%\\facebank\\numba``). Kept there, the cache survives a reinstall into
    a fresh environment of the same path and read-only installs, and CI can keep it as one folder."""
    import os
    from pathlib import Path

    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    if os.environ.get("FACEBANK_CACHE"):
        return Path(os.environ["FACEBANK_CACHE"]) / "numba"
    if os.name == "nt" and os.environ.get("LOCALAPPDATA"):
        return Path(os.environ["LOCALAPPDATA"]) / "facebank" / "numba"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "facebank" / "numba"


def _setup_numba_cache() -> None:
    """Point numba's on-disk cache of facebank's own kernels at ``numba_cache_dir()``, before they are
    decorated (the compiled modules call this first). Only facebank's files are redirected (a locator
    tried before numba's own), so other numba code in the process keeps numba's defaults; with
    ``NUMBA_CACHE_DIR`` set nothing changes. Where the folder cannot be created, numba's own rule
    (the package's ``__pycache__``, else ~/.cache/numba) applies."""
    global _NUMBA_CACHE_SET
    if _NUMBA_CACHE_SET:
        return
    _NUMBA_CACHE_SET = True
    import os

    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover - numba missing: nothing is compiled
        return
    root = str(numba_cache_dir())
    pkg = os.path.dirname(os.path.abspath(__file__)) + os.sep

    class _FacebankCacheLocator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = os.path.join(root, self.get_suitable_cache_subpath(py_file))

        def get_cache_path(self):
            return self._cache_path

        @classmethod
        def from_function(cls, py_func, py_file):
            if not os.path.abspath(py_file).startswith(pkg):
                return None
            return super().from_function(py_func, py_file)

    classes = caching.CacheImpl._locator_classes
    if not any(c.__name__ == "_FacebankCacheLocator" for c in classes):
        classes.insert(0, _FacebankCacheLocator)


def __getattr__(name: str):
    # the compiled parts load on first use, so `import facebank` stays fast
    if name in ("Solver", "SolveResult", "TakeSolveResult", "solve_bounded"):
        from . import solve

        return getattr(solve, name)
    if name in ("Character", "load_character"):
        from . import character

        return getattr(character, name)
    if name == "diagnose":
        from .diagnostics import diagnose

        return diagnose
    if name in ("Rebuilder", "rebuild"):
        # by import_module: ``from . import rebuild`` asks this module for ``rebuild`` first, which lands
        # here again before the submodule exists (an endless recursion)
        import importlib

        return getattr(importlib.import_module(f"{__name__}.rebuild"), name)
    raise AttributeError(f"module 'facebank' has no attribute {name!r}")
