"""The character, built: specs -> the banks, binding, virtual markers, sub-banks and rig, once.

``build_character`` turns a checked ``CharacterSpec`` into a frozen ``Character`` whose prepared objects
are all made at load (what can fail on geometry fails then, naming the file, not mid-session). The
character then hands them to ``FramePipeline.from_character``, the one path of a frame.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding
from ..errors import FacebankError
from ..options import SolveOptions
from .schema import CharacterSpec, parse_spec, prefix

__all__ = ["Character", "build_character", "load_character", "parse_character", "apply_bounds"]


def apply_bounds(bank: Bank, bounds, *, skip_missing: bool = False) -> Bank:
    """``bank`` with the ``(name, lo, hi, rest)`` entries applied (None keeps a value; rest clipped)."""
    if not bounds:
        return bank
    lo, hi, rest = bank.lo.copy(), bank.hi.copy(), bank.rest.copy()
    pos = {n: i for i, n in enumerate(bank.names)}
    for name, lo_, hi_, rest_ in bounds:
        if name not in pos:
            continue  # validated on load: a split half, applied after the split
        i = pos[name]
        if lo_ is not None:
            lo[i] = lo_
        if hi_ is not None:
            hi[i] = hi_
        if rest_ is not None:
            rest[i] = rest_
    return bank.with_bounds(lo, hi, np.clip(rest, lo, hi))


@dataclass(frozen=True, eq=False)
class Character(CharacterSpec):
    """One performable character: its checked file (every ``CharacterSpec`` field: name, path, bank as
    loaded, bank_source, marker_map, leave_out, bounds, split, solve, filter, neutral, stabilise, virtual,
    subbanks, rigid, accessories) and what ``build_character`` prepared from it, once.

    ``eyelids`` here are the calibrated ``rig.Eyelid`` controls (open/closed filled in from the bank
    where the file leaves them out).
    """

    _character_bank: Bank | None = field(default=None, repr=False)
    _solve_bank: Bank | None = field(default=None, repr=False)
    _binding: Binding | None = field(default=None, repr=False)
    _virtual: Any = field(default=None, repr=False)
    _subbanks: Any = field(default=None, repr=False)
    _rig: Any = field(default=None, repr=False)

    # -- banks
    def character_bank(self) -> Bank:
        """The source bank after ``leave_out``, splits and ``[bounds]``: what the face's weights index."""
        return self._character_bank

    def solve_bank(self) -> Bank:
        """``character_bank()`` minus the eyelid in-between shapes: the bank the solver sees."""
        return self._solve_bank

    @property
    def inbetweens(self) -> tuple[str, ...]:
        """Eyelid shapes strictly between closed and open, driven only by the eyelid control."""
        return _inbetweens(self.eyelids)

    # -- markers
    def binding(self, names: Sequence[str] | None = None) -> Binding:
        """The marker map bound to the character's bank (real markers; ``names`` keeps only those)."""
        return self._binding if names is None else self._binding.subset([n for n in self._binding.names if n in names])

    def virtual_markers(self):
        """The ``VirtualMarkers`` of ``[virtual]`` built on the full binding, or None."""
        return self._virtual

    def solve_binding(self) -> Binding:
        """The binding the solver uses: the real markers, then the virtual ones."""
        return self._binding if self._virtual is None else self._virtual.extend(self._binding)

    def sub_banks(self):
        """The ``SubBanks`` of ``[subbanks]`` on the solve bank, or None."""
        return self._subbanks

    def rig(self):
        """The ``Rig`` that turns the solver's weights into face, accessory and rigid outputs.

        Without sub-banks the solver's weights are in ``solve_bank().names`` order and the face bank is
        ``character_bank()``; with sub-banks both are the blended bank's (``sub_banks().bank``).
        """
        return self._rig

    # -- what a run uses
    def options(self) -> SolveOptions:
        """The file's ``[solve]``, ``[filter]`` and ``[neutral]`` as the pipeline's options."""
        s, f, n = self.solve, self.filter, self.neutral
        params = dict(f.params)
        max_gap = int(params.pop("max_gap", 8))
        return SolveOptions(neutral=n.frame, neutral_method=n.method, neutral_bandwidth=n.bandwidth_mm,
                            lowpass_hz=f.lowpass_hz, shape_hz=f.shapes, causal=f.causal, causal_params=tuple(params.items()),
                            max_gap=max_gap, smoothness=s.smoothness, temporal=s.temporal, method=s.method,
                            l1=s.l1, rigid=s.rigid, weight_filter=f.weights, noise=f.noise,
                            min_coverage=s.min_coverage, hold=s.hold)

    def pipeline(self, options: SolveOptions | None = None):
        """The character's ``FramePipeline``."""
        from ..pipeline import FramePipeline

        return FramePipeline.from_character(self, options=options)

    def solver(self):
        """A ``Solver`` for the solve bank and ``solve_binding()`` with the ``[solve]`` options."""
        from ..solve import Solver

        kw = {"l1": self.solve.l1} if self.solve.l1 else {}
        if self.solve.rigid:
            kw["rigid"] = True
        return Solver.from_binding(self._solve_bank, self.solve_binding(), dims=self.solve.dims,
                                   method=self.solve.method, smoothness=self.solve.smoothness, **kw)

    def diagnose(self, **options):
        """``diagnostics.diagnose`` of the solve bank under the solve binding."""
        from ..diagnostics import diagnose

        return diagnose(self._solve_bank, self.solve_binding(), dims=self.solve.dims, **options)


def _inbetweens(eyelids) -> tuple[str, ...]:
    out: list[str] = []
    for lid in eyelids:
        out += [s.expression for s in lid.shapes if s.expression and 0.0 < s.at < 1.0 and s.expression not in out]
    return tuple(out)


def _character_bank(spec: CharacterSpec) -> Bank:
    bank = spec.bank
    if spec.leave_out:
        bank = bank.subset([n for n in bank.names if n not in set(spec.leave_out)])
    bank = apply_bounds(bank, spec.bounds)  # bounds on source names before the split: halves inherit
    if spec.split.expressions:
        from ..rig.split import Plane, split_expressions

        plane = None if spec.split.point is None else Plane(spec.split.point, spec.split.normal)
        bank = split_expressions(bank, spec.split.expressions, plane=plane, width=spec.split.width,
                                 unsplittable=spec.split.unsplittable)
        bank = apply_bounds(bank, spec.bounds, skip_missing=True)
    return bank


def _eyelids(spec: CharacterSpec, cbank: Bank, binding: Binding) -> tuple:
    from ..rig.eyelid import Eyelid

    lids = []
    pts = binding.points(cbank.neutral)
    for lid in spec.eyelids:
        w = f"eyelids.{lid.name}"
        kt, kb = binding.names.index(lid.top), binding.names.index(lid.bottom)
        op = lid.open if lid.open is not None else float(np.linalg.norm(pts[kt] - pts[kb]))
        if lid.closed is not None:
            cl = lid.closed
        elif lid.shapes[0].expression is not None:
            i = cbank.index(lid.shapes[0].expression)
            d = binding.points(cbank.neutral[None] + cbank.deltas[i][None])[0]
            cl = float(np.linalg.norm(d[kt] - d[kb]))
        else:
            raise FacebankError(f"{spec.source}: {w}.closed: missing: the closed shape is the neutral, so give "
                                "the calibrated distance")
        if not op > cl:
            raise FacebankError(f"{spec.source}: {w}: open distance {op:.4g} must exceed closed {cl:.4g} "
                                "(calibrate open/closed)")
        lids.append(Eyelid(name=lid.name, top=lid.top, bottom=lid.bottom, closed=cl, open=op, shapes=lid.shapes,
                           overrides=lid.overrides))
    return tuple(lids)


def _rig(cbank: Bank, solve_bank: Bank, binding: Binding, subbanks, eyelids, spec: CharacterSpec):
    from ..rig import EyelidShape, Rig

    face = cbank if subbanks is None else subbanks.bank
    solve_names = solve_bank.names if subbanks is None else subbanks.bank.names
    lids = list(eyelids)
    if subbanks is not None:
        lids = []  # an eyelid drives the expression in every region that solves it
        for lid in eyelids:
            for r in subbanks.regions:
                shapes = tuple(EyelidShape(s.at, None if s.expression is None else f"{r.name}.{s.expression}")
                               for s in lid.shapes)
                over = tuple(f"{r.name}.{n}" for n in lid.overrides)
                if over and all(n in face.names for n in over) and \
                        all(s.expression is None or s.expression in face.names for s in shapes):
                    lids.append(dataclasses.replace(lid, name=f"{lid.name}@{r.name}", shapes=shapes, overrides=over))
    return Rig(face, binding, solve_names=solve_names, accessories=spec.accessories, rigid=spec.rigid, eyelids=lids)


def build_character(spec: CharacterSpec) -> Character:
    """Build a checked spec: banks, binding, eyelid calibration, virtual markers, sub-banks, rig."""
    with prefix(spec.source):
        cbank = _character_bank(spec)
        binding = spec.marker_map.bind(cbank)
        eyelids = _eyelids(spec, cbank, binding)
        drop = set(_inbetweens(eyelids))
        solve_bank = cbank if not drop else cbank.subset([n for n in cbank.names if n not in drop])
        virtual = None
        if spec.virtual is not None:
            from ..rig.virtual import VirtualMarkers

            virtual = VirtualMarkers.build(cbank, binding, spec.virtual.zones, vertices=spec.virtual.vertices or None,
                                           per_zone=spec.virtual.per_zone)
        subbanks = None
        if spec.subbanks:
            from ..rig.subbank import SubBanks

            sb_binding = binding if virtual is None else virtual.extend(binding)
            subbanks = SubBanks.build(solve_bank, sb_binding, spec.subbanks)
        rig = _rig(cbank, solve_bank, binding, subbanks, eyelids, spec)
    given = {f.name: getattr(spec, f.name) for f in dataclasses.fields(CharacterSpec)}
    return Character(**{**given, "eyelids": eyelids}, _character_bank=cbank, _solve_bank=solve_bank,
                     _binding=binding, _virtual=virtual, _subbanks=subbanks, _rig=rig)


def load_character(path: str | os.PathLike, *, bank: Bank | None = None,
                   marker_map: str | os.PathLike | None = None) -> Character:
    """Read, validate and build a character file.

    Parameters
    ----------
    path : path of the TOML file
    bank : Bank, optional
        Use this already-loaded bank instead of loading ``[bank].source`` (its ``neutral`` and
        ``source`` keys are still checked for type, not for existence).
    marker_map : path, optional
        A marker map file in place of the file's ``map =`` (a performer's calibrated copy of it).

    Raises FacebankError naming the file and key path at the first problem.
    """
    from ..formats.maptoml import read_toml

    path = Path(path)
    data = read_toml(path)
    if marker_map is not None:
        from ..formats._paths import kind

        m = Path(marker_map)
        if kind(m, "marker map") != "file":
            raise FacebankError(f"{m}: no such map file")
        data = {**data, "map": str(m.resolve())}
    return parse_character(data, source=str(path), base=path.parent, bank=bank, path=path)


def parse_character(data: Mapping[str, Any], *, source: str = "<character>", base: str | os.PathLike = ".",
                    bank: Bank | None = None, path: Path | None = None) -> Character:
    """Build a Character from parsed TOML ``data`` (see ``facebank.character``); paths relative to ``base``."""
    return build_character(parse_spec(data, source=source, base=base, bank=bank, path=path))
