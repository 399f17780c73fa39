"""Scale calibration: per-marker, per-axis gains from a range-of-motion take.

A performer's markers move by their own amounts; the character's bound points by the bank's. Before the
solve each marker displacement is multiplied by a gain per axis so that the performer's largest
gesture asks for about the bank's largest expression. The gains are written into the map entries.
Computation in float64.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Mapping, Sequence

import numpy as np

from .bank import Bank
from .binding import MarkerMap
from .errors import FacebankError
from .take import Take, unit_scale

__all__ = ["calibrate", "calibration_table"]


def _as_takes(rom: Take | Sequence[Take]) -> list[Take]:
    takes = [rom] if isinstance(rom, Take) else list(rom)
    if not takes:
        raise FacebankError("calibrate: no range-of-motion take given")
    return takes


def marker_extents(marker_map: MarkerMap, rom_take: Take | Sequence[Take], *, reference: int = 0,
                   stable: Sequence[str] | None = None, linear: np.ndarray | None = None) -> np.ndarray:
    """Largest |displacement| of each marker per axis over the ROM take(s), (K, 3), map units.

    Each take is converted to the map's units, stabilised on ``stable`` (default: the map's
    ``[stabilise] markers``) with ``reference`` as neutral, and its displacements from the reference
    frame are carried into model axes by ``linear`` (default: the map's ``[registration] linear``).
    Markers absent from every take get NaN.
    """
    from .stabilise import stabilise

    extra = marker_map.extra or {}
    if stable is None and isinstance(extra.get("stabilise"), Mapping):
        stable = extra["stabilise"].get("markers")
    if linear is None and isinstance(extra.get("registration"), Mapping) and "linear" in extra["registration"]:
        linear = np.asarray(extra["registration"]["linear"], dtype=np.float64)
    names = marker_map.names
    ext = np.full((len(names), 3), np.nan)
    for take in _as_takes(rom_take):
        if take.dims != 3:
            raise FacebankError(f"{take.source}: calibration needs 3D markers, the take has D = {take.dims}")
        take = take.to_units(marker_map.units)
        if stable:
            take, _ = stabilise(take, list(stable), reference=reference)
        idx = [take.names.index(n) if n in take.names else -1 for n in names]
        have = np.array([i >= 0 for i in idx])
        if not have.any():
            raise FacebankError(f"{take.source}: none of the map's markers are in the range-of-motion take")
        pos = take.positions[:, [i for i in idx if i >= 0]].astype(np.float64)
        ref = pos[reference]
        if np.isnan(ref).any():
            present = [n for n, i in zip(names, idx) if i >= 0]
            bad = [n for n, r in zip(present, ref) if np.isnan(r).any()]
            raise FacebankError(f"{take.source}: markers {bad} are missing in the reference frame {reference}")
        d = pos - ref[None]
        if linear is not None:
            d = d @ np.asarray(linear, dtype=np.float64).T
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
            m = np.nanmax(np.abs(d), axis=0)
        ext[have] = np.fmax(ext[have], m)
    return ext


def calibrate(bank: Bank, marker_map: MarkerMap, rom_take: Take | Sequence[Take], *,
              overrides: Mapping[str, float | Sequence[float]] | None = None, reference: int = 0,
              stable: Sequence[str] | None = None, min_motion_mm: float = 0.5,
              limits: tuple[float, float] = (0.1, 10.0)) -> MarkerMap:
    """Per-marker, per-axis gains from a range-of-motion take, written into a copy of the map.

    For marker k bound to model point p_k and axis d (model axes, x y z):

        model_k,d  = max_i |A_i[k, d]|                  the largest displacement of the bound point
                                                        over the N expressions of the bank (each at 1)
        marker_k,d = max_t |L (x_k(t) - x_k(ref))|_d    the marker's largest displacement over the
                                                        stabilised ROM take, in map units, carried into
                                                        model axes by L (the registration's linear map)
        gain_k,d   = model_k,d / marker_k,d, clipped to ``limits``, times the manual override.

    An axis on which the marker moves less than ``min_motion_mm`` keeps gain 1 (its ratio would only
    amplify noise); a marker that never moves on any axis gets gain 1 on all axes and a warning (the
    stable markers, which are meant to stay still, do not warn). Overrides are factors per marker
    (one number, or one per axis): < 1 attenuates, > 1 amplifies.

    Parameters
    ----------
    bank : Bank
    marker_map : MarkerMap
    rom_take : Take or sequence of Take
        The performer's extreme gestures (several takes pool their maxima); any length units.
    overrides : mapping marker name -> factor or (fx, fy, fz), optional
    reference : int
        Neutral frame of each ROM take.
    stable : sequence of str, optional
        Stable markers for stabilisation (default: the map's ``[stabilise] markers``; none: no
        stabilisation).

    Returns
    -------
    MarkerMap : the same entries with ``gain`` set; the other fields are unchanged.
    """
    lo, hi = limits
    if not 0 < lo <= hi:
        raise FacebankError(f"calibrate: limits must satisfy 0 < lo <= hi, got {limits}")
    overrides = dict(overrides or {})
    unknown = [n for n in overrides if n not in marker_map.names]
    if unknown:
        raise FacebankError(f"calibrate: overrides name markers {unknown} that the map does not have")
    extra = marker_map.extra or {}
    if stable is None and isinstance(extra.get("stabilise"), Mapping):
        stable = extra["stabilise"].get("markers")
    binding = marker_map.bind(bank)
    model = np.abs(binding.points(bank.deltas)).max(axis=0) if bank.n_expressions else np.zeros((len(binding.names), 3))
    marker = marker_extents(marker_map, rom_take, reference=reference, stable=stable)
    still = min_motion_mm * unit_scale("mm", marker_map.units, where="calibrate: map units")
    moves = np.isfinite(marker) & (marker >= still)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(moves, np.clip(model / np.where(moves, marker, 1.0), lo, hi), 1.0)
    stable_set = set(stable or ())
    never = [n for n, m in zip(binding.names, moves) if not m.any() and n not in stable_set]
    if never:
        warnings.warn(f"calibrate: markers {never} never move by {min_motion_mm} mm in the range-of-motion "
                      "take; their gain stays 1", UserWarning, stacklevel=2)
    entries = []
    for k, e in enumerate(marker_map.markers):
        g = gain[k].copy()
        if e.name in overrides:
            f = np.broadcast_to(np.asarray(overrides[e.name], dtype=np.float64), (3,))
            if not (np.isfinite(f).all() and (f >= 0).all()):
                raise FacebankError(f"calibrate: override for {e.name!r} must be finite factors >= 0, got {f.tolist()}")
            g = g * f
        entries.append(dataclasses.replace(e, gain=tuple(float(round(x, 6)) for x in g)))
    new_extra = dict(extra)
    # the gains already hold the overrides; the table records how they were made
    new_extra["calibration"] = {"min_motion_mm": float(min_motion_mm), "limits": [float(lo), float(hi)],
                                "overridden": sorted(overrides)}
    return dataclasses.replace(marker_map, markers=tuple(entries), extra=new_extra)


def calibration_table(bank: Bank, marker_map: MarkerMap, rom_take: Take | Sequence[Take], *,
                      reference: int = 0) -> dict[str, np.ndarray]:
    """The numbers behind ``calibrate``: model and marker extents (K, 3), map units, and the gains."""
    binding = marker_map.bind(bank)
    model = np.abs(binding.points(bank.deltas)).max(axis=0)
    marker = marker_extents(marker_map, rom_take, reference=reference)
    return {"names": np.asarray(binding.names), "model": model, "marker": marker,
            "gain": np.asarray([e.gain for e in marker_map.markers])}
