"""The character file's schema: TOML tables -> typed specs, one small parser per table.

Every parser checks its table's keys (unknown ones are errors with a did-you-mean suggestion), types and
ranges, and names the file and the key path in its error: ``hero.toml: bounds.jawOpen.hi: expected a
finite number, got "high"``. Names of expressions and markers are checked against the bank and the map
here, so a file that parses is a file the builder (``facebank.character.model``) can build.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..bank import Bank
from ..binding import MarkerMap
from ..errors import FacebankError, did_you_mean
from ..options import Noise, WeightFilter
from ..rig.subbank import Region

__all__ = ["CharacterSpec", "BankSource", "SplitSpec", "SubBankSpec", "VirtualSpec", "SolveSpec",
           "FilterSpec", "NeutralSpec", "EyelidSpec", "parse_spec", "load_source", "TABLES"]

#: the top-level keys and tables of a character file
TABLES = ("name", "units", "map", "bank", "markers", "bounds", "split", "solve", "filter", "neutral",
          "stabilise", "virtual", "subbanks", "accessories", "eyelids")

Bounds = tuple[tuple[str, float | None, float | None, float | None], ...]


# ------------------------------------------------------------------------------------------------
# specs
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BankSource:
    """Where a bank comes from: ``path`` (folder of OBJs, .glb/.gltf/.vrm), the neutral's stem (OBJ folders)
    and, for a glTF avatar, the meshes to read (names, node names or indices; default: every mesh with
    morph targets that shares target names with the main one, joined into one bank)."""

    path: Path
    neutral: str = "neutral"
    mesh: tuple = ()


@dataclass(frozen=True)
class SplitSpec:
    """``[split]``: expressions to split, those that may not be, the blend band and the plane."""

    expressions: tuple[str, ...] = ()
    unsplittable: tuple[str, ...] = ()
    width: float = 1.0
    point: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None


#: ``[subbanks.NAME]``: a region's markers, expressions and vertex selection (``rig.subbank.Region``)
SubBankSpec = Region


@dataclass(frozen=True)
class VirtualSpec:
    """``[virtual]``: zones and the chosen virtual marker vertices."""

    zones: tuple = ()
    vertices: tuple[int, ...] = ()
    per_zone: int = 0


@dataclass(frozen=True)
class SolveSpec:
    """``[solve]``: dims, method, smoothness, temporal (mu1, mu2), l1, rigid, hold, coverage."""

    dims: int = 3
    method: str = "auto"
    smoothness: float = 0.0
    temporal: tuple[float, float] | None = None
    l1: float = 0.0
    rigid: bool = False
    hold: str = "last"
    min_coverage: float = 0.5


@dataclass(frozen=True)
class FilterSpec:
    """``[filter]``: offline low-pass, per-shape timing (``[filter.shapes]``: (name or glob, Hz) in file
    order), the live causal filter and its parameters, weight post-filter, noise."""

    lowpass_hz: float | None = None
    shapes: tuple[tuple[str, float], ...] = ()
    causal: str = "none"
    params: tuple[tuple[str, float], ...] = ()
    weights: WeightFilter | None = None
    noise: Noise | None = None

    def options(self) -> dict[str, float]:
        """The causal filter's keyword arguments (``OneEuro(**options)`` / ``ConstantVelocityKalman``)."""
        return dict(self.params)


@dataclass(frozen=True)
class NeutralSpec:
    """``[neutral]``: which face is the neutral: a frame, or each marker's density peak near it."""

    method: str = "frame"
    frame: int | None = None  # None: the pipeline's default start (SolveOptions.neutral)
    bandwidth_mm: float = 3.0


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


@dataclass(frozen=True, eq=False)
class CharacterSpec:
    """A character file, checked: everything the builder needs, nothing built yet."""

    name: str
    path: Path | None
    source: str
    bank: Bank
    bank_source: BankSource
    marker_map: MarkerMap
    leave_out: tuple[str, ...] = ()
    bounds: Bounds = ()
    split: SplitSpec = field(default_factory=SplitSpec)
    solve: SolveSpec = field(default_factory=SolveSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    neutral: NeutralSpec = field(default_factory=NeutralSpec)
    stabilise: tuple[str, ...] = ()
    virtual: VirtualSpec | None = None
    eyelids: tuple[EyelidSpec, ...] = ()
    subbanks: tuple[SubBankSpec, ...] = ()
    rigid: tuple = ()
    accessories: tuple = ()


# ------------------------------------------------------------------------------------------------
# checks that name the file and the key path
# ------------------------------------------------------------------------------------------------

@contextmanager
def prefix(path: Path | str | None):
    """Re-raise FacebankErrors from constructors with the file name in front."""
    try:
        yield
    except FacebankError as exc:
        msg = str(exc)
        if path is not None and not msg.startswith(str(path)):
            raise FacebankError(f"{path}: {msg}") from None
        raise


class Ctx:
    """Type checks that name the file and the key path."""

    def __init__(self, source: str, base: Path):
        self.source = source
        self.base = base

    def fail(self, where: str, msg: str):
        raise FacebankError(f"{self.source}: {where}: {msg}")

    def table(self, value: Any, where: str, keys: Sequence[str] | None = None) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(where, f"expected a table, got {type(value).__name__} {value!r}")
        if keys is not None:
            for k in value:
                if k not in keys:
                    self.fail(f"{where}.{k}" if where else k,
                              f"unknown key{did_you_mean(k, keys)}; expected one of {', '.join(sorted(keys))}")
        return value

    def num(self, value: Any, where: str, *, lo: float | None = None, positive: bool = False,
            hi: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            self.fail(where, f"expected a finite number, got {value!r}")
        if positive and value <= 0:
            self.fail(where, f"expected a number > 0, got {value!r}")
        if lo is not None and value < lo:
            self.fail(where, f"expected a number >= {lo:g}, got {value!r}")
        if hi is not None and value > hi:
            self.fail(where, f"expected a number <= {hi:g}, got {value!r}")
        return float(value)

    def int_(self, value: Any, where: str, *, lo: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(where, f"expected an integer, got {value!r}")
        if lo is not None and value < lo:
            self.fail(where, f"expected an integer >= {lo}, got {value!r}")
        return int(value)

    def bool_(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            self.fail(where, f"expected true or false, got {value!r}")
        return value

    def str_(self, value: Any, where: str, choices: Sequence[str] | None = None) -> str:
        if not isinstance(value, str):
            self.fail(where, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(where, f"expected one of {', '.join(repr(c) for c in choices)}, got {value!r}"
                      f"{did_you_mean(value, choices)}")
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

    def ranges(self, value: Any, where: str, v: int) -> list[int]:
        """``[[start, stop], ...]`` half-open vertex ranges -> the vertices."""
        if not isinstance(value, list):
            self.fail(where, f"expected a list of [start, stop] pairs, got {value!r}")
        out: list[int] = []
        for i, r in enumerate(value):
            if not (isinstance(r, list) and len(r) == 2):
                self.fail(f"{where}[{i}]", f"expected [start, stop], got {r!r}")
            a, b = self.ints(r, f"{where}[{i}]", v + 1).tolist()
            if b <= a:
                self.fail(f"{where}[{i}]", f"empty range [{a}, {b})")
            out += list(range(a, b))
        return out

    def name_in(self, name: str, pool: Sequence[str], where: str, what: str = "expression") -> str:
        if name not in pool:
            self.fail(where, f'unknown {what} "{name}"{did_you_mean(name, pool)}')
        return name

    def path(self, p: str, where: str) -> Path:
        """``p`` resolved against the file's folder; one too long for the system is refused here."""
        from ..formats._paths import too_long

        q = Path(os.path.expanduser(p))
        q = q if q.is_absolute() else self.base / q
        why = too_long(q)
        if why:
            self.fail(where, f"{p[:60]}...: {why}")
        return q


def load_source(src: BankSource, units: str, where: str, ctx: Ctx | None = None) -> Bank:
    """A bank from a folder of OBJs or a glTF/GLB file (the one place a bank source is chosen)."""
    path = src.path
    fail = (lambda msg: ctx.fail(where, msg)) if ctx is not None else (lambda msg: _raise(f"{where}: {msg}"))
    if path.is_dir():
        from ..formats.obj import load_bank

        if src.mesh:
            fail(f"mesh = {list(src.mesh)!r} chooses meshes of a glTF file; {path} is a folder of OBJs")
        return load_bank(path, neutral=src.neutral)
    if path.suffix.lower() in (".glb", ".gltf", ".vrm") and path.is_file():
        from ..formats.gltf import read_bank_gltf

        return read_bank_gltf(path, units=units, mesh=list(src.mesh) or None)
    if not path.exists():
        rel = f"; a relative source is read from the character file's folder, {ctx.base}" if ctx is not None else ""
        fail(f"{path} does not exist (expected a folder of OBJs or a .glb/.gltf file{rel})")
    fail(f"{path}: expected a folder of OBJs or a .glb/.gltf file")


def _raise(msg: str):
    raise FacebankError(msg)


# ------------------------------------------------------------------------------------------------
# one parser per table
# ------------------------------------------------------------------------------------------------

def _bank_source(t: Mapping, where: str, ctx: Ctx) -> BankSource:
    if "source" not in t:
        ctx.fail(f"{where}.source", "missing: the bank's folder of OBJs or .glb file")
    mesh = t.get("mesh", [])
    if isinstance(mesh, (str, int)) and not isinstance(mesh, bool):
        mesh = [mesh]
    if not isinstance(mesh, list) or not all(isinstance(m, (str, int)) and not isinstance(m, bool) for m in mesh):
        ctx.fail(f"{where}.mesh", f"expected a mesh name or index, or a list of them, got {mesh!r}")
    return BankSource(path=ctx.path(ctx.str_(t["source"], f"{where}.source"), f"{where}.source"),
                      neutral=ctx.str_(t.get("neutral", "neutral"), f"{where}.neutral"), mesh=tuple(mesh))


def _map(data: Mapping, ctx: Ctx) -> MarkerMap:
    from ..formats.maptoml import parse_map, read_map

    if "map" in data and "markers" in data:
        ctx.fail("map", "give either map = FILE or inline [markers.NAME] tables, not both")
    if "map" in data:
        mpath = ctx.path(ctx.str_(data["map"], "map"), "map")
        if not mpath.is_file():
            ctx.fail("map", f"{mpath} does not exist")
        mmap = read_map(mpath)
        if "units" in data and data["units"] != mmap.units:
            ctx.fail("units", f"the character says {data['units']!r} but {mpath} says {mmap.units!r}")
        return mmap
    if "markers" in data:
        return parse_map({"units": data.get("units", "cm"), "markers": data["markers"]}, source=ctx.source,
                         base="markers")
    ctx.fail("map", "missing: give map = FILE or inline [markers.NAME] tables")


def _leave_out(t: Mapping, names: Sequence[str], ctx: Ctx) -> tuple[str, ...]:
    out = ctx.strs(t.get("leave_out", []), "bank.leave_out")
    for i, n in enumerate(out):
        ctx.name_in(n, names, f"bank.leave_out[{i}]")
    if len(set(out)) >= len(names):
        ctx.fail("bank.leave_out", "leaves no expression")
    return out


def _split(t: Any, src_names: Sequence[str], kept: Sequence[str], leave_out, ctx: Ctx) -> SplitSpec:
    st = ctx.table(t, "split", ("expressions", "unsplittable", "width", "plane"))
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
        pt = ctx.table(st["plane"], "split.plane", ("point", "normal"))
        for k in ("point", "normal"):
            if k not in pt:
                ctx.fail(f"split.plane.{k}", "missing")
        point = ctx.vec(pt["point"], 3, "split.plane.point")
        normal = ctx.vec(pt["normal"], 3, "split.plane.normal")
        if not np.any(normal):
            ctx.fail("split.plane.normal", "must not be zero")
    return SplitSpec(expressions=exprs, unsplittable=unspl, width=width, point=point, normal=normal)


def parse_bounds(t: Any, where: str, names: Sequence[str], ctx: Ctx) -> Bounds:
    """``{NAME = { lo, hi, rest }}``: per-expression bounds and rest values."""
    ctx.table(t, where)
    out = []
    for name, spec in t.items():
        w = f"{where}.{name}"
        ctx.name_in(name, names, w)
        ctx.table(spec, w, ("lo", "hi", "rest"))
        vals = [None if k not in spec else ctx.num(spec[k], f"{w}.{k}") for k in ("lo", "hi", "rest")]
        if vals[0] is not None and vals[1] is not None and vals[0] > vals[1]:
            ctx.fail(w, f"lo {vals[0]} > hi {vals[1]}")
        out.append((name, *vals))
    return tuple(out)


def _solve(t: Any, ctx: Ctx) -> SolveSpec:
    sv = ctx.table(t, "solve", ("dims", "method", "smoothness", "temporal", "l1", "rigid", "hold", "min_coverage"))
    dims = ctx.int_(sv.get("dims", 3), "solve.dims")
    if dims not in (2, 3):
        ctx.fail("solve.dims", f"expected 2 or 3, got {dims}")
    temporal = None
    if "temporal" in sv:
        tv = sv["temporal"]
        if not isinstance(tv, list) or len(tv) not in (1, 2):
            ctx.fail("solve.temporal", f"expected [mu1] or [mu1, mu2], got {tv!r}")
        vals = [ctx.num(x, f"solve.temporal[{i}]", lo=0.0) for i, x in enumerate(tv)]
        temporal = (vals[0], vals[1] if len(vals) > 1 else 0.0)
    return SolveSpec(dims=dims,
                     method=ctx.str_(sv.get("method", "auto"), "solve.method", ("auto", "normal", "lsq")),
                     smoothness=ctx.num(sv.get("smoothness", 0.0), "solve.smoothness", lo=0.0),
                     temporal=temporal,
                     l1=ctx.num(sv.get("l1", 0.0), "solve.l1", lo=0.0),
                     rigid=ctx.bool_(sv.get("rigid", False), "solve.rigid"),
                     hold=ctx.str_(sv.get("hold", "last"), "solve.hold", ("last", "rest")),
                     min_coverage=ctx.num(sv.get("min_coverage", 0.5), "solve.min_coverage", lo=0.0, hi=1.0))


_CAUSAL_PARAMS = {"one-euro": ("min_cutoff", "beta", "d_cutoff", "max_gap"),
                  "kalman": ("accel_std", "noise_std", "max_gap"), "none": ()}


def _filter(t: Any, ctx: Ctx) -> FilterSpec:
    keys = ("lowpass_hz", "causal", "min_cutoff", "beta", "d_cutoff", "max_gap", "accel_std", "noise_std",
            "weights", "sigma", "window", "order", "noise", "shapes")
    ft = ctx.table(t, "filter", keys)
    causal = ctx.str_(ft.get("causal", "none"), "filter.causal", tuple(_CAUSAL_PARAMS))
    allowed = _CAUSAL_PARAMS[causal]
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
    weights = None
    if "weights" in ft:
        kind = ctx.str_(ft["weights"], "filter.weights", ("gaussian", "savgol"))
        own = {"gaussian": ("sigma",), "savgol": ("window", "order")}[kind]
        for k in ("sigma", "window", "order"):
            if k in ft and k not in own:
                ctx.fail(f"filter.{k}", f'is not a parameter of weights = "{kind}" (its parameters: {", ".join(own)})')
        with prefix(f"{ctx.source}: filter"):
            weights = WeightFilter(kind, sigma=ctx.num(ft.get("sigma", 2.0), "filter.sigma", positive=True),
                                   window=ctx.int_(ft.get("window", 9), "filter.window", lo=3),
                                   order=ctx.int_(ft.get("order", 3), "filter.order", lo=0))
    else:
        for k in ("sigma", "window", "order"):
            if k in ft:
                ctx.fail(f"filter.{k}", 'is a weight post-filter parameter: give weights = "gaussian" or "savgol"')
    noise = None
    if "noise" in ft:
        nt = ctx.table(ft["noise"], "filter.noise", ("std", "seed", "cutoff_hz", "shapes"))
        noise = Noise(std=ctx.num(nt.get("std", 0.02), "filter.noise.std", lo=0.0),
                      seed=ctx.int_(nt.get("seed", 0), "filter.noise.seed"),
                      cutoff_hz=None if "cutoff_hz" not in nt else ctx.num(nt["cutoff_hz"], "filter.noise.cutoff_hz",
                                                                           positive=True),
                      shapes=ctx.strs(nt.get("shapes", []), "filter.noise.shapes"))
    shapes = ()
    if "shapes" in ft:
        st = ctx.table(ft["shapes"], "filter.shapes")
        shapes = tuple((k, ctx.num(v, f'filter.shapes."{k}"', positive=True)) for k, v in st.items())
        if shapes and lowpass is None:
            ctx.fail("filter.shapes", "needs filter.lowpass_hz: the cutoff of the shapes not listed and the "
                     "live filter's reference speed")
    return FilterSpec(lowpass_hz=lowpass, shapes=shapes, causal=causal, params=tuple(params), weights=weights,
                      noise=noise)


def _neutral(t: Any, ctx: Ctx) -> NeutralSpec:
    nt = ctx.table(t, "neutral", ("method", "frame", "bandwidth_mm"))
    return NeutralSpec(method=ctx.str_(nt.get("method", "frame"), "neutral.method", ("frame", "density")),
                       frame=ctx.int_(nt["frame"], "neutral.frame") if "frame" in nt else None,
                       bandwidth_mm=ctx.num(nt.get("bandwidth_mm", 3.0), "neutral.bandwidth_mm", positive=True))


def _stabilise(t: Any, ctx: Ctx) -> tuple[str, ...]:
    stt = ctx.table(t, "stabilise", ("markers",))
    out = ctx.strs(stt.get("markers", []), "stabilise.markers")
    if out and len(set(out)) < 3:
        ctx.fail("stabilise.markers", f"need at least 3 rigid markers for a head pose, got {len(out)}")
    return out


def _virtual(t: Any, markers: Sequence[str], v_count: int, ctx: Ctx) -> VirtualSpec:
    from ..rig.virtual import FALLOFFS, Zone

    vt = ctx.table(t, "virtual", ("zones", "vertices", "per_zone"))
    zl = vt.get("zones", [])
    if not isinstance(zl, list) or not zl:
        ctx.fail("virtual.zones", "expected a non-empty list of [[virtual.zones]] tables")
    zones = []
    for i, z in enumerate(zl):
        w = f"virtual.zones[{i}]"
        ctx.table(z, w, ("marker", "radii", "offset", "rotate", "falloff", "sigma", "weight"))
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
    return VirtualSpec(zones=tuple(zones), vertices=verts, per_zone=per_zone)


def _eyelids(t: Any, markers: Sequence[str], char_names: Sequence[str], ctx: Ctx) -> tuple[EyelidSpec, ...]:
    from ..rig.eyelid import EyelidShape

    out = []
    for lname, lt in ctx.table(t, "eyelids").items():
        w = f"eyelids.{lname}"
        ctx.table(lt, w, ("top", "bottom", "open", "closed", "shapes", "overrides"))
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
            ctx.table(s, sw, ("at", "expression"))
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
        out.append(EyelidSpec(
            name=lname, top=top, bottom=bottom, shapes=tuple(shapes), overrides=over,
            open=None if "open" not in lt else ctx.num(lt["open"], f"{w}.open", lo=0.0),
            closed=None if "closed" not in lt else ctx.num(lt["closed"], f"{w}.closed", lo=0.0)))
    return tuple(out)


def _read_paint(p: Path, v: int, ctx: Ctx, where: str) -> np.ndarray:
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


def _subbanks(t: Any, markers: Sequence[str], solve_names: Sequence[str], bank: Bank, ctx: Ctx):
    out = []
    v_count = bank.n_vertices
    for rname, rt in ctx.table(t, "subbanks").items():
        w = f"subbanks.{rname}"
        ctx.table(rt, w, ("markers", "expressions", "vertices", "ranges", "spheres", "paint", "border"))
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
            paint = _read_paint(ctx.path(ctx.str_(rt["paint"], f"{w}.paint"), f"{w}.paint"), v_count, ctx, f"{w}.paint")
        else:
            core += ctx.ints(rt.get("vertices", []), f"{w}.vertices", v_count).tolist()
            core += ctx.ranges(rt.get("ranges", []), f"{w}.ranges", v_count)
            sl = rt.get("spheres", [])
            if not isinstance(sl, list):
                ctx.fail(f"{w}.spheres", f"expected a list of {{ centre, radius }} tables, got {sl!r}")
            for i, s in enumerate(sl):
                sw = f"{w}.spheres[{i}]"
                ctx.table(s, sw, ("centre", "radius"))
                c = np.array(ctx.vec(s.get("centre"), 3, f"{sw}.centre"))
                rad = ctx.num(s.get("radius"), f"{sw}.radius", positive=True)
                core += np.nonzero(np.linalg.norm(bank.neutral - c, axis=1) <= rad)[0].tolist()
            if not core:
                ctx.fail(w, "selects no vertex (give vertices, ranges, spheres or paint)")
        out.append(SubBankSpec(name=rname, markers=rm, expressions=re_,
                               vertices=None if paint is not None else np.unique(np.array(core, np.int32)),
                               paint=paint, border=ctx.num(rt.get("border", 1.0), f"{w}.border", lo=0.0)))
    return tuple(out)


def subbank_names(subbanks: Sequence[SubBankSpec]) -> list[str]:
    """What sub-bank drivers may name: ``<region>.<expression>``, then each plain expression once."""
    out = []
    for s in subbanks:
        out += [f"{s.name}.{e}" for e in s.expressions]
    for s in subbanks:
        out += [e for e in s.expressions if e not in out]
    return out


def _rigid(a: Mapping, w: str, name: str, bank: Bank, ctx: Ctx):
    from ..bank import triangulate
    from ..rig.accessory import RigidItem

    v_count = bank.n_vertices
    ctx.table(a, w, ("kind", "anchors", "vertices", "ranges", "mesh"))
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
        vs += ctx.ranges(a.get("ranges", []), f"{w}.ranges", v_count)
        vs_arr = np.unique(np.array(vs, np.int32))
        return RigidItem(name=name, anchors=anchors, rest=bank.neutral[vs_arr].astype(np.float64), vertices=vs_arr)
    from ..formats.obj import read_obj

    mp = ctx.path(ctx.str_(a["mesh"], f"{w}.mesh"), f"{w}.mesh")
    if not mp.is_file():
        ctx.fail(f"{w}.mesh", f"{mp} does not exist")
    mesh = read_obj(mp)
    tris = triangulate(mesh.face_sizes, mesh.face_vertices)[0] if len(mesh.face_sizes) else None
    return RigidItem(name=name, anchors=anchors, rest=np.asarray(mesh.vertices, np.float64), faces=tris)


def _accessories(t: Any, bank: Bank, units: str, driver_pool: Sequence[str], ctx: Ctx):
    from ..rig.accessory import AccessoryBank, Driver, DriverGraph
    from .model import apply_bounds

    rigid, pending, banks = [], [], {}
    for aname, a in ctx.table(t, "accessories").items():
        w = f"accessories.{aname}"
        ctx.table(a, w)
        kind = ctx.str_(a.get("kind", ""), f"{w}.kind", ("bank", "rigid"))
        if kind == "rigid":
            rigid.append(_rigid(a, w, aname, bank, ctx))
            continue
        ctx.table(a, w, ("kind", "source", "neutral", "mesh", "bounds", "drivers"))
        abank = load_source(_bank_source(a, w, ctx), units, f"{w}.source", ctx)
        ab = parse_bounds(a["bounds"], f"{w}.bounds", abank.names, ctx) if "bounds" in a else ()
        banks[aname] = apply_bounds(abank, ab)
        dl = a.get("drivers", [])
        if not isinstance(dl, list):
            ctx.fail(f"{w}.drivers", "expected a list of [[drivers]] tables")
        pending.append((aname, dl))
    # drivers may name face expressions or any accessory's expressions: checked once all are loaded
    pool = list(driver_pool) + [f"{n}.{e}" for n, b in banks.items() for e in b.names]
    accessories = []
    for aname, dl in pending:
        w = f"accessories.{aname}"
        drivers, seen = [], set()
        for i, d in enumerate(dl):
            dw = f"{w}.drivers[{i}]"
            ctx.table(d, dw, ("target", "sources"))
            if "target" not in d or "sources" not in d:
                ctx.fail(dw, "needs target = EXPRESSION and sources = { NAME = coefficient, ... }")
            tgt = ctx.name_in(ctx.str_(d["target"], f"{dw}.target"), banks[aname].names, f"{dw}.target")
            if tgt in seen:
                ctx.fail(f"{dw}.target", f'"{tgt}" is already driven')
            seen.add(tgt)
            srcs = ctx.table(d["sources"], f"{dw}.sources")
            if not srcs:
                ctx.fail(f"{dw}.sources", "is empty")
            pairs = []
            for s, c in srcs.items():
                if s not in pool:
                    ctx.fail(dw, f'unknown expression "{s}"{did_you_mean(s, pool)}')
                pairs.append((s, ctx.num(c, f"{dw}.sources.{s}")))
            drivers.append(Driver(target=tgt, sources=tuple(pairs)))
        accessories.append(AccessoryBank(name=aname, bank=banks[aname], drivers=tuple(drivers)))
    with prefix(ctx.source):
        DriverGraph(list(driver_pool), accessories)  # cycles
    return tuple(rigid), tuple(accessories)


# ------------------------------------------------------------------------------------------------
# the whole file
# ------------------------------------------------------------------------------------------------

def parse_spec(data: Mapping[str, Any], *, source: str = "<character>", base: str | os.PathLike = ".",
               bank: Bank | None = None, path: Path | None = None) -> CharacterSpec:
    """Check a parsed character file table by table; loads the bank (unless given) and accessory banks."""
    ctx = Ctx(source, Path(base))
    ctx.table(data, "", TABLES)
    name = ctx.str_(data.get("name", path.stem if path else "character"), "name")
    if "bank" not in data:
        ctx.fail("bank", "missing: a [bank] table with source = folder of OBJs or .glb file")
    bt = ctx.table(data["bank"], "bank", ("source", "neutral", "mesh", "leave_out"))
    bank_source = _bank_source(bt, "bank", ctx)
    mmap = _map(data, ctx)
    if bank is None:
        bank = load_source(bank_source, mmap.units, "bank.source", ctx)
    with prefix(source):
        mmap.bind(bank)  # vertex ranges, barycentrics, duplicates: the map's own messages
    markers = mmap.names
    src_names = bank.names
    leave_out = _leave_out(bt, src_names, ctx)
    kept = [n for n in src_names if n not in set(leave_out)]
    split = _split(data["split"], src_names, kept, leave_out, ctx) if "split" in data else SplitSpec()
    halves = [h for n in split.expressions for h in (f"{n}_L", f"{n}_R")]
    char_names = [h for n in kept for h in ((f"{n}_L", f"{n}_R") if n in split.expressions else (n,))]
    bounds = parse_bounds(data["bounds"], "bounds", kept + halves, ctx) if "bounds" in data else ()
    solve = _solve(data.get("solve", {}), ctx)
    filt = _filter(data.get("filter", {}), ctx)
    neutral = _neutral(data.get("neutral", {}), ctx)
    stabilise = _stabilise(data["stabilise"], ctx) if "stabilise" in data else mmap.stabilise
    virtual = _virtual(data["virtual"], markers, bank.n_vertices, ctx) if "virtual" in data else None
    lids = _eyelids(data["eyelids"], markers, char_names, ctx) if "eyelids" in data else ()
    inbetween = {s.expression for lid in lids for s in lid.shapes if s.expression and 0 < s.at < 1}
    solve_names = [n for n in char_names if n not in inbetween]
    for s in (filt.noise.shapes if filt.noise else ()):
        ctx.name_in(s, solve_names, "filter.noise.shapes")
    subbanks = _subbanks(data["subbanks"], markers, solve_names, bank, ctx) if "subbanks" in data else ()
    if filt.shapes:  # names and globs against what the solve solves (a sub-bank's "<region>.<expression>")
        from ..timing import match_shapes

        match_shapes(filt.shapes, subbank_names(subbanks) if subbanks else solve_names,
                     where=f"{source}: filter.shapes")
    rigid, accessories = (), ()
    if "accessories" in data:
        pool = char_names if not subbanks else subbank_names(subbanks)
        rigid, accessories = _accessories(data["accessories"], bank, mmap.units, pool, ctx)
    return CharacterSpec(name=name, path=path, source=source, bank=bank, bank_source=bank_source,
                         marker_map=mmap, leave_out=leave_out, bounds=bounds, split=split, solve=solve,
                         filter=filt, neutral=neutral, stabilise=tuple(stabilise), virtual=virtual, eyelids=lids,
                         subbanks=subbanks, rigid=rigid, accessories=accessories)
