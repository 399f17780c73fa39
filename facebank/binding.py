"""Marker binding: which point of the neutral model each tracked marker stands for.

A ``MarkerMap`` is what the user writes (TOML, see ``formats.maptoml``): per marker a vertex, or a
triangle with barycentric coordinates, an importance weight and a per-axis gain. ``MarkerMap.bind``
checks it against a bank and gives a ``Binding``: arrays the solver reads, K markers in map order.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .bank import Bank
from .errors import FacebankError, did_you_mean

__all__ = ["MarkerEntry", "MarkerMap", "Binding", "Registration", "MAP_TABLES"]

#: the tables a marker map may hold besides ``units`` and ``[markers]``
MAP_TABLES = ("stabilise", "registration", "calibration", "track")


@dataclass(frozen=True)
class MarkerEntry:
    """One marker of a map.

    Attributes
    ----------
    name : str
        Marker label as the take spells it.
    vertex : int or None
        Bound vertex index (exclusive with ``triangle``).
    triangle : tuple of 3 int, or None
        Vertex indices of the bound triangle.
    face : int or None
        Alternatively, an index into the mesh polygons; resolved to a triangle on bind.
    barycentric : tuple of 3 float, or None
        Barycentric coordinates on ``triangle`` (or the face's first triangle), summing to 1.
    weight : float
        Importance w of the marker: its rows of the objective are multiplied by w.
    gain : tuple of 3 float
        Per-axis scale applied to the marker's displacement before the solve.
    minus : tuple of int, or None
        A *relative* marker: it measures the vector from the mean of these one or two vertices to its
        ``vertex`` (an eyelid's opening, an iris from the eye's corners), not a position. Its rows are
        the bank's deltas at ``vertex`` less theirs; rigid motion turns it but does not shift it.
    span : bool
        With ``minus``: the marker spans an opening that closes (an eyelid's). Its displacement is read
        as a share of the performer's opening at the neutral and given the character's: the most any one
        expression closes it (``FramePipeline``), so a performer's eye shut closes the character's eye
        whatever the two faces' apertures.
    only : tuple of str, or None
        The marker measures only these expressions (names or globs, ``eyeLook*``; ``!glob`` leaves those
        out): its rows of the design are zero for the others. An iris measures the gaze, not the lid that
        the bank's blink moves over the eye's surface; a lid measures the lid, not a look that lowers it.
    """

    name: str
    vertex: int | None = None
    triangle: tuple[int, int, int] | None = None
    face: int | None = None
    barycentric: tuple[float, float, float] | None = None
    weight: float = 1.0
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    minus: tuple[int, ...] | None = None
    span: bool = False
    only: tuple[str, ...] | None = None


@dataclass(frozen=True, eq=False)
class Registration:
    """``[registration]``: the similarity that carried the performer's markers onto the model.

    Attributes
    ----------
    linear : ndarray of shape (3, 3), float64
        Take axes -> model axes, applied to every displacement (s R for a similarity).
    scale : float
    rotation : ndarray of shape (3, 3) or None
    translation : ndarray of shape (3,) or None
        Positions: x_model = scale * rotation @ x_take + translation (model units).
    neutral : dict of str -> ndarray of shape (3,), or None
        The registered neutral of each marker in model units (``[registration] neutral``): each take's
        head frame is aligned onto it (``take_linear``).
    motion_pitch_deg : float
        ``[registration] motion_pitch_deg``: a rotation of the performer's displacements about the model's
        left-right (x) axis, in degrees, fitted by calibration (``calibrate.fit_ratios``): the direction
        in which the performer's skin moves for a gesture differs from the character's by a pitch that the
        landmark similarity does not see. Displacements only; the head frame (``linear``) keeps its own.
    fields : dict
        Any further keys the registration wrote (how it was made), kept as written.
    """

    linear: np.ndarray
    scale: float = 1.0
    rotation: np.ndarray | None = None
    translation: np.ndarray | None = None
    neutral: dict | None = None
    motion_pitch_deg: float = 0.0
    fields: dict = field(default_factory=dict)

    @property
    def motion(self) -> np.ndarray | None:
        """The displacement rotation (3, 3) of ``motion_pitch_deg`` about the model's x axis, None at 0."""
        if not self.motion_pitch_deg:
            return None
        return pitch_rotation(self.motion_pitch_deg)

    def take_linear(self, names, neutral: np.ndarray, stable=()) -> np.ndarray:
        """The take-axes -> model-axes map (3, 3) for one take of the registered performer.

        Each take is stabilised in its own neutral's head frame, which differs from the registration take's
        by a rotation Q: ``minimize sum_k ||s Q x_k + t - n_k||^2`` over the stable markers (all markers
        with a registered neutral when fewer than 3 stable ones have one), x_k this take's neutral (map
        units), n_k the registered one, s the registration's scale; ``linear = s Q``. Without a registered
        neutral, ``linear`` as written.
        """
        if not self.neutral:
            return self.linear
        from .stabilise import kabsch

        names = list(names)
        x = np.asarray(neutral, dtype=np.float64)
        ok = {n for n, row in zip(names, x) if np.isfinite(row).all()}
        use = [n for n in stable if n in self.neutral and n in ok]
        if len(use) < 3:
            use = [n for n in names if n in self.neutral and n in ok]
        if len(use) < 3:
            return self.linear
        X = np.asarray([x[names.index(n)] for n in use])
        Y = np.asarray([self.neutral[n] for n in use])
        Q, _ = kabsch(self.scale * X, Y)
        return self.scale * Q

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"scale": float(self.scale)}
        if self.rotation is not None:
            out["rotation"] = np.round(self.rotation, 9).tolist()
        if self.translation is not None:
            out["translation"] = np.round(self.translation, 9).tolist()
        out["linear"] = np.round(self.linear, 9).tolist()
        if self.motion_pitch_deg:
            out["motion_pitch_deg"] = round(float(self.motion_pitch_deg), 6)
        out.update(self.fields)
        if self.neutral:
            out["neutral"] = {n: np.round(v, 9).tolist() for n, v in self.neutral.items()}
        return out



def pitch_rotation(degrees: float) -> np.ndarray:
    """The rotation (3, 3) by ``degrees`` about the x axis (y toward z for a positive angle)."""
    a = np.deg2rad(float(degrees))
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _matrix(value: Any, shape: tuple, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.isfinite(arr).all():
        raise FacebankError(f"{where}: expected {'a ' + 'x'.join(map(str, shape)) + ' matrix' if len(shape) == 2 else f'{shape[0]} numbers'} "
                            f"of finite numbers, got {value!r}")
    return arr


def parse_registration(t: Any, where: str) -> Registration:
    """Check a ``[registration]`` table; the displacement map must be an invertible 3x3 matrix."""
    if not isinstance(t, Mapping):
        raise FacebankError(f"{where}: expected a table, got {t!r}")
    rot = _matrix(t["rotation"], (3, 3), f"{where}.rotation") if "rotation" in t else None
    tr = _matrix(t["translation"], (3,), f"{where}.translation") if "translation" in t else None
    scale = t.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
        raise FacebankError(f"{where}.scale: expected a number > 0, got {scale!r}")
    if "linear" in t:
        lin = _matrix(t["linear"], (3, 3), f"{where}.linear")
    elif rot is not None:
        lin = float(scale) * rot
    else:
        raise FacebankError(f"{where}: needs linear = 3x3 matrix (or scale and rotation)")
    if abs(np.linalg.det(lin)) < 1e-12:
        raise FacebankError(f"{where}.linear: the matrix is singular (determinant {np.linalg.det(lin):.3g})")
    neutral = None
    if "neutral" in t:
        nt = t["neutral"]
        if not isinstance(nt, Mapping):
            raise FacebankError(f"{where}.neutral: expected a table of marker = [x, y, z], got {nt!r}")
        neutral = {str(k): _matrix(v, (3,), f"{where}.neutral.{k}") for k, v in nt.items()}
    pitch = t.get("motion_pitch_deg", 0.0)
    if isinstance(pitch, bool) or not isinstance(pitch, (int, float)) or not np.isfinite(pitch) or abs(pitch) > 45:
        raise FacebankError(f"{where}.motion_pitch_deg: expected a number of degrees within [-45, 45], got {pitch!r}")
    rest = {k: v for k, v in t.items()
            if k not in ("scale", "rotation", "translation", "linear", "neutral", "motion_pitch_deg")}
    return Registration(linear=lin, scale=float(scale), rotation=rot, translation=tr, neutral=neutral,
                        motion_pitch_deg=float(pitch), fields=rest)


def check_barycentric(b, where: str) -> None:
    """Barycentric coordinates: 3 finite numbers >= 0 summing to 1 (a NaN compares false to every bound,
    so each test is written to fail on it)."""
    b = np.asarray(b, dtype=np.float64)
    if b.shape != (3,) or not (np.isfinite(b).all() and (b >= -1e-9).all() and abs(b.sum() - 1.0) <= 1e-6):
        raise FacebankError(f"{where}: barycentric {b.tolist()} must be non-negative and sum to 1: 3 finite "
                            f"numbers (sums to {b.sum():.6g})")


def parse_stabilise(t: Any, where: str) -> tuple[str, ...]:
    """Check a ``[stabilise]`` table: ``markers`` = at least 3 distinct names."""
    if not isinstance(t, Mapping):
        raise FacebankError(f"{where}: expected a table with markers = [...], got {t!r}")
    unknown = [k for k in t if k != "markers"]
    if unknown:
        raise FacebankError(f"{where}.{unknown[0]}: unknown key{did_you_mean(unknown[0], ['markers'])}; expected markers")
    if "markers" not in t:
        raise FacebankError(f"{where}.markers: missing, expected a list of at least 3 rigid markers")
    m = t["markers"]
    if not isinstance(m, list) or not all(isinstance(x, str) for x in m):
        raise FacebankError(f"{where}.markers: expected a list of marker names, got {m!r}")
    if m and len(set(m)) < 3:
        raise FacebankError(f"{where}.markers: need at least 3 distinct rigid markers for a head pose, got {m}")
    dup = next((x for x in m if m.count(x) > 1), None)
    if dup is not None:
        raise FacebankError(f"{where}.markers: {dup!r} appears twice, expected each rigid marker once")
    return tuple(m)


@dataclass(frozen=True)
class MarkerMap:
    """The user's marker map: entries in order, the model's units and where it came from.

    Attributes
    ----------
    markers : tuple of MarkerEntry
    units : str
        The model's units.
    source : str
    stabilise : tuple of str
        ``[stabilise] markers``: rigid head markers (take names); empty when none.
    registration : Registration or None
        ``[registration]``: its ``linear`` maps take axes onto model axes for every displacement.
    calibration : dict
        ``[calibration]``: what calibration recorded (kept as written; gains live on the markers).
    track : dict
        ``[track]``: what a tracker's map tells the tracker (``eye_corner_distance``, map units).
    axis_weights : tuple of 3 float
        ``axis_weights``: each axis's rows of the objective are weighted so (x, y, z), on top of the
        markers' weights; a monocular tracker's z (its depth guess) gets less than x and y.
    """

    markers: tuple[MarkerEntry, ...]
    units: str = "cm"
    source: str = "<memory>"
    extra: dict = field(default_factory=dict, compare=False, repr=False)
    stabilise: tuple[str, ...] = ()
    registration: Registration | None = field(default=None, compare=False)
    calibration: dict = field(default_factory=dict, compare=False, repr=False)
    track: dict = field(default_factory=dict, compare=False, repr=False)
    axis_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        # ``extra`` is the tables as read: each is checked and typed here, once; unknown ones are errors
        extra = dict(self.extra or {})
        for k in extra:
            if k not in MAP_TABLES:
                raise FacebankError(f"{self.source}: [{k}]: unknown table{did_you_mean(k, MAP_TABLES)}; "
                                    f"a map holds units, [markers.NAME] and {', '.join('[' + t + ']' for t in MAP_TABLES)}")
        if "stabilise" in extra and not self.stabilise:
            object.__setattr__(self, "stabilise", parse_stabilise(extra["stabilise"], f"{self.source}: stabilise"))
        if "registration" in extra and self.registration is None:
            object.__setattr__(self, "registration",
                               parse_registration(extra["registration"], f"{self.source}: registration"))
        if "calibration" in extra and not self.calibration:
            c = extra["calibration"]
            if not isinstance(c, Mapping):
                raise FacebankError(f"{self.source}: calibration: expected a table, got {c!r}")
            object.__setattr__(self, "calibration", dict(c))
        ratios = self.calibration.get("ratios", {}) if self.calibration else {}
        if not isinstance(ratios, Mapping):
            raise FacebankError(f"{self.source}: calibration.ratios: expected a table of marker = ratio, got {ratios!r}")
        names = set(self.names)
        for k, v in ratios.items():
            if k not in names:
                raise FacebankError(f"{self.source}: calibration.ratios.{k}: not a marker of the map"
                                    f"{did_you_mean(k, names)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise FacebankError(f"{self.source}: calibration.ratios.{k}: expected a number > 0, got {v!r}")
        response = self.calibration.get("response", {}) if self.calibration else {}
        if not isinstance(response, Mapping):
            raise FacebankError(f"{self.source}: calibration.response: expected a table of shape = [gain, offset], "
                                f"got {response!r}")
        for k, v in response.items():
            ok = (isinstance(v, (list, tuple)) and len(v) == 2
                  and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v))
            if not ok or v[0] <= 0:
                raise FacebankError(f"{self.source}: calibration.response.{k}: expected [gain, offset] with a gain > 0, "
                                    f"got {v!r}")
        if "track" in extra and not self.track:
            t = extra["track"]
            if not isinstance(t, Mapping) or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in t.values()):
                raise FacebankError(f"{self.source}: track: expected a table of finite numbers, got {t!r}")
            object.__setattr__(self, "track", dict(t))
        object.__setattr__(self, "stabilise", tuple(self.stabilise))
        tables: dict[str, Any] = {}
        if self.registration is not None:
            tables["registration"] = self.registration.to_dict()
        if self.stabilise:
            tables["stabilise"] = {"markers": list(self.stabilise)}
        if self.calibration:
            tables["calibration"] = dict(self.calibration)
        if self.track:
            tables["track"] = dict(self.track)
        object.__setattr__(self, "extra", tables)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.markers)

    @property
    def linear(self) -> np.ndarray | None:
        """The registration's displacement map (3, 3), or None (identity)."""
        return None if self.registration is None else self.registration.linear

    @property
    def ratios(self) -> dict:
        """``[calibration] ratios``: marker -> performer/character motion ratio m_k (absent: 1)."""
        r = self.calibration.get("ratios", {}) if self.calibration else {}
        return {str(k): float(v) for k, v in r.items()}

    @property
    def response(self) -> dict:
        """``[calibration] response``: expression -> (gain, offset) of the solve's output, w -> gain w + offset
        (fitted from an animator's poses, ``calibrate.fit_poses``); absent: (1, 0)."""
        r = self.calibration.get("response", {}) if self.calibration else {}
        return {str(k): (float(v[0]), float(v[1])) for k, v in r.items()}

    def bind(self, bank: Bank, names: tuple[str, ...] | list[str] | None = None) -> "Binding":
        """Check the map against ``bank`` and build the arrays of the solve.

        Parameters
        ----------
        bank : Bank
        names : sequence of str, optional
            Keep only these markers (for instance those the take carries), in map order.
        """
        keep = set(self.names if names is None else names)
        v = bank.n_vertices
        tri = []
        bary = []
        out_names = []
        weights = []
        gains = []
        spans = []
        onlys: list = []
        ratios = self.ratios
        seen: set[str] = set()
        for m in self.markers:
            where = f"{self.source}: markers.{m.name}"
            if m.name in seen:
                raise FacebankError(f"{where}: marker name appears twice")
            seen.add(m.name)
            if m.minus is not None:
                if m.vertex is None or not 1 <= len(m.minus) <= 2:
                    raise FacebankError(f"{where}: minus goes with vertex and lists one or two vertices, "
                                        f"got {list(m.minus)}")
                if any(not 0 <= x < v for x in (m.vertex, *m.minus)):
                    raise FacebankError(f"{where}: vertex {m.vertex} or minus {list(m.minus)} is out of range "
                                        f"0..{v - 1}")
                if len(m.minus) == 1:
                    t, b = (m.vertex, m.minus[0], m.minus[0]), (1.0, -1.0, 0.0)
                else:
                    t, b = (m.vertex, m.minus[0], m.minus[1]), (1.0, -0.5, -0.5)
            elif m.span:
                raise FacebankError(f"{where}: span goes with minus (a relative marker)")
            elif m.vertex is not None:
                if not 0 <= m.vertex < v:
                    raise FacebankError(f"{where}: vertex {m.vertex} is out of range 0..{v - 1}")
                t, b = (m.vertex, m.vertex, m.vertex), (1.0, 0.0, 0.0)
            else:
                if m.face is not None:
                    nf = len(bank.face_sizes)
                    if not 0 <= m.face < nf:
                        raise FacebankError(f"{where}: face {m.face} is out of range 0..{nf - 1}")
                    t = tuple(int(x) for x in bank.triangles[np.searchsorted(bank.tri_face, m.face)])
                else:
                    t = m.triangle  # type: ignore[assignment]
                    if t is None or any(not 0 <= x < v for x in t):
                        raise FacebankError(f"{where}: triangle {t} has a vertex out of range 0..{v - 1}")
                b = m.barycentric if m.barycentric is not None else (1 / 3, 1 / 3, 1 / 3)
                check_barycentric(b, where)
            if not (np.isfinite(m.weight) and m.weight >= 0):
                raise FacebankError(f"{where}: weight must be a finite number >= 0, got {m.weight}")
            if len(m.gain) != 3 or not np.all(np.isfinite(m.gain)):
                raise FacebankError(f"{where}: gain must be 3 finite numbers, got {list(m.gain)}")
            if m.name not in keep:  # every entry is checked, only the kept ones are bound
                continue
            tri.append(t)
            bary.append(b)
            out_names.append(m.name)
            weights.append(m.weight)
            gains.append(m.gain)
            spans.append(bool(m.span))
            onlys.append(tuple(m.only) if m.only else None)
        rel = np.asarray([abs(sum(b)) < 0.5 for b in bary], dtype=bool)
        return Binding(
            names=tuple(out_names),
            triangles=np.asarray(tri, dtype=np.int32).reshape(-1, 3),
            barycentric=np.asarray(bary, dtype=np.float64).reshape(-1, 3),
            weights=np.asarray(weights, dtype=np.float64),
            gains=np.asarray(gains, dtype=np.float64).reshape(-1, 3),
            source=self.source,
            scales=np.asarray([ratios.get(n, 1.0) for n in out_names], dtype=np.float64),
            relative=rel if rel.any() else None,
            axis_weights=np.asarray(self.axis_weights, dtype=np.float64),
            spans=np.asarray(spans, dtype=bool) if any(spans) else None,
            only=tuple(onlys) if any(o is not None for o in onlys) else None,
        )


@dataclass(frozen=True, eq=False)
class Binding:
    """A marker map checked against a bank: K bound model points.

    Attributes
    ----------
    names : tuple of str, length K
    triangles : ndarray of shape (K, 3), int32
        Vertex indices of each bound point (a vertex binding repeats the vertex).
    barycentric : ndarray of shape (K, 3), float64
        Barycentric coordinates on ``triangles``.
    weights : ndarray of shape (K,), float64
        Marker importance w_k (multiplies the marker's residual rows).
    gains : ndarray of shape (K, 3), float64
        Per-axis gain on the marker's displacement.
    scales : ndarray of shape (K,), float64, or None
        The performer/character motion ratio m_k of each marker (``[calibration] ratios``): the solve
        explains the marker's displacement by m_k times the bank's motion there (``design``); the rebuilt
        face uses the bank as it is. None: all 1.
    relative : ndarray of shape (K,), bool, or None
        Relative markers (``MarkerEntry.minus``): ``points`` gives a vector between model points for them
        (their barycentric coordinates sum to 0), not a position. None: none.
    spans : ndarray of shape (K,), bool, or None
        Relative markers that span an opening (``MarkerEntry.span``). None: none.
    axis_weights : ndarray of shape (3,), or None
        The map's per-axis row weights (``MarkerMap.axis_weights``). None: all 1.
    only : tuple (length K) of tuples of str or None, or None
        Per marker, the expressions (names or globs) it measures (``MarkerEntry.only``). None: all.
    """

    names: tuple[str, ...]
    triangles: np.ndarray
    barycentric: np.ndarray
    weights: np.ndarray
    gains: np.ndarray
    source: str = "<memory>"
    scales: np.ndarray | None = None
    relative: np.ndarray | None = None
    spans: np.ndarray | None = None
    axis_weights: np.ndarray | None = None
    only: tuple | None = None

    @property
    def positional(self) -> np.ndarray:
        """(K,) bool: the markers that stand for a point of the face (not relative ones)."""
        return np.ones(len(self.names), bool) if self.relative is None else ~self.relative

    def anchor_points(self, positions: np.ndarray) -> np.ndarray:
        """Where each marker sits on the face, (..., K, 3): its bound point; a relative marker's own
        ``vertex`` (an eyelid's opening is drawn at the upper lid, moving as the opening changes)."""
        p = self.points(positions)
        if self.relative is not None:
            p[..., self.relative, :] = np.asarray(positions, dtype=np.float64)[..., self.triangles[self.relative, 0], :]
        return p

    def as_points(self) -> "Binding":
        """The same markers with each relative one bound to its own vertex (``anchor_points``): the control
        points of a mask, which stand for places on the face, not for measurements between them."""
        if self.relative is None:
            return self
        tri, bary = self.triangles.copy(), self.barycentric.copy()
        tri[self.relative] = self.triangles[self.relative, :1]
        bary[self.relative] = (1.0, 0.0, 0.0)
        return dataclasses.replace(self, triangles=tri, barycentric=bary, relative=None, spans=None)

    def rigid_points(self, positions: np.ndarray) -> np.ndarray:
        """The bound points for the rigid nuisance columns (``solve.rigid_columns``): (K, 3), or with
        relative markers (K, 4) homogeneous, the 4th column 1 for a point and 0 for a vector."""
        p = self.points(positions)
        if self.relative is None:
            return p
        return np.concatenate([p, (~self.relative).astype(np.float64)[:, None]], axis=1)

    @property
    def n_markers(self) -> int:
        return len(self.names)

    @classmethod
    def from_vertices(cls, vertices, names=None, weights=None) -> "Binding":
        """A binding of K markers to K vertices (handy for synthetic tests)."""
        vertices = np.asarray(vertices, dtype=np.int32)
        k = len(vertices)
        return cls(
            names=tuple(names) if names is not None else tuple(f"m{i}" for i in range(k)),
            triangles=np.repeat(vertices[:, None], 3, axis=1),
            barycentric=np.tile([1.0, 0.0, 0.0], (k, 1)),
            weights=np.ones(k) if weights is None else np.asarray(weights, dtype=np.float64),
            gains=np.ones((k, 3)),
        )

    def points(self, positions: np.ndarray) -> np.ndarray:
        """Sample bound points from per-vertex data.

        positions : ndarray of shape (..., V, 3) -> ndarray of shape (..., K, 3), float64
        """
        p = np.asarray(positions, dtype=np.float64)[..., self.triangles, :]  # (..., K, 3, 3)
        return np.einsum("...kcd,kc->...kd", p, self.barycentric)

    def design(self, bank: Bank, dims: int = 3) -> np.ndarray:
        """The bank's deltas at the bound points, times each marker's motion ratio: A of shape (K*D, N), float64.

        Row k*D + d is marker k, axis d (x, y, z; D = 2 keeps x and y).
        """
        a = self.points(bank.deltas)[:, :, :dims]  # (N, K, D)
        if self.scales is not None:
            a = a * self.scales[None, :, None]
        if self.only is not None:
            a = a * self.sees(bank.names).T[:, :, None]
        return np.ascontiguousarray(a.reshape(bank.n_expressions, -1).T)

    def sees(self, names) -> np.ndarray:
        """(K, N) float64: 1 where marker k measures expression n (``MarkerEntry.only``), else 0."""
        from fnmatch import fnmatchcase

        out = np.ones((self.n_markers, len(names)))
        for k, pats in enumerate(self.only or ()):
            if pats is not None:
                yes = [p for p in pats if not p.startswith("!")]
                no = [p[1:] for p in pats if p.startswith("!")]
                out[k] = [(not yes or any(fnmatchcase(n, p) for p in yes)) and not any(fnmatchcase(n, p) for p in no)
                          for n in names]
        return out

    def row_weights(self, dims: int = 3) -> np.ndarray:
        """Per-row weights of W, shape (K*D,), marker-major: the marker's weight times its axis's."""
        rw = np.repeat(self.weights, dims)
        if self.axis_weights is not None:
            rw = rw * np.tile(self.axis_weights[:dims], len(self.weights))
        return rw

    def subset(self, names) -> "Binding":
        """Only the named markers, in the given order."""
        idx = [self.names.index(n) for n in names]
        return Binding(tuple(self.names[i] for i in idx), self.triangles[idx], self.barycentric[idx],
                       self.weights[idx], self.gains[idx], self.source,
                       None if self.scales is None else self.scales[idx],
                       None if self.relative is None or not self.relative[idx].any() else self.relative[idx],
                       None if self.spans is None or not self.spans[idx].any() else self.spans[idx],
                       self.axis_weights, None if self.only is None else tuple(self.only[i] for i in idx))
