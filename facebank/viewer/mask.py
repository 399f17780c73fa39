"""The mask's solve: what a drag of one control point means, solved through the one frame pipeline.

The mask's control points are the map's markers at their bound points P0. Two kinds of mask frame go
through ``facebank.pipeline.FramePipeline``:

* a *drag* (``MaskSolver.drag_start``, then ``MaskDrag.solve`` per pointer move): one point moved by the pointer, the others held softly where they are.
  It is a frame whose neutral is the face when the drag began (P0 + A w0; P0 itself from the rest pose),
  solved for the change dw = w - w0 in the view plane (the pointer moves in the plane facing the camera,
  so depth is the face's to choose)::

      minimize  sum_k h_k^2 |P_view (A_k dw - (m_k - c_k))|^2 + mu^2 ||dw||^2 + beta ||dw||_1
      subject to  lo - w0 <= dw <= hi - w0,  dw_j = 0 for shapes that hardly move the dragged point

  with m_k the targets (the pointer for the dragged point, c_k for the others), c_k = P0_k + A_k w0 the
  points when the drag began, h_dragged = 1 and the others held with 1/strength, looser near the dragged point (they may go with
  it: the jaw line with the chin) and firmer far away. mu (the pipeline's smoothness term against the
  rest value 0 of dw) keeps the change small (Lewis and Anjyo's direct-manipulation prior), beta (the
  pipeline's L1 prior) keeps it to few shapes; both scale with the bank's typical motion at the points,
  so the options are unit-free. Shapes that move the dragged point less than ``locality`` times their
  own largest motion at the points are held: a drag changes what is near it, and a point on one side
  leaves the other side's shapes alone (they hardly move it). Of two shapes that move the dragged point in opposite
  directions (cosine < ``OPPOSITE``) only the one along the drag may grow.
* a *mask frame* (``MaskSolver.positions``): every point given (mask keys, interpolated), solved as any
  tracked frame with neutral P0 and the binding's marker weights, with the same L1 prior.

Solves run in float64 (the mask bank stores float32, as every bank); positions are model units.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np

from ..bank import Bank
from ..binding import Binding
from ..errors import FacebankError

__all__ = ["MaskOptions", "MaskSolver", "MaskDrag", "view_basis", "OPPOSITE"]

#: two shapes whose motions at the dragged point (in the view plane) have a cosine below this are opposite
OPPOSITE = -0.7


@dataclass(frozen=True)
class MaskOptions:
    """How a drag of one control point is solved (see the module docstring for the objective).

    Attributes
    ----------
    strength : float > 0
        The dragged point's weight relative to the far held points (1/h_far): high, the point follows the
        pointer closely and the rest of the face gives way; low, the face holds and the point lags.
    l1 : float >= 0
        The sparsity prior beta, in units of s^2, s the bank's median peak motion at the points.
    prior : float >= 0
        The small-change prior mu, in units of s (model units per unit of weight change).
    reach : float > 0
        How far a drag pulls its neighbours along: held points within ~``reach`` times the mask's RMS
        radius of the dragged point are held loosely (down to ``near`` of the far hold).
    near : float in [0, 1]
        The hold of a point at the dragged point, as a share of the far hold.
    locality : float in [0, 1)
        Shapes whose motion at the dragged point is below this share of their largest motion at any
        point are held during the drag (0: every shape may move).
    """

    strength: float = 10.0
    l1: float = 0.03
    prior: float = 0.3
    reach: float = 0.5
    near: float = 0.1
    locality: float = 0.25

    def __post_init__(self) -> None:
        def num(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)

        if not (num(self.strength) and self.strength > 0):
            raise FacebankError(f"mask: strength must be a number > 0, got {self.strength!r}")
        for name in ("l1", "prior"):
            v = getattr(self, name)
            if not (num(v) and v >= 0):
                raise FacebankError(f"mask: {name} must be a number >= 0, got {v!r}")
        if not (num(self.reach) and self.reach > 0):
            raise FacebankError(f"mask: reach must be a number > 0, got {self.reach!r}")
        if not (num(self.near) and 0 <= self.near <= 1):
            raise FacebankError(f"mask: near must be in [0, 1], got {self.near!r}")
        if not (num(self.locality) and 0 <= self.locality < 1):
            raise FacebankError(f"mask: locality must be in [0, 1), got {self.locality!r}")


def view_basis(view) -> np.ndarray:
    """A rotation R (3, 3) whose rows are the view plane's two axes and the direction toward the camera.

    ``view`` (3,) is the camera's viewing direction in model space (the page sends its camera's); None is
    the front view, looking down -z. R @ p gives (u, v, depth) coordinates."""
    d = np.array([0.0, 0.0, -1.0]) if view is None else np.asarray(view, dtype=np.float64).reshape(-1)
    if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) < 1e-9:
        raise FacebankError(f"mask: view must be 3 finite numbers, not all 0, got {list(np.ravel(d))}")
    back = -d / np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0]) if abs(back[1]) < 0.9 else np.array([0.0, 0.0, -1.0])
    x = np.cross(up, back)
    x /= np.linalg.norm(x)
    y = np.cross(back, x)
    return np.stack([x, y, back])


class MaskDrag:
    """One drag, prepared at its start: the pipeline stream whose frames are the pointer's positions.

    Made by ``MaskSolver.drag_start``; ``solve(position)`` per pointer move returns the weights (N,)."""

    def __init__(self, solver: "MaskSolver", index: int, weights: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 view, options: MaskOptions) -> None:
        from ..options import SolveOptions
        from ..pipeline import FramePipeline

        s = solver
        self.index = int(index)
        self.options = options
        self.view = None if view is None else np.asarray(view, dtype=np.float64).copy()
        self.w0 = np.clip(np.asarray(weights, dtype=np.float64), lo, hi)
        self.R = view_basis(view)
        self.anchor = s.fit(self.w0)  # (K, 3) the held points' targets: where they are now
        k = self.index
        # in view coordinates: the first two axes are the plane the pointer moves in
        a_view = np.einsum("ij,kjn->kin", self.R, s.A)  # (K, 3, N)
        motion = np.linalg.norm(a_view[:, :2], axis=1)  # (K, N)
        peak = motion.max(axis=0)
        held = (motion[k] < options.locality * peak) | (peak <= 0)
        dlo, dhi = lo - self.w0, hi - self.w0
        dlo[held] = 0.0
        dhi[held] = 0.0
        # opposite shapes: free ones that move the dragged point in (near) opposite directions. Of a pair
        # only the one along the drag may grow (both growing would cancel at the point and pile up
        # shapes, e.g. jawLeft + jawRight under a chin pulled past jawOpen's bound)
        free = np.nonzero(~held)[0]
        a = a_view[k, :2][:, free]  # (2, F)
        unit = a / np.maximum(np.linalg.norm(a, axis=0), 1e-300)
        cos = unit.T @ unit
        i, j = np.nonzero(np.triu(cos < OPPOSITE, 1))
        self._pairs = np.stack([free[i], free[j]], axis=1)
        self._a2 = a_view[k, :2]  # (2, N) the dragged point's in-plane motion per shape
        self._dlo, self._dhi = dlo, dhi
        self._capped: tuple = ()
        dist = np.linalg.norm(s.p0 - s.p0[k], axis=1)
        ramp = 1.0 - np.exp(-0.5 * (dist / (options.reach * s.radius)) ** 2)
        hold = (options.near + (1.0 - options.near) * ramp) / options.strength
        hold[k] = 1.0
        # the change dw is solved on a bank of the control points in view coordinates, rest 0
        bank = Bank(names=s.names, neutral=self.anchor @ self.R.T, deltas=np.moveaxis(a_view, 2, 0),
                    face_sizes=np.full(len(s.triangles), 3, np.int32), face_vertices=s.triangles.reshape(-1),
                    lo=dlo, hi=dhi, rest=np.zeros(len(s.names)), source=f"{s.source} (mask)")
        binding = dataclasses.replace(s.point_binding, weights=hold)
        opts = SolveOptions(l1=options.l1 * s.scale ** 2, smoothness=options.prior * s.scale)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # shapes the points cannot see are held at 0 change
            self.pipeline = FramePipeline(bank, binding, dims=2, units=s.units, options=opts)
            self.stream = self.pipeline.stream(neutral=(self.anchor @ self.R.T)[:, :2])
        self._frames = 0
        self.status = 0

    def solve(self, position) -> np.ndarray:
        """The face for the dragged point at ``position`` (3,) model units: weights (N,), float64."""
        target = self.anchor.copy()
        target[self.index] = np.asarray(position, dtype=np.float64)
        capped = self._against((self.R @ (target[self.index] - self.anchor[self.index]))[:2])
        if capped != self._capped:
            hi = self._dhi.copy()
            hi[list(capped)] = np.minimum(hi[list(capped)], 0.0)
            self.stream.set_bounds(self._dlo, hi)
            self._capped = capped
        self.stream.reset()  # each pointer position is its own frame: w_prev is the drag's start
        r = self.stream.step((target @ self.R.T)[:, :2], float(self._frames))
        self._frames += 1
        self.status = r.status
        return self.w0 + r.solve_weights

    def _against(self, d: np.ndarray) -> tuple[int, ...]:
        """Shapes of opposite pairs that may not grow for an in-plane drag ``d`` (2,): the one of each pair
        less along the drag, both on a tie (a drag along neither moves neither)."""
        if not len(self._pairs):
            return ()
        proj = d @ self._a2  # (N,)
        i, j = self._pairs[:, 0], self._pairs[:, 1]
        size = np.linalg.norm(self._a2, axis=0)
        tol = 1e-6 * np.linalg.norm(d) * (size[i] + size[j])
        out = set(j[proj[i] > proj[j] + tol]) | set(i[proj[j] > proj[i] + tol])
        tie = np.abs(proj[i] - proj[j]) <= tol
        out |= set(i[tie]) | set(j[tie])
        return tuple(sorted(int(x) for x in out))


def _triangles(points: np.ndarray) -> np.ndarray:
    """The mask as a mesh: a Delaunay triangulation of the points seen from the front, (F, 3) int32
    (points in a line or fewer than 3: one triangle over the first ones, so the mask bank has a face)."""
    p = points[:, :2]
    k = len(p)
    if k >= 3 and np.linalg.matrix_rank(p - p.mean(axis=0)) == 2:
        from scipy.spatial import Delaunay

        try:
            return Delaunay(p).simplices.astype(np.int32)
        except Exception:  # noqa: BLE001 - qhull refuses degenerate sets: fall back to one triangle
            pass
    return np.array([[0, min(1, k - 1), min(2, k - 1)]], dtype=np.int32)


class MaskSolver:
    """The mask of a bank + binding: its control points P0, the deltas there, and its two solves.

    Parameters
    ----------
    bank : Bank
        N expressions; bounds are given per solve (the session's sliders).
    binding : Binding
        The K markers; their bound points are the control points. Gains, motion ratios and
        registration belong to tracked markers, not to the character's own mask: they are not applied.
    units : str
        Model units.
    """

    def __init__(self, bank: Bank, binding: Binding, *, units: str = "cm") -> None:
        binding = binding.as_points()  # a relative marker (an eyelid's opening) is a point of the mask at its vertex
        self.names = bank.names
        self.units = units
        self.source = bank.source
        self.p0 = binding.points(bank.neutral)  # (K, 3)
        self.A = np.ascontiguousarray(np.moveaxis(binding.points(bank.deltas), 0, -1))  # (K, 3, N)
        k = binding.n_markers
        peak = np.linalg.norm(self.A, axis=1).max(axis=0)
        seen = peak[peak > 0]
        #: the bank's typical motion at the points (model units): the unit of the drag's priors
        self.scale = float(np.median(seen)) if len(seen) else 1.0
        r = np.sqrt(((self.p0 - self.p0.mean(axis=0)) ** 2).sum(axis=1).mean())
        self.radius = float(r) if r > 0 else 1.0
        self.binding = dataclasses.replace(binding, gains=np.ones((k, 3)), scales=None)
        self.point_binding = Binding.from_vertices(np.arange(k), names=binding.names, weights=binding.weights)
        self.rest = np.array(bank.rest, dtype=np.float64)
        self.triangles = _triangles(self.p0)
        self._bank = bank
        self._frame_pipes: dict = {}

    @property
    def n_points(self) -> int:
        return len(self.p0)

    def fit(self, weights: np.ndarray) -> np.ndarray:
        """The control points of the face at ``weights`` (N,): P0 + A w, (K, 3) model units."""
        return self.p0 + self.A @ np.asarray(weights, dtype=np.float64)

    def drag_start(self, index: int, weights: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, view=None,
                   options: MaskOptions = MaskOptions()) -> MaskDrag:
        """Prepare a drag of point ``index`` from the pose ``weights`` (N,) within [lo, hi]."""
        return MaskDrag(self, index, weights, np.asarray(lo, float), np.asarray(hi, float), view, options)

    def positions(self, frames: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, l1: float = MaskOptions.l1,
                  times: np.ndarray | None = None) -> np.ndarray:
        """Solve mask frames: positions (T, K, 3) model units (neutral P0) -> weights (T, N), float64.

        Each frame goes through the pipeline's stream (neutral P0, the binding's marker weights, the L1
        prior ``l1`` in units of the bank's typical motion squared), warm-started from the previous."""
        from ..options import SolveOptions
        from ..pipeline import FramePipeline

        x = np.asarray(frames, dtype=np.float64)
        if x.ndim != 3 or x.shape[1:] != (self.n_points, 3):
            raise FacebankError(f"mask: frames must have shape (T, {self.n_points}, 3), got {x.shape}")
        key = (float(l1), tuple(np.asarray(lo, float)), tuple(np.asarray(hi, float)))
        pipe = self._frame_pipes.get(key)
        if pipe is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # unidentifiable shapes are listed in hello instead
                pipe = FramePipeline(self._bank, self.binding, dims=3, units=self.units,
                                     options=SolveOptions(l1=float(l1) * self.scale ** 2))
                pipe = pipe.with_bounds(lo, hi)
            self._frame_pipes = {key: pipe}
        stream = pipe.stream(neutral=self.p0)
        t = np.arange(len(x), dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
        out = np.empty((len(x), len(self.names)))
        for i in range(len(x)):
            out[i] = stream.step(x[i], float(t[i])).solve_weights
        return out
