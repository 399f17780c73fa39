"""The video path offline: MediaPipe landmarks -> a head-stabilised ``Take`` -> the one frame pipeline.

``facebank track --save FILE.npz`` keeps the raw landmarks; ``--out TAKE.csv`` writes what
``landmarks_take`` builds here (the same code, ``landmarks.py``), so ``facebank solve`` runs a video
offline and ``facebank live`` gets the same markers live. The solve options of video (``video_options``)
are the marker takes' protocol: a density neutral, the L1 prior and the six rigid nuisance columns;
with a prior strength for MediaPipe's landmark error (see ``VIDEO_L1``).

Shapes: ICT's ``PupilDilate_*`` move only the pupil, which no landmark sees (``VIDEO_LEAVE_OUT``);
the eyes are driven by their own measurements (``landmarks.eye_markers``: the lids' openings and the
iris in the eye's frame, relative markers of the video map). Positions are float32 in the Take (map units),
float64 in the fits.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bank import Bank
from ..binding import MarkerMap
from ..errors import FacebankError
from ..options import SolveOptions
from ..take import Take
from . import landmarks as _lm
from . import MAPS

__all__ = ["VIDEO_MAP", "VIDEO_L1", "VIDEO_LEAVE_OUT", "TrackedTake", "landmarks_take", "read_landmarks",
           "video_bank", "video_options", "video_pipeline"]

#: the video map: landmarks on image features only, no [stabilise] (the head is removed before)
VIDEO_MAP = MAPS["ict-video"]
#: L1 prior beta (cm^2) for the video map's 147 landmarks. The team's 0.03 cm^2 is for ~41 mocap markers
#: with independent ~0.3 mm noise; per marker, 0.3 cm^2 over the video map's sum of squared weights
#: (137.5) is 0.09 cm^2 over 41 markers: three times the mocap prior, because MediaPipe's error
#: (measured on warped stills: 0.4-0.5 mm rms per axis after stabilisation, lag-1 autocorrelation 0.7)
#: is a regressor's, correlated between neighbouring landmarks and across frames, so it does not
#: average out over landmarks or frames the way marker noise does.
VIDEO_L1 = 0.3
#: expressions no landmark can see
VIDEO_LEAVE_OUT = ("PupilDilate_L", "PupilDilate_R")
_NAME = re.compile(r"^mp(\d{3})$")


@dataclass(frozen=True)
class TrackedTake:
    """A tracked video as a take.

    take : Take
        Markers (T, K, 3), the map's names and units, head motion removed; NaN rows where no face was found.
    head_pose : ndarray of shape (T, 4, 4), float64
        ``[[s R, t], [0, 1]]``: the removed similarity, from the template head frame (map units) to the
        tracker's model frame (pixels, +y up); NaN where no face was found.
    """

    take: Take
    head_pose: np.ndarray


def _check_names(marker_map: MarkerMap) -> None:
    eyes = set(_lm.marker_names("R") + _lm.marker_names("L"))
    for n in marker_map.names:
        m = _NAME.match(n)
        if n not in eyes and (not m or int(m.group(1)) >= _lm.N_LANDMARKS):
            raise FacebankError(f"{marker_map.source}: marker {n!r} is not a MediaPipe landmark "
                                f"(expected mpNNN, NNN < {_lm.N_LANDMARKS}) or an eye measurement "
                                f"({', '.join(sorted(eyes))})")


def landmarks_take(landmarks: np.ndarray, times: np.ndarray | None = None, *, rate: float = 30.0,
                   marker_map: MarkerMap | str | os.PathLike = VIDEO_MAP, rigid=_lm.RIGID,
                   source: str = "<tracked video>") -> TrackedTake:
    """MediaPipe landmarks -> a head-stabilised take in the map's names and units.

    Parameters
    ----------
    landmarks : ndarray of shape (T, 478, 3) (or (T, 468, 3): no irises, those markers are NaN)
        Pixel positions as the tracker gives them (x right, y down, z = MediaPipe's z times the image
        width); NaN rows for frames without a face.
    times : ndarray of shape (T,), seconds, optional (default: frame / rate)
    rate : float, frames per second
    marker_map : MarkerMap or path
        A map of ``mpNNN`` markers with ``[track] eye_corner_distance`` (map units).
    rigid : sequence of int
        The landmarks the head pose is fitted on (``landmarks.RIGID``).
    """
    from ..formats.maptoml import read_map

    mmap = marker_map if isinstance(marker_map, MarkerMap) else read_map(marker_map)
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[2] != 3 or lm.shape[1] not in (468, _lm.N_LANDMARKS):
        raise FacebankError(f"{source}: landmarks must have shape (T, 478 or 468, 3), got {lm.shape}")
    track = mmap.extra.get("track", {})
    eye = track.get("eye_corner_distance") if isinstance(track, dict) else None
    if not (isinstance(eye, (int, float)) and eye > 0):
        raise FacebankError(f"{mmap.source}: [track] eye_corner_distance must be a number > 0 (map units), "
                            f"got {eye!r}")
    full = np.full((len(lm), _lm.N_LANDMARKS, 3), np.nan)
    full[:, :lm.shape[1]] = lm
    stab, poses = _lm.stabilise_landmarks(_lm.image_to_model(full), _lm.template(float(eye)), rigid=rigid)
    times = np.arange(len(lm)) / rate if times is None else np.asarray(times, dtype=np.float64)
    _check_names(mmap)
    take = Take(names=mmap.names, positions=_lm.markers(stab, mmap.names).astype(np.float32), rate=rate,
                units=mmap.units, times=times, source=source)
    return TrackedTake(take=take, head_pose=poses)


def read_landmarks(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A ``facebank track --save`` file: landmarks (T, 478, 3) pixels, times (T,) s, image size (w, h)."""
    path = Path(path)
    try:
        d = np.load(path)
        return d["landmarks"], d["times"], tuple(int(v) for v in d["size"])
    except (OSError, KeyError, ValueError) as exc:
        raise FacebankError(f"{path}: not a facebank track --save file ({exc})") from None


def video_bank(bank: Bank, leave_out=VIDEO_LEAVE_OUT) -> Bank:
    """The bank without the expressions landmarks cannot see (those it has of ``leave_out``)."""
    drop = set(leave_out)
    return bank.subset([n for n in bank.names if n not in drop])


def video_options(**overrides) -> SolveOptions:
    """The video path's solve: no second stabilisation (the head is removed with its scale before),
    each marker's density-peak neutral, the L1 prior ``VIDEO_L1``, the six rigid nuisance columns, a
    6 Hz zero-phase low-pass offline (live: use ``causal="kalman"``). ``overrides`` replace fields."""
    base = dict(stabilise=(), neutral_method="density", l1=VIDEO_L1, rigid=True, lowpass_hz=6.0)
    return SolveOptions(**{**base, **overrides})


def video_pipeline(bank: Bank, marker_map: MarkerMap | str | os.PathLike = VIDEO_MAP, *,
                   options: SolveOptions | None = None):
    """The one frame pipeline for video: ``video_bank(bank)``, the video map, ``video_options()``.

    ``.take(landmarks_take(...).take)`` offline; ``.stream(...)`` live (stream with
    ``options=video_options(causal="kalman", lowpass_hz=None)``)."""
    from ..formats.maptoml import read_map
    from ..pipeline import FramePipeline

    mmap = marker_map if isinstance(marker_map, MarkerMap) else read_map(marker_map)
    return FramePipeline.from_map(video_bank(bank), mmap, dims=3, options=options or video_options())
