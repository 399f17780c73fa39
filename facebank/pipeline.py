"""The one path of a frame, prepared once: markers -> stabilise -> filter -> displacements -> solve -> rig.

``FramePipeline`` is built once from (bank, map) or from a character file and holds everything a frame
passes through: the binding (with virtual markers), the displacement transfer (registration), the stable
markers, the solver or sub-banks, and the rig. Every face calls it and none re-implements a stage:

    pipeline = FramePipeline.from_character(load_character("hero.toml"))
    result = pipeline.take(read_take("take.c3d"))         # offline, replay, batch, the viewer's timeline
    stream = pipeline.stream()                            # live and the viewer: one frame at a time
    frame = stream.step(positions, t)                     # -> FrameResult (None while the neutral is taken)

Offline, per take (``take``)::

    take (map units) -> coverage check -> head stabilisation (Kabsch on the stable markers; pose kept)
      -> zero-phase low-pass (per marker with per-shape timing) -> neutral (a frame, a take, or each
         marker's density peak)
      -> e = gain * L (x - x_neutral) for the real markers, then the virtual ones
      -> Solver.solve_take (or per region) [-> temporal solve] -> hold the last pose where a frame has no
         marker -> per-shape weight smoothing -> weight post-filter, seeded noise -> rig (eyelids,
         accessories, rigid items)
      -> TakeResult: weights, rig output, head pose, per-frame confidence

Live, per frame (``FrameStream.step``): the same stages, causal: the neutral is the median of the first
complete frames, the filter predicts across short gaps (per marker at its shapes' speed with per-shape
timing, whose slow shapes then pass a causal low-pass), the solver warm-starts from the last frame.
Solve in float64; results are float64 (stream and store them as float32).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerMap
from .errors import CoverageError, FacebankError, did_you_mean
from .options import SolveOptions
from .take import Take, unit_scale

__all__ = ["FramePipeline", "FrameStream", "TakeResult", "FrameResult", "Prepared", "Confidence", "neutral_pose",
           "NEUTRAL_FRAMES"]

#: complete frames whose per-marker median is the live neutral (one packet is never the neutral)
NEUTRAL_FRAMES = 10
#: the quantile of a spanning marker's opening over a take that is its open rest (``FramePipeline._open_spans``)
SPAN_OPEN = 0.75
#: a live "density" neutral is re-estimated this many frames after its capture (``FrameStream``) ...
DENSITY_REFINE = frozenset(list(range(30, 241, 30)) + list(range(360, 961, 120)))
#: ... over at most this many of the latest frames
DENSITY_FRAMES = 480
#: incomplete frames waited for before frames with half the markers may form the live neutral
NEUTRAL_WAIT = 30
#: an expression is flagged in a frame when the present markers see less than this share of its energy
#: ||A_j||^2 at the markers (the solver itself holds it only when they see none of it)
VISIBLE = 0.1


# ------------------------------------------------------------------------------------------------
# results
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Confidence:
    """How much each frame's solve can be trusted.

    Attributes
    ----------
    seen : ndarray of shape (T,), float64
        Share of the map's real markers measured in the frame (a marker a live filter bridges is
        predicted, not seen: live and offline agree).
    residual : ndarray of shape (T,), float64
        RMS distance |A_k w - e_k| over the measured real markers, map units; NaN with none measured.
    held : ndarray of shape (T, N_solve), bool
        Expressions whose markers are (almost) all gone in that frame: the present ones see less than
        ``VISIBLE`` of their motion at the markers. With none left the solver holds the last value; with a
        little left the value is poorly determined. Either way: flagged.
    names : tuple of str, length N_solve
        The solved expressions, ``held``'s columns.
    """

    seen: np.ndarray
    residual: np.ndarray
    held: np.ndarray
    names: tuple[str, ...]

    def held_names(self, t: int) -> tuple[str, ...]:
        """Names of the expressions held in frame ``t``."""
        return tuple(n for n, h in zip(self.names, self.held[t]) if h)


@dataclass(frozen=True, eq=False)
class TakeResult:
    """The result of one take through the pipeline.

    Attributes
    ----------
    names : tuple of str, length N
        The face's expression names (the character's face bank; the bank's for a plain map).
    times : ndarray of shape (T,), seconds
    weights : ndarray of shape (T, N), float64
        Face weights: the solve after the weight filters, with the rig's eyelid overrides.
    solve : TakeSolveResult
        The solver's own per-frame status, objective and iterations (``solve.path``).
    solve_names : tuple of str
        Names of the solver's weights (``solve.weights`` columns; eyelid in-betweens are not solved).
    binding : Binding
        The map's K real markers, in solve order (markers absent from the take are NaN columns).
    take : Take
        The bound markers as solved: map units, stabilised and filtered where asked (NaN = absent).
    displacements : ndarray of shape (T, K, D), float64
        Real markers' displacements from the neutral, after gains and registration; NaN where missing.
    head_pose : ndarray of shape (T, 4, 4) or None
        Rigid head motion removed by stabilisation (reference head frame -> frame t), map units.
    missing : tuple of str
        Map markers the take lacks (left out).
    unused : tuple of str
        Take markers the map does not bind.
    raw_take : Take
        The bound markers present in the take before stabilisation and filtering (map units).
    linear : ndarray of shape (D, D) or None
        The take-axes -> model-axes map applied to the displacements (registration).
    rig : RigOutput or None
        Accessory weights, rigid transforms and eyelid openings (characters only).
    confidence : Confidence
    neutral : ndarray of shape (K, D)
        The neutral marker positions used (solved-take coordinates).
    options : SolveOptions
        The options the take was solved with.
    rigid_motion : ndarray of shape (T, K, D) or None
        With ``options.rigid``: the part of each displacement the rigid-motion columns explained (head
        motion stabilisation left); ``displacements - rigid_motion`` is what the face explains.
    """

    names: tuple[str, ...]
    times: np.ndarray
    weights: np.ndarray
    solve: object
    solve_names: tuple[str, ...]
    binding: Binding
    take: Take
    displacements: np.ndarray
    head_pose: np.ndarray | None
    missing: tuple[str, ...]
    unused: tuple[str, ...]
    raw_take: Take | None
    linear: np.ndarray | None
    rig: object | None
    confidence: Confidence
    neutral: np.ndarray
    options: SolveOptions
    rigid_motion: np.ndarray | None = None
    fit_bank: Bank | None = field(default=None, repr=False)

    @property
    def face_displacements(self) -> np.ndarray:
        """The displacements the face explains (T, K, D): ``displacements`` less the rigid motion."""
        return self.displacements if self.rigid_motion is None else self.displacements - self.rigid_motion

    def marker_residuals(self, bank: Bank | None = None) -> np.ndarray:
        """Per-marker residual distance |A_k w_t - e_k(t)|, shape (T, K), map units; NaN where missing.

        ``bank`` is the face bank the weights index (default: the pipeline's).
        """
        bank = bank if bank is not None else self.fit_bank
        d = self.displacements.shape[2]
        a = self.binding.points(bank.deltas)[:, :, :d]  # (N, K, D)
        if self.binding.scales is not None:  # the performer's motion is m_k times the character's
            a = a * self.binding.scales[None, :, None]
        fit = np.einsum("tn,nkd->tkd", self.weights, a)
        return np.linalg.norm(fit - self.face_displacements, axis=2)

    def status_message(self, status: int) -> str:
        """What a frame of this status got: the solver's message, except that a frame without data holds
        the last solved pose under ``hold = "last"`` (rest values only before the first solved frame)."""
        from .solve import MESSAGES

        if status == 2 and self.options.hold == "last":
            return "no usable data in this frame; the last solved pose is held (rest before the first)"
        return MESSAGES[status]


@dataclass(frozen=True, eq=False)
class Prepared:
    """A take made ready for the solve (``FramePipeline.prepare``): ``take`` the bound markers stabilised and
    filtered in map units (NaN columns for absent ones), ``raw_take`` the present ones as read,
    ``neutral`` (K, D), ``linear`` (D, D) or None, ``displacements`` (T, K, D) float64, ``head_pose``
    (T, 4, 4) or None, ``missing`` and ``unused`` marker names."""

    take: Take
    raw_take: Take
    neutral: np.ndarray
    linear: np.ndarray | None
    displacements: np.ndarray
    head_pose: np.ndarray | None
    missing: tuple[str, ...]
    unused: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class FrameResult:
    """One live frame through the pipeline.

    Attributes
    ----------
    weights : ndarray of shape (N,), float64 — face weights (eyelid overrides applied)
    outputs : ndarray of shape (N_out,), float64 — face then accessory weights, ``FramePipeline.out_names``
    solve_weights : ndarray of shape (N_solve,), float64
    status : int — the solve's status (regions: the worst)
    rig : RigOutput or None
    head : ndarray of shape (4, 4) or None — the head pose removed (map units)
    displacements : ndarray of shape (K, D) — the real markers' displacements (NaN where left out)
    seen : float — share of real markers measured in this frame (bridged ones are predicted, not seen)
    residual : float — RMS marker residual over the measured markers, map units; NaN with none
    held : tuple of str — expressions whose measured markers see (almost) none of them (``Confidence.held``)
    """

    weights: np.ndarray
    outputs: np.ndarray
    solve_weights: np.ndarray
    status: int
    rig: object | None
    head: np.ndarray | None
    displacements: np.ndarray
    seen: float
    residual: float
    held: tuple[str, ...]


# ------------------------------------------------------------------------------------------------
# the solve stage: one bank, or one solver per region
# ------------------------------------------------------------------------------------------------

class _SolveStage:
    """The prepared solve for the pipeline's solve binding: one ``Solver``, or one per sub-bank region."""

    def __init__(self, bank: Bank, binding: Binding, dims: int, regions, options: SolveOptions,
                 lo=None, hi=None) -> None:
        from .solve import Solver

        kw = {"dims": dims, "method": options.method, "smoothness": options.smoothness}
        if options.l1:
            kw["l1"] = options.l1
        if options.rigid:
            kw["rigid"] = True
        self.dims = dims
        self.regions = regions
        with warnings.catch_warnings():
            if lo is not None:
                warnings.simplefilter("ignore")  # re-bounded: unidentifiable ones were reported already
            if regions is None:
                self.names = bank.names
                self.lo = np.array(bank.lo if lo is None else lo, dtype=np.float64)
                self.hi = np.array(bank.hi if hi is None else hi, dtype=np.float64)
                self.solvers = [Solver.from_binding(bank, binding, lo=self.lo, hi=self.hi, **kw)]
                self.rows = [np.arange(binding.n_markers * dims)]
                self.cols = [np.arange(bank.n_expressions)]
                designs = [binding.design(bank, dims)]
                self._points = [binding.rigid_points(bank.neutral)]
            else:
                sb = regions
                self.names = sb.bank.names
                self.lo = np.array(sb.bank.lo if lo is None else lo, dtype=np.float64)
                self.hi = np.array(sb.bank.hi if hi is None else hi, dtype=np.float64)
                self.solvers, self.rows, self.cols, designs, self._points = [], [], [], [], []
                for g, (b, bd) in enumerate(zip(sb.banks, sb.bindings)):
                    c = sb.columns[g]
                    self.solvers.append(Solver.from_binding(b, bd, lo=self.lo[c], hi=self.hi[c], **kw))
                    self.rows.append(sb._rows(binding.names, g, dims))
                    self.cols.append(c)
                    designs.append(bd.design(b, dims))
                    self._points.append(bd.rigid_points(b.neutral))
        self.rest = np.zeros(len(self.names))
        for s, c in zip(self.solvers, self.cols):
            self.rest[c] = s.rest
        # support[r, j]: the share of expression j's energy at the markers that row r carries ("held" flags)
        m = binding.n_markers * dims
        self.support = np.zeros((m, len(self.names)), dtype=np.float64)
        for a, r, c in zip(designs, self.rows, self.cols):
            e2 = a * a
            tot = e2.sum(axis=0)
            self.support[np.ix_(r, c)] = e2 / np.where(tot > 0, tot, np.inf)
        self._key = (dims, options.method, options.smoothness, options.l1, options.rigid)
        self._bank, self._binding = bank, binding
        self.rigid = bool(options.rigid)
        self.n_rows = m
        if self.rigid:
            from .solve import rigid_columns

            self._R = [rigid_columns(pts, dims) for pts in self._points]

    def with_bounds(self, lo, hi, options: SolveOptions) -> "_SolveStage":
        return _SolveStage(self._bank, self._binding, self.dims, self.regions, options, lo=lo, hi=hi)

    @property
    def path(self) -> str:
        paths = {s.path for s in self.solvers}
        return paths.pop() if len(paths) == 1 else "+".join(sorted(paths))

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        out = []
        for s, c in zip(self.solvers, self.cols):
            out += [self.names[c[j]] for j in s.unidentifiable]
        return tuple(out)

    def reset(self) -> None:
        for s in self.solvers:
            s.reset()

    def frame(self, e: np.ndarray) -> tuple[np.ndarray, int, np.ndarray | None]:
        """One frame: e (M,) -> (weights (N_solve,), status, rigid motion fit R nu (M,) or None)."""
        if len(self.solvers) == 1:
            r = self.solvers[0].solve(e)
            return r.weights, r.status, (self._R[0] @ r.rigid if self.rigid and r.rigid is not None else None)
        out = np.empty(len(self.names))
        status = 0
        results = []
        for s, r_, c in zip(self.solvers, self.rows, self.cols):
            r = s.solve(e[r_])
            out[c] = r.weights
            status = max(status, r.status)
            results.append(r.rigid)
        fit = self._rigid_fit([None if x is None else x[None] for x in results], 1)
        return out, status, None if fit is None else fit[0]

    def _rigid_fit(self, nus, t: int) -> np.ndarray | None:
        """The rigid columns' fit R nu per row (T, M), averaged where regions share a marker; None without."""
        if not self.rigid or any(nu is None for nu in nus):
            return None
        fit = np.zeros((t, self.n_rows))
        count = np.zeros(self.n_rows)
        for nu, R, r in zip(nus, self._R, self.rows):
            fit[:, r] += nu @ R.T
            count[r] += 1
        return fit / np.maximum(count, 1)

    def take(self, E: np.ndarray, *, progress: bool = False):
        """T frames: E (T, M) -> (TakeSolveResult over all regions (status the worst region's), the rigid
        columns' fit R nu (T, M) or None)."""
        results = [s.solve_take(np.ascontiguousarray(E[:, r]), progress=progress)
                   for s, r in zip(self.solvers, self.rows)]
        rfit = self._rigid_fit([getattr(res, "rigid", None) for res in results], len(E))
        if len(results) == 1:
            return results[0], rfit
        w = np.empty((len(E), len(self.names)))
        for res, c in zip(results, self.cols):
            w[:, c] = res.weights
        status = np.max([res.status for res in results], axis=0)
        counts = np.bincount(status.astype(np.int64), minlength=3)
        msg = (f"{len(E)} frames over {len(results)} regions: {counts[0]} optimal, {counts[1]} at the "
               f"iteration limit, {counts[2]} without data")
        return dataclasses.replace(
            results[0], weights=w, status=status, objective=np.sum([r.objective for r in results], axis=0),
            iterations=np.sum([r.iterations for r in results], axis=0), path=self.path,
            unidentifiable=tuple(int(c[j]) for res, c in zip(results, self.cols) for j in res.unidentifiable),
            message=msg, **({"rigid": None} if hasattr(results[0], "rigid") else {})), rfit

    def temporal(self, E: np.ndarray, first: float, second: float, x0: np.ndarray,
                 where: str) -> tuple[np.ndarray, np.ndarray | None]:
        """The whole take at once with difference penalties on the weights, per region, with the solve's
        L1 prior and rigid columns; x0 (T, N_solve) the per-frame solve. Returns the weights and the rigid
        columns' fit R nu (T, M) or None."""
        from .temporal import temporal_solve

        out = np.array(x0, dtype=np.float64)
        nus = []
        for i, (s, r, c) in enumerate(zip(self.solvers, self.rows, self.cols)):
            res = temporal_solve(s._A, E[:, r], row_weights=s._rw, lo=s.lo, hi=s.hi, rest=s.rest,
                                 first=first, second=second, x0=x0[:, c], l1=s.l1,
                                 rigid_points=self._points[i] if self.rigid else None)
            if not res.success:
                warnings.warn(f"{where}: temporal solve: {res.message}", UserWarning, stacklevel=3)
            out[:, c] = res.weights
            nus.append(res.rigid)
        return out, self._rigid_fit(nus, len(E))

    def edit(self, E: np.ndarray, w: np.ndarray, rfit: np.ndarray | None, targets: np.ndarray,
             spread: float) -> np.ndarray:
        """The take's weights w (T, N_solve) edited toward soft ``targets`` (T, N_solve; NaN: free), each
        edit spreading ``spread`` frames either side; E (T, M) the solve rows, rfit the rigid columns'
        fit (T, M) or None.

        The shapes an animator posed are solved again, per region, on the frames within 3 ``spread`` of
        their edits, against the markers with the other shapes and the head motion held as solved (their
        fit removed from e_t), with the poses as soft constraints and second differences on the change:

            sum_t ||W (A_p w'_t - (e_t - A_o w_o,t - R nu_t))||^2 + mu^2 ||D2 (w' - w_p)||^2
                + kappa sum_posed (w' - p)^2 + eps ||w' - w_p||^2,   lo <= w' <= hi

        so the posed frame reaches its pose (kappa = 1e4 g, g the posed shapes' mean data curvature), the
        frames around it move toward it smoothly and the change fades over ``spread`` frames (mu^2 =
        g (spread / 3)^4: the change's decay length against the markers' pull), the motion underneath is
        kept and the shapes the animator did not touch stay as they were (the markers would have them
        cancel the edit). No L1 prior: the change is measured from the solve, which had it."""
        from .temporal import temporal_solve

        out = np.array(w, dtype=np.float64)
        T = len(out)
        for s, r, c in zip(self.solvers, self.rows, self.cols):
            P = targets[:, c]
            cols = np.flatnonzero(np.isfinite(P).any(axis=0))
            if not len(cols):
                continue
            A, rw = s._A, s._rw
            Ap = A[:, cols]
            g = float(((Ap * rw[:, None]) ** 2).sum(axis=0).mean()) or 1.0
            reach = int(math.ceil(3 * spread)) + 2
            frames = np.zeros(T, bool)
            for f in np.flatnonzero(np.isfinite(P).any(axis=1)):
                frames[max(0, f - reach): f + reach + 1] = True
            edges = np.flatnonzero(np.diff(np.r_[0, frames.astype(np.int8), 0]))
            for a, b in zip(edges[::2], edges[1::2]):  # each stretch of edited frames on its own
                wc = np.clip(out[a:b][:, c], s.lo, s.hi)
                anchor = wc[:, cols]
                rest = E[a:b][:, r] - np.delete(wc, cols, axis=1) @ np.delete(A, cols, axis=1).T
                if rfit is not None:
                    rest = rest - rfit[a:b][:, r]
                pp = P[a:b][:, cols]
                res = temporal_solve(Ap, rest, row_weights=rw, lo=s.lo[cols], hi=s.hi[cols], rest=s.rest[cols],
                                     second=math.sqrt(g) * (max(spread, 0.5) / 3) ** 2, x0=anchor,
                                     targets=np.where(np.isfinite(pp), pp, anchor),
                                     target_weight=np.where(np.isfinite(pp), 1e4 * g, 1e-3 * g), anchor=anchor)
                wc[:, cols] = res.weights
                out[a:b, c] = wc
        return out

    def held(self, E: np.ndarray) -> np.ndarray:
        """(T, N_solve) bool: expressions the present rows of each frame see less than ``VISIBLE`` of."""
        present = np.isfinite(E).astype(np.float64)
        return (present @ self.support) < VISIBLE


# ------------------------------------------------------------------------------------------------
# the pipeline
# ------------------------------------------------------------------------------------------------

class FramePipeline:
    """Everything one frame passes through, prepared once for a bank and a marker map (or a character).

    Parameters
    ----------
    bank : Bank
        The bank the solver sees (a character's ``solve_bank()``).
    binding : Binding
        The real markers, K, in solve order.
    dims : 2 or 3
    units : str
        The model's (the map's) units: takes and live frames are converted into them.
    linear : ndarray of shape (D, D), optional
        Registration: take axes -> model axes, applied to displacements.
    registration : Registration, optional
        The map's registration; with a registered neutral, each take's (and stream's) own head frame is
        aligned onto it (``Registration.take_linear``) instead of using ``linear`` as it is.
    stable : sequence of str
        Rigid head markers (take names) for stabilisation; empty: none.
    virtual : VirtualMarkers, optional
    regions : SubBanks, optional
        Regions solved on their own (the rig's face bank is then the blended bank).
    rig : Rig, optional
        Eyelids, accessories, rigid items (characters).
    options : SolveOptions
        The defaults of every run (a character's file; per-take overrides go to ``take``).
    name : str
    """

    def __init__(self, bank: Bank, binding: Binding, *, dims: int = 3, units: str = "cm",
                 linear: np.ndarray | None = None, registration=None, stable: Sequence[str] = (), virtual=None,
                 regions=None, rig=None, options: SolveOptions | None = None, name: str = "character",
                 response=None) -> None:
        if dims not in (2, 3):
            raise FacebankError(f"pipeline: dims must be 2 or 3, got {dims}")
        if binding.n_markers == 0:
            raise FacebankError(f"{binding.source}: the map binds no marker")
        self.bank = bank
        self.binding = binding
        self.dims = dims
        self.units = units
        if linear is None and registration is not None:
            linear = registration.linear
        self.linear = None if linear is None else np.asarray(linear, dtype=np.float64)[:dims, :dims]
        # calibration's rotation of the performer's displacements onto the character's (3D only)
        self.motion = None if registration is None or dims != 3 else registration.motion
        self.registration = registration
        self.stable = tuple(stable)
        self.virtual = virtual
        self.regions = regions
        self.rig = rig
        self.options = options or SolveOptions()
        self.name = name
        self.response = dict(response or {})  # expression -> (gain, offset) of the solve's output
        self.solve_binding = binding if virtual is None else virtual.extend(binding)
        self._stages: dict = {}
        self._timings: dict = {}
        self._responses: dict = {}
        face = self.face_bank
        self.accessories = [] if rig is None else [(a.name, a.bank) for a in rig.graph.accessories]
        self.out_names = face.names + tuple(f"{a}.{n}" for a, b in self.accessories for n in b.names)
        # the fit of the face at the real markers, for residuals (blended bank with sub-banks)
        fit_bank = regions.bank if regions is not None else bank
        self._fit_bank = fit_bank
        self._fit_A = binding.design(fit_bank, dims)  # (K*D, N_solve)
        self.bound_points = binding.anchor_points(face.neutral)  # (K, 3) model units: where markers are drawn
        self._span_close = _span_closures(bank, binding)

    # ---- construction
    @classmethod
    def from_map(cls, bank: Bank, marker_map: MarkerMap | Binding, *, dims: int = 3,
                 options: SolveOptions | None = None) -> "FramePipeline":
        """A pipeline for a bank and a marker map: its stable markers and registration come along."""
        if isinstance(marker_map, MarkerMap):
            binding = marker_map.bind(bank)
            return cls(bank, binding, dims=dims, units=marker_map.units, registration=marker_map.registration,
                       stable=marker_map.stabilise, options=options, name=bank.source, response=marker_map.response)
        return cls(bank, marker_map, dims=dims, units="cm", options=options, name=bank.source)

    @classmethod
    def from_character(cls, character, *, options: SolveOptions | None = None,
                       dims: int | None = None) -> "FramePipeline":
        """A character's pipeline: virtual markers, sub-banks, the rig and the file's ``[solve]``/``[filter]``.

        ``dims``: 2 solves a 3D character in the image plane (a 2D tracker); None: the file's ``[solve] dims``."""
        mmap = character.marker_map
        return cls(character.solve_bank(), character.binding(), dims=int(character.solve.dims if dims is None else dims),
                   units=mmap.units, registration=mmap.registration, stable=character.stabilise,
                   virtual=character.virtual_markers(), regions=character.sub_banks(), rig=character.rig(),
                   options=options or character.options(), name=character.name, response=mmap.response)

    def with_bounds(self, lo, hi) -> "FramePipeline":
        """The same pipeline with other bounds on the solved expressions (the viewer's sliders)."""
        new = self._copy()
        stage = self._stage(self.options)
        new._stages = {stage._key: stage.with_bounds(lo, hi, self.options)}
        return new

    def with_gains(self, gains) -> "FramePipeline":
        """The same pipeline with other per-marker, per-axis gains (K, 3) on the displacements."""
        g = np.asarray(gains, dtype=np.float64)
        if g.shape != (self.binding.n_markers, 3):
            raise FacebankError(f"gains: expected shape ({self.binding.n_markers}, 3), got {g.shape}")
        new = self._copy()
        new.binding = dataclasses.replace(self.binding, gains=g)
        return new

    def _copy(self) -> "FramePipeline":
        new = object.__new__(FramePipeline)
        new.__dict__.update(self.__dict__)
        new._stages = dict(self._stages)
        return new

    # ---- properties
    @property
    def face_bank(self) -> Bank:
        """The bank whose weights the face output holds (the rig's, else the solve bank)."""
        if self.rig is not None:
            return self.rig.bank
        return self.bank if self.regions is None else self.regions.bank

    @property
    def names(self) -> tuple[str, ...]:
        """The face's expression names (``TakeResult.names``)."""
        return self.face_bank.names

    @property
    def n_virtual(self) -> int:
        return 0 if self.virtual is None else self.virtual.n_virtual

    def _stage(self, options: SolveOptions) -> _SolveStage:
        key = (self.dims, options.method, options.smoothness, options.l1, options.rigid)
        st = self._stages.get(key)
        if st is None:
            st = self._stages[key] = _SolveStage(self.bank, self.solve_binding, self.dims, self.regions, options)
        return st

    def solve_names(self, options: SolveOptions | None = None) -> tuple[str, ...]:
        return self._stage(options or self.options).names

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the solved expressions as the running solve uses them."""
        st = self._stage(self.options)
        return st.lo, st.hi

    # ---- the stages shared by take and stream
    def timing(self, options: SolveOptions | None = None):
        """The per-shape timing of ``options.shape_hz`` resolved on this solve (``facebank.timing.ShapeTiming``),
        or None without a table; prepared once per (table, lowpass_hz)."""
        from .timing import ShapeTiming

        opts = options or self.options
        if not opts.shape_hz:
            return None
        key = (opts.shape_hz, opts.lowpass_hz)
        if key not in self._timings:
            self._timings[key] = ShapeTiming.prepare(opts.shape_hz, self._fit_bank.names, self._fit_A, self.dims,
                                                     opts.lowpass_hz)
        return self._timings[key]

    def _lowpass(self, take: Take, opts: SolveOptions, src: str) -> Take:
        """The offline marker low-pass: ``lowpass_hz`` for all, or per marker with per-shape timing."""
        from .filter import lowpass

        timing = self.timing(opts)
        if timing is None:
            return lowpass(take, opts.lowpass_hz)
        timing.check_rate(take.rate, src)
        return lowpass(take, timing.take_cutoffs(take.names, self.binding.names))

    def linear_for(self, neutral: np.ndarray, stable: Sequence[str] | None = None) -> np.ndarray | None:
        """The take-axes -> model-axes map for a take (or stream) with this neutral (K, D), map units."""
        if self.registration is None or not self.registration.neutral or self.dims != 3:
            return self.linear
        st = self.stable if stable is None else stable
        return self.registration.take_linear(self.binding.names, neutral, st)

    def displacements(self, positions: np.ndarray, neutral: np.ndarray, gains: np.ndarray | None = None,
                      linear: np.ndarray | None = None, span: np.ndarray | None = None) -> np.ndarray:
        """e = gain * (M L (x - x_neutral)) for the real markers: (..., K, D) float64, NaN where missing.

        ``linear`` L (D, D) defaults to the pipeline's (the registration's); M is the registration's
        motion rotation (``Registration.motion``), identity when calibration fitted none. Spanning markers
        are scaled by ``span_factors(neutral, L)`` (``span``: those factors computed already, as a live
        stream keeps them for its neutral)."""
        d = np.asarray(positions, dtype=np.float64) - neutral
        lin = self.linear if linear is None else linear
        if lin is not None:
            d = d @ lin.T
        if self.motion is not None:
            d = d @ self.motion.T
        g = self.binding.gains if gains is None else gains
        d = d * g[:, : self.dims]
        if self._span_close is not None:
            d = d * (self.span_factors(neutral, lin) if span is None else span)[:, None]
        return d

    def _no_relative_with(self, stable, where: str) -> None:
        """Head stabilisation moves positions; a relative marker is a vector (it turns, it does not
        shift), so the two are refused together: a map with relative markers has the head removed before
        (``facebank track``)."""
        if stable and self.binding.relative is not None:
            rel = [n for n, r in zip(self.binding.names, self.binding.relative) if r]
            raise FacebankError(f"{where}: head stabilisation would shift the relative markers {rel[:4]} "
                                "(vectors, not positions); give their take with the head removed and "
                                "stabilise none")

    def span_factors(self, neutral: np.ndarray, linear: np.ndarray | None = None) -> np.ndarray:
        """(K,) the factor on each marker's displacement that gives a spanning marker (an eyelid's opening,
        ``MarkerEntry.span``) the character's opening: the most any one expression closes it over the
        performer's opening at ``neutral`` (its length, model axes), so a performer's opening closed to
        nothing closes the character's as far as its bank can. 1 for the other markers and where the
        neutral lacks the marker."""
        out = np.ones(self.binding.n_markers)
        if self._span_close is None:
            return out
        idx, close = self._span_close
        n = np.asarray(neutral, dtype=np.float64)[idx]
        lin = self.linear if linear is None else linear
        if lin is not None:
            n = n @ lin.T
        length = np.linalg.norm(n, axis=-1)
        ok = np.isfinite(length) & (length > 1e-9) & (close > 0)
        out[idx[ok]] = close[ok] / length[ok]
        return out

    def solve_rows(self, e: np.ndarray) -> np.ndarray:
        """Real displacements (..., K, D) -> the solver's rows (..., (K + J) * D), virtual markers added."""
        if self.virtual is not None:
            e = self.virtual.augment(e)
        return e.reshape(e.shape[:-2] + (-1,))

    def _rig(self, w: np.ndarray, e: np.ndarray):
        if self.rig is None:
            return None, w
        e3 = e if e.shape[-1] == 3 else np.concatenate([e, np.zeros(e.shape[:-1] + (1,))], axis=-1)
        out = self.rig.evaluate(w, e3)
        return out, out.face

    def _residual(self, w: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RMS residual over present real markers and the share present: w (T, N_solve), e (T, K, D)."""
        fit = (w @ self._fit_A.T).reshape(e.shape)
        ok = np.isfinite(e).all(axis=-1)
        r2 = np.where(ok, ((fit - np.where(ok[..., None], e, 0.0)) ** 2).sum(axis=-1), 0.0)
        n = ok.sum(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rms = np.where(n > 0, np.sqrt(r2.sum(axis=-1) / np.maximum(n, 1)), np.nan)
        return rms, n / ok.shape[-1]

    # ---- offline
    def prepare(self, take: Take, options: SolveOptions | None = None) -> Prepared:
        """The front half of ``take``: units, coverage, stabilisation, low-pass, neutral, registration and the
        real markers' displacements, everything the solve is given (calibration fits on this too)."""
        from .stabilise import stabilise as _stabilise

        opts = options or self.options
        src = take.source
        if take.units != "px":
            take = take.to_units(self.units)
        if take.dims < self.dims:
            raise FacebankError(f"{src}: the take has {take.dims}D markers, the solve needs {self.dims}D")
        names = self.binding.names
        present = [n for n in names if n in take.names]
        missing = tuple(n for n in names if n not in take.names)
        self._check_coverage(src, take, present, missing, opts)
        stable = self.stable if opts.stabilise is None else opts.stabilise
        ref = 0 if opts.neutral is None or isinstance(opts.neutral, Take) else int(opts.neutral)
        if not -take.n_frames <= ref < take.n_frames:
            raise FacebankError(f"{src}: neutral frame {ref} is outside 0..{take.n_frames - 1}")
        head = None
        raw_take = take.select(present)
        self._no_relative_with(stable, src)
        if stable:
            if self.dims == 2 or take.dims == 2:
                raise FacebankError(f"{src}: head stabilisation needs 3D markers; turn it off for a 2D solve")
            absent = [n for n in stable if n not in take.names]
            if absent:
                raise FacebankError(f"{src}: stable markers {absent} are not in the take")
            take, head = _stabilise(take, list(stable), reference=ref)
        if opts.lowpass_hz:
            take = self._lowpass(take, opts, src)
        solved = _aligned(take, names, self.dims)
        neutral = self._neutral(solved, opts, src, stable)
        linear = self.linear_for(neutral, stable)
        e = self.displacements(solved.positions, neutral, linear=linear)
        return Prepared(take=solved, raw_take=raw_take, neutral=neutral, linear=linear, displacements=e,
                        head_pose=head, missing=missing, unused=tuple(n for n in take.names if n not in names))

    def take(self, take: Take, options: SolveOptions | None = None, *, progress: bool = False,
             poses: Sequence = (), spread: float | None = None) -> TakeResult:
        """Solve a whole take (see the module docstring for the stages); ``options`` default to the pipeline's.

        ``poses`` (``facebank.poses.Pose``: a frame and the weights an animator wants there) edit the
        solved take last: each posed frame reaches its pose and the frames within ``spread`` seconds
        (default ``poses.DEFAULT_SPREAD_S``) move toward it smoothly (``_SolveStage.edit``)."""
        from .filter import add_noise, smooth_weights

        opts = options or self.options
        src = take.source
        prep = self.prepare(take, opts)
        solved, e, neutral, linear = prep.take, prep.displacements, prep.neutral, prep.linear
        take = solved
        E = self.solve_rows(e)
        stage = self._stage(opts)
        stage.reset()  # a take starts cold from rest: its result never depends on a take solved before it
        res, rfit = stage.take(E, progress=progress)
        w = res.weights
        if opts.temporal is not None:
            w, rfit = stage.temporal(E, opts.temporal[0], opts.temporal[1], w, src)
        w = self._respond(w, stage)
        rigid_motion = None
        if rfit is not None:  # the head motion the rigid columns took: not the face's
            rigid_motion = rfit[:, : e.shape[1] * e.shape[2]].reshape(e.shape)
        held = stage.held(E)
        if opts.hold == "last":
            w = _hold_last(w, np.asarray(res.status) == 2)
        timing = self.timing(opts)
        if timing is not None:
            w = timing.smooth_take(w, take.rate, stage.lo, stage.hi)
        if opts.weight_filter is not None:
            f = opts.weight_filter
            if f.kind == "savgol" and len(w) < f.window:
                raise FacebankError(f"{src}: {len(w)} frames, fewer than the savgol window of {f.window}")
            w = smooth_weights(w, kernel=f.kind, sigma_frames=f.sigma, window=f.window, polyorder=f.order,
                               lo=stage.lo, hi=stage.hi)
        if opts.noise is not None:
            nz = opts.noise
            unknown = [s for s in nz.shapes if s not in stage.names]
            if unknown:
                raise FacebankError(f"noise: unknown expression {unknown[0]!r}")
            cols = [stage.names.index(s) for s in nz.shapes] or None
            w = add_noise(w, shapes=cols, amplitude=nz.std, cutoff=nz.cutoff_hz, rate=take.rate, seed=nz.seed,
                          lo=stage.lo, hi=stage.hi)
        if len(poses):
            from .poses import DEFAULT_SPREAD_S, pose_targets

            spread_s = DEFAULT_SPREAD_S if spread is None else float(spread)
            if not (math.isfinite(spread_s) and spread_s >= 0):
                raise FacebankError(f"{src}: the poses' spread must be a number of seconds >= 0, got {spread}")
            targets = pose_targets(poses, stage.names, len(w), lo=stage.lo, hi=stage.hi, where=f"{src}: poses")
            w = stage.edit(E, w, rfit, targets, spread_s * take.rate)
        rig_out, face = self._rig(w, e)
        rms, seen = self._residual(w, e if rigid_motion is None else e - rigid_motion)
        conf = Confidence(seen=seen, residual=rms, held=held, names=stage.names)
        return TakeResult(names=self.names, times=solved.times, weights=face, solve=res, solve_names=stage.names,
                          binding=self.binding, take=solved, displacements=e, head_pose=prep.head_pose,
                          missing=prep.missing, unused=prep.unused, raw_take=prep.raw_take, linear=linear,
                          rig=rig_out, confidence=conf,
                          neutral=neutral, options=opts, rigid_motion=rigid_motion, fit_bank=self.face_bank)

    def _respond(self, w: np.ndarray, stage: "_SolveStage") -> np.ndarray:
        """The calibrated response of the solve's output (``MarkerMap.response``): w_i -> gain_i w_i +
        offset_i within the bounds, for the expressions it names; w (..., N_solve)."""
        if not self.response:
            return w
        key = stage.names
        if key not in self._responses:
            unknown = [n for n in self.response if n not in stage.names]
            if unknown:
                raise FacebankError(f"{self.binding.source}: calibration.response.{unknown[0]}: not an expression "
                                    f"of the solve{did_you_mean(unknown[0], stage.names)}")
            cols = np.array([stage.names.index(n) for n in self.response], dtype=np.int64)
            g = np.array([v[0] for v in self.response.values()])
            o = np.array([v[1] for v in self.response.values()])
            self._responses[key] = (cols, g, o)
        cols, g, o = self._responses[key]
        out = np.array(w, dtype=np.float64)
        out[..., cols] = np.clip(g * out[..., cols] + o, stage.lo[cols], stage.hi[cols])
        return out

    def _check_coverage(self, src: str, take: Take, present: list, missing: tuple, opts: SolveOptions) -> None:
        k = self.binding.n_markers
        if not present:
            raise CoverageError(f"{src}: none of the map's markers are in the take (the map has {k}: "
                                f"{', '.join(self.binding.names[:5])}...; take has {', '.join(take.names[:5])}...)")
        if not missing:
            return
        stage = self._stage(opts)
        need = len(stage.names) - len(stage.unidentifiable)
        few = len(present) < opts.min_coverage * k
        under = len(present) * self.dims < need and self.virtual is None
        listed = ", ".join(missing[:12]) + (f" and {len(missing) - 12} more" if len(missing) > 12 else "")
        why = (f"carries {len(present)} of the map's {k} markers" if few else
               f"carries {len(present)} markers ({len(present) * self.dims} rows) for {need} identifiable expressions")
        if (few or under) and not opts.allow_partial:
            raise CoverageError(f"{src}: the take {why}; missing: {listed} "
                                "(check the map matches the take, or go on anyway with --allow-partial)")
        warnings.warn(f"{src}: {len(missing)} map markers are not in the take and are left out: {listed}",
                      UserWarning, stacklevel=3)

    def _neutral(self, solved: Take, opts: SolveOptions, src: str, stable: Sequence[str] | None = None) -> np.ndarray:
        if isinstance(opts.neutral, Take):
            return self._neutral_take(opts.neutral, solved, opts, stable)
        frame = 0 if opts.neutral is None else int(opts.neutral)
        if opts.neutral_method == "density":
            from .neutral import estimate_neutral

            start = self._registered_rest(solved, stable) if opts.neutral is None else None
            n = estimate_neutral(solved, method="density", frame=frame, bandwidth=opts.neutral_bandwidth,
                                 bandwidth_units="px" if solved.units == "px" else "mm", start=start,
                                 search=opts.neutral is None)  # a frame the user named is trusted
            return self._open_spans(solved, n)
        return neutral_pose(solved, frame, allow_missing=True)

    def _open_spans(self, solved: Take, neutral: np.ndarray) -> np.ndarray:
        """The density neutral with each spanning marker (an eyelid's opening) at its open rest: its
        direction kept, its length the ``SPAN_OPEN`` quantile of its length over the take. An eye's rest is
        open; the density peak is the opening the take holds longest, which a take with long squints,
        frowns or looks down (a third of a clip, on the shared ones) pulls half shut, and every open
        frame then reads as a wide eye."""
        if self._span_close is None:
            return neutral
        out = np.array(neutral, dtype=np.float64)
        for k in self._span_close[0]:
            length = np.linalg.norm(solved.positions[:, k].astype(np.float64), axis=-1)
            length = length[np.isfinite(length)]
            n = np.linalg.norm(out[k])
            if len(length) and np.isfinite(n) and n > 0:
                out[k] *= float(np.quantile(length, SPAN_OPEN)) / n
        return out

    def _registered_rest(self, solved: Take, stable: Sequence[str] | None) -> np.ndarray | None:
        """The performer's rest face from the registration (``[registration] neutral``, carried back by
        the similarity into the registration take's own coordinates), moved rigidly onto this take's head
        frame on its stable markers (their median: stabilised, they barely move): (K, 3) in the take's
        units, NaN for markers the registration lacks; None without a registered neutral, 3D markers or
        3 stable markers seen in both."""
        reg = self.registration
        if reg is None or not reg.neutral or reg.rotation is None or self.dims != 3 or solved.units == "px":
            return None
        from .neutral import carry_neutral

        names = list(solved.names)
        Y = np.array([reg.neutral.get(n, (np.nan,) * 3) for n in names], dtype=np.float64)
        t = np.zeros(3) if reg.translation is None else np.asarray(reg.translation, dtype=np.float64)
        X = (Y - t) @ np.asarray(reg.rotation, dtype=np.float64) / reg.scale  # map units, the registration take's frame
        seen = np.isfinite(solved.positions).all(axis=2).any(axis=0)
        st = [m for m in (self.stable if stable is None else stable) or ()
              if m in names and np.isfinite(X[names.index(m)]).all() and seen[names.index(m)]]
        if len(st) < 3:
            return None
        return carry_neutral(X, names, solved, st)

    def _neutral_take(self, neutral: Take, solved: Take, opts: SolveOptions,
                      stable: Sequence[str] | None) -> np.ndarray:
        """The neutral from a separate take of the performer's neutral face, in the solved take's frame.

        The neutral take goes through the same front half as the solved take (units, stabilisation on the
        stable markers in its own frame 0's head coordinates, the low-pass), then gives its frame 0 (the
        "frame" method) or each marker's density peak from frame 0 ("density"). With head stabilisation
        each take sits in its own frame 0's head coordinates, so the neutral is carried onto the solved
        take's by the rigid motion of its stable markers (``neutral.carry_neutral``); without it the two
        takes are taken to share one head frame (a live session's rest take, a head-mounted camera)."""
        from .neutral import carry_neutral, estimate_neutral
        from .stabilise import stabilise as _stabilise

        ref = neutral if neutral.units == "px" else neutral.to_units(self.units)
        seen = [n for j, n in enumerate(solved.names) if np.isfinite(solved.positions[:, j]).any()]
        absent = [n for n in seen if n not in ref.names]
        if absent:
            raise FacebankError(f"{neutral.source}: the neutral take lacks markers {absent[:8]}")
        three_d = self.dims == 3 and ref.dims == 3 and ref.units != "px"
        if three_d and stable:
            missing = [n for n in stable if n not in ref.names]
            if missing:
                raise FacebankError(f"{neutral.source}: the neutral take lacks the stable markers {missing}")
            ref, _ = _stabilise(ref, list(stable), reference=0)
        if opts.lowpass_hz and ref.n_frames > 1:
            ref = self._lowpass(ref, opts, neutral.source)
        ref = _aligned(ref, solved.names, self.dims)
        if opts.neutral_method == "density":
            n = estimate_neutral(ref, method="density", frame=0, bandwidth=opts.neutral_bandwidth,
                                 bandwidth_units="px" if ref.units == "px" else "mm")
        else:
            n = neutral_pose(ref, 0, allow_missing=True)
        seen_both = [m for j, m in enumerate(solved.names) if np.isfinite(n[j]).all() and m in seen]
        carry = [m for m in (stable or ()) if m in seen_both]
        if three_d and len(carry) >= 3:
            return carry_neutral(n, solved.names, solved, carry)
        return n  # no head stabilisation: the takes are taken to share one head frame already

    # ---- live
    def stream(self, *, neutral: np.ndarray | None = None, neutral_frames: int = NEUTRAL_FRAMES,
               options: SolveOptions | None = None) -> "FrameStream":
        """A causal, frame-by-frame session on this pipeline (see ``FrameStream``)."""
        return FrameStream(self, neutral=neutral, neutral_frames=neutral_frames, options=options)


def _span_closures(bank: Bank, binding: Binding):
    """(indices, closures) of the binding's spanning markers: for each, the most any one expression of
    ``bank`` shortens its neutral vector along itself (model units); None when it has none."""
    if binding.spans is None:
        return None
    idx = np.nonzero(binding.spans)[0]
    b = binding.points(bank.neutral)[idx]                      # (S, 3) the character's openings
    unit = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    along = np.einsum("nsd,sd->ns", binding.points(bank.deltas)[:, idx], unit)  # (N, S)
    return idx, np.maximum(-along.min(axis=0), 0.0) if len(along) else np.zeros(len(idx))


def _aligned(take: Take, names: Sequence[str], dims: int) -> Take:
    """The take's markers in ``names`` order (NaN columns for absent ones), first ``dims`` axes."""
    pos = np.full((take.n_frames, len(names), dims), np.nan, dtype=np.float32)
    idx = {n: i for i, n in enumerate(take.names)}
    for j, n in enumerate(names):
        if n in idx:
            pos[:, j] = take.positions[:, idx[n], :dims]
    return Take(names=tuple(names), positions=pos, rate=take.rate, units=take.units, times=take.times,
                source=take.source)


def _mean_rotation(rotations: Sequence[np.ndarray]) -> np.ndarray:
    """The chordal mean of rotations: the rotation nearest their sum (SVD projection)."""
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _hold_last(w: np.ndarray, empty: np.ndarray) -> np.ndarray:
    """Frames without data (``empty``) take the last solved frame's weights (leading ones keep theirs)."""
    if not empty.any():
        return w
    idx = np.where(~empty, np.arange(len(w)), -1)
    idx = np.maximum.accumulate(idx)
    idx = np.where(idx >= 0, idx, np.arange(len(w)))
    return w[idx]


def neutral_pose(take: Take, neutral: int | Take = 0, *, allow_missing: bool = False) -> np.ndarray:
    """Neutral marker positions (K, D), float64: a frame of ``take``, or the first frame of another take.

    A marker missing in the chosen frame takes its nearest valid sample in time; one never seen is an
    error, or NaN with ``allow_missing`` (a marker absent from the whole take).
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
            if allow_missing:
                out[k] = np.nan
                continue
            raise FacebankError(f"{take.source}: marker {take.names[k]} has no valid sample in any frame")
        out[k] = pos[valid[np.argmin(np.abs(valid - frame))], k]
    return out


# ------------------------------------------------------------------------------------------------
# the live stream
# ------------------------------------------------------------------------------------------------

class FrameStream:
    """One causal session on a pipeline: ``step(positions, t)`` per frame.

    The neutral face is the per-marker median of the first ``neutral_frames`` complete frames (or of the
    frames after ``request_neutral()``), so no single packet can become the neutral; a tracker that
    never sees some markers gets a neutral from frames with at least half of them after
    ``NEUTRAL_WAIT`` incomplete ones, and those markers take their first sample later. With
    ``options.neutral_method = "density"`` that median is where the offline estimate starts: it is
    re-estimated as each marker's density peak over the frames seen so far at ``DENSITY_REFINE`` frames
    after the capture (every second for 8 s, then every 4 s to 32 s at 30 Hz; over at most the last
    ``DENSITY_FRAMES``), so first frames
    that were not the rest face stop mattering within seconds. The causal
    filter (``options.causal``) predicts missing markers for ``options.max_gap`` frames, then leaves them
    out. ``options.lowpass_hz`` is the offline filter and does not apply to a stream. Per-shape timing
    (``options.shape_hz``) runs the causal filter per marker at c_k / lowpass_hz times its speed and the
    weights of the shapes it smooths through a first-order causal low-pass at their cutoffs; with
    ``causal = "none"`` a stream filters nothing, so neither applies.

    Parameters
    ----------
    pipeline : FramePipeline
    neutral : ndarray of shape (K, D), optional
        A given neutral (map units); default: captured from the stream.
    neutral_frames : int
    options : SolveOptions, optional (default the pipeline's)
    """

    def __init__(self, pipeline: FramePipeline, *, neutral: np.ndarray | None = None,
                 neutral_frames: int = NEUTRAL_FRAMES, options: SolveOptions | None = None) -> None:
        from .filter import make_causal

        self.pipeline = pipeline
        self.options = options or pipeline.options
        if self.options.temporal is not None or self.options.weight_filter is not None or self.options.noise is not None:
            raise FacebankError("live: temporal solves, weight post-filters and noise need the whole take; "
                                "use a causal filter (options.causal) for a live stream")
        if int(neutral_frames) < 1:
            raise FacebankError(f"live: neutral_frames must be >= 1, got {neutral_frames}")
        k, d = pipeline.binding.n_markers, pipeline.dims
        self.shape = (k, d)
        self.stage = pipeline._stage(self.options)
        self.gains = pipeline.binding.gains[:, :d].copy()
        self.timing = pipeline.timing(self.options)
        self.filter = make_causal(self.options.causal, (k, d), max_gap=self.options.max_gap,
                                  speed=None if self.timing is None else self.timing.marker_speed,
                                  **dict(self.options.causal_params))
        # the slow shapes' causal weight smoothing (per-shape timing), with the marker filter only
        self.weight_smoother = None if self.timing is None or self.filter is None else self.timing.weight_filter()
        self._smooth_cols = None if self.weight_smoother is None else np.nonzero(self.timing.smooth)[0]
        self.neutral_frames = int(neutral_frames)
        stable = pipeline.stable if self.options.stabilise is None else self.options.stabilise
        pipeline._no_relative_with(stable, "live")
        self._stable_names = tuple(stable)
        self.linear = pipeline.linear
        self._stable = np.array([pipeline.binding.names.index(m) for m in stable
                                 if m in pipeline.binding.names], dtype=np.int64)
        if len(stable) and len(self._stable) != len(stable):
            absent = [m for m in stable if m not in pipeline.binding.names]
            raise FacebankError(f"live: stable markers {absent} are not in the map")
        if d == 2:
            self._stable = np.zeros(0, np.int64)  # rigid stabilisation needs 3D markers
        self.neutral: np.ndarray | None = None
        self._neutral_missing = np.zeros(k, bool)
        self._any_neutral_missing = False
        self._gather: list[np.ndarray] = []
        self._head_gather: list[np.ndarray] = []
        self._head_ref: np.ndarray | None = None  # the given head rotation at the neutral
        self._tries = 0
        self.want_neutral = neutral is None
        # a "density" neutral live: the captured median is re-estimated as each marker's density peak over
        # the frames seen so far at ``DENSITY_REFINE`` frames after the capture (from the frames kept in
        # a ring, at most ``DENSITY_FRAMES`` of them)
        self._refine = self.options.neutral_method == "density" and neutral is None
        self._hist = np.full((DENSITY_FRAMES, k, d), np.nan, dtype=np.float32) if self._refine else None
        self._n_since = 0
        self._span: np.ndarray | None = None  # the spanning markers' factors for the current neutral
        if neutral is not None:
            n = np.asarray(neutral, dtype=np.float64)
            if n.shape != (k, d):
                raise FacebankError(f"live: neutral must have shape ({k}, {d}), got {n.shape}")
            self._set_neutral(n)
        self._head: np.ndarray | None = None
        self._last = self.stage.rest.copy()
        self.neutral_changed = False

    # ---- control
    def request_neutral(self) -> None:
        """Take the neutral again from the next complete frames."""
        self.want_neutral = True
        self._gather = []
        self._head_gather = []
        self._tries = 0

    def set_bounds(self, lo, hi) -> None:
        """New bounds on the solved expressions for the running solve."""
        self.stage = self.stage.with_bounds(lo, hi, self.options)

    def set_gains(self, gains) -> None:
        """New per-marker gains (K, >= D) for the running solve."""
        g = np.asarray(gains, dtype=np.float64)
        if g.ndim != 2 or g.shape[0] != self.shape[0] or g.shape[1] < self.shape[1]:
            raise FacebankError(f"live: gains for {g.shape[0] if g.ndim else 0} markers, the map has {self.shape[0]}")
        self.gains[:] = g[:, : self.shape[1]]

    def reset(self) -> None:
        """Forget the solve's warm start and previous weights (the next frame starts from rest) and the
        filter's state; the neutral is kept."""
        self.stage.reset()
        self.reset_filter()
        self._last = self.stage.rest.copy()

    def reset_filter(self) -> None:
        """Forget the filter's state (the sender restarted its clock)."""
        if self.filter is not None:
            self.filter.reset()
        if self.weight_smoother is not None:
            self.weight_smoother.reset()

    def _set_neutral(self, n: np.ndarray) -> None:
        self.neutral = n.copy()
        self.linear = self.pipeline.linear_for(self.neutral, self._stable_names)
        self._span = self.pipeline.span_factors(self.neutral, self.linear)
        self._neutral_missing = ~np.isfinite(n).all(axis=1)
        self._any_neutral_missing = bool(self._neutral_missing.any())
        self.want_neutral = False
        self.neutral_changed = True
        self.reset_filter()
        self.stage.reset()
        self._head = None
        self._head_ref = None

    def _capture(self, x: np.ndarray, seen: np.ndarray) -> bool:
        """Gather frames for the neutral; True once it is set."""
        k = len(seen)
        complete = seen.all()
        if not complete and not (self._tries >= NEUTRAL_WAIT and seen.sum() >= max(3, k // 2)):
            self._tries += 1  # NEUTRAL_WAIT incomplete frames are waited for, then half a face will do
            return False
        self._gather.append(np.where(seen[:, None], x, np.nan))
        if len(self._gather) < self.neutral_frames:
            return False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN markers stay NaN
            self._set_neutral(np.nanmedian(np.stack(self._gather), axis=0))
        self._gather = []
        self._tries = 0
        self._n_since = 0
        return True

    def _refine_neutral(self, xf: np.ndarray) -> None:
        """Keep the frame for the density neutral; at ``DENSITY_REFINE`` frames after the capture, the
        neutral becomes each marker's density peak over the frames kept (started from the current one),
        the offline estimate on the take so far: a stream whose first frames were not the rest face
        (a word, a smile) finds its rest within seconds."""
        n = self._n_since
        self._hist[n % DENSITY_FRAMES] = xf
        self._n_since = n + 1
        if self._n_since not in DENSITY_REFINE:
            return
        from .neutral import densest_samples, estimate_neutral

        kept = self._hist[: min(self._n_since, DENSITY_FRAMES)]
        p = self.pipeline
        take = Take(names=p.binding.names, positions=kept, rate=30.0, units=p.units)
        h = self.options.neutral_bandwidth * (1.0 if p.units == "px" else unit_scale("mm", p.units))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            n_new = estimate_neutral(take, method="density", bandwidth=self.options.neutral_bandwidth,
                                     bandwidth_units="px" if p.units == "px" else "mm",
                                     start=densest_samples(kept, h, fallback=self.neutral))
        n_new = p._open_spans(take, n_new)
        keep = np.isfinite(n_new).all(axis=1)
        n_new[~keep] = self.neutral[~keep]
        self.neutral = n_new
        self.linear = p.linear_for(self.neutral, self._stable_names)
        self._span = p.span_factors(self.neutral, self.linear)
        self.neutral_changed = True

    # ---- the frame
    def step(self, positions: np.ndarray, t: float, head: np.ndarray | None = None) -> FrameResult | None:
        """One frame: positions (K, D) in map units (NaN = missing) at time ``t`` (s, increasing).

        ``head``: the rotation (3, 3) the sender already removed from the markers (``facebank track``): the
        frame's head pose is then its rotation since the neutral, ``R_t R_n^T`` (R_n the rotations' chordal
        mean over the neutral's frames, or the first one given after a neutral set from outside), composed
        with what the stream's own stabilisation still finds. Returns None while the neutral is taken.
        """
        x = np.asarray(positions, dtype=np.float64)
        if x.shape != self.shape:
            raise FacebankError(f"live: a frame must have shape {self.shape}, got {x.shape}")
        given = None if head is None else np.asarray(head, dtype=np.float64)
        if given is not None and given.shape != (3, 3):
            raise FacebankError(f"live: a head rotation must have shape (3, 3), got {given.shape}")
        self.neutral_changed = False
        if self.want_neutral:
            if given is not None:
                self._head_gather.append(given)
            if not self._capture(x, np.isfinite(x).all(axis=1)):
                return None
            if self._head_gather:
                self._head_ref = _mean_rotation(self._head_gather)
                self._head_gather = []
        if self._any_neutral_missing:  # markers never seen at capture: their first sample is theirs
            fill = self._neutral_missing & np.isfinite(x).all(axis=1)
            if fill.any():
                self.neutral[fill] = x[fill]
                self._neutral_missing &= ~fill
                self._any_neutral_missing = bool(self._neutral_missing.any())
                self._span = self.pipeline.span_factors(self.neutral, self.linear)
                self.neutral_changed = True
        xf = self.filter.step(x, t) if self.filter is not None else x
        head = None
        if len(self._stable):
            head, xf = self._stabilise(xf)
        if given is not None:  # the sender's removed rotation since the neutral, then what stabilisation found
            if self._head_ref is None:
                self._head_ref = given
            g = np.eye(4)
            g[:3, :3] = given @ self._head_ref.T
            head = g if head is None else g @ head
        if self._refine:
            self._refine_neutral(xf)
        p = self.pipeline
        e = p.displacements(xf, self.neutral, self.gains, self.linear, self._span)
        w, status, rfit = self.stage.frame(p.solve_rows(e))
        w = p._respond(w, self.stage)
        if status == 2 and self.options.hold == "last":
            w = self._last.copy()
        self._last = w
        if self.weight_smoother is not None:
            c = self._smooth_cols
            w = w.copy()
            w[c] = self.weight_smoother.step(w[c, None], t)[:, 0]
        rig_out, face = p._rig(w, e)
        if rig_out is not None and p.accessories:
            outputs = np.concatenate([face] + [rig_out.accessories[a] for a, _ in p.accessories])
        else:
            outputs = face
        # confidence from what was measured: a marker the filter bridged is a prediction, not seen (as
        # offline, where it is missing); the residual of the measured markers, lean: this runs every frame
        d = (p._fit_A @ w).reshape(e.shape) - e
        if rfit is not None:
            d += rfit[: e.size].reshape(e.shape)
        r2 = (d * d).sum(axis=1)
        ok = ~np.isnan(r2) & ~np.isnan(x).any(axis=1)
        n_ok = int(ok.sum())
        rms = float(np.sqrt(r2[ok].sum() / n_ok)) if n_ok else float("nan")
        share = n_ok / len(ok)
        held = ()
        if n_ok < len(ok):
            rows = np.repeat(ok, p.dims)
            if p.virtual is not None:
                rows = np.isfinite(p.solve_rows(np.where(ok[:, None], e, np.nan)))
            h = (rows.astype(np.float64) @ self.stage.support[: len(rows)]) < VISIBLE
            held = tuple(n for n, f in zip(self.stage.names, h) if f)
        # a frozen dataclass's __init__ costs microseconds through object.__setattr__: this is the hot path
        fr = object.__new__(FrameResult)
        fr.__dict__.update(weights=face, outputs=outputs, solve_weights=w, status=int(status), rig=rig_out,
                           head=head, displacements=e, seen=share, residual=rms, held=held)
        return fr

    def _stabilise(self, xf: np.ndarray):
        from .stabilise import fit_pose

        idx = self._stable
        pose = fit_pose(self.neutral[idx], xf[idx])
        if pose is None:
            pose = self._head  # hold the last pose
        else:
            self._head = pose
        if pose is None:
            return None, xf
        R, t = pose[:3, :3], pose[:3, 3]
        return pose, (xf - t) @ R  # the inverse motion: back to the neutral head frame
