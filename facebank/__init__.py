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
        from . import rebuild as _rebuild

        return getattr(_rebuild, name)
    raise AttributeError(f"module 'facebank' has no attribute {name!r}")
