"""Trackers that feed ``facebank live``: MediaPipe's face mesh on video or a webcam (``mediapipe_tracker``).

``landmarks`` removes the head's motion from landmarks (numpy only: shared with the tracker process);
``video`` turns tracked landmarks into a take and gives the video path's solve (map, bank, options).

The tracker runs in its own process and virtual environment (mediapipe 0.10.21 needs numpy < 2);
this package only finds that interpreter and the shipped maps (MediaPipe landmark -> character vertex)
and starts it. Set it up once::

    python3 -m venv .venv-track
    .venv-track/bin/pip install --no-deps mediapipe==0.10.21
    .venv-track/bin/pip install absl-py attrs flatbuffers 'protobuf<5' opencv-contrib-python-headless \\
        matplotlib 'numpy<2' python-osc scikit-image
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from ..errors import FacebankError

__all__ = ["TRACKER", "MAPS", "SETUP", "tracker_python", "resolve_map", "run_tracker"]

HERE = Path(__file__).resolve().parent
#: the tracker script, run by path in the tracker's interpreter (it imports nothing from facebank)
TRACKER = HERE / "mediapipe_tracker.py"
#: shipped maps: MediaPipe landmarks (mpNNN) -> the demo head and ICT-FaceKit
#: "ict-video": the video map (image-feature landmarks, head removed before the solve: ``track.video``)
MAPS = {"demo": HERE / "maps" / "mediapipe-demo.toml", "ict": HERE / "maps" / "mediapipe-ict.toml",
        "ict-video": HERE / "maps" / "mediapipe-ict-video.toml"}
SETUP = ("python3 -m venv .venv-track && .venv-track/bin/pip install --no-deps mediapipe==0.10.21 && "
         ".venv-track/bin/pip install absl-py attrs flatbuffers 'protobuf<5' opencv-contrib-python-headless "
         "matplotlib 'numpy<2' python-osc scikit-image")


def tracker_python() -> Path | None:
    """The interpreter with mediapipe: $FACEBANK_TRACK_PYTHON, else ``.venv-track`` in the working folder
    or the repository, else None."""
    env = os.environ.get("FACEBANK_TRACK_PYTHON")
    if env:
        return Path(env) if Path(env).exists() or shutil.which(env) else None
    for root in (Path.cwd(), HERE.parents[1]):
        for rel in (".venv-track/bin/python", ".venv-track/Scripts/python.exe"):
            if (root / rel).exists():
                return root / rel
    return None


def resolve_map(name: str | None) -> Path | None:
    """``demo`` / ``ict`` -> the shipped map; a path as it is; None -> None (all 478 landmarks)."""
    if name is None:
        return None
    if name in MAPS:
        return MAPS[name]
    p = Path(name)
    if not p.exists():
        raise FacebankError(f"{name}: no such map (or use one of the shipped maps: {', '.join(MAPS)})")
    return p


def run_tracker(args: list[str], *, python: str | os.PathLike | None = None, **popen) -> subprocess.CompletedProcess:
    """Run the tracker script with ``args`` (its own command line) in the tracker interpreter."""
    py = python or tracker_python()
    if py is None:
        raise FacebankError("track: no interpreter with mediapipe found; set up .venv-track "
                            f"({SETUP}) or set FACEBANK_TRACK_PYTHON")
    return subprocess.run([str(py), str(TRACKER), *args], **popen)
