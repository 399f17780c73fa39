"""A character file: one TOML file holds everything that makes a bank into a performable character.

The bank source, the marker map, per-expression bounds and rest values, expressions left out, splits,
sub-banks, virtual markers, accessories, eyelids, filters and stabilisation markers. ``load_character``
reads and validates the file once — every error names the file and the key path, with expected vs
found, e.g. ``hero.toml: accessories.teeth.drivers[2]: unknown expression "smlie" (did you mean
"smile"?)`` — and returns a frozen ``Character``. Relative paths are resolved against the file's folder.

Schema (every table but the bank and the markers is optional)::

    name = "hero"                       # default: the file's stem
    units = "cm"                        # model units, for an inline map
    map = "hero-map.toml"               # a marker map file ... or inline [markers.NAME] tables below

    [bank]
    source = "../data/ict-facekit"      # folder of OBJs (one expression a file) or a .glb/.gltf
    neutral = "generic_neutral_mesh"    # the neutral's file stem (OBJ folders; default "neutral")
    leave_out = ["PupilDilate_L", "PupilDilate_R"]   # expressions dropped from the character

    [markers.Chin]                      # inline map: the same schema as a map file
    vertex = 1234
    weight = 1.0
    [markers.MouthCorner_L]
    triangle = [10, 11, 12]
    barycentric = [0.2, 0.3, 0.5]

    [bounds]                            # per expression (a split one's name covers both halves)
    jawOpen = { hi = 0.9 }
    mouthPucker_L = { lo = 0.0, hi = 1.0, rest = 0.0 }

    [split]                             # one shape -> X_L + X_R, summing exactly to X
    expressions = ["mouthPucker"]
    unsplittable = ["jawOpen"]          # asking to split one of these is an error
    width = 1.0                         # blend band across the plane, model units
    plane = { point = [0, 0, 0], normal = [1, 0, 0] }  # default: the neutral's symmetry plane; the
                                        # normal points to the _L side (the character's left)

    [solve]
    dims = 3                            # 3, or 2 (x and y only)
    method = "auto"                     # "auto" | "normal" | "lsq"
    smoothness = 0.0                    # temporal term mu

    [filter]                            # stored and checked here; the pipeline applies it
    lowpass_hz = 8.0                    # offline zero-phase low-pass (none when absent)
    causal = "one-euro"                 # live: "one-euro" | "kalman" | "none"
    min_cutoff = 1.0                    # one-euro parameters (Hz, -, Hz)
    beta = 0.007
    d_cutoff = 1.0
    max_gap = 10                        # frames bridged by prediction
    # accel_std, noise_std              # kalman parameters

    [stabilise]
    markers = ["Head_L", "Head_R", "Head_M", "NoseTop"]   # rigid head markers (take names)

    [virtual]                           # virtual markers that follow real ones (extra solve rows)
    vertices = [5012, 5013]             # chosen vertices, each inside a zone ...
    per_zone = 2                        # ... and/or this many spread over each zone
    [[virtual.zones]]
    marker = "MouthCorner_L"            # a real marker of the map
    radii = [1.0, 0.6, 0.6]             # ellipsoid semi-axes, model units
    offset = [0.0, 0.0, 0.0]            # centre relative to the marker's bound point
    rotate = [0.0, 0.0, 30.0]           # orientation, degrees, x-y-z Euler angles (extrinsic)
    falloff = "gaussian"                # "gaussian" | "linear" | "smooth" | "constant"
    sigma = 0.5
    weight = 0.5                        # row weight of the virtual markers it drives

    [subbanks.mouth]                    # regions solved on their own, blended per vertex
    markers = ["Chin", "MouthCorner_L"]
    expressions = ["jawOpen", "mouthSmile_L"]
    vertices = [1, 2, 3]                # core vertices, and/or
    ranges = [[4000, 5000]]             # half-open vertex ranges, and/or
    spheres = [{ centre = [0, -4, 10], radius = 3 }]
    # paint = "mouth.npy"               # or painted weights: .npy or text, one number per vertex
    border = 1.0                        # soft overlap grown around the core, model units

    [accessories.teeth]                 # an accessory bank driven by the face
    kind = "bank"
    source = "teeth"                    # folder of OBJs or .glb
    neutral = "teeth_neutral"
    bounds = { open = { hi = 1.0 } }
    [[accessories.teeth.drivers]]
    target = "open"                     # an expression of the teeth bank
    sources = { jawOpen = 1.0, mouthClose = -0.5 }   # face expressions or "<accessory>.<expression>"

    [accessories.eyeball_L]             # a rigid item
    kind = "rigid"
    anchors = [3411, 3412, 3420]        # face vertices it follows (>= 3)
    ranges = [[21000, 21500]]           # the bank's own vertices it moves, or
    # mesh = "glasses.obj"              # a separate mesh

    [eyelids.left]
    top = "LidUpper_L"                  # markers
    bottom = "LidLower_L"
    open = 1.05                         # calibrated lid distances, model units (default: the
    closed = 0.10                       #   neutral's and the closed shape's bound points)
    shapes = [{ at = 0.0, expression = "eyeBlink_L" }, { at = 0.5, expression = "eyeHalf_L" },
              { at = 1.0 }]             # 2-5 keys; no expression = the neutral
    overrides = ["eyeBlink_L"]          # solved weights replaced (default: the shapes' expressions)

Banks. ``Character.bank`` is the source bank as loaded. ``character_bank()`` is it after ``leave_out``,
splits and ``[bounds]``; ``solve_bank()`` is that minus the eyelid in-between shapes (keys strictly
between 0 and 1), which only the eyelid control drives. ``rig()`` turns the solver's weights into
the character's outputs (face weights with eyelid overrides, accessory weights, rigid transforms);
``animate(displacements)`` runs solve + rig for a frame or a take.

Sub-banks. With ``[subbanks]`` the face's weights are the blended bank's, named
``<region>.<expression>``; accessory drivers name those, or the plain expression (its first region),
and an eyelid overrides its expressions in every region that solves them.

Stabilisation markers given here are also written into ``marker_map.extra["stabilise"]``, where the
offline pipeline looks for them; without ``[stabilise]`` the map file's own table is used.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerMap
from .errors import FacebankError

__all__ = ["Character", "load_character", "parse_character", "BankSource", "SplitSpec", "SubBankSpec",
           "VirtualSpec", "RigidSpec", "AccessorySpec", "FilterSpec", "SolveSpec", "EyelidSpec"]

_TOP = {"name", "units", "map", "bank", "markers", "bounds", "split", "solve", "filter", "stabilise",
        "virtual", "subbanks", "accessories", "eyelids"}


# ------------------------------------------------------------------------------------------------
# specs: the file's content, checked for types and shapes
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BankSource:
    """Where a bank comes from: ``path`` (folder of OBJs or .glb/.gltf) and the neutral's stem."""

    path: Path
    neutral: str = "neutral"


@dataclass(frozen=True)
class SplitSpec:
    """``[split]``: expressions to split, those that may not be, the blend band and the plane."""

    expressions: tuple[str, ...] = ()
    unsplittable: tuple[str, ...] = ()
    width: float = 1.0
    point: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None


@dataclass(frozen=True, eq=False)
class SubBankSpec:
    """``[subbanks.NAME]``: a region's markers, expressions and vertex selection."""

    name: str
    markers: tuple[str, ...]
    expressions: tuple[str, ...]
    vertices: np.ndarray | None = None
    paint: np.ndarray | None = None
    border: float = 1.0


@dataclass(frozen=True)
class VirtualSpec:
    """``[virtual]``: zones and the chosen virtual marker vertices."""

    zones: tuple = ()
    vertices: tuple[int, ...] = ()
    per_zone: int = 0


@dataclass(frozen=True, eq=False)
class RigidSpec:
    """``[accessories.NAME]`` with ``kind = "rigid"``."""

    name: str
    anchors: np.ndarray
    vertices: np.ndarray | None = None
    mesh: Path | None = None


@dataclass(frozen=True)
class AccessorySpec:
    """``[accessories.NAME]`` with ``kind = "bank"``."""

    name: str
    source: BankSource
    drivers: tuple = ()
    bounds: tuple[tuple[str, float | None, float | None, float | None], ...] = ()


@dataclass(frozen=True)
class FilterSpec:
    """``[filter]``: offline low-pass cut-off and the live causal filter with its parameters."""

    lowpass_hz: float | None = None
    causal: str = "none"
    params: tuple[tuple[str, float], ...] = ()

    def options(self) -> dict[str, float]:
        """The causal filter's keyword arguments (``OneEuro(**options)`` / ``ConstantVelocityKalman``)."""
        return dict(self.params)


@dataclass(frozen=True)
class SolveSpec:
    """``[solve]``: the solver's options."""

    dims: int = 3
    method: str = "auto"
    smoothness: float = 0.0


@dataclass(frozen=True)
class EyelidSpec:
    """``[eyelids.NAME]`` before calibration defaults are filled in (open/closed None: from the bank)."""

    name: str
    top: str
    bottom: str
    shapes: tuple = ()
    open: float | None = None
    closed: float | None = None
    overrides: tuple[str, ...] = ()


# ------------------------------------------------------------------------------------------------
# the character
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Character:
    """One performable character, as read from its TOML file.

    Attributes
    ----------
    name : str
    path : Path or None
        The file (None when parsed from memory).
    bank : Bank
        The source bank, as loaded (all expressions, their own bounds).
    bank_source : BankSource
    marker_map : MarkerMap
    leave_out : tuple of str
    bounds : tuple of (name, lo, hi, rest)
        ``[bounds]``, None where a value is not given.
    split : SplitSpec
    solve : SolveSpec
    filter : FilterSpec
    stabilise : tuple of str
    virtual : VirtualSpec or None
    subbanks : tuple of SubBankSpec
    rigid : tuple of RigidItem
    accessories : tuple of AccessoryBank
    eyelids : tuple of Eyelid
    """

    name: str
    path: Path | None
    bank: Bank
    bank_source: BankSource
    marker_map: MarkerMap
    leave_out: tuple[str, ...] = ()
    bounds: tuple[tuple[str, float | None, float | None, float | None], ...] = ()
    split: SplitSpec = field(default_factory=SplitSpec)
    solve: SolveSpec = field(default_factory=SolveSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    stabilise: tuple[str, ...] = ()
    virtual: VirtualSpec | None = None
    subbanks: tuple[SubBankSpec, ...] = ()
    rigid: tuple = ()
    accessories: tuple = ()
    eyelids: tuple = ()

    # -- banks -------------------------------------------------------------------------------
    @cached_property
    def _character_bank(self) -> Bank:
        bank = self.bank
        if self.leave_out:
            bank = bank.subset([n for n in bank.names if n not in set(self.leave_out)])
        bank = _apply_bounds(bank, self.bounds)  # bounds on source names before the split: halves inherit
        if self.split.expressions:
            from .rig.split import Plane, split_expressions

            plane = None if self.split.point is None else Plane(self.split.point, self.split.normal)
            bank = split_expressions(bank, self.split.expressions, plane=plane, width=self.split.width,
                                     unsplittable=self.split.unsplittable)
            bank = _apply_bounds(bank, self.bounds, skip_missing=True)
        return bank

    def character_bank(self) -> Bank:
        """The source bank after ``leave_out``, splits and ``[bounds]``: what the face's weights index."""
        return self._character_bank

    @cached_property
    def _solve_bank(self) -> Bank:
        bank = self._character_bank
        drop = set(self.inbetweens)
        return bank if not drop else bank.subset([n for n in bank.names if n not in drop])

    def solve_bank(self) -> Bank:
        """``character_bank()`` minus the eyelid in-between shapes: the bank the solver sees."""
        return self._solve_bank

    @property
    def inbetweens(self) -> tuple[str, ...]:
        """Eyelid shapes strictly between closed and open, driven only by the eyelid control."""
        out: list[str] = []
        for lid in self.eyelids:
            out += [s.expression for s in lid.shapes if s.expression and 0.0 < s.at < 1.0
                    and s.expression not in out]
        return tuple(out)

    # -- markers -------------------------------------------------------------------------------
    def binding(self, names: Sequence[str] | None = None) -> Binding:
        """The marker map bound to the character's bank (real markers; ``names`` keeps only those)."""
        return self.marker_map.bind(self._character_bank, names)

    @cached_property
    def _virtual(self):
        if self.virtual is None:
            return None
        from .rig.virtual import VirtualMarkers

        return VirtualMarkers.build(self._character_bank, self.binding(), self.virtual.zones,
                                    vertices=self.virtual.vertices or None, per_zone=self.virtual.per_zone)

    def virtual_markers(self):
        """The ``VirtualMarkers`` of ``[virtual]`` built on the full binding, or None."""
        return self._virtual

    def solve_binding(self) -> Binding:
        """The binding the solver uses: the real markers, then the virtual ones."""
        b = self.binding()
        return b if self._virtual is None else self._virtual.extend(b)

    def solve_displacements(self, real: np.ndarray) -> np.ndarray:
        """Real marker displacements (..., K, D) -> the solver's (..., K + J, D) with virtual markers."""
        return np.asarray(real, dtype=np.float64) if self._virtual is None else self._virtual.augment(real)

    def animate(self, displacements: np.ndarray, *, solver=None):
        """Solve and rig: real marker displacements -> (solver weights, RigOutput).

        Parameters
        ----------
        displacements : ndarray of shape (T, K, D) or (K, D)
            The real markers' displacements from the neutral (``binding()`` order, gains applied, model
            units; NaN where missing); D = ``solve.dims``.
        solver : Solver, optional
            A prepared ``solver()`` to reuse (ignored with sub-banks, which keep their own).

        Returns
        -------
        weights : ndarray of shape (T, N_solve) or (N_solve,), float64 — the solver's weights
        out : RigOutput — face weights (``rig().bank`` order), accessories, transforms, openings
        """
        e = np.asarray(displacements, dtype=np.float64)
        single = e.ndim == 2
        frames = e[None] if single else e
        k = self.marker_map.bind(self._character_bank).n_markers
        if frames.ndim != 3 or frames.shape[1] != k or frames.shape[2] != self.solve.dims:
            raise FacebankError(f"{self.name}: expected displacements of shape (T, {k}, {self.solve.dims}), "
                                f"got {e.shape}")
        flat = self.solve_displacements(frames).reshape(len(frames), -1)
        opts = {"method": self.solve.method, "smoothness": self.solve.smoothness}
        if self._subbanks is not None:
            w = self._subbanks.solve_take(flat, self.solve_binding().names, dims=self.solve.dims, **opts)
        else:
            w = (solver or self.solver()).solve_take(flat).weights
        w = w[0] if single else w
        return w, self._rig.evaluate(w, e)

    @cached_property
    def _rig(self):
        return self.rig()

    # -- prepared objects --------------------------------------------------------------------
    @cached_property
    def _subbanks(self):
        if not self.subbanks:
            return None
        from .rig.subbank import Region, SubBanks

        regions = [Region(name=s.name, markers=s.markers, expressions=s.expressions, vertices=s.vertices,
                          paint=s.paint, border=s.border) for s in self.subbanks]
        return SubBanks.build(self._solve_bank, self.solve_binding(), regions)

    def sub_banks(self):
        """The ``SubBanks`` of ``[subbanks]`` on the solve bank, or None."""
        return self._subbanks

    def solver(self):
        """A ``Solver`` for the solve bank and ``solve_binding()`` with the ``[solve]`` options."""
        from .solve import Solver

        return Solver.from_binding(self._solve_bank, self.solve_binding(), dims=self.solve.dims,
                                   method=self.solve.method, smoothness=self.solve.smoothness)

    def rig(self):
        """The ``Rig`` that turns the solver's weights into face, accessory and rigid outputs.

        Without sub-banks the solver's weights are in ``solve_bank().names`` order and the face bank is
        ``character_bank()``; with sub-banks both are the blended bank's (``sub_banks().bank``).
        """
        from .rig import EyelidShape, Rig

        sb = self._subbanks
        face = self._character_bank if sb is None else sb.bank
        solve_names = self._solve_bank.names if sb is None else sb.bank.names
        lids = list(self.eyelids)
        if sb is not None:
            # an eyelid drives the expression in every region that solves it
            lids = []
            for lid in self.eyelids:
                for r in sb.regions:
                    shapes = tuple(EyelidShape(s.at, None if s.expression is None else f"{r.name}.{s.expression}")
                                   for s in lid.shapes)
                    over = tuple(f"{r.name}.{n}" for n in lid.overrides)
                    if all(n in face.names for n in over) and over:
                        if all(s.expression is None or s.expression in face.names for s in shapes):
                            lids.append(dataclasses.replace(lid, name=f"{lid.name}@{r.name}", shapes=shapes,
                                                            overrides=over))
        with _prefix(self.path):
            return Rig(face, self.binding(), solve_names=solve_names, accessories=self.accessories,
                       rigid=self.rigid, eyelids=lids)

    def diagnose(self, **options):
        """``diagnostics.diagnose`` of the solve bank under the solve binding."""
        from .diagnostics import diagnose

        return diagnose(self._solve_bank, self.solve_binding(), dims=self.solve.dims, **options)


def _apply_bounds(bank: Bank, bounds, *, skip_missing: bool = False) -> Bank:
    if not bounds:
        return bank
    lo, hi, rest = bank.lo.copy(), bank.hi.copy(), bank.rest.copy()
    pos = {n: i for i, n in enumerate(bank.names)}
    for name, l, h, r in bounds:
        if name not in pos:
            continue  # validated on load: a split half, applied after the split
        i = pos[name]
        if l is not None:
            lo[i] = l
        if h is not None:
            hi[i] = h
        if r is not None:
            rest[i] = r
    return bank.with_bounds(lo, hi, np.clip(rest, lo, hi))


# ------------------------------------------------------------------------------------------------
# loading and validation
# ------------------------------------------------------------------------------------------------

@contextmanager
def _prefix(path: Path | None):
    """Re-raise FacebankErrors from the rig's constructors with the file name in front."""
    try:
        yield
    except FacebankError as exc:
        msg = str(exc)
        if path is not None and not msg.startswith(str(path)):
            raise FacebankError(f"{path}: {msg}") from None
        raise


def _hint(name: str, pool) -> str:
    near = difflib.get_close_matches(str(name), [str(p) for p in pool], n=1)
    return f' (did you mean "{near[0]}"?)' if near else ""


class _Ctx:
    """Type checks that name the file and the key path."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str):
        raise FacebankError(f"{self.source}: {where}: {msg}")

    def table(self, value: Any, where: str, keys: set[str] | None = None) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(where, f"expected a table, got {type(value).__name__} {value!r}")
        if keys is not None:
            for k in value:
                if k not in keys:
                    self.fail(f"{where}.{k}" if where else k,
                              f"unknown key{_hint(k, keys)}; expected one of {', '.join(sorted(keys))}")
        return value

    def num(self, value: Any, where: str, *, lo: float | None = None, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            self.fail(where, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            self.fail(where, f"expected a number > 0, got {value!r}")
        if lo is not None and value < lo:
            self.fail(where, f"expected a number >= {lo:g}, got {value!r}")
        return float(value)

    def int_(self, value: Any, where: str, *, lo: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(where, f"expected an integer, got {value!r}")
        if lo is not None and value < lo:
            self.fail(where, f"expected an integer >= {lo}, got {value!r}")
        return int(value)

    def str_(self, value: Any, where: str, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str):
            self.fail(where, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(where, f"expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        return value

    def strs(self, value: Any, where: str) -> tuple[str, ...]:
        if not isinstance(value, list):
            self.fail(where, f"expected a list of strings, got {value!r}")
        for i, x in enumerate(value):
            if not isinstance(x, str):
                self.fail(f"{where}[{i}]", f"expected a string, got {x!r}")
        return tuple(value)

    def vec(self, value: Any, n: int, where: str) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != n:
            self.fail(where, f"expected a list of {n} numbers, got {value!r}")
        return tuple(self.num(x, f"{where}[{i}]") for i, x in enumerate(value))

    def ints(self, value: Any, where: str, v: int) -> np.ndarray:
        if not isinstance(value, list):
            self.fail(where, f"expected a list of vertex indices, got {value!r}")
        out = [self.int_(x, f"{where}[{i}]") for i, x in enumerate(value)]
        for i, x in enumerate(out):
            if not 0 <= x < v:
                self.fail(f"{where}[{i}]", f"vertex {x} is out of range 0..{v - 1}")
        return np.asarray(out, dtype=np.int32)

    def name_in(self, name: str, pool: Sequence[str], where: str, what: str = "expression") -> str:
        if name not in pool:
            self.fail(where, f'unknown {what} "{name}"{_hint(name, pool)}')
        return name


def _resolve(base: Path, p: str) -> Path:
    q = Path(os.path.expanduser(p))
    return q if q.is_absolute() else base / q


def _load_source(src: BankSource, units: str, ctx: _Ctx, where: str) -> Bank:
    path = src.path
    if path.is_dir():
        from .formats.obj import load_bank

        return load_bank(path, neutral=src.neutral)
    if path.suffix.lower() in (".glb", ".gltf") and path.is_file():
        from .formats.gltf import read_bank_gltf

        return read_bank_gltf(path, units=units)
    if not path.exists():
        ctx.fail(where, f"{path} does not exist (expected a folder of OBJs or a .glb/.gltf file)")
    ctx.fail(where, f"{path}: expected a folder of OBJs or a .glb/.gltf file")


def _bank_source(t: Mapping, where: str, base: Path, ctx: _Ctx) -> BankSource:
    if "source" not in t:
        ctx.fail(f"{where}.source", "missing: the bank's folder of OBJs or .glb file")
    return BankSource(path=_resolve(base, ctx.str_(t["source"], f"{where}.source")),
                      neutral=ctx.str_(t.get("neutral", "neutral"), f"{where}.neutral"))


def _bounds(t: Any, where: str, names: Sequence[str], ctx: _Ctx):
    ctx.table(t, where)
    out = []
    for name, spec in t.items():
        w = f"{where}.{name}"
        ctx.name_in(name, names, w)
        ctx.table(spec, w, {"lo", "hi", "rest"})
        vals = [None if k not in spec else ctx.num(spec[k], f"{w}.{k}") for k in ("lo", "hi", "rest")]
        if vals[0] is not None and vals[1] is not None and vals[0] > vals[1]:
            ctx.fail(w, f"lo {vals[0]} > hi {vals[1]}")
        out.append((name, *vals))
    return tuple(out)


def load_character(path: str | os.PathLike, *, bank: Bank | None = None) -> Character:
    """Read and validate a character file.

    Parameters
    ----------
    path : path of the TOML file
    bank : Bank, optional
        Use this already-loaded bank instead of loading ``[bank].source`` (its ``neutral`` and
        ``source`` keys are still checked for type, not for existence).

    Raises FacebankError naming the file and key path at the first problem.
    """
    from .formats.maptoml import read_toml

    path = Path(path)
    return parse_character(read_toml(path), source=str(path), base=path.parent, bank=bank, path=path)


def parse_character(data: Mapping[str, Any], *, source: str = "<character>", base: str | os.PathLike = ".",
                    bank: Bank | None = None, path: Path | None = None) -> Character:
    """Build a Character from parsed TOML ``data`` (see the module docstring); paths relative to ``base``."""
    from .formats.maptoml import parse_map, read_map
    from .rig.accessory import AccessoryBank, Driver, RigidItem
    from .rig.eyelid import Eyelid, EyelidShape
    from .rig.virtual import FALLOFFS, Zone

    ctx = _Ctx(source)
    base = Path(base)
    ctx.table(data, "", _TOP)
    name = ctx.str_(data.get("name", path.stem if path else "character"), "name")

    # -- bank ----------------------------------------------------------------------------------
    if "bank" not in data:
        ctx.fail("bank", "missing: a [bank] table with source = folder of OBJs or .glb file")
    bt = ctx.table(data["bank"], "bank", {"source", "neutral", "leave_out"})
    bank_source = _bank_source(bt, "bank", base, ctx)

    # -- map -----------------------------------------------------------------------------------
    if "map" in data and "markers" in data:
        ctx.fail("map", "give either map = FILE or inline [markers.NAME] tables, not both")
    if "map" in data:
        mpath = _resolve(base, ctx.str_(data["map"], "map"))
        if not mpath.is_file():
            ctx.fail("map", f"{mpath} does not exist")
        mmap = read_map(mpath)
        if "units" in data and data["units"] != mmap.units:
            ctx.fail("units", f"the character says {data['units']!r} but {mpath} says {mmap.units!r}")
    elif "markers" in data:
        inline = {"units": data.get("units", "cm"), "markers": data["markers"]}
        mmap = parse_map(inline, source=source, base="markers")
    else:
        ctx.fail("map", "missing: give map = FILE or inline [markers.NAME] tables")

    if bank is None:
        bank = _load_source(bank_source, mmap.units, ctx, "bank.source")
    src_names = bank.names
    with _prefix(Path(source)):
        mmap.bind(bank)  # vertex ranges, barycentrics, duplicates: the map's own messages
    markers = mmap.names

    leave_out = ctx.strs(bt.get("leave_out", []), "bank.leave_out")
    for i, n in enumerate(leave_out):
        ctx.name_in(n, src_names, f"bank.leave_out[{i}]")
    kept = [n for n in src_names if n not in set(leave_out)]
    if not kept:
        ctx.fail("bank.leave_out", "leaves no expression")

    # -- split ---------------------------------------------------------------------------------
    split = SplitSpec()
    if "split" in data:
        st = ctx.table(data["split"], "split", {"expressions", "unsplittable", "width", "plane"})
        exprs = ctx.strs(st.get("expressions", []), "split.expressions")
        unspl = ctx.strs(st.get("unsplittable", []), "split.unsplittable")
        for i, n in enumerate(unspl):
            ctx.name_in(n, src_names, f"split.unsplittable[{i}]")
        for i, n in enumerate(exprs):
            w = f"split.expressions[{i}]"
            if n in leave_out:
                ctx.fail(w, f'"{n}" is left out (bank.leave_out)')
            ctx.name_in(n, kept, w)
            if n in unspl:
                ctx.fail(w, f'"{n}" is marked unsplittable')
            if exprs.count(n) > 1:
                ctx.fail(w, f'"{n}" is listed twice')
            for half in (f"{n}_L", f"{n}_R"):
                if half in kept:
                    ctx.fail(w, f'cannot split "{n}": the bank already has "{half}"')
        width = ctx.num(st.get("width", 1.0), "split.width", lo=0.0)
        point = normal = None
        if "plane" in st:
            pt = ctx.table(st["plane"], "split.plane", {"point", "normal"})
            for k in ("point", "normal"):
                if k not in pt:
                    ctx.fail(f"split.plane.{k}", "missing")
            point = ctx.vec(pt["point"], 3, "split.plane.point")
            normal = ctx.vec(pt["normal"], 3, "split.plane.normal")
            if not np.any(normal):
                ctx.fail("split.plane.normal", "must not be zero")
        split = SplitSpec(expressions=exprs, unsplittable=unspl, width=width, point=point, normal=normal)
    halves = [h for n in split.expressions for h in (f"{n}_L", f"{n}_R")]
    char_names = [h for n in kept for h in ((f"{n}_L", f"{n}_R") if n in split.expressions else (n,))]

    bounds = _bounds(data.get("bounds", {}), "bounds", kept + halves, ctx) if "bounds" in data else ()

    # -- solve, filter, stabilise --------------------------------------------------------------
    sv = ctx.table(data.get("solve", {}), "solve", {"dims", "method", "smoothness"})
    dims = ctx.int_(sv.get("dims", 3), "solve.dims")
    if dims not in (2, 3):
        ctx.fail("solve.dims", f"expected 2 or 3, got {dims}")
    solve = SolveSpec(dims=dims,
                      method=ctx.str_(sv.get("method", "auto"), "solve.method", ("auto", "normal", "lsq")),
                      smoothness=ctx.num(sv.get("smoothness", 0.0), "solve.smoothness", lo=0.0))
    ft = ctx.table(data.get("filter", {}), "filter",
                   {"lowpass_hz", "causal", "min_cutoff", "beta", "d_cutoff", "max_gap", "accel_std", "noise_std"})
    causal = ctx.str_(ft.get("causal", "none"), "filter.causal", ("one-euro", "kalman", "none"))
    allowed = {"one-euro": ("min_cutoff", "beta", "d_cutoff", "max_gap"),
               "kalman": ("accel_std", "noise_std", "max_gap"), "none": ()}[causal]
    params = []
    for k in ("min_cutoff", "beta", "d_cutoff", "max_gap", "accel_std", "noise_std"):
        if k in ft:
            if k not in allowed:
                ctx.fail(f"filter.{k}", f"is not a parameter of causal = {causal!r}"
                         + (f" (its parameters: {', '.join(allowed)})" if allowed else ""))
            if k == "max_gap":
                params.append((k, ctx.int_(ft[k], f"filter.{k}", lo=0)))
            else:
                params.append((k, ctx.num(ft[k], f"filter.{k}", lo=0.0 if k == "beta" else None,
                                          positive=k != "beta")))
    lowpass = None if "lowpass_hz" not in ft else ctx.num(ft["lowpass_hz"], "filter.lowpass_hz", positive=True)
    filt = FilterSpec(lowpass_hz=lowpass, causal=causal, params=tuple(params))
    stt = ctx.table(data.get("stabilise", {}), "stabilise", {"markers"})
    stabilise = ctx.strs(stt.get("markers", []), "stabilise.markers")
    if stabilise and len(stabilise) < 3:
        ctx.fail("stabilise.markers", f"need at least 3 rigid markers for a head pose, got {len(stabilise)}")
    # one place for the head markers: the character's win, else the map's; the map carries them on, so
    # the pipeline that reads map.extra["stabilise"] sees the character's choice
    map_stab = mmap.extra.get("stabilise")
    map_stab = map_stab.get("markers", []) if isinstance(map_stab, Mapping) else []
    if stabilise:
        mmap = dataclasses.replace(mmap, extra={**mmap.extra, "stabilise": {"markers": list(stabilise)}})
    else:
        stabilise = tuple(str(m) for m in map_stab)

    v_count = bank.n_vertices

    # -- virtual markers -----------------------------------------------------------------------
    virtual = None
    if "virtual" in data:
        vt = ctx.table(data["virtual"], "virtual", {"zones", "vertices", "per_zone"})
        zl = vt.get("zones", [])
        if not isinstance(zl, list) or not zl:
            ctx.fail("virtual.zones", "expected a non-empty list of [[virtual.zones]] tables")
        zones = []
        for i, z in enumerate(zl):
            w = f"virtual.zones[{i}]"
            ctx.table(z, w, {"marker", "radii", "offset", "rotate", "falloff", "sigma", "weight"})
            if "marker" not in z or "radii" not in z:
                ctx.fail(w, "needs marker and radii")
            m = ctx.name_in(ctx.str_(z["marker"], f"{w}.marker"), markers, f"{w}.marker", "marker")
            radii = ctx.vec(z["radii"], 3, f"{w}.radii")
            if min(radii) <= 0:
                ctx.fail(f"{w}.radii", f"expected 3 numbers > 0, got {list(radii)}")
            rot = None
            if "rotate" in z:
                from scipy.spatial.transform import Rotation

                rot = Rotation.from_euler("xyz", ctx.vec(z["rotate"], 3, f"{w}.rotate"), degrees=True).as_matrix()
            zones.append(Zone(marker=m, radii=radii, offset=ctx.vec(z.get("offset", [0, 0, 0]), 3, f"{w}.offset"),
                              rotation=rot, falloff=ctx.str_(z.get("falloff", "gaussian"), f"{w}.falloff", FALLOFFS),
                              sigma=ctx.num(z.get("sigma", 0.5), f"{w}.sigma", positive=True),
                              weight=ctx.num(z.get("weight", 0.5), f"{w}.weight", lo=0.0)))
        verts = tuple(int(x) for x in ctx.ints(vt.get("vertices", []), "virtual.vertices", v_count))
        per_zone = ctx.int_(vt.get("per_zone", 0), "virtual.per_zone", lo=0)
        if not verts and not per_zone:
            ctx.fail("virtual", "give vertices = [...] or per_zone = n")
        virtual = VirtualSpec(zones=tuple(zones), vertices=verts, per_zone=per_zone)

    # -- eyelids (before sub-banks: in-betweens leave the solve) -------------------------------
    lid_specs = []
    if "eyelids" in data:
        for lname, lt in ctx.table(data["eyelids"], "eyelids").items():
            w = f"eyelids.{lname}"
            ctx.table(lt, w, {"top", "bottom", "open", "closed", "shapes", "overrides"})
            for k in ("top", "bottom", "shapes"):
                if k not in lt:
                    ctx.fail(f"{w}.{k}", "missing")
            top = ctx.name_in(ctx.str_(lt["top"], f"{w}.top"), markers, f"{w}.top", "marker")
            bottom = ctx.name_in(ctx.str_(lt["bottom"], f"{w}.bottom"), markers, f"{w}.bottom", "marker")
            if top == bottom:
                ctx.fail(w, f'top and bottom are the same marker "{top}"')
            sl = lt["shapes"]
            if not isinstance(sl, list) or not 2 <= len(sl) <= 5:
                ctx.fail(f"{w}.shapes", f"expected a list of 2 to 5 shapes, got {sl!r}")
            shapes = []
            for i, s in enumerate(sl):
                sw = f"{w}.shapes[{i}]"
                ctx.table(s, sw, {"at", "expression"})
                if "at" not in s:
                    ctx.fail(f"{sw}.at", "missing: the opening (0 closed .. 1 open) of this shape")
                at = ctx.num(s["at"], f"{sw}.at")
                ex = None
                if "expression" in s:
                    ex = ctx.name_in(ctx.str_(s["expression"], f"{sw}.expression"), char_names, f"{sw}.expression")
                shapes.append(EyelidShape(at=at, expression=ex))
            keys = [s.at for s in shapes]
            if keys[0] != 0.0 or keys[-1] != 1.0 or any(b <= a for a, b in zip(keys, keys[1:])):
                ctx.fail(f"{w}.shapes", f"openings must rise strictly from 0 to 1, got {keys}")
            over = ctx.strs(lt.get("overrides", []), f"{w}.overrides")
            for i, n in enumerate(over):
                ctx.name_in(n, char_names, f"{w}.overrides[{i}]")
            lid_specs.append(EyelidSpec(
                name=lname, top=top, bottom=bottom, shapes=tuple(shapes), overrides=over,
                open=None if "open" not in lt else ctx.num(lt["open"], f"{w}.open", lo=0.0),
                closed=None if "closed" not in lt else ctx.num(lt["closed"], f"{w}.closed", lo=0.0)))
    inbetween = {s.expression for L in lid_specs for s in L.shapes if s.expression and 0 < s.at < 1}
    solve_names = [n for n in char_names if n not in inbetween]

    # -- sub-banks -----------------------------------------------------------------------------
    subbanks = []
    if "subbanks" in data:
        for rname, rt in ctx.table(data["subbanks"], "subbanks").items():
            w = f"subbanks.{rname}"
            ctx.table(rt, w, {"markers", "expressions", "vertices", "ranges", "spheres", "paint", "border"})
            for k in ("markers", "expressions"):
                if k not in rt:
                    ctx.fail(f"{w}.{k}", "missing")
            rm = ctx.strs(rt["markers"], f"{w}.markers")
            if not rm:
                ctx.fail(f"{w}.markers", "is empty")
            for i, m in enumerate(rm):
                ctx.name_in(m, markers, f"{w}.markers[{i}]", "marker")
            re_ = ctx.strs(rt["expressions"], f"{w}.expressions")
            if not re_:
                ctx.fail(f"{w}.expressions", "is empty")
            for i, n in enumerate(re_):
                ctx.name_in(n, solve_names, f"{w}.expressions[{i}]")
            paint = None
            core: list[int] = []
            if "paint" in rt:
                if any(k in rt for k in ("vertices", "ranges", "spheres")):
                    ctx.fail(f"{w}.paint", "give painted weights or a vertex selection, not both")
                paint = _read_paint(_resolve(base, ctx.str_(rt["paint"], f"{w}.paint")), v_count, ctx, f"{w}.paint")
            else:
                core += ctx.ints(rt.get("vertices", []), f"{w}.vertices", v_count).tolist()
                rl = rt.get("ranges", [])
                if not isinstance(rl, list):
                    ctx.fail(f"{w}.ranges", f"expected a list of [start, stop] pairs, got {rl!r}")
                for i, r in enumerate(rl):
                    if not (isinstance(r, list) and len(r) == 2):
                        ctx.fail(f"{w}.ranges[{i}]", f"expected [start, stop], got {r!r}")
                    a, b = ctx.ints(r, f"{w}.ranges[{i}]", v_count + 1).tolist()
                    if b <= a:
                        ctx.fail(f"{w}.ranges[{i}]", f"empty range [{a}, {b})")
                    core += list(range(a, b))
                sl = rt.get("spheres", [])
                if not isinstance(sl, list):
                    ctx.fail(f"{w}.spheres", f"expected a list of {{ centre, radius }} tables, got {sl!r}")
                for i, s in enumerate(sl):
                    sw = f"{w}.spheres[{i}]"
                    ctx.table(s, sw, {"centre", "radius"})
                    c = np.array(ctx.vec(s.get("centre"), 3, f"{sw}.centre"))
                    rad = ctx.num(s.get("radius"), f"{sw}.radius", positive=True)
                    core += np.nonzero(np.linalg.norm(bank.neutral - c, axis=1) <= rad)[0].tolist()
                if not core:
                    ctx.fail(w, "selects no vertex (give vertices, ranges, spheres or paint)")
            subbanks.append(SubBankSpec(name=rname, markers=rm, expressions=re_,
                                        vertices=None if paint is not None else np.unique(np.array(core, np.int32)),
                                        paint=paint, border=ctx.num(rt.get("border", 1.0), f"{w}.border", lo=0.0)))

    # -- accessories ---------------------------------------------------------------------------
    rigid = []
    acc_specs = []
    acc_banks: dict[str, Bank] = {}
    if "accessories" in data:
        at = ctx.table(data["accessories"], "accessories")
        for aname, a in at.items():
            w = f"accessories.{aname}"
            ctx.table(a, w)
            kind = ctx.str_(a.get("kind", ""), f"{w}.kind", ("bank", "rigid"))
            if kind == "rigid":
                ctx.table(a, w, {"kind", "anchors", "vertices", "ranges", "mesh"})
                if "anchors" not in a:
                    ctx.fail(f"{w}.anchors", "missing: the face vertices the item follows")
                anchors = ctx.ints(a["anchors"], f"{w}.anchors", v_count)
                if len(anchors) < 3:
                    ctx.fail(f"{w}.anchors", f"need at least 3 anchor vertices, got {len(anchors)}")
                p = bank.neutral[anchors].astype(np.float64)
                if np.linalg.matrix_rank(p - p.mean(axis=0), tol=1e-6 * (1 + np.abs(p).max())) < 2:
                    ctx.fail(f"{w}.anchors", "the anchors are collinear; a rotation needs 3 that span a plane")
                own = "vertices" in a or "ranges" in a
                if own and "mesh" in a:
                    ctx.fail(w, "give the bank's own vertices (vertices/ranges) or a mesh file, not both")
                if not own and "mesh" not in a:
                    ctx.fail(w, "give vertices/ranges (the bank's own vertices it moves) or mesh = FILE")
                if own:
                    vs = ctx.ints(a.get("vertices", []), f"{w}.vertices", v_count).tolist()
                    for i, r in enumerate(a.get("ranges", [])):
                        if not (isinstance(r, list) and len(r) == 2):
                            ctx.fail(f"{w}.ranges[{i}]", f"expected [start, stop], got {r!r}")
                        lo_, hi_ = ctx.ints(r, f"{w}.ranges[{i}]", v_count + 1).tolist()
                        vs += list(range(lo_, hi_))
                    vs_arr = np.unique(np.array(vs, np.int32))
                    rigid.append(RigidItem(name=aname, anchors=anchors, rest=bank.neutral[vs_arr].astype(np.float64),
                                           vertices=vs_arr))
                else:
                    from .formats.obj import read_obj

                    mp = _resolve(base, ctx.str_(a["mesh"], f"{w}.mesh"))
                    if not mp.is_file():
                        ctx.fail(f"{w}.mesh", f"{mp} does not exist")
                    mesh = read_obj(mp)
                    from .bank import triangulate

                    tris = triangulate(mesh.face_sizes, mesh.face_vertices)[0] if len(mesh.face_sizes) else None
                    rigid.append(RigidItem(name=aname, anchors=anchors, rest=np.asarray(mesh.vertices, np.float64),
                                           faces=tris))
            else:
                ctx.table(a, w, {"kind", "source", "neutral", "bounds", "drivers"})
                src = _bank_source(a, w, base, ctx)
                abank = _load_source(src, mmap.units, ctx, f"{w}.source")
                ab = _bounds(a.get("bounds", {}), f"{w}.bounds", abank.names, ctx) if "bounds" in a else ()
                acc_banks[aname] = _apply_bounds(abank, ab)
                dl = a.get("drivers", [])
                if not isinstance(dl, list):
                    ctx.fail(f"{w}.drivers", "expected a list of [[drivers]] tables")
                acc_specs.append((aname, src, dl, ab))
        # drivers may name face expressions or any accessory's expressions: check after all are loaded
        acc_nodes = [f"{n}.{e}" for n, b in acc_banks.items() for e in b.names]
        for aname, src, dl, ab in acc_specs:
            w = f"accessories.{aname}"
            drivers = []
            seen: set[str] = set()
            for i, d in enumerate(dl):
                dw = f"{w}.drivers[{i}]"
                ctx.table(d, dw, {"target", "sources"})
                if "target" not in d or "sources" not in d:
                    ctx.fail(dw, "needs target = EXPRESSION and sources = { NAME = coefficient, ... }")
                tgt = ctx.name_in(ctx.str_(d["target"], f"{dw}.target"), acc_banks[aname].names, f"{dw}.target")
                if tgt in seen:
                    ctx.fail(f"{dw}.target", f'"{tgt}" is already driven')
                seen.add(tgt)
                srcs = ctx.table(d["sources"], f"{dw}.sources")
                if not srcs:
                    ctx.fail(f"{dw}.sources", "is empty")
                pool = list(char_names if not subbanks else _subbank_names(subbanks)) + acc_nodes
                pairs = []
                for s, c in srcs.items():
                    if s not in pool:
                        ctx.fail(dw, f'unknown expression "{s}"{_hint(s, pool)}')
                    pairs.append((s, ctx.num(c, f"{dw}.sources.{s}")))
                drivers.append(Driver(target=tgt, sources=tuple(pairs)))
            acc = AccessoryBank(name=aname, bank=acc_banks[aname], drivers=tuple(drivers))
            acc_specs[acc_specs.index((aname, src, dl, ab))] = acc
        from .rig.accessory import DriverGraph

        with _prefix(Path(source)):
            DriverGraph(char_names if not subbanks else _subbank_names(subbanks), acc_specs)  # cycles

    # -- assemble; eyelid calibration defaults need the character bank ---------------------------
    ch = Character(name=name, path=path, bank=bank, bank_source=bank_source, marker_map=mmap,
                   leave_out=leave_out, bounds=bounds, split=split, solve=solve, filter=filt,
                   stabilise=stabilise, virtual=virtual, subbanks=tuple(subbanks), rigid=tuple(rigid),
                   accessories=tuple(acc_specs), eyelids=())
    lids = []
    if lid_specs:
        cbank = ch.character_bank()
        b = mmap.bind(cbank, None)
        pts = b.points(cbank.neutral)
        for L in lid_specs:
            w = f"eyelids.{L.name}"
            kt, kb = b.names.index(L.top), b.names.index(L.bottom)
            op = L.open if L.open is not None else float(np.linalg.norm(pts[kt] - pts[kb]))
            if L.closed is not None:
                cl = L.closed
            elif L.shapes[0].expression is not None:
                i = cbank.index(L.shapes[0].expression)
                d = b.points(cbank.neutral[None] + cbank.deltas[i][None])[0]
                cl = float(np.linalg.norm(d[kt] - d[kb]))
            else:
                ctx.fail(f"{w}.closed", "missing: the closed shape is the neutral, so give the calibrated distance")
            if not op > cl:
                ctx.fail(w, f"open distance {op:.4g} must exceed closed {cl:.4g} (calibrate open/closed)")
            with _prefix(Path(source)):
                lids.append(Eyelid(name=L.name, top=L.top, bottom=L.bottom, closed=cl, open=op,
                                   shapes=L.shapes, overrides=L.overrides))
    cached = {k: v for k, v in ch.__dict__.items() if k == "_character_bank"}  # the split is not free
    ch = dataclasses.replace(ch, eyelids=tuple(lids))
    ch.__dict__.update(cached)
    # build what can still fail on geometry now, so a bad file fails on load, not mid-session
    with _prefix(Path(source)):
        ch.character_bank()
        if ch.virtual is not None:
            ch.virtual_markers()
        if ch.subbanks:
            ch.sub_banks()
    return ch


def _subbank_names(subbanks) -> list[str]:
    out = []
    for s in subbanks:
        out += [f"{s.name}.{e}" for e in s.expressions]
    for s in subbanks:
        out += [e for e in s.expressions if e not in out]
    return out


def _read_paint(p: Path, v: int, ctx: _Ctx, where: str) -> np.ndarray:
    if not p.is_file():
        ctx.fail(where, f"{p} does not exist")
    try:
        w = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as exc:
        ctx.fail(where, f"{p}: cannot read painted weights ({exc})")
    w = np.asarray(w, dtype=np.float64).ravel()
    if w.shape != (v,):
        ctx.fail(where, f"{p}: expected {v} weights (one per vertex), found {w.size}")
    if not np.isfinite(w).all() or (w < 0).any():
        ctx.fail(where, f"{p}: weights must be finite and >= 0")
    return w
