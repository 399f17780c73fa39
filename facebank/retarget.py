"""Offline retargeting of a take onto a bank: the pipeline that wires the stages, nothing more.

take -> units -> (head stabilisation) -> (low-pass) -> displacements at the bound markers
     -> Solver.solve_take -> weights (T, N)  [-> rebuild / export, by the caller]
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerMap
from .errors import FacebankError
from .take import Take

__all__ = ["Retarget", "retarget", "displacements", "neutral_pose"]


@dataclass(frozen=True, eq=False)
class Retarget:
    """The result of retargeting one take.

    Attributes
    ----------
    names : tuple of str, length N
        Expression names (the bank's order).
    times : ndarray of shape (T,), seconds
    weights : ndarray of shape (T, N), float64
    solve : TakeSolveResult
        Per-frame status, objective and iterations; ``solve.path`` says which solver path ran.
    binding : Binding
        The K markers used, in solve order.
    take : Take
        The take as solved (map units, stabilised and filtered where asked).
    displacements : ndarray of shape (T, K, D), float64
        Marker displacements from the neutral pose, after gains, map units; NaN where missing.
    head_pose : ndarray of shape (T, 4, 4) or None
        Rigid head motion removed by stabilisation (reference head frame -> frame t), map units.
    missing : tuple of str
        Map markers the take lacks (reported, not fatal).
    unused : tuple of str
        Take markers the map does not bind.
    raw_take : Take
        The bound markers before stabilisation and filtering (map units).
    linear : ndarray of shape (D, D) or None
        The take-axes -> model-axes map applied to the displacements.
    """

    names: tuple[str, ...]
    times: np.ndarray
    weights: np.ndarray
    solve: object
    binding: Binding
    take: Take
    displacements: np.ndarray
    head_pose: np.ndarray | None
    missing: tuple[str, ...]
    unused: tuple[str, ...]
    raw_take: Take | None = None
    linear: np.ndarray | None = None

    def marker_residuals(self, bank: Bank) -> np.ndarray:
        """Per-marker residual distance |A_k w_t - e_k(t)|, shape (T, K), map units; NaN where missing."""
        d = self.displacements.shape[2]
        a = self.binding.points(bank.deltas)[:, :, :d]  # (N, K, D)
        fit = np.einsum("tn,nkd->tkd", self.weights, a)
        return np.linalg.norm(fit - self.displacements, axis=2)


def neutral_pose(take: Take, neutral: int | Take = 0) -> np.ndarray:
    """Neutral marker positions (K, D), float64: a frame of ``take``, or the first frame of another take.

    A marker missing in the chosen frame takes its nearest valid sample in time.
    """
    if isinstance(neutral, Take):
        ref = neutral.to_units(take.units).select(take.names) if neutral.units != "px" else neutral.select(take.names)
        frame = 0
        pos = ref.positions.astype(np.float64)
    else:
        frame = int(neutral)
        if not -take.n_frames <= frame < take.n_frames:
            raise FacebankError(f"{take.source}: neutral frame {frame} is outside 0..{take.n_frames - 1}")
        pos = take.positions.astype(np.float64)
    out = pos[frame].copy()
    mask = np.isfinite(pos).all(axis=2)
    for k in np.nonzero(~mask[frame])[0]:
        valid = np.nonzero(mask[:, k])[0]
        if len(valid) == 0:
            raise FacebankError(f"{take.source}: marker {take.names[k]} has no valid sample in any frame")
        out[k] = pos[valid[np.argmin(np.abs(valid - frame))], k]
    return out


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
             progress: bool = False) -> Retarget:
    """Retarget a take onto a bank and return the weights of every frame.

    Per frame t this solves ``minimize ||W (A w - e_t)||^2 (+ smoothness^2 ||w - w_{t-1}||^2)
    subject to lo <= w <= hi`` with A the bank's deltas at the bound points and e_t the markers'
    displacements from the neutral pose.

    Parameters
    ----------
    bank : Bank
    marker_map : MarkerMap or Binding
        Markers absent from the take are reported in ``Retarget.missing`` and left out.
    take : Take
        Converted to the map's units first (2D takes in px are used as they are).
    neutral : int or Take
        Neutral frame of ``take`` (default 0), or a separate neutral take (its first frame).
    stabilise : sequence of str, optional
        Stable markers (forehead, nose bridge): the rigid head motion is removed first and returned
        as ``head_pose``. Defaults to the map's ``[stabilise] markers`` when present.
    lowpass_hz : float, optional
        Zero-phase low-pass on the marker trajectories before the solve.
    smoothness : float
        mu of the temporal term mu^2 ||w_t - w_{t-1}||^2 (0: frames independent).
    linear : ndarray of shape (D, D), optional
        Take-axes -> model-axes map applied to displacements (default: the map's
        ``[registration] linear`` when present, else the identity).
    temporal : (mu1, mu2), optional
        Solve the whole take at once instead (``facebank.temporal``): the data term plus
        mu1^2 sum ||w_t - w_{t-1}||^2 + mu2^2 sum ||w_{t+1} - 2 w_t + w_{t-1}||^2, bounds exact; the
        per-frame solve is its starting point.
    """
    from .solve import Solver

    units = marker_map.units if isinstance(marker_map, MarkerMap) else take.units
    if take.units != "px":
        take = take.to_units(units)
    if isinstance(marker_map, MarkerMap):
        extra = marker_map.extra
        if stabilise is None and isinstance(extra.get("stabilise"), dict):
            stabilise = extra["stabilise"].get("markers")
        if linear is None and isinstance(extra.get("registration"), dict) and "linear" in extra["registration"]:
            linear = np.asarray(extra["registration"]["linear"], dtype=np.float64)
        present = [n for n in marker_map.names if n in take.names]
        missing = tuple(n for n in marker_map.names if n not in take.names)
        binding = marker_map.bind(bank, present)
    else:
        binding = marker_map
        missing = tuple(n for n in binding.names if n not in take.names)
        binding = binding.subset([n for n in binding.names if n in take.names])
    if binding.n_markers == 0:
        raise FacebankError(f"{take.source}: none of the map's markers are in the take "
                            f"(map has {', '.join(marker_map.names[:5])}...; take has {', '.join(take.names[:5])}...)")
    if missing:
        warnings.warn(f"{take.source}: {len(missing)} map markers are not in the take and are left out: "
                      f"{', '.join(missing)}", UserWarning, stacklevel=2)
    unused = tuple(n for n in take.names if n not in binding.names)
    raw_take = take.select(list(binding.names))
    head_pose = None
    if stabilise:
        from .stabilise import stabilise as _stabilise

        absent = [n for n in stabilise if n not in take.names]
        if absent:
            raise FacebankError(f"{take.source}: stable markers {absent} are not in the take")
        take, head_pose = _stabilise(take, list(stabilise), reference=neutral if isinstance(neutral, int) else 0)
    if lowpass_hz:
        from .filter import lowpass

        take = lowpass(take, lowpass_hz)
    solved = take.select(list(binding.names))
    p0 = neutral_pose(solved, neutral)
    e = displacements(solved, binding, p0, linear)
    dims = take.dims
    solver = Solver.from_binding(bank, binding, dims=dims, method=method, smoothness=smoothness)
    result = solver.solve_take(e.reshape(len(e), -1), progress=progress)
    weights = result.weights
    if temporal is not None:
        from .temporal import solve_temporal_binding

        first, second = temporal
        tres = solve_temporal_binding(bank, binding, e.reshape(len(e), -1), first=first, second=second,
                                      dims=dims, x0=weights)
        if not tres.success:
            warnings.warn(f"{take.source}: temporal solve: {tres.message}", UserWarning, stacklevel=2)
        weights = tres.weights
    return Retarget(names=bank.names, times=solved.times, weights=weights, solve=result,
                    binding=binding, take=solved, displacements=e, head_pose=head_pose,
                    missing=missing, unused=unused, raw_take=raw_take, linear=linear)


def retarget_character(character, take: Take, *, neutral: int | Take = 0, lowpass_hz: float | None = None,
                       progress: bool = False):
    """Retarget a take onto a character file: the plain solve, then virtual markers, sub-banks and the rig.

    Returns ``(result, rig_output, face_bank)``: ``result.weights`` are the face bank's weights
    (``face_bank.names`` order, eyelid overrides applied); ``rig_output`` carries accessory weights,
    rigid transforms and eyelid openings.
    """
    import dataclasses

    lowpass_hz = lowpass_hz if lowpass_hz is not None else character.filter.lowpass_hz
    res = retarget(character.solve_bank(), character.marker_map, take, neutral=neutral, lowpass_hz=lowpass_hz,
                   smoothness=character.solve.smoothness, method=character.solve.method, progress=progress)
    names = character.binding().names
    full = np.full((len(res.displacements), len(names), res.displacements.shape[2]), np.nan)
    for j, n in enumerate(res.binding.names):
        full[:, names.index(n)] = res.displacements[:, j]
    _, out = character.animate(full)
    rig = character.rig()
    return dataclasses.replace(res, weights=out.face, names=rig.bank.names), out, rig.bank
