"""Poses: the weights an animator sets on a few frames of a take.

A pose is (a frame of a take, the weights wanted there for the shapes the animator set; the others are
free). A poses file is TOML that other tools can write too::

    [[pose]]
    frame = 412            # frame index of the take (or time = 6.87, seconds)
    [pose.weights]
    jawOpen = 0.8
    mouthFunnel = 0.3

Poses are used as edits: ``FramePipeline.take(take, poses=...)`` makes each a soft constraint of a
whole-take solve of the change from the per-frame solve (``temporal.temporal_solve`` with ``targets``
and ``anchor``): the posed frame reaches the pose as closely as the markers and bounds allow, the frames
around it move toward it smoothly over ``spread`` seconds (other shapes rebalanced by the markers), the
motion underneath is kept, and frames outside the window do not change. ``suggest_frames`` lists the
frames of a solved take that most need a pose. Reading validates the whole file once (names, ranges);
the pipeline checks the shape names against its bank.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Mapping, Sequence

import numpy as np

from .errors import FacebankError

__all__ = ["Pose", "read_poses", "write_poses", "pose_targets", "suggest_frames", "DEFAULT_SPREAD_S"]

#: how far an edit reaches either side of its frame by default, seconds: about a syllable, so an edit of
#: a mouth shape blends into the words around it and a blink's edit stays within the blink
DEFAULT_SPREAD_S = 0.25


@dataclass(frozen=True)
class Pose:
    """The weights wanted on one frame.

    Attributes
    ----------
    frame : int, frame index of the take (0-based)
    weights : mapping of str to float, the shapes the animator set (the others are free)
    """

    frame: int
    weights: Mapping[str, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "weights", MappingProxyType(dict(self.weights)))


def read_poses(path: str | os.PathLike, *, rate: float | None = None,
               n_frames: int | None = None) -> tuple[Pose, ...]:
    """The poses of a TOML poses file (see the module docstring), in frame order.

    ``rate`` (Hz) turns a pose's ``time`` into its frame (round(time * rate)); ``n_frames`` checks that
    every frame is inside the take. Two poses on one frame are merged when they set different shapes,
    refused when they set the same one.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FacebankError(f"{path}: no such poses file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FacebankError(f"{path}: cannot read the poses file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise FacebankError(f"{path}: not valid TOML ({exc})") from None
    extra = sorted(set(doc) - {"pose"})
    if extra:
        raise FacebankError(f"{path}: unknown table {extra[0]!r}; a poses file holds [[pose]] entries only")
    entries = doc.get("pose", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise FacebankError(f"{path}: 'pose' must be an array of tables ([[pose]])")
    byframe: dict[int, dict[str, float]] = {}
    for i, e in enumerate(entries):
        where = f"{path}: pose {i + 1}"
        unknown = sorted(set(e) - {"frame", "time", "weights"})
        if unknown:
            raise FacebankError(f"{where}: unknown field {unknown[0]!r}; expected frame or time, and weights")
        if ("frame" in e) == ("time" in e):
            raise FacebankError(f"{where}: give exactly one of frame (an index) or time (seconds)")
        if "frame" in e:
            f = e["frame"]
            if isinstance(f, bool) or not isinstance(f, int) or f < 0:
                raise FacebankError(f"{where}: frame must be an integer >= 0, got {f!r}")
        else:
            t = e["time"]
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and t >= 0):
                raise FacebankError(f"{where}: time must be a number of seconds >= 0, got {t!r}")
            if rate is None:
                raise FacebankError(f"{where}: a pose given by time needs the take's frame rate")
            f = int(round(float(t) * float(rate)))
        if n_frames is not None and f >= n_frames:
            raise FacebankError(f"{where}: frame {f} is outside the take's frames 0..{n_frames - 1}")
        w = e.get("weights")
        if not isinstance(w, dict) or not w:
            raise FacebankError(f"{where}: weights must be a table of shape = weight with at least one shape")
        got = byframe.setdefault(int(f), {})
        for name, v in w.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise FacebankError(f"{where}: weights.{name} must be a finite number, got {v!r}")
            if name in got:
                raise FacebankError(f"{where}: frame {f} sets {name} twice")
            got[name] = float(v)
    return tuple(Pose(frame=f, weights=byframe[f]) for f in sorted(byframe))


def write_poses(path: str | os.PathLike, poses: Sequence[Pose], *, header: str | None = None) -> Path:
    """Write ``poses`` as a poses file (frames, weights rounded to 6 decimals); returns the path."""
    path = Path(path)
    lines = [f"# {h}" for h in (header or "").splitlines()] + ([""] if header else [])
    for p in sorted(poses, key=lambda p: p.frame):
        lines += ["[[pose]]", f"frame = {int(p.frame)}", "[pose.weights]"]
        lines += [f"{_key(n)} = {round(float(v), 6)!r}" for n, v in p.weights.items()]
        lines.append("")
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _key(name: str) -> str:
    bare = name.replace("_", "").replace("-", "").isalnum() and name.isascii()
    return name if bare else '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def pose_targets(poses: Sequence[Pose], names: Sequence[str], n_frames: int, *, lo=None, hi=None,
                 where: str = "poses") -> np.ndarray:
    """The poses as a (T, N) array of targets in ``names`` order, NaN where a shape is free.

    Every posed shape must be one of ``names``; with ``lo``/``hi`` (N,) a posed weight outside its
    bounds is refused (a pose the solve cannot reach)."""
    names = list(names)
    P = np.full((n_frames, len(names)), np.nan)
    for p in poses:
        if not 0 <= p.frame < n_frames:
            raise FacebankError(f"{where}: frame {p.frame} is outside the take's frames 0..{n_frames - 1}")
        for n, v in p.weights.items():
            if n not in names:
                raise FacebankError(f"{where}: frame {p.frame} poses {n!r}, which the solve does not have "
                                    f"(expected one of {', '.join(names[:6])}, ...)")
            j = names.index(n)
            if lo is not None and hi is not None and not (lo[j] - 1e-9 <= v <= hi[j] + 1e-9):
                raise FacebankError(f"{where}: frame {p.frame} poses {n} = {v}, outside its bounds "
                                    f"[{lo[j]:g}, {hi[j]:g}]")
            P[p.frame, j] = v
    return P


def suggest_frames(weights: np.ndarray, residual: np.ndarray, lo: np.ndarray, hi: np.ndarray, n: int, *,
                   min_gap: int | None = None, exclude: Sequence[int] = ()) -> list[int]:
    """The ``n`` frames of a solved take that most need a pose, in the order to pose them.

    Each frame scores its residual (relative to the take's median) plus the number of its weights at a
    bound: where the markers and the bank disagree most. Frames are taken greedily by score, each at
    least ``min_gap`` frames (default 15, fewer on a take too short for n such gaps) from those taken
    (and from ``exclude``, frames posed already), and each
    scored down by its nearness in weights to the frames taken, so the list covers different poses
    rather than one long gesture.

    Parameters
    ----------
    weights : ndarray of shape (T, N)
    residual : ndarray of shape (T,), the solve's RMS residual per frame (NaN: no data)
    lo, hi : ndarray of shape (N,)
    n : int
    """
    W = np.asarray(weights, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    T = len(W)
    ok = np.isfinite(r) & np.isfinite(W).all(axis=1)
    if not ok.any() or n <= 0:
        return []
    if min_gap is None:
        min_gap = max(1, min(15, T // (2 * int(n))))
    med = float(np.median(r[ok])) or 1.0
    at = ((W >= np.asarray(hi) - 1e-3) | ((np.asarray(lo) < 0) & (W <= np.asarray(lo) + 1e-3))).sum(axis=1)
    score = np.where(ok, r / med + at, -np.inf)
    taken: list[int] = []
    blocked = np.zeros(T, bool)
    for f in exclude:
        blocked[max(0, f - min_gap + 1): f + min_gap] = True
    near = np.zeros(T)
    for _ in range(int(n)):
        s = np.where(blocked, -np.inf, score - near)
        f = int(np.argmax(s))
        if not np.isfinite(s[f]):
            break
        taken.append(f)
        blocked[max(0, f - min_gap + 1): f + min_gap] = True
        d = np.linalg.norm(np.nan_to_num(W - W[f]), axis=1)
        near = np.maximum(near, np.exp(-d / 0.25))  # a frame within ~0.25 of a taken pose scores ~1 less
    return taken
