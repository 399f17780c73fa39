"""Calibration: how much the performer's face moves where the character's moves by one unit.

After registration and before the solve. The protocol's calibration (``fit_ratios``) fits one motion
ratio m_k per marker over training takes: the character's deltas at marker k are scaled by m_k in the
design (A -> diag(m) A), by alternating exact solves of the weights and closed-form ratios, regularised
toward the performer's typical ratio and bounded. It only rescales, never turns, a displacement. ``prior_solve`` is the exact
per-frame solve it alternates with (``facebank.Solver`` with its L1 prior, rigid nuisance columns and
bounds), returning the model's fit as well.

``calibrate`` (per-axis gains on the displacements from a range-of-motion take's extents) is the older,
manual control: it turns displacements as well as scaling them and saturates on takes that are not a
full range of motion, so the protocol leaves gains at 1. Computation in float64.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .bank import Bank
from .binding import MarkerMap, pitch_rotation
from .errors import FacebankError
from .take import Take, unit_scale

__all__ = ["calibrate", "calibration_table", "PriorSolve", "prior_solve", "Ratios", "mirror_groups", "PoseFit", "fit_poses",
           "fit_ratios", "ratio_vector", "with_ratios", "protocol_displacements"]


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
    from .register import with_tables

    return with_tables(dataclasses.replace(marker_map, markers=tuple(entries)), new_extra)


def calibration_table(bank: Bank, marker_map: MarkerMap, rom_take: Take | Sequence[Take], *,
                      reference: int = 0) -> dict[str, np.ndarray]:
    """The numbers behind ``calibrate``: model and marker extents (K, 3), map units, and the gains."""
    binding = marker_map.bind(bank)
    model = np.abs(binding.points(bank.deltas)).max(axis=0)
    marker = marker_extents(marker_map, rom_take, reference=reference)
    return {"names": np.asarray(binding.names), "model": model, "marker": marker,
            "gain": np.asarray([e.gain for e in marker_map.markers])}


# ------------------------------------------------------------------------------------------------
# the protocol: an exact solve with an L1 prior and rigid nuisance columns; per-marker motion ratios
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PriorSolve:
    """The exact per-frame solve of a take with the protocol's terms.

    Attributes
    ----------
    weights : ndarray of shape (T, N), float64
    nuisance : ndarray of shape (T, 6) or None
        Rigid motion nu per frame (rotations in radians about x, y, z through the bound points'
        centroid, then translations in model units); None without ``rigid``.
    objective : ndarray of shape (T,), float64
        ||W (A w + R nu - e)||^2 + l1 * sum |w| at the optimum, over the rows present.
    status : ndarray of shape (T,), int8
        The underlying ``Solver`` status of the chosen branch (0 optimum).
    fit : ndarray of shape (T, M), float64
        A w + R nu, the model's displacements (model units).
    """

    weights: np.ndarray
    nuisance: np.ndarray | None
    objective: np.ndarray
    status: np.ndarray
    fit: np.ndarray

    @property
    def success(self) -> bool:
        return bool(np.all(self.status == 0))


def prior_solve(A: np.ndarray, E: np.ndarray, *, lo: np.ndarray, hi: np.ndarray,
                row_weights: np.ndarray | None = None, l1: float = 0.0,
                rigid_points: np.ndarray | None = None, dims: int = 3) -> PriorSolve:
    """Solve every frame of a take exactly (``facebank.Solver`` with ``l1`` and ``rigid``):

        minimize  ||W (A w + R nu - e_t)||^2 + l1 * sum_i |w_i|   subject to  lo <= w <= hi,  nu free

    with R the rigid-motion columns of ``rigid_points`` (``solve.rigid_columns``; none when None).
    Returns the weights together with the model's fit A w + R nu, which calibration needs.

    Parameters
    ----------
    A : ndarray of shape (M, N), model units, rows marker-major (M = K*D)
    E : ndarray of shape (T, M), displacements (deltas, model units), NaN where missing
    lo, hi : ndarray of shape (N,)
    row_weights : ndarray of shape (M,), optional (W's diagonal; default ones)
    l1 : float
        beta >= 0, in model units squared (cm^2 for a bank in cm).
    rigid_points : ndarray of shape (K, 3), optional
        Bound points of the K markers (model units) for the nuisance columns.
    dims : int, D
    """
    from .solve import Solver, rigid_columns

    A = np.asarray(A, dtype=np.float64)
    E = np.atleast_2d(np.asarray(E, dtype=np.float64))
    M, N = A.shape
    if E.shape[1] != M:
        raise FacebankError(f"prior_solve: E must have {M} columns (rows of A), got {E.shape[1]}")
    if not (np.isfinite(l1) and l1 >= 0):
        raise FacebankError(f"prior_solve: l1 must be a finite number >= 0, got {l1}")
    rigid = rigid_points is not None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # columns no marker sees: held at rest, as the solve says
        solver = Solver(A, row_weights=row_weights, lo=lo, hi=hi, l1=l1, rigid=rigid,
                        points=np.asarray(rigid_points, dtype=np.float64) if rigid else None)
    res = solver.solve_take(E)
    fit = res.weights @ A.T
    if rigid:
        fit = fit + res.rigid @ rigid_columns(rigid_points, dims).T
    rw = np.ones(M) if row_weights is None else np.asarray(row_weights, dtype=np.float64)
    r = np.where(np.isfinite(E), (fit - E) * rw, 0.0)
    obj = (r ** 2).sum(axis=1) + l1 * np.abs(res.weights).sum(axis=1)
    return PriorSolve(weights=res.weights, nuisance=res.rigid if rigid else None, objective=obj,
                      status=np.asarray(res.status, dtype=np.int8), fit=fit)


def ratio_vector(marker_map: MarkerMap, names: Sequence[str] | None = None) -> np.ndarray:
    """The map's ``[calibration] ratios`` as a vector (K,) in ``names`` order (default map order); 1 where absent."""
    names = marker_map.names if names is None else tuple(names)
    cal = (marker_map.extra or {}).get("calibration")
    table = cal.get("ratios") if isinstance(cal, Mapping) else None
    if table is None:
        return np.ones(len(names))
    if not isinstance(table, Mapping):
        raise FacebankError(f"{marker_map.source}: calibration.ratios must be a table of marker = ratio")
    out = np.ones(len(names))
    for k, n in enumerate(names):
        if n in table:
            v = table[n]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise FacebankError(f"{marker_map.source}: calibration.ratios.{n} must be a number > 0, got {v!r}")
            out[k] = float(v)
    return out


def protocol_displacements(bank: Bank, marker_map: MarkerMap, take: Take, *, lowpass_hz: float | None = 6.0,
                           neutral: str = "density", bandwidth_mm: float = 3.0, frame: int | None = None):
    """A take's marker displacements as the solve forms them: the one frame pipeline's front half
    (``FramePipeline.prepare``: units -> stabilise on the map's ``[stabilise] markers`` -> zero-phase
    low-pass -> neutral -> e_k(t) = L (x_k(t) - n_k), L this take's head frame aligned to the
    registration's). Returns the pipeline's ``Prepared`` (``displacements`` (T, K, D) in map order, model
    units, NaN where missing; ``take``, ``neutral``, ``linear``, ``head_pose``). A 2D take (D = 2) is
    prepared as a 2D solve prepares it: x, y only, and no head stabilisation (the map must have none)."""
    from .options import SolveOptions
    from .pipeline import FramePipeline

    if take.dims not in (2, 3):
        raise FacebankError(f"{take.source}: calibration needs 2D or 3D markers, the take has D = {take.dims}")
    opts = SolveOptions(lowpass_hz=lowpass_hz or None, neutral=frame, neutral_method=neutral,  # type: ignore[arg-type]
                        neutral_bandwidth=bandwidth_mm, allow_partial=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # markers the take lacks are NaN rows here
        return FramePipeline.from_map(bank, marker_map, dims=take.dims, options=opts).prepare(take)


@dataclass(frozen=True, eq=False)
class Ratios:
    """Result of ``fit_ratios``.

    Attributes
    ----------
    marker_map : MarkerMap
        The map with ``[calibration] ratios = {name = m_k}`` (and how they were fitted).
    names : tuple of str, length K
    ratios : ndarray of shape (K,), the performer/character motion ratio per marker
    history : ndarray of shape (I, K), the ratios after each alternation
    objective : ndarray of shape (I,), the joint objective after each alternation
    converged : bool
    pitch_deg : float, the map's motion pitch after the fit (``[registration] motion_pitch_deg``)
    pitch_history : ndarray of shape (I,), the fitted increment after each alternation, degrees
    centre : float, the value the prior pulls each ratio toward in the final stage
    first_stage : int, alternations of the first stage (centred on 1); ``objective`` never increases
        within a stage
    """

    marker_map: MarkerMap
    names: tuple[str, ...]
    ratios: np.ndarray
    history: np.ndarray
    objective: np.ndarray
    converged: bool
    pitch_deg: float = 0.0
    pitch_history: np.ndarray | None = None
    centre: float = 1.0
    first_stage: int = 0


def with_ratios(marker_map: MarkerMap, ratios: Mapping[str, float], **record) -> MarkerMap:
    """A copy of the map whose ``[calibration]`` table holds ``ratios`` (and ``record``)."""
    extra = dict(marker_map.extra or {})
    cal = {"method": "ratio", **record, "ratios": {n: float(round(v, 6)) for n, v in ratios.items()}}
    extra["calibration"] = cal
    from .register import with_tables

    return with_tables(marker_map, extra)


def mirror_groups(points: np.ndarray, *, tol: float | None = None) -> np.ndarray:
    """Group ids (K,) that pair each bound point with its mirror image across the face's midplane.

    Parameters
    ----------
    points : ndarray of shape (K, 3), positions, model units, with x across the face (the character's
        left-right axis). The midplane is x = the median x of the points.
    tol : float, optional
        Largest distance (model units) from a point to its partner's mirror image. Default: half the
        median distance from a point to its nearest other point, so a partner is unambiguous.

    Returns
    -------
    ndarray of shape (K,), int: k and j share an id when each is the other's nearest mirror image and
    within ``tol`` of it; a point on the midline, or one whose mirror has no marker, has an id of its own.
    """
    P = np.asarray(points, dtype=np.float64)
    K = len(P)
    if K < 2:
        return np.arange(K)
    Mi = P.copy()
    Mi[:, 0] = 2 * float(np.median(P[:, 0])) - Mi[:, 0]
    d = np.linalg.norm(P[:, None] - Mi[None], axis=2)  # d[k, j]: k to j's mirror image
    if tol is None:
        nn = np.linalg.norm(P[:, None] - P[None], axis=2) + np.diag(np.full(K, np.inf))
        tol = 0.5 * float(np.median(nn.min(axis=1)))
    g = np.arange(K)
    for k in range(K):
        j = int(np.argmin(d[k]))
        if j != k and int(np.argmin(d[j])) == k and d[k, j] <= tol:
            g[max(k, j)] = min(k, j)
    return np.unique(g, return_inverse=True)[1]


def fit_ratios(bank: Bank, marker_map: MarkerMap, takes: Take | Sequence[Take], *, l1: float = 0.03,
               rigid: bool = True, bounds: tuple[float, float] = (0.5, 2.0), prior_mm: float = 1.0,
               lowpass_hz: float | None = 6.0, neutral: str = "density", bandwidth_mm: float = 3.0,
               max_iter: int = 60, tol: float = 1e-3, stride: int | None = None,
               fixed: Sequence[str] = (), symmetric: bool = True, pitch: bool = False,
               max_pitch_deg: float = 30.0, centre: float | None = None) -> Ratios:
    """Per-marker motion ratios m_k over training takes, by alternating exact solves.

    With a_k(t) = A_k w_t (the character's displacement of marker k's bound point, model units, A the
    bank's deltas, bounds ``bank.lo``/``bank.hi``) and r_k(t) the rigid nuisance at marker k::

        minimize over m, w_t, nu_t   sum_t [ ||W (diag(m) A w_t + R nu_t - e_t)||^2 + l1 sum_i |w_ti| ]
                                     + sum_k w_k^2 gamma (m_k - c)^2,    lo <= w_t <= hi,  m_lo <= m_k <= m_hi

    1. w, nu: ``prior_solve`` of every frame with diag(m) A (exact).
    2. m: each m_k in closed form, clipped to ``bounds``:
       m_k = (sum_t a_k . (e_k - r_k) + gamma c) / (sum_t |a_k|^2 + gamma),  gamma = T (prior_mm)^2.
       (With ``symmetric``, a mirror pair's sums, each times w_k^2, are pooled into one ratio.)
       The prior acts as one extra observation per frame of ``prior_mm`` of motion matched at ratio c:
       a marker whose bank motion is well above ``prior_mm`` is fitted by its data, one that barely
       moves stays near c.
    3. (``pitch``) theta: the rotation P of the performer's displacements about the model's left-right (x)
       axis, e_t -> P e_t, in closed form: with f the model's fit diag(m) A w + R nu,
       theta = atan2(sum w_k^2 (f_z e_y - f_y e_z), sum w_k^2 (f_y e_y + f_z e_z)), clipped to
       ``max_pitch_deg``. The landmark similarity places the performer's face, but not the direction in
       which its skin moves for a gesture (the character's cheeks rise up and forward, the performer's
       straight up): one angle for the whole face, the only rotation that keeps the face's left-right
       symmetry, so it carries from the training takes to any other take. Written as
       ``[registration] motion_pitch_deg`` (added to the map's own); the head frame is untouched.
       Measured on the shared takes (cross-trained, benchmarks/quality.py --pitch): fitted +20 deg on
       EyebrowsMoCap and +16 deg on CheeksMoCap; on the other take the residual falls 1.596 -> 1.530 mm
       (Cheeks) and 1.176 -> 1.083 mm (Eyebrows) at the same share of frames with a weight at a bound
       (23.1%, 21.1 -> 21.3%), and on a frown eyeSquint replaces eyeWide. But the jaw moves less on
       Cheeks (jaw mass 0.57 -> 0.49, jawOpen's correlation with the chin 0.965 -> 0.950), and on takes
       that do not begin at rest (``--halves``) the Eyebrows halves reach a bound in 23.8% -> 29.2% of
       frames, jawOpen's correlation 0.76 -> 0.70. Off by default for that.
    The centre c, in two stages. Stage one pulls toward c = 1: that pull is what fixes the scale shared by
    m and w (m -> c m, w -> w / c leaves the data term unchanged while the L1 term falls). Stage two
    starts from its ratios with c the mean ratio of the markers the data determine, each weighted by the
    data's share of its precision, s_k = sum_t |a_k|^2 / (sum_t |a_k|^2 + gamma): one empirical-Bayes
    step. A marker the training takes barely move (the mouth on a brow take, the brows on a cheek take)
    then takes the performer's typical ratio rather than the character's 1. Measured cross-trained on the
    shared takes, one ratio per marker (benchmarks/quality.py --per-side; c = 1.13 fitted on EyebrowsMoCap,
    1.16 on CheeksMoCap; 1.13 and 1.17 with mirror pairs sharing a ratio): residual
    1.614 -> 1.596 mm and frames at a bound 26.8% -> 23.1% (Cheeks), 1.199 -> 1.176 mm and
    24.6% -> 21.1% (Eyebrows). One step only: repeating it feeds the L1 term's pull on the scale back
    into c (measured 1.13 -> 1.23 at the next step), and a centre fitted jointly with the ratios runs
    away to the upper bound (19 of 41 markers at 2.0 when fitted on EyebrowsMoCap), a face that moves
    half as much as the performer.
    Each step minimises the joint objective of its stage over its block, so the objective never
    increases within a stage; a stage stops when no ratio moves by more than ``tol``.

    Parameters
    ----------
    bank : Bank
        The character as solved (expressions left out and bounds set, e.g. ``Character.solve_bank()``).
    marker_map : MarkerMap
        A registered map (``[registration]`` with its carried neutral, ``[stabilise] markers``).
    takes : Take or sequence of Take
        Training takes of the performer (any length units), all 3D or all 2D: 2D takes are fitted with
        2D solves (the x, y rows of A and 2D rigid columns: in-plane rotation, scale, shifts), as a
        ``[solve] dims = 2`` character solves them; ``pitch`` needs 3D.
    l1 : float
        beta of the L1 prior, model units squared.
    rigid : bool
        Free rigid-motion nuisance columns in the solve.
    bounds : (m_lo, m_hi)
        A performer's face moves within half to twice the character's after scaling by the registration.
    prior_mm : float
        Strength of the pull toward the centre, millimetres (see above).
    centre : float, optional
        Fix the centre of the second stage (1.0: a single stage, every ratio pulled toward 1). Default:
        fitted (see above).
    lowpass_hz, neutral, bandwidth_mm : how displacements are formed (``protocol_displacements``).
    fixed : sequence of str
        Markers whose ratio stays 1.
    pitch : bool
        Fit the motion pitch (step 3); off by default (see step 3). ``max_pitch_deg`` bounds it.
    symmetric : bool
        Mirror pairs of markers (``mirror_groups`` of the bound points: Mouth_Lend/Mouth_Rend, ...) share
        one ratio, fitted from both sides' sums: how much skin moves per unit of the character's motion is
        a property of the tissue, not of the side, so a pair halves each ratio's variance. Measured on the
        shared takes (cross-trained, benchmarks/quality.py against --per-side): residual 1.596 -> 1.590 mm
        and frames at a bound 23.1% -> 23.1% (Cheeks), 1.176 -> 1.173 mm and 21.1% -> 20.0% (Eyebrows); on
        takes that do not begin at rest (``--halves``) 29.3% -> 26.8% and 23.8% -> 13.5%: a side the training
        takes move less no longer saturates. Uses the bank's x axis as left-right (the same assumption as the
        mirror splits); a marker with no mirror image keeps its own ratio. False: one ratio per marker.
    stride : int, optional
        Fit on every ``stride``-th frame. Default: after a low-pass at f Hz the trajectories carry
        nothing above f, so sampling at 2.5 f loses no information: stride = floor(rate / (2.5 f))
        (4 for 60 Hz and 6 Hz); 1 without a low-pass.
    """
    m_lo, m_hi = bounds
    if not 0 < m_lo <= 1 <= m_hi:
        raise FacebankError(f"fit_ratios: bounds must satisfy 0 < lo <= 1 <= hi, got {bounds}")
    if not (np.isfinite(prior_mm) and prior_mm >= 0):
        raise FacebankError(f"fit_ratios: prior_mm must be a finite number >= 0, got {prior_mm}")
    takes = [takes] if isinstance(takes, Take) else list(takes)
    if not takes:
        raise FacebankError("fit_ratios: no training take given")
    D = takes[0].dims  # the solves are D-dimensional, as the takes' solve is (a 2D take: x, y rows)
    other = next((t for t in takes if t.dims != D), None)
    if other is not None:
        raise FacebankError(f"{other.source}: the take has {other.dims}D markers, {takes[0].source} has {D}D; "
                            "calibrate on takes of one kind")
    if pitch and D == 2:
        raise FacebankError(f"{takes[0].source}: the motion pitch turns displacements in depth, which a 2D take "
                            "does not measure; fit ratios without pitch")
    names = marker_map.names
    binding = dataclasses.replace(marker_map.bind(bank), scales=None)  # the bank's own motion: ratios refitted
    K = len(names)
    A = binding.design(bank, D)  # (D K, N)
    rw = binding.row_weights(D)
    pts = binding.rigid_points(bank.neutral)
    # every take's displacements over the full marker list (absent markers: NaN rows)
    Es = []
    for take in takes:
        full = protocol_displacements(bank, marker_map, take, lowpass_hz=lowpass_hz, neutral=neutral,
                                      bandwidth_mm=bandwidth_mm).displacements  # (T, K, D), map order
        E = full
        step = stride if stride is not None else (max(1, int(take.rate // (2.5 * lowpass_hz))) if lowpass_hz else 1)
        if int(step) != step or step < 1:
            raise FacebankError(f"fit_ratios: stride must be an integer >= 1, got {stride}")
        Es.append(full.reshape(len(E), D * K)[:: int(step)])
    E = np.vstack(Es)
    valid = np.isfinite(E)
    T_k = valid.reshape(len(E), K, D).all(axis=2).sum(axis=0)  # frames per marker
    gamma = T_k * (prior_mm * unit_scale("mm", marker_map.units, where="fit_ratios: map units")) ** 2
    wk2 = binding.weights ** 2
    unknown = [n for n in fixed if n not in names]
    if unknown:
        raise FacebankError(f"fit_ratios: fixed names markers {unknown} that the map does not have")
    keep = np.isin(np.asarray(names), list(fixed))
    if binding.relative is not None:  # relative markers (an eye's opening, its iris) keep their ratio:
        keep |= binding.relative      # the front end measures them on the performer's own eye already
    groups = mirror_groups(binding.points(bank.neutral)) if symmetric else None
    if groups is not None and keep.any():  # a fixed marker pins its partner too
        keep = np.isin(groups, groups[keep])
    if not (np.isfinite(max_pitch_deg) and 0 <= max_pitch_deg <= 45):
        raise FacebankError(f"fit_ratios: max_pitch_deg must be within [0, 45], got {max_pitch_deg}")
    if centre is not None and not (isinstance(centre, (int, float)) and m_lo <= centre <= m_hi):
        raise FacebankError(f"fit_ratios: centre must be a number within the bounds {list(bounds)}, got {centre!r}")
    E0 = E.reshape(len(E), K, D)
    ok = valid.reshape(len(E), K, D)
    history: list[np.ndarray] = []
    objective: list[float] = []
    pitches: list[float] = []

    def alternate(m: np.ndarray, theta: float, c: float) -> tuple[np.ndarray, float, np.ndarray, bool]:
        """Block descent from (m, theta) with the prior centred on c; returns (m, theta, the data's
        share of each ratio's precision, converged). Appends to history/objective/pitches."""
        share = np.zeros(K)
        for _ in range(int(max_iter)):
            e = E0 @ pitch_rotation(theta).T if pitch else E0
            Et = e.reshape(len(E), D * K)
            Am = A * np.repeat(m, D)[:, None]
            sol = prior_solve(Am, Et, lo=bank.lo, hi=bank.hi, row_weights=rw, l1=l1,
                              rigid_points=pts if rigid else None, dims=D)
            a = (sol.weights @ A.T).reshape(len(E), K, D)
            rig = (sol.fit - sol.weights @ Am.T).reshape(len(E), K, D)
            num = np.where(ok, a * (e - rig), 0.0).sum(axis=(0, 2))
            den = np.where(ok, a * a, 0.0).sum(axis=(0, 2))
            if groups is not None:  # a mirror pair shares one ratio: the block minimiser pools both sides' sums
                num = np.bincount(groups, wk2 * num)[groups]
                den = np.bincount(groups, wk2 * den)[groups]
                gam = np.bincount(groups, wk2 * gamma)[groups]
            else:
                gam = gamma
            with np.errstate(divide="ignore", invalid="ignore"):
                new = np.where(den + gam > 0, (num + gam * c) / (den + gam), c)
                share = np.where(den + gam > 0, den / (den + gam), 0.0)
            new = np.clip(new, m_lo, m_hi)
            new[keep] = 1.0
            share[keep] = 0.0
            step = float(np.abs(new - m).max())
            m = new
            if pitch:
                f = np.where(ok, np.repeat(m, 3).reshape(1, K, 3) * a + rig, 0.0)  # D = 3 here
                e0 = np.where(ok, E0, 0.0)
                sin = (wk2 * (f[..., 2] * e0[..., 1] - f[..., 1] * e0[..., 2]).sum(axis=0)).sum()
                cos = (wk2 * (f[..., 1] * e0[..., 1] + f[..., 2] * e0[..., 2]).sum(axis=0)).sum()
                new_theta = float(np.clip(np.degrees(np.arctan2(sin, cos)), -max_pitch_deg, max_pitch_deg))
                # a degree of pitch moves a 1 cm displacement by ~0.17 mm: compare it with tol like a ratio
                step = max(step, abs(np.radians(new_theta - theta)))
                theta = new_theta
                e = E0 @ pitch_rotation(theta).T
            r = np.where(ok, m[None, :, None] * a + rig - e, 0.0)
            obj = float(((r ** 2).sum(axis=2) * wk2).sum() + l1 * np.abs(sol.weights).sum()
                        + (wk2 * gamma * (m - c) ** 2).sum())
            history.append(m.copy())
            objective.append(obj)
            pitches.append(theta)
            if step < tol:
                return m, theta, share, True
        return m, theta, share, False

    # stage 1: anchored at 1 (this fixes the scale m and w share); stage 2: centred on the ratio the data
    # determine (one empirical-Bayes step), so a marker the takes barely move takes the performer's typical
    # ratio rather than 1
    m, theta, share, converged = alternate(np.ones(K), 0.0, 1.0)
    first_stage = len(history)
    if centre is None:
        c = float(np.clip((share * m).sum() / share.sum(), m_lo, m_hi)) if share.sum() > 0 else 1.0
    else:
        c = float(centre)
    if c != 1.0:
        m, theta, _, converged = alternate(m, theta, c)
    out = with_ratios(marker_map, dict(zip(names, m)), l1=float(l1), rigid=bool(rigid),
                      bounds=[float(m_lo), float(m_hi)], prior_mm=float(prior_mm), symmetric=bool(symmetric),
                      pitch=bool(pitch), centre=round(c, 6), takes=[str(t.source).split("/")[-1] for t in takes],
                      iterations=len(history))
    total = 0.0 if marker_map.registration is None else marker_map.registration.motion_pitch_deg
    total += theta
    if theta and marker_map.registration is not None:
        from .register import with_tables

        reg = dataclasses.replace(out.registration, motion_pitch_deg=float(total))
        out = with_tables(out, {**out.extra, "registration": reg.to_dict()})
    return Ratios(marker_map=out, names=names, ratios=m, history=np.asarray(history),
                  objective=np.asarray(objective), converged=converged, pitch_deg=float(total),
                  pitch_history=np.asarray(pitches), centre=c, first_stage=first_stage)


@dataclass(frozen=True, eq=False)
class PoseFit:
    """Result of ``fit_poses``.

    Attributes
    ----------
    marker_map : MarkerMap
        The map with the fitted ``[calibration] ratios`` and ``response`` (and the poses' record).
    names : tuple of str, the markers (K)
    ratios : ndarray of shape (K,)
    response : dict of str to (gain, offset), the posed expressions' output response
    frames : tuple of int, the posed frames
    error_before, error_after : ndarray of shape (P,)
        Per pose, the largest |solved - posed| over the shapes it sets, with the map as given and as
        fitted: how far each pose is from being reproduced.
    """

    marker_map: MarkerMap
    names: tuple[str, ...]
    ratios: np.ndarray
    response: dict
    frames: tuple[int, ...]
    error_before: np.ndarray
    error_after: np.ndarray


def fit_poses(bank: Bank, marker_map: MarkerMap, take: Take, poses, *, l1: float = 0.03, rigid: bool = True,
              bounds: tuple[float, float] = (0.5, 2.0), prior_mm: float = 1.0, lowpass_hz: float | None = 6.0,
              neutral: str = "density", bandwidth_mm: float = 3.0, symmetric: bool = True, max_iter: int = 40,
              tol: float = 1e-4, response_prior: float = 0.05) -> PoseFit:
    """Teach the map an animator's poses on frames of ``take``: per-marker ratios, then per-shape response.

    With P the posed frames, p_f the weights posed there (some shapes; the others free) and e_f the
    frame's displacements (``protocol_displacements``):

    1. Ratios, by alternation as ``fit_ratios`` but on the posed frames, the posed shapes held at their
       pose: w_f (the free shapes) and nu_f by the exact solve with lo_i = hi_i = p_fi for the posed
       shapes; then each m_k in closed form, m_k = (sum_f a_k . (e_k - r_k) + gamma m0_k) /
       (sum_f |a_k|^2 + gamma), a_k = A_k w_f, gamma = |P| (prior_mm)^2, clipped to ``bounds``: the prior
       pulls each ratio toward the map's own (m0), so the markers the poses do not move keep theirs. Mirror
       pairs share a ratio (``symmetric``). The design then explains the posed frames' markers with the
       posed weights as closely as a per-marker scale can.
    2. Response, where ratios are not enough (a shape the bank makes differently from this performer): the
       posed frames are solved with the fitted map, and each posed expression i gets w -> g_i w + o_i, the
       ridge fit of its posed values on its solved ones, sum_f (g ŵ_fi + o - p_fi)^2 + rho n_i ((g - 1)^2
       + o^2) (rho = ``response_prior``, n_i its poses), with g > 0 and o <= 0 (a threshold, never a lift of
       the rest face); written only where it moves a pose by more than 0.01.

    Returns the fitted map and, per pose, its largest error over the shapes it sets before and after.
    """
    from .poses import pose_targets

    poses = list(poses)
    if not poses:
        raise FacebankError("fit_poses: no pose given")
    m_lo, m_hi = bounds
    if not 0 < m_lo <= 1 <= m_hi:
        raise FacebankError(f"fit_poses: bounds must satisfy 0 < lo <= 1 <= hi, got {bounds}")
    D = take.dims
    names = marker_map.names
    K = len(names)
    P = pose_targets(poses, bank.names, take.n_frames, lo=bank.lo, hi=bank.hi, where=f"{take.source}: poses")
    frames = np.flatnonzero(np.isfinite(P).any(axis=1))
    full = protocol_displacements(bank, marker_map, take, lowpass_hz=lowpass_hz, neutral=neutral,
                                  bandwidth_mm=bandwidth_mm).displacements  # (T, K, D) map order
    E0 = full[frames].astype(np.float64)  # (F, K, D)
    ok = np.isfinite(E0)
    Pf = P[frames]
    binding = dataclasses.replace(marker_map.bind(bank), scales=None)
    A = binding.design(bank, D)
    rw = binding.row_weights(D)
    pts = binding.rigid_points(bank.neutral)
    wk2 = binding.weights ** 2
    m0 = ratio_vector(marker_map, names)
    keep = np.zeros(K, bool) if binding.relative is None else binding.relative.copy()
    groups = mirror_groups(binding.points(bank.neutral)) if symmetric else None
    if groups is not None and keep.any():
        keep = np.isin(groups, groups[keep])
    T_k = ok.all(axis=2).sum(axis=0)
    gamma = T_k * (prior_mm * unit_scale("mm", marker_map.units, where="fit_poses: map units")) ** 2

    def solve(m: np.ndarray, pinned: bool) -> PriorSolve:
        """The posed frames solved with ratios m (the posed shapes held at their pose with ``pinned``)."""
        Am = A * np.repeat(m, D)[:, None]
        rows = []
        for j in range(len(frames)):
            lo, hi = bank.lo.copy(), bank.hi.copy()
            if pinned:
                s = np.isfinite(Pf[j])
                lo[s] = hi[s] = Pf[j, s]
            rows.append(prior_solve(Am, E0[j].reshape(1, -1), lo=lo, hi=hi, row_weights=rw, l1=l1,
                                    rigid_points=pts if rigid else None, dims=D))
        return PriorSolve(weights=np.vstack([r.weights for r in rows]),
                          nuisance=None if not rigid else np.vstack([r.nuisance for r in rows]),
                          objective=np.concatenate([r.objective for r in rows]),
                          status=np.concatenate([r.status for r in rows]),
                          fit=np.vstack([r.fit for r in rows]))

    def error(weights: np.ndarray) -> np.ndarray:
        return np.nanmax(np.where(np.isfinite(Pf), np.abs(weights - np.nan_to_num(Pf)), np.nan), axis=1)

    before = error(solve(m0, pinned=False).weights)
    m = m0.copy()
    for _ in range(int(max_iter)):
        sol = solve(m, pinned=True)
        Am = A * np.repeat(m, D)[:, None]
        a = (sol.weights @ A.T).reshape(len(frames), K, D)
        rig = (sol.fit - sol.weights @ Am.T).reshape(len(frames), K, D)
        num = np.where(ok, a * (E0 - rig), 0.0).sum(axis=(0, 2))
        den = np.where(ok, a * a, 0.0).sum(axis=(0, 2))
        if groups is not None:
            num = np.bincount(groups, wk2 * num)[groups]
            den = np.bincount(groups, wk2 * den)[groups]
            gam = np.bincount(groups, wk2 * gamma)[groups]
            centre = np.bincount(groups, wk2 * gamma * m0)[groups] / np.maximum(gam, 1e-300)
        else:
            gam, centre = gamma, m0
        with np.errstate(divide="ignore", invalid="ignore"):
            new = np.where(den + gam > 0, (num + gam * centre) / (den + gam), m0)
        new = np.clip(new, m_lo, m_hi)
        new[keep] = m0[keep]
        step = float(np.abs(new - m).max())
        m = new
        if step < tol:
            break
    # 2. the posed expressions' response
    solved = solve(m, pinned=False).weights
    response: dict[str, tuple[float, float]] = dict(marker_map.response)
    for i in np.flatnonzero(np.isfinite(Pf).any(axis=0)):
        s = np.isfinite(Pf[:, i])
        x, y, n = solved[s, i], Pf[s, i], int(s.sum())
        rho = response_prior * n
        # normal equations of the ridge fit toward (g, o) = (1, 0)
        H = np.array([[x @ x + rho, x.sum()], [x.sum(), n + rho]])
        b = np.array([x @ y + rho, y.sum()])
        g, o = np.linalg.solve(H, b)
        if o > 0:  # never lift the rest face: refit the gain alone
            g, o = (x @ y + rho) / (x @ x + rho), 0.0
        g = max(float(g), 1e-3)
        if np.abs(np.clip(g * x + o, bank.lo[i], bank.hi[i]) - x).max() > 0.01:
            response[bank.names[i]] = (round(g, 6), round(float(o), 6))
    cal = dict(marker_map.calibration or {"method": "ratio"})
    cal["ratios"] = {n: float(round(v, 6)) for n, v in zip(names, m)}
    cal["response"] = {k: [v[0], v[1]] for k, v in response.items()}
    cal["poses"] = {"take": str(take.source).split("/")[-1], "frames": [int(f) for f in frames]}
    from .register import with_tables

    out = with_tables(marker_map, {**marker_map.extra, "calibration": cal})
    final = solved.copy()
    for n, (g, o) in response.items():
        j = bank.index(n)
        final[:, j] = np.clip(g * solved[:, j] + o, bank.lo[j], bank.hi[j])
    return PoseFit(marker_map=out, names=names, ratios=m, response=response, frames=tuple(int(f) for f in frames),
                   error_before=before, error_after=error(final))
