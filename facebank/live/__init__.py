"""Live: tracker packets in, per-frame solve, weights out, the session recorded.

``protocol`` decodes UDP packets (facebank OSC, Live Link Face, Face Cap) into frames; ``server`` runs
the per-frame path (causal filter -> solve -> rig -> publish); ``output`` sends OSC/VMC, ``wsfeed`` the
browser feed; ``recording`` writes the crash-safe ``.fbrec`` session file and ``replay`` runs a recorded
session through other characters. Submodules load on first use so ``import facebank.live`` stays cheap.
"""

from __future__ import annotations

__all__ = ["WeightFeed", "LiveServer", "read_recording", "Recorder", "Recording", "replay"]


def __getattr__(name: str):
    if name == "WeightFeed":
        from .wsfeed import WeightFeed

        return WeightFeed
    if name == "LiveServer":
        from .server import LiveServer

        return LiveServer
    if name in ("read_recording", "Recorder", "Recording"):
        from . import recording

        return getattr(recording, name)
    if name == "replay":
        from .replay import replay

        return replay
    raise AttributeError(f"module 'facebank.live' has no attribute {name!r}")
