"""Offline retargeting in one call: a take onto a bank and a map, or onto a character.

Both are thin wrappers over ``facebank.pipeline.FramePipeline``, the one path of a frame:

    retarget(bank, map, take, lowpass_hz=6)     == FramePipeline.from_map(bank, map).take(take, options)
    retarget_character(character, take)         == FramePipeline.from_character(character).take(take)
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerMap
from .errors import FacebankError
from .options import SolveOptions
from .pipeline import FramePipeline, TakeResult, neutral_pose
from .take import Take

__all__ = ["Retarget", "retarget", "retarget_character", "displacements", "neutral_pose"]

#: the result of retargeting a take (the pipeline's ``TakeResult``)
Retarget = TakeResult


def displacements(take: Take, binding: Binding, neutral: np.ndarray, linear: np.ndarray | None = None) -> np.ndarray:
    """e = gain * (L (p_t - p_neutral)) for the bound markers: shape (T, K, D), float64, NaN where missing.

    ``take`` must already hold exactly ``binding.names`` in order; ``linear`` (D, D) maps take axes to
    model axes (from registration) and defaults to the identity.
    """
    d = take.positions.astype(np.float64) - neutral[None]
    if linear is not None:
        d = d @ np.asarray(linear, dtype=np.float64).T
    return d * binding.gains[None, :, : take.dims]


def retarget(bank: Bank, marker_map: MarkerMap | Binding, take: Take, *,
             neutral: int | Take = 0,
             stabilise: Sequence[str] | None = None,
             lowpass_hz: float | None = None,
             smoothness: float = 0.0,
             method: Literal["auto", "normal", "lsq"] = "auto",
             linear: np.ndarray | None = None,
             temporal: tuple[float, float] | None = None,
             options: SolveOptions | None = None,
             progress: bool = False) -> TakeResult:
    """Retarget a take onto a bank and return the weights of every frame.

    Per frame t this solves ``minimize ||W (A w - e_t)||^2 (+ smoothness^2 ||w - w_{t-1}||^2)
    subject to lo <= w <= hi`` with A the bank's deltas at the bound points and e_t the markers'
    displacements from the neutral pose.

    Parameters
    ----------
    bank : Bank
    marker_map : MarkerMap or Binding
        Map markers absent from the take are reported in ``missing`` and left out (an error when the
        take carries fewer than half of them: ``options.allow_partial`` goes on anyway).
    take : Take
        Converted to the map's units first (2D takes in px are used as they are).
    neutral : int or Take
        Neutral frame of ``take`` (default 0), or a separate neutral take (its first frame).
    stabilise : sequence of str, optional
        Stable markers; defaults to the map's ``[stabilise] markers``.
    lowpass_hz, smoothness, method, temporal
        As ``SolveOptions``; ``options`` gives all of them at once (these keywords then must be left out).
    linear : ndarray of shape (D, D), optional
        Take-axes -> model-axes map (default: the map's ``[registration] linear``).
    """
    given = {"neutral": neutral if not (isinstance(neutral, int) and neutral == 0) else None,
             "stabilise": None if stabilise is None else tuple(stabilise), "lowpass_hz": lowpass_hz,
             "smoothness": smoothness or None, "method": None if method == "auto" else method, "temporal": temporal}
    if options is None:
        options = SolveOptions().override(**given)
    elif any(v is not None for v in given.values()):
        raise FacebankError("retarget: give the solve options either as keywords or as options=, not both")
    pipe = FramePipeline.from_map(bank, marker_map, dims=min(take.dims, 3), options=options)
    if linear is not None:
        pipe.linear = np.asarray(linear, dtype=np.float64)[: pipe.dims, : pipe.dims]
    return pipe.take(take, progress=progress)


def retarget_character(character, take: Take, *, options: SolveOptions | None = None,
                       progress: bool = False) -> TakeResult:
    """Retarget a take onto a character: virtual markers, sub-banks and the rig, with its file's options.

    ``options`` default to ``character.options()``; ``result.weights`` are the face bank's weights
    (``result.names``) and ``result.rig`` carries accessory weights, rigid transforms and eyelid openings.
    """
    return FramePipeline.from_character(character).take(take, options or character.options(), progress=progress)
