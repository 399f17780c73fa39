"""The browser viewer's server side: an HTTP server for the page and the character, and a session.

The page (``static/``) loads the character once as a GLB with morph targets and blends on the browser's
GPU; per frame it receives only weights (and the mask's positions) over the WebSocket feed
(``facebank.live.wsfeed.WeightFeed``). ``ViewerSession`` owns what the page edits: the mask (dragging a
control point re-solves the face through the frame pipeline, ``facebank.viewer.mask``), per-expression
bounds and per-marker gains (applied to the running solve at once, saved back to the character on
request), keys of poses or of mask positions that interpolate into a sequence, and a timeline (a
recorded session or an offline take).

Wire conventions: positions are in the bank's model units (``hello.units``); ``hello.scale`` is metres
per model unit, the scale the GLB was written with (glTF is metres). Weights follow ``hello.names``,
the bank's order, which is also the GLB's morph-target order. Solves run in float64; the wire carries
JSON numbers. The HTTP server and the feed bind 127.0.0.1 and refuse foreign Host / Origin headers.
"""

from __future__ import annotations

import dataclasses
import http.server
import json
import mimetypes
import os
import tempfile
import threading
import time
import webbrowser
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Sequence
from urllib.parse import urlsplit

import numpy as np

from ..bank import Bank
from ..binding import Binding, MarkerMap
from ..errors import FacebankError
from ..take import unit_scale
from .mask import MaskOptions, MaskSolver

__all__ = ["MESSAGE_TYPES", "Timeline", "Key", "ViewerSession", "ViewerServer", "start_viewer", "mask_edges",
           "load_timeline", "interpolate_keys", "sample_keys", "STATIC"]

#: the page, its script and the vendored three.js modules
STATIC = Path(__file__).resolve().parent / "static"

Interpolation = Literal["linear", "smooth"]
#: client -> server message types the viewer session answers (see ``ViewerSession.handle``)
MESSAGE_TYPES = frozenset({"mask", "weights", "bounds", "gain", "key", "delete_key", "export", "save", "seek",
                           "state", "drag_strength", "save_pose", "delete_pose"})
KeyKind = Literal["weights", "mask"]


# --------------------------------------------------------------------------------------------- mask

def mask_edges(points: np.ndarray, *, max_ratio: float = 2.5) -> np.ndarray:
    """The mask: control points linked into a mesh, as the edges of a Delaunay triangulation.

    Parameters
    ----------
    points : ndarray of shape (K, 3) or (K, 2)
        Neutral bound points, model units; triangulated as seen from the front (x, y).
    max_ratio : float
        Edges longer than ``max_ratio`` times the median edge are dropped (the long slivers of the
        convex hull that link, say, a temple to the chin).

    Returns
    -------
    edges : ndarray of shape (E, 2), int64
        Index pairs (i < j) into ``points``, sorted.
    """
    p = np.asarray(points, dtype=np.float64)[:, :2]
    k = len(p)
    if k < 2:
        return np.zeros((0, 2), dtype=np.int64)
    uniq, first = np.unique(np.round(p, 9), axis=0, return_index=True)
    if len(uniq) < 3 or np.linalg.matrix_rank(uniq - uniq.mean(axis=0)) < 2:
        order = np.argsort(p[:, 0] + 1e-6 * p[:, 1])  # collinear: a polyline
        e = np.stack([order[:-1], order[1:]], axis=1)
        return np.unique(np.sort(e, axis=1), axis=0)
    from scipy.spatial import Delaunay

    tri = Delaunay(p[first]).simplices
    tri = first[tri]
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    length = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    keep = length <= max_ratio * np.median(length)
    return e[keep].astype(np.int64)


# ----------------------------------------------------------------------------------------- timeline

@dataclass(frozen=True, eq=False)
class Timeline:
    """Weight curves to scrub: a recorded session, an offline take solved on the bank, or keys.

    Attributes
    ----------
    times : ndarray of shape (T,), float64, seconds
    weights : ndarray of shape (T, N), float64
        In the bank's expression order (columns a source lacks are at the bank's rest value).
    markers : ndarray of shape (T, K, 3), float64, or None
        Marker positions in model space (neutral bound point + displacement), model units, NaN where
        missing; present when the timeline was solved from markers.
    source : str
    to_pose : tuple of int
        The frames an animator's pose would teach the solve most (``poses.suggest_frames``), for a solved take.
    before : ndarray of shape (T, N) or None
        The weights before the last pose was saved or deleted (the page draws them dashed).
    """

    times: np.ndarray
    weights: np.ndarray
    markers: np.ndarray | None = None
    source: str = "<memory>"
    to_pose: tuple = ()
    before: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.times)


def _align_weights(bank: Bank, names: Sequence[str], weights: np.ndarray, source: str) -> np.ndarray:
    """Columns named ``names`` -> the bank's order; unknown names are an error, absent ones rest."""
    from ..names import to_arkit

    w = np.asarray(weights, dtype=np.float64)
    out = np.tile(bank.rest, (len(w), 1))
    lookup = {n: i for i, n in enumerate(bank.names)}
    lookup.update({to_arkit(n): i for i, n in enumerate(bank.names) if to_arkit(n)})
    matched = 0
    for j, name in enumerate(names):
        i = lookup.get(name, lookup.get(to_arkit(name) or "", None))
        if i is not None:
            out[:, i] = w[:, j]
            matched += 1
    if matched == 0:
        raise FacebankError(f"{source}: none of its {len(names)} weight columns ({', '.join(list(names)[:4])}...) "
                            f"name an expression of the bank ({', '.join(bank.names[:4])}...)")
    return out


def load_timeline(path: str | os.PathLike, bank: Bank, marker_map: MarkerMap | Binding | None = None, *,
                  kind: Literal["auto", "weights", "take", "session"] = "auto") -> Timeline:
    """A timeline from a weights CSV, a recorded session (.fbrec) or a take solved on ``bank``.

    ``kind="auto"`` reads a ``.csv`` whose header starts ``frame,time`` as weights, ``.fbrec`` as a
    session (its recorded weights when it holds them, else its markers solved), anything else as a take
    of markers (needs ``marker_map``).
    """
    path = Path(path)
    if not path.exists():
        raise FacebankError(f"{path}: no such file")
    if kind == "auto":
        ext = path.suffix.lower()
        if ext == ".fbrec":
            kind = "session"
        elif ext == ".csv" and path.read_text(errors="replace")[:11].startswith("frame,time,"):
            kind = "weights"
        else:
            kind = "take"
    if kind == "weights":
        from ..formats.weights import read_weights_csv

        names, times, weights = read_weights_csv(path)
        return Timeline(times, _align_weights(bank, names, weights, str(path)), None, str(path))
    if kind == "session":
        from ..formats.fbrec import read_recording

        rec = read_recording(path)
        w = getattr(rec, "weights", None)
        names = getattr(rec, "names", None)
        if w is not None and names is not None and len(w):
            times = np.asarray(getattr(rec, "times", None) if getattr(rec, "times", None) is not None
                               else rec.take.times, dtype=np.float64)
            return Timeline(times, _align_weights(bank, names, w, str(path)), None, str(path))
        take = rec.take
    else:
        from ..formats import read_take

        take = read_take(path)
    if marker_map is None:
        raise FacebankError(f"{path}: a marker map is needed to solve a take of markers (--map MAP.toml)")
    return solve_timeline(bank, marker_map, take)


def solve_timeline(bank: Bank, marker_map: MarkerMap | Binding, take, *, gains: np.ndarray | None = None,
                   poses=(), character=None) -> Timeline:
    """Solve ``take`` on ``bank`` (its bounds) through the pipeline into a Timeline, as ``facebank solve``
    does: a character's own pipeline and options (``bank`` its solve bank, ``marker_map`` its map), else
    the marker protocol for the map's units (``options.protocol``); ``gains`` (K, 3) override the map's;
    ``poses`` (``poses.Pose``) edit it as ``facebank solve --poses`` does."""
    import warnings

    from ..options import protocol
    from ..pipeline import FramePipeline

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if character is not None:
            pipe = FramePipeline.from_character(character).with_bounds(bank.lo, bank.hi)
        else:
            units = marker_map.units if isinstance(marker_map, MarkerMap) else "cm"
            pipe = FramePipeline.from_map(bank, marker_map, dims=min(take.dims, 3), options=protocol(units))
        if gains is not None:
            pipe = pipe.with_gains(gains)
        res = pipe.take(take, pipe.options.override(allow_partial=True), poses=poses)
    p0 = pipe.bound_points[:, : res.displacements.shape[2]]
    markers = None
    if res.displacements.shape[2] == 3:
        g = pipe.binding.gains
        markers = p0[None] + res.displacements / np.where(g == 0, 1.0, g)[None]
    from ..poses import suggest_frames

    face = pipe.face_bank
    to_pose = suggest_frames(res.weights, res.confidence.residual, face.lo, face.hi, 8,
                             exclude=[p.frame for p in poses])
    weights = res.weights if tuple(res.names) == tuple(bank.names) else _align_weights(
        bank, _plain_names(res.names), res.weights, take.source)
    return Timeline(np.asarray(res.times, dtype=np.float64), weights, markers, take.source,
                    to_pose=tuple(to_pose))


def _plain_names(names: Sequence[str]) -> list[str]:
    """A character's face names in the viewer bank's terms: a sub-bank's ``<region>.<expression>`` is its
    plain expression (the first region that solves it wins, as accessory drivers read them)."""
    seen: set[str] = set()
    out = []
    for n in names:
        plain = n.split(".", 1)[1] if "." in n else n
        out.append(plain if plain not in seen else n)
        seen.add(plain)
    return out


# ---------------------------------------------------------------------------------------------- keys

@dataclass(frozen=True)
class Key:
    """A stored pose at ``time`` seconds: weights (N,) float64, and for a mask key the mask's positions.

    mask : ndarray of shape (K, 3), float64, or None
        A *mask key* stores the control points (model units): the sequence interpolates the positions
        between two mask keys and re-solves every frame from them (``ViewerSession.key_sequence``);
        ``weights`` is then the pose the key was stored from. None: a weights key.
    """

    time: float
    weights: np.ndarray
    mask: np.ndarray | None = None

    @property
    def kind(self) -> KeyKind:
        return "weights" if self.mask is None else "mask"


def interpolate_keys(keys: Sequence[Key], rate: float = 30.0, *,
                     interpolation: Interpolation = "smooth") -> tuple[np.ndarray, np.ndarray]:
    """Sample keys into a sequence: times (T,) from the first key to the last at ``rate`` Hz, weights (T, N).

    ``"linear"`` blends neighbouring keys linearly; ``"smooth"`` eases in and out of each key
    (smoothstep), so the curve is flat at every key. Weights stay within the keys' range, hence
    within the bounds the keys obeyed. (The keys' weights only; see ``sample_keys`` for the positions
    of mask keys.)
    """
    t, ks, seg, u = sample_keys(keys, rate, interpolation=interpolation)
    kw = np.stack([np.asarray(k.weights, dtype=np.float64) for k in ks])
    return t, kw[seg] * (1.0 - u)[:, None] + kw[seg + 1] * u[:, None]


def sample_keys(keys: Sequence[Key], rate: float = 30.0, *, interpolation: Interpolation = "smooth"):
    """Where each sample of the key sequence falls: (times (T,), keys sorted by time, seg (T,), u (T,)).

    Sample i blends ``keys[seg[i]]`` (share 1 - u[i]) with ``keys[seg[i] + 1]`` (share u[i]); u is eased
    for ``"smooth"``. A single key gives one sample (seg 0, u 0, the key listed twice)."""
    if not keys:
        raise FacebankError("keys: no keys to interpolate; store a pose as a key first")
    if interpolation not in ("linear", "smooth"):
        raise FacebankError(f"keys: unknown interpolation {interpolation!r}, expected linear or smooth")
    if not (np.isfinite(rate) and rate > 0):
        raise FacebankError(f"keys: rate must be > 0, got {rate}")
    ks = sorted(keys, key=lambda k: k.time)
    kt = np.array([k.time for k in ks], dtype=np.float64)
    if len(ks) == 1:
        return kt.copy(), [ks[0], ks[0]], np.zeros(1, np.int64), np.zeros(1)
    n = int(np.floor((kt[-1] - kt[0]) * rate + 1e-9)) + 1
    t = kt[0] + np.arange(n) / rate
    if t[-1] < kt[-1] - 1e-9:
        t = np.append(t, kt[-1])
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    span = kt[seg + 1] - kt[seg]
    u = np.where(span > 0, (t - kt[seg]) / np.where(span > 0, span, 1.0), 1.0)
    u = np.clip(u, 0.0, 1.0)
    if interpolation == "smooth":
        u = u * u * (3.0 - 2.0 * u)
    return t, ks, seg, u


# ------------------------------------------------------------------------------------------- session

class ViewerSession:
    """What the viewer page edits, and the mask solve that answers it (``facebank.viewer.mask``).

    Parameters
    ----------
    bank : Bank
        The character's solve bank: N expressions, V vertices, model units ``units``.
    binding : Binding
        The K markers, which are also the mask's control points (their neutral bound points P0).
    character : object, optional
        A loaded character (``facebank.character``); ``save`` writes bounds and gains back to it.
    character_path : path, optional
        Where ``save`` writes (default: the character's own path; else ``<bank>.viewer.toml``).
    marker_map : MarkerMap, optional
        The map, for re-solving a take of markers when gains or bounds change, and for saving gains.
    timeline : Timeline, optional
    take : Take, optional
        When given, the timeline is solved from it and re-solved on every bound, gain or pose change.
    poses_path : path, optional
        The poses file of the take (``facebank.poses``): read when it exists, written by ``save_pose``
        (default ``facebank-out/view/poses.toml``).
    units : str
        Model units of the bank.
    drag_weight : float
        The drag strength: the dragged control point's weight relative to the far points, which are
        held softly where they are (``MaskOptions.strength``; the page's slider, ``set_drag_strength``).
    mask_options : MaskOptions, optional
        The rest of the drag's solve (L1 prior, small-change prior, reach, locality); its strength is
        ``drag_weight``.
    publish : callable, optional
        Called with every frame message the session produces (``WeightFeed.publish``).

    Callbacks (decorators, like viser's ``@handle.on_update``): ``on_bounds(fn(lo, hi))``,
    ``on_gains(fn(gains))``, ``on_weights(fn(weights))``, ``on_saved(fn(what, paths))`` -- a live
    server applies bound and gain changes to its own running solve through them.
    """

    def __init__(self, bank: Bank, binding: Binding, *, character=None, character_path=None,
                 marker_map: MarkerMap | None = None, timeline: Timeline | None = None, take=None,
                 units: str = "cm", drag_weight: float = 10.0, rate: float = 30.0,
                 mask_options: MaskOptions | None = None,
                 publish: Callable[[dict], None] | None = None, poses_path=None) -> None:
        if binding.n_markers == 0:
            raise FacebankError(f"{binding.source}: the viewer needs at least one marker for the mask")
        if not (np.isfinite(drag_weight) and drag_weight > 0):
            raise FacebankError(f"viewer: drag_weight must be > 0, got {drag_weight}")
        self.bank = bank
        self.binding = binding
        self.character = character
        self.character_path = Path(character_path) if character_path else None
        self.marker_map = marker_map
        self.units = units
        self.scale = unit_scale(units, "m", where="viewer: units")
        self.mask_options = dataclasses.replace(mask_options or MaskOptions(), strength=float(drag_weight))
        self.rate = float(rate)
        self.publish = publish
        self._lock = threading.RLock()
        self.lo = np.array(bank.lo, dtype=np.float64)
        self.hi = np.array(bank.hi, dtype=np.float64)
        self.gains = np.array(binding.gains, dtype=np.float64)
        # neutral bound points P0 (K, 3) and the bank's deltas there A (K, 3, N), model units
        self.masker = MaskSolver(bank, binding, units=units)
        self.p0 = self.masker.p0
        self.A = self.masker.A
        self.edges = mask_edges(self.p0)
        self._drag = None  # the drag in progress (MaskDrag), made at its first pointer move
        self.weights = np.array(bank.rest, dtype=np.float64)
        self.mask = self.fit()
        self.keys: list[Key] = []
        self.frame = 0
        self.take = take
        self.timeline = timeline
        # an animator's poses on frames of the take (facebank.poses), kept in ``poses_path``
        self.poses_path = Path(poses_path) if poses_path else Path("facebank-out/view/poses.toml")
        self.poses: dict[int, dict[str, float]] = {}
        if take is not None and poses_path and Path(poses_path).exists():
            from ..poses import read_poses

            self.poses = {p.frame: dict(p.weights) for p in read_poses(poses_path, rate=take.rate,
                                                                        n_frames=take.n_frames)}
        if take is not None and timeline is None and marker_map is not None and self.poses:
            self.timeline = solve_timeline(bank, marker_map, take, poses=self._pose_list(),
                                           character=character)
        if take is not None and self.timeline is None and marker_map is not None:
            self.timeline = solve_timeline(bank, marker_map, take, character=character)
        self.last: dict = {}
        self._last_status = (0, "", "")
        self._solve_us = 0.0
        self._cb: dict[str, list[Callable]] = {"bounds": [], "gains": [], "weights": [], "saved": []}

    # ---- callbacks
    def on_bounds(self, fn: Callable[[np.ndarray, np.ndarray], None]):
        """Register ``fn(lo (N,), hi (N,))``, called after every bound change."""
        self._cb["bounds"].append(fn)
        return fn

    def on_gains(self, fn: Callable[[np.ndarray], None]):
        """Register ``fn(gains (K, 3))``, called after every gain change."""
        self._cb["gains"].append(fn)
        return fn

    def on_weights(self, fn: Callable[[np.ndarray], None]):
        """Register ``fn(weights (N,))``, called whenever the session's pose changes."""
        self._cb["weights"].append(fn)
        return fn

    def on_saved(self, fn: Callable[[str, tuple[Path, ...]], None]):
        """Register ``fn(what, paths)``, called after keys are exported or bounds and gains saved."""
        self._cb["saved"].append(fn)
        return fn

    def _emit(self, what: str, *args) -> None:
        for fn in self._cb[what]:
            fn(*args)

    # ---- geometry
    def fit(self, weights: np.ndarray | None = None) -> np.ndarray:
        """Bound points of the face at ``weights`` (default the current pose): P0 + A w, (K, 3) model units."""
        w = self.weights if weights is None else np.asarray(weights, dtype=np.float64)
        return self.p0 + self.A @ w

    def solve_mask(self) -> np.ndarray:
        """Solve the face from the mask's positions as one frame through the pipeline (neutral P0, the
        session's bounds); the session's weights take the result, weights (N,)."""
        t0 = time.perf_counter()
        w = self.masker.positions(self.mask[None], self.lo, self.hi, l1=self.mask_options.l1)[0]
        self._solve_us = (time.perf_counter() - t0) * 1e6
        self.weights = w
        self._last_status = (0, "mask frame solved", "pipeline")
        return w

    # ---- operations (each validates its input; the handlers below only parse the wire)
    def drag(self, index: int, position: Sequence[float], *, release: bool = False, view=None) -> dict:
        """Move control point ``index`` to ``position`` (3,) model units and re-solve the whole face.

        The first move of a drag fixes where it starts: the pose then, the other points' positions (their
        soft targets for the whole drag) and the view. ``view`` (3,) is the camera's viewing direction in
        model space (default: the front view, -z); the point is fitted in the plane facing it. While
        dragging, the point stays where the pointer put it and the others at the solved face; on
        ``release`` every point snaps onto the solved face and the drag ends."""
        k = self._marker_index(index)
        p = np.asarray(position, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise FacebankError(f"mask: position must be 3 finite numbers, got {list(np.ravel(p))}")
        v = None if view is None else np.asarray(view, dtype=np.float64)
        with self._lock:
            d = self._drag
            same_view = d is not None and (d.view is None if v is None else
                                           d.view is not None and d.view.shape == v.shape and np.allclose(d.view, v))
            if d is None or d.index != k or not same_view:
                d = self.masker.drag_start(k, self.weights, self.lo, self.hi, view=v, options=self.mask_options)
                self._drag = d
            t0 = time.perf_counter()
            self.weights = d.solve(p)
            self._solve_us = (time.perf_counter() - t0) * 1e6
            self._last_status = (d.status, "drag solved", "pipeline")
            self.mask = self.fit()
            if release:
                self._drag = None
            else:
                self.mask[k] = p
            return self._frame_message()

    @property
    def drag_strength(self) -> float:
        """The dragged point's weight relative to the far held points (``MaskOptions.strength``)."""
        return self.mask_options.strength

    def set_drag_strength(self, strength: float) -> float:
        """A new drag strength (> 0); a drag in progress goes on from where it is with it."""
        with self._lock:
            self.mask_options = dataclasses.replace(self.mask_options, strength=_number(strength, "drag_strength"))
            self._drag = None
            return self.mask_options.strength

    def set_weights(self, values: dict[str, float] | np.ndarray) -> dict:
        """Pose by hand: set some weights (clipped to the bounds); the mask follows the face."""
        with self._lock:
            w = self.weights.copy()
            if isinstance(values, dict):
                for name, v in values.items():
                    w[self._expr_index(name)] = float(v)
            else:
                v = np.asarray(values, dtype=np.float64)
                if v.shape != w.shape:
                    raise FacebankError(f"weights: expected {len(w)} values, got {v.shape}")
                w = v.copy()
            if not np.isfinite(w).all():
                raise FacebankError("weights: values must be finite numbers")
            self.weights = np.clip(w, self.lo, self.hi)
            self.mask = self.fit()
            self._solve_us = 0.0
            self._drag = None
            return self._frame_message()

    def set_bounds(self, index: int | str, lo: float | None = None, hi: float | None = None) -> dict:
        """New bounds for one expression, applied to the running solve at once (the mask re-solves)."""
        j = self._expr_index(index)
        with self._lock:
            nlo = self.lo[j] if lo is None else float(lo)
            nhi = self.hi[j] if hi is None else float(hi)
            if not (np.isfinite(nlo) and np.isfinite(nhi)) or nlo > nhi:
                raise FacebankError(f"bounds: {self.bank.names[j]} needs finite lo <= hi, got lo {nlo}, hi {nhi}")
            self.lo[j], self.hi[j] = nlo, nhi
            self._drag = None
            self.weights = np.clip(self.weights, self.lo, self.hi)
            self.solve_mask()
            self.mask = self.fit()
            self._resolve_timeline()
            self._emit("bounds", self.lo.copy(), self.hi.copy())
            return self._frame_message()

    def set_gain(self, marker: int | str, gain: float | Sequence[float]) -> dict:
        """Per-axis gain of one marker's displacement (a number sets all three axes).

        Gains scale *tracked* displacements before the solve (a take's, a live server's); the mask is
        already in model space, so its solve does not change, but a take is re-solved at once."""
        k = self._marker_index(marker)
        g = np.broadcast_to(np.asarray(gain, dtype=np.float64), (3,)) if np.ndim(gain) == 0 else \
            np.asarray(gain, dtype=np.float64)
        if g.shape != (3,) or not np.isfinite(g).all():
            raise FacebankError(f"gain: marker {self.binding.names[k]} needs 1 or 3 finite numbers, got {gain!r}")
        with self._lock:
            self.gains[k] = g
            self._resolve_timeline()
            self._emit("gains", self.gains.copy())
            return self._frame_message()

    def add_key(self, t: float | None = None, *, kind: KeyKind = "weights") -> Key:
        """Store the current pose as a key at time ``t`` (default: one second after the last key).

        ``kind="weights"`` stores the weights; ``kind="mask"`` stores the mask's positions too, and the
        sequence between two mask keys is re-solved from the interpolated positions (``key_sequence``)."""
        if kind not in ("weights", "mask"):
            raise FacebankError(f"key: unknown kind {kind!r}, expected weights or mask")
        with self._lock:
            if t is None:
                t = (max(k.time for k in self.keys) + 1.0) if self.keys else 0.0
            t = float(t)
            if not np.isfinite(t):
                raise FacebankError(f"key: time must be a finite number of seconds, got {t}")
            self.keys = [k for k in self.keys if abs(k.time - t) > 1e-9]
            key = Key(t, self.weights.copy(), self.fit() if kind == "mask" else None)
            self.keys.append(key)
            self.keys.sort(key=lambda k: k.time)
            return key

    def delete_key(self, index: int) -> None:
        with self._lock:
            if not 0 <= int(index) < len(self.keys):
                raise FacebankError(f"key: index {index} is outside 0..{len(self.keys) - 1}")
            del self.keys[int(index)]

    def key_sequence(self, rate: float | None = None, interpolation: Interpolation = "smooth"):
        """The keys interpolated: (times (T,), weights (T, N)).

        Between weights keys (or a weights key and a mask key) the weights are interpolated
        (``interpolate_keys``); between two mask keys the mask's positions are, and every frame is
        solved from them through the pipeline (``MaskSolver.positions``, the session's bounds)."""
        with self._lock:  # the mask's solver keeps a warm start: one sequence at a time
            t, ks, seg, u = sample_keys(self.keys, self.rate if rate is None else rate, interpolation=interpolation)
            kw = np.stack([k.weights for k in ks])
            w = kw[seg] * (1.0 - u)[:, None] + kw[seg + 1] * u[:, None]
            is_mask = np.array([k.mask is not None for k in ks])
            from_mask = is_mask[seg] & is_mask[seg + 1]
            if from_mask.any():
                km = np.stack([k.mask if k.mask is not None else self.fit(k.weights) for k in ks])
                m = km[seg] * (1.0 - u)[:, None, None] + km[seg + 1] * u[:, None, None]
                w[from_mask] = self.masker.positions(m[from_mask], self.lo, self.hi, l1=self.mask_options.l1,
                                                     times=t[from_mask])
            return t, w

    def export_keys(self, path: str | os.PathLike, *, rate: float | None = None,
                    interpolation: Interpolation = "smooth") -> Path:
        """Write the key sequence like any take's result: a weights CSV (``.csv``) or an animated GLB."""
        path = Path(path)
        t, w = self.key_sequence(rate, interpolation)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() in (".glb", ".gltf"):
            from ..formats.gltf import write_gltf

            if len(t) == 1:
                return write_gltf(path, self.bank, weights=w, units=self.units)
            return write_gltf(path, self.bank, weights=w, times=t, units=self.units)
        from ..formats.weights import write_weights_csv

        return write_weights_csv(path, self.bank.names, t, w)

    def seek(self, frame: int) -> dict:
        """Show frame ``frame`` of the timeline (weights, and markers when it has them)."""
        with self._lock:
            if self.timeline is None:
                raise FacebankError("seek: no timeline loaded (view --take, --session or --weights FILE)")
            f = int(frame)
            if not 0 <= f < self.timeline.n_frames:
                raise FacebankError(f"seek: frame {f} is outside 0..{self.timeline.n_frames - 1}")
            self.frame = f
            self.weights = np.clip(self.timeline.weights[f], self.lo, self.hi)
            self.mask = self.fit()
            self._drag = None
            self._solve_us = 0.0
            msg = self._frame_message()
            if self.timeline.markers is not None:
                msg["markers"] = self.timeline.markers[f]
            msg["time"] = float(self.timeline.times[f])
            return msg

    def save(self, path: str | os.PathLike | None = None) -> tuple[Path, ...]:
        """Write the bounds and gains back; returns the files written.

        With a character file: its ``[bounds]`` table is rewritten (every other line kept) and changed
        gains go into its inline ``[markers.*]`` tables, or into the map file it names. Without one: a
        TOML beside the bank (or ``path``) with ``[bounds]``, ``[gains]`` and the map with its gains."""
        with self._lock:
            lo, hi, gains = self.lo.copy(), self.hi.copy(), self.gains.copy()
        char_file = self.character_path or getattr(self.character, "path", None)
        if path is None and char_file is not None and Path(char_file).is_file():
            return save_to_character(Path(char_file), self.bank, lo, hi, self.binding, gains)
        target = Path(path) if path else None
        if target is None:
            src = Path(self.bank.source)
            target = (src.parent / f"{src.name}.viewer.toml") if src.exists() else \
                Path("facebank-out/view/character.viewer.toml")
        return (_write_bounds_toml(target, self.bank.names, lo, hi, self.binding, gains,
                                   self.marker_map, self.units),)

    # ---- poses
    def _pose_list(self):
        from ..poses import Pose

        return [Pose(f, w) for f, w in sorted(self.poses.items())]

    def save_pose(self, frame: int | None = None) -> dict:
        """The shapes changed on a frame of the take (the face posed with the mask or the sliders, against
        the timeline's solve there) become a pose of that frame (``facebank.poses``): written to
        ``poses_path``, and the take is solved again with every pose, the frames around each moving toward
        it (``FramePipeline.take(poses=)``); the timeline keeps the curves from before (``before``)."""
        with self._lock:
            if self.take is None or self.timeline is None or self.marker_map is None:
                raise FacebankError("pose: poses are frames of a take solved here: start the viewer with --take")
            f = self.frame if frame is None else int(frame)
            if not 0 <= f < self.timeline.n_frames:
                raise FacebankError(f"pose: frame {f} is outside 0..{self.timeline.n_frames - 1}")
            if f != self.frame:
                raise FacebankError(f"pose: the face shows frame {self.frame}, not {f}; go to the frame first")
            changed = np.abs(self.weights - self.timeline.weights[f]) > 1e-3
            if not changed.any():
                raise FacebankError(f"pose: nothing changed on frame {f}; pose the face first (the mask or the sliders)")
            pose = {**self.poses.get(f, {}),
                    **{self.bank.names[j]: round(float(self.weights[j]), 6) for j in np.flatnonzero(changed)}}
            return self._set_poses({**self.poses, f: pose}, f)

    def delete_pose(self, frame: int) -> dict:
        with self._lock:
            f = int(frame)
            if f not in self.poses:
                raise FacebankError(f"pose: frame {f} has no pose")
            return self._set_poses({k: v for k, v in self.poses.items() if k != f}, f)

    def _set_poses(self, poses: dict, frame: int) -> dict:
        from ..poses import write_poses

        before = self.timeline.weights.copy()
        self.poses = poses
        self.poses_path.parent.mkdir(parents=True, exist_ok=True)
        write_poses(self.poses_path, self._pose_list(), header=f"poses of {self.take.source}, saved by facebank view")
        self._resolve_timeline()
        self.timeline = dataclasses.replace(self.timeline, before=before)
        self._emit("saved", "poses", (self.poses_path,))
        out = self.seek(frame)
        self._publish(out)
        return {"type": "poses", "path": str(self.poses_path), "frame": frame,
                "poses": [{"frame": k, "weights": v} for k, v in sorted(self.poses.items())]}

    # ---- wire
    def hello(self, **extra) -> dict:
        """The hello message: names, bounds, markers, the mask, the bank's deltas at the bound points."""
        with self._lock:
            msg = {
                "type": "hello", "names": list(self.bank.names), "lo": self.lo, "hi": self.hi,
                "rest": self.bank.rest, "markers": list(self.binding.names), "rate": self.rate,
                "units": self.units, "scale": self.scale, "glb": "/character.glb",
                "bound_points": self.p0, "bound_deltas": self.A, "mask_edges": self.edges,
                "gains": self.gains, "weights": self.weights, "mask": self.mask,
                "keys": [{"time": k.time, "kind": k.kind} for k in self.keys],
                "drag_strength": self.mask_options.strength,
                "timeline": None if self.timeline is None else {
                    "frames": self.timeline.n_frames, "url": "/api/timeline",
                    "source": self.timeline.source},
            }
        msg.update(extra)
        return msg

    def state(self) -> dict:
        """The session's state, for the page and tests: weights, bounds, gains, mask, keys, frame."""
        with self._lock:
            return {"type": "state", "names": list(self.bank.names), "weights": self.weights.tolist(),
                    "lo": self.lo.tolist(), "hi": self.hi.tolist(), "gains": self.gains.tolist(),
                    "mask": self.mask.tolist(), "frame": self.frame,
                    "keys": [{"time": k.time, "kind": k.kind, "weights": k.weights.tolist(),
                              "mask": None if k.mask is None else k.mask.tolist()} for k in self.keys],
                    "drag_strength": self.mask_options.strength,
                    "status": list(self._last_status)}

    def handle(self, msg: dict) -> dict | None:
        """A client message -> the reply (sent back to that client); frames go to ``publish``.

        Messages (positions in model units, ``index`` a marker or expression index, or a name)::

            {"type": "mask", "index": k, "position": [x, y, z], "release": bool, "view": [dx, dy, dz] | null}
            {"type": "drag_strength", "value": s}                   # the dragged point's weight, > 0
            {"type": "weights", "weights": {name: value}}           # pose by hand
            {"type": "bounds", "index": j, "lo": float, "hi": float}
            {"type": "gain", "marker": k, "gain": g | [gx, gy, gz]}
            {"type": "key", "time": t | null, "kind": "weights" | "mask"}  {"type": "delete_key", "index": i}
            {"type": "export", "path": "keys.csv", "rate": 30, "interpolation": "smooth"}
            {"type": "save", "path": null}     {"type": "seek", "frame": f}    {"type": "state"}
            {"type": "save_pose", "frame": f | null}  {"type": "delete_pose", "frame": f}  # poses of the take
        """
        kind = msg.get("type")
        try:
            if kind == "mask":
                out = self.drag(msg["index"], msg["position"], release=bool(msg.get("release", False)),
                                view=msg.get("view"))
            elif kind == "drag_strength":
                return {"type": "drag_strength", "value": self.set_drag_strength(msg["value"])}
            elif kind == "weights":
                out = self.set_weights(msg["weights"])
            elif kind == "bounds":
                out = self.set_bounds(msg["index"], msg.get("lo"), msg.get("hi"))
                self._publish(out)
                return {"type": "bounds", "lo": self.lo.tolist(), "hi": self.hi.tolist()}
            elif kind == "gain":
                out = self.set_gain(msg["marker"], msg["gain"])
                self._publish(out)
                return {"type": "gains", "gains": self.gains.tolist()}
            elif kind == "key":
                key = self.add_key(msg.get("time"), kind=msg.get("kind") or "weights")
                return {"type": "keys", "keys": self._key_list(), "added": key.time}
            elif kind == "delete_key":
                self.delete_key(msg["index"])
                return {"type": "keys", "keys": self._key_list()}
            elif kind == "export":
                p = self.export_keys(msg.get("path") or "facebank-out/view/keys.csv", rate=msg.get("rate"),
                                     interpolation=msg.get("interpolation", "smooth"))
                self._emit("saved", "keys", (p,))
                return {"type": "saved", "what": "keys", "path": str(p)}
            elif kind == "save":
                paths = self.save(msg.get("path"))
                self._emit("saved", "bounds and gains", paths)
                return {"type": "saved", "what": "bounds and gains", "path": ", ".join(map(str, paths))}
            elif kind == "seek":
                out = self.seek(msg["frame"])
            elif kind == "save_pose":
                return self.save_pose(msg.get("frame"))
            elif kind == "delete_pose":
                return self.delete_pose(msg["frame"])
            elif kind == "state":
                return self.state()
            else:
                return {"type": "error", "message": f"unknown message type {kind!r}"}
        except FacebankError as exc:
            return {"type": "error", "message": str(exc)}
        except (KeyError, TypeError, ValueError) as exc:
            return {"type": "error", "message": f"{kind}: malformed message ({exc!r})"}
        self._publish(out)
        return None

    def handler(self, fallback: Callable[[dict], dict | None] | None = None) -> Callable[[dict], dict | None]:
        """A ``WeightFeed`` ``on_message`` that gives the viewer's messages (``MESSAGE_TYPES``) to ``handle``
        and every other one to ``fallback`` (a live server's ``on_feed_message``)."""
        def route(msg: dict) -> dict | None:
            if msg.get("type") in MESSAGE_TYPES or fallback is None:
                return self.handle(msg)
            return fallback(msg)

        return route

    def _key_list(self) -> list[dict]:
        return [{"time": k.time, "kind": k.kind} for k in self.keys]

    def _publish(self, msg: dict) -> None:
        self.last = msg
        self._emit("weights", self.weights.copy())
        if self.publish is not None:
            self.publish(msg)

    def _frame_message(self) -> dict:
        return {"type": "frame", "frame": self.frame, "time": 0.0, "weights": self.weights.copy(),
                "head": None, "markers": None, "mask": self.mask.copy(),
                "solve_us": float(self._solve_us)}

    def _resolve_timeline(self) -> None:
        if self.take is None or self.marker_map is None:
            return
        self.timeline = solve_timeline(self.bank.with_bounds(self.lo, self.hi), self.marker_map, self.take,
                                       gains=self.gains, poses=self._pose_list(),
                                       character=self.character)

    def _expr_index(self, index: int | str) -> int:
        if isinstance(index, str):
            return self.bank.index(index)
        j = int(index)
        if not 0 <= j < self.bank.n_expressions:
            raise FacebankError(f"expression index {j} is outside 0..{self.bank.n_expressions - 1}")
        return j

    def _marker_index(self, index: int | str) -> int:
        if isinstance(index, str):
            if index not in self.binding.names:
                raise FacebankError(f"marker {index!r} is not in the map")
            return self.binding.names.index(index)
        k = int(index)
        if not 0 <= k < self.binding.n_markers:
            raise FacebankError(f"marker index {k} is outside 0..{self.binding.n_markers - 1}")
        return k


def _number(value, what: str) -> float:
    """A finite number > 0 from the wire or the API, else an error naming ``what``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FacebankError(f"{what}: expected a number > 0, got {value!r}") from None
    if not (np.isfinite(v) and v > 0) or isinstance(value, bool):
        raise FacebankError(f"{what}: expected a number > 0, got {value!r}")
    return v


_HEADER = __import__("re").compile(r"^\s*\[(?!\[)\s*([^\]]+?)\s*\]\s*(#.*)?$")


def _sections(text: str) -> list[tuple[str | None, list[str]]]:
    """A TOML text cut at its [table] headers: (header key or None for the top, lines)."""
    out: list[tuple[str | None, list[str]]] = [(None, [])]
    for line in text.splitlines():
        m = _HEADER.match(line)
        if m:
            out.append((m.group(1).replace('"', "").replace("'", "").replace(" ", ""), [line]))
        else:
            out[-1][1].append(line)
    return out


def _set_gain(text: str, gains: dict[str, tuple]) -> str:
    """Set ``gain = [...]`` in the ``[markers.NAME]`` tables of ``gains``; other lines untouched."""
    import re

    secs = _sections(text)
    for key, lines in secs:
        if key is None or not key.startswith("markers."):
            continue
        name = key[len("markers."):]
        if name not in gains:
            continue
        g = gains[name]
        new = f"gain = [{g[0]:.6g}, {g[1]:.6g}, {g[2]:.6g}]"
        for i, line in enumerate(lines):
            if re.match(r"^\s*gain\s*=", line):
                lines[i] = new
                break
        else:
            at = len(lines)
            while at > 1 and not lines[at - 1].strip():
                at -= 1
            lines.insert(at, new)
    return "\n".join(line for _, ls in secs for line in ls) + "\n"


def save_to_character(path: Path, bank: Bank, lo: np.ndarray, hi: np.ndarray, binding: Binding,
                      gains: np.ndarray) -> tuple[Path, ...]:
    """Write bounds into a character file's ``[bounds]`` and changed gains into its markers.

    Only expressions whose bounds differ from [0, 1] are listed (the file's other bounds keys, such as
    ``rest``, are kept); gains are written where they differ from the map's."""
    import tomllib

    text = path.read_text()
    data = tomllib.loads(text)
    old = data.get("bounds", {}) if isinstance(data.get("bounds"), dict) else {}
    entries = []
    for name, a, b in zip(bank.names, lo.tolist(), hi.tolist()):
        spec = {k: v for k, v in (old.get(name) or {}).items() if k not in ("lo", "hi")}
        if a != 0.0 or b != 1.0 or name in old:
            spec = {"lo": a, "hi": b, **spec}
        if spec:
            entries.append(f"{name} = {{ " + ", ".join(f"{k} = {v:.6g}" for k, v in spec.items()) + " }")
    secs = [(k, ls) for k, ls in _sections(text) if not (k == "bounds" or (k or "").startswith("bounds."))]
    body = "\n".join(line for _, ls in secs for line in ls).rstrip("\n")
    if entries:
        body += "\n\n[bounds]  # written by the facebank viewer\n" + "\n".join(entries)
    changed = {n: tuple(g) for n, g, g0 in zip(binding.names, gains.tolist(), binding.gains.tolist())
               if not np.allclose(g, g0)}
    written = [path]
    if changed and "map" in data:
        map_path = (path.parent / data["map"]).resolve()
        map_path.write_text(_set_gain(map_path.read_text(), changed))
        tomllib.loads(map_path.read_text())
        written.append(map_path)
    elif changed:
        body = _set_gain(body, changed)
    tomllib.loads(body)  # never leave a file that does not parse
    path.write_text(body.rstrip("\n") + "\n")
    return tuple(written)


def _write_bounds_toml(path: Path, names, lo, hi, binding: Binding, gains, marker_map, units) -> Path:
    from ..formats.maptoml import map_to_dict

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# bounds and marker gains saved by the facebank viewer", f'units = "{units}"', "", "[bounds]"]
    for n, a, b in zip(names, lo, hi):
        lines.append(f'"{n}" = [{a:.6g}, {b:.6g}]')
    lines += ["", "[gains]"]
    for n, g in zip(binding.names, gains):
        lines.append(f'"{n}" = [{g[0]:.6g}, {g[1]:.6g}, {g[2]:.6g}]')
    if marker_map is not None:
        g = dict(zip(binding.names, map(tuple, np.asarray(gains).tolist())))
        mm = dataclasses.replace(marker_map, markers=tuple(
            dataclasses.replace(m, gain=g.get(m.name, m.gain)) for m in marker_map.markers))
        d = map_to_dict(mm)
        lines += ["", "# the marker map with the gains applied"]
        for name, entry in d.get("markers", {}).items():
            lines.append(f'[markers."{name}"]')
            for key, val in entry.items():
                lines.append(f"{key} = {json.dumps(val)}")
    path.write_text("\n".join(lines) + "\n")
    return path


# -------------------------------------------------------------------------------------------- server

_ALLOWED_HOSTS = ("127.0.0.1", "localhost", "[::1]")


class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "facebank-viewer"
    viewer: "ViewerServer"  # set on the subclass made per server

    def log_message(self, fmt, *args):  # quiet: the CLI prints the URL, not every request
        pass

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").rsplit(":", 1)[0] if "]" not in (self.headers.get("Host") or "") \
            else (self.headers.get("Host") or "").split("]")[0] + "]"
        if host in _ALLOWED_HOSTS or host == self.viewer.host:
            return True
        self._send(403, b"forbidden host\n", "text/plain")
        return False

    def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, code: int = 200) -> None:
        from ..live.wsfeed import encode

        self._send(code, encode(obj).encode(), "application/json")

    def do_HEAD(self):  # noqa: N802
        self.do_GET()

    def do_GET(self):  # noqa: N802
        if not self._host_ok():
            return
        v = self.viewer
        route = urlsplit(self.path).path
        try:
            if route in ("/", "/index.html"):
                self._send(200, (STATIC / "index.html").read_bytes(), "text/html; charset=utf-8")
            elif route.startswith("/static/"):
                self._static(route[len("/static/"):])
            elif route == "/favicon.ico":
                self._send(204, b"", "image/x-icon")
            elif route == "/character.glb":
                self._send(200, v.glb(), "model/gltf-binary")
            elif route == "/api/looks":
                self._send(200, v.looks(), "application/json")
            elif route == "/api/hello":
                self._json(v.hello())
            elif route == "/api/state":
                self._json(v.session.state())
            elif route == "/api/timeline":
                tl = v.session.timeline
                if tl is None:
                    self._json({"type": "error", "message": "no timeline loaded"}, 404)
                else:
                    small = tl.markers is not None and tl.markers.size <= 600_000
                    s = v.session
                    posing = s.take is not None and s.marker_map is not None
                    self._json({"type": "timeline", "times": tl.times, "weights": tl.weights,
                                "markers": tl.markers if small else None, "source": tl.source,
                                "to_pose": list(tl.to_pose), "before": tl.before,
                                "poses": [{"frame": f, "weights": w} for f, w in sorted(s.poses.items())]
                                if posing else None})
            elif route == "/api/keys.csv":
                with tempfile.TemporaryDirectory() as d:
                    p = v.session.export_keys(Path(d) / "keys.csv")
                    body = p.read_bytes()
                self._send(200, body, "text/csv", {"Content-Disposition": 'attachment; filename="keys.csv"'})
            else:
                self._send(404, b"not found\n", "text/plain")
        except FacebankError as exc:
            self._json({"type": "error", "message": str(exc)}, 400)
        except (BrokenPipeError, ConnectionResetError):
            pass

    def do_POST(self):  # noqa: N802
        if not self._host_ok():
            return
        if urlsplit(self.path).path != "/api/message":
            self._send(404, b"not found\n", "text/plain")
            return
        origin = self.headers.get("Origin")
        if origin is not None and urlsplit(origin).hostname not in ("127.0.0.1", "localhost", "::1",
                                                                    self.viewer.host):
            self._send(403, b"forbidden origin\n", "text/plain")
            return
        n = int(self.headers.get("Content-Length") or 0)
        if n > 65536:
            self._send(413, b"message too large\n", "text/plain")
            return
        try:
            msg = json.loads(self.rfile.read(n) or b"null")
        except ValueError:
            self._json({"type": "error", "message": "body is not JSON"}, 400)
            return
        if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
            self._json({"type": "error", "message": "expected a JSON object with a \"type\""}, 400)
            return
        try:
            reply = self.viewer.session.handle(msg)
        except Exception as exc:  # noqa: BLE001 - a bug in a handler answers 500, the server lives on
            self._json({"type": "error", "message": f"{msg['type']}: internal error ({exc!r})"}, 500)
            return
        self._json(reply if reply is not None else {"type": "ok", "frame": self.viewer.session.last or None})

    def _static(self, rel: str) -> None:
        root = STATIC.resolve()
        p = (root / rel).resolve()
        if root not in p.parents or not p.is_file():
            self._send(404, b"not found\n", "text/plain")
            return
        ctype = {".js": "text/javascript", ".mjs": "text/javascript", ".css": "text/css",
                 ".html": "text/html; charset=utf-8"}.get(p.suffix, mimetypes.guess_type(p.name)[0] or
                                                          "application/octet-stream")
        self._send(200, p.read_bytes(), ctype)


class ViewerServer:
    """The viewer: an HTTP server (page, scripts, GLB, JSON API) and a WebSocket feed, both on 127.0.0.1.

    Use ``start_viewer`` to make one. Attributes: ``session`` (ViewerSession), ``feed`` (WeightFeed),
    ``url`` (the page), ``port``.

    Routes: ``/`` the page, ``/static/*`` its script and the vendored three.js, ``/character.glb`` the
    bank with its morph targets (written once), ``/api/looks`` its parts and eyes (``facebank.looks``),
    ``/api/hello``, ``/api/state``, ``/api/timeline``,
    ``/api/keys.csv`` (the keys interpolated), and ``POST /api/message`` (the same messages as the
    WebSocket, for clients without one). Requests whose Host is not this machine get 403 (DNS
    rebinding), POSTs from a foreign Origin too.

    It is also feed-like (``publish``, ``set_hello``), so a live server can publish through it.
    """

    def __init__(self, session: ViewerSession, feed, *, host: str = "127.0.0.1", port: int = 8080,
                 own_feed: bool = True) -> None:
        self.session = session
        self.feed = feed
        self.host = host
        self._own_feed = own_feed
        self._glb: bytes | None = None
        self._looks: bytes | None = None
        self._glb_lock = threading.Lock()
        self._feed_names: tuple[str, ...] | None = None
        self._feed_index: np.ndarray | None = None
        handler = type("Handler", (_Handler,), {"viewer": self})
        try:
            self._httpd = http.server.ThreadingHTTPServer((host, int(port)), handler)
        except OSError as exc:
            raise FacebankError(f"viewer: cannot listen on {host}:{port} ({exc.strerror})") from None
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def hello(self) -> dict:
        return self.session.hello(ws=self.feed.url, looks="/api/looks")

    def looks(self) -> bytes:
        """How the page draws the bank (``facebank.looks``: parts, eye colours, gaze) as JSON, made once."""
        with self._glb_lock:
            if self._looks is None:
                from ..live.wsfeed import encode
                from ..looks import bank_looks

                self._looks = encode(bank_looks(self.session.bank).to_json()).encode()
            return self._looks

    def glb(self) -> bytes:
        """The character as GLB (morph targets in the bank's order), written once and kept."""
        with self._glb_lock:
            if self._glb is None:
                from ..formats.gltf import write_gltf

                with tempfile.TemporaryDirectory() as d:
                    p = write_gltf(Path(d) / "character.glb", self.session.bank, units=self.session.units)
                    self._glb = p.read_bytes()
            return self._glb

    def start(self) -> "ViewerServer":
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="facebank-viewer-http",
                                        daemon=True)
        self._thread.start()
        self.feed.set_hello(self.hello())
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._own_feed:
            self.feed.stop()

    def __enter__(self) -> "ViewerServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- feed-like: a live server can publish through the viewer (``LiveServer(..., feed=viewer)``)
    @property
    def feed_names(self) -> tuple[str, ...] | None:
        return self._feed_names

    def set_hello(self, message: dict) -> None:
        """A live server's hello: its output names map its weights onto the bank's; passed on to the page."""
        names = message.get("names")
        self._feed_names = tuple(names) if names is not None else None
        if names is not None and tuple(names) != self.session.bank.names:
            pos = {n: i for i, n in enumerate(names)}
            self._feed_index = np.array([pos.get(n, -1) for n in self.session.bank.names])
        else:
            self._feed_index = None
        self.feed.set_hello(message)

    def publish(self, message: dict) -> None:
        """Forward a frame to the page; the session's pose follows it (keys, bounds and the mask start there)."""
        w = message.get("weights") if message.get("type") == "frame" else None
        if w is not None:
            w = np.asarray(w, dtype=np.float64)
            s = self.session
            if self._feed_index is not None:
                w = np.where(self._feed_index >= 0, w[np.clip(self._feed_index, 0, None)], s.weights)
            if w.shape == s.weights.shape and np.isfinite(w).all():
                with s._lock:
                    s.weights = w
                    s.frame = int(message.get("frame", s.frame))
        self.feed.publish(message)

    def publish_frame(self, weights: np.ndarray, *, frame: int = 0, t: float = 0.0,
                      head: np.ndarray | None = None, markers: np.ndarray | None = None,
                      solve_us: float = 0.0) -> None:
        """Show a pose from elsewhere (a live server's solve): weights (N,), markers (K, 3) model units.

        The session's pose follows it, so the page's mask, keys and bound changes start from it."""
        s = self.session
        with s._lock:
            s.weights = np.clip(np.asarray(weights, dtype=np.float64), s.lo, s.hi)
            s.mask = s.fit()
            s._drag = None
            s.frame = int(frame)
            mask = s.mask.copy()
        self.feed.publish({"type": "frame", "frame": int(frame), "time": float(t), "weights": weights,
                           "head": None if head is None else np.asarray(head).reshape(-1),
                           "markers": markers, "mask": mask, "solve_us": float(solve_us)})


def start_viewer(bank: Bank, binding: Binding, feed=None, *, port: int = 8080, ws_port: int = 0,
                 host: str = "127.0.0.1", character=None, character_path=None,
                 marker_map: MarkerMap | None = None, timeline: Timeline | None = None, take=None,
                 units: str | None = None, rate: float = 30.0, open_browser: bool = False,
                 on_message: Callable[[dict], dict | None] | None = None,
                 prebuild_glb: bool = True, poses_path=None) -> ViewerServer:
    """Serve the viewer for ``bank`` + ``binding`` and return the running ``ViewerServer``.

    Parameters
    ----------
    bank, binding : Bank, Binding
        The character's solve bank and its K markers (the mask's control points).
    feed : WeightFeed, optional
        None (usual): the viewer makes and owns a feed on ``ws_port`` (0 = any free port). An existing
        feed must route client messages to the viewer: build it with
        ``on_message=lambda m: viewer.session.handler(other)(m)``.
    on_message : callable, optional
        Where client messages the viewer does not answer go (a live server's ``on_feed_message``,
        for ``{"type": "neutral"}``); see ``ViewerSession.handler``.
    port : int
        HTTP port of the page (0 = any free port; read ``.port``/``.url``).
    character, character_path, marker_map, timeline, take, rate, poses_path :
        See ``ViewerSession``.
    units : str, optional
        Model units (default the map's units, else "cm").
    open_browser : bool
        Open the page in the default browser.

    With ``facebank live`` (``--view``): the returned server is feed-like, so the live server
    publishes through it and the page's pose, keys and mask follow the performance::

        viewer = start_viewer(bank, binding, port=8080, ws_port=8765, marker_map=mmap,
                              character=character, on_message=lambda m: live.on_feed_message(m))
        live = LiveServer(bank, mmap, character=character, feed=viewer, ...)
        viewer.set_hello(live.hello())            # its output names map its weights onto the bank's
        viewer.session.on_bounds(lambda lo, hi: ...)   # apply the page's bounds to the live solve
        viewer.session.on_gains(lambda gains: ...)     # and its marker gains (K, 3)
    """
    if units is None:
        units = marker_map.units if marker_map is not None else "cm"
    session = ViewerSession(bank, binding, character=character, character_path=character_path,
                            marker_map=marker_map, timeline=timeline, take=take, units=units, rate=rate,
                            poses_path=poses_path)
    own = feed is None
    if own:
        from ..live.wsfeed import WeightFeed

        feed = WeightFeed(host, ws_port, on_message=session.handler(on_message)).start()
    session.publish = feed.publish
    try:
        server = ViewerServer(session, feed, host=host, port=port, own_feed=own)
    except FacebankError:
        if own:
            feed.stop()
        raise
    if prebuild_glb:
        server.glb()
        server.looks()
    server.start()
    if open_browser:
        webbrowser.open(server.url)
    return server
