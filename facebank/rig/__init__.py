"""The rig: what happens between the solve and the rebuild (seed §4).

After the solver has found the face weights, the rig turns them into everything a character needs: the
face weights with eyelid overrides (``eyelid``), accessory banks driven through a dependency graph and
rigid items moved by Kabsch on anchor points (``accessory``). Before the solve it shapes the problem:
virtual markers add rows (``virtual``), splits add columns (``split``), sub-banks cut the face into
regions solved on their own (``subbank``). Everything here is pure NumPy over prepared objects; float64
in, float64 out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding
from ..errors import FacebankError
from .accessory import AccessoryBank, Driver, DriverGraph, RigidItem, kabsch
from .gaze import Gaze
from .eyelid import Eyelid, EyelidShape, inbetween_weights, opening
from .split import Plane, side_weights, split_deltas, split_expression, split_expressions, symmetry_plane
from .subbank import Region, SubBanks, blend_weights
from .virtual import VirtualMarkers, Zone, falloff

__all__ = [
    "Rig", "RigOutput",
    "AccessoryBank", "Driver", "DriverGraph", "RigidItem", "kabsch",
    "Gaze", "Eyelid", "EyelidShape", "inbetween_weights", "opening",
    "Plane", "side_weights", "split_deltas", "split_expression", "split_expressions", "symmetry_plane",
    "Region", "SubBanks", "blend_weights",
    "VirtualMarkers", "Zone", "falloff",
]


@dataclass(frozen=True, eq=False)
class RigOutput:
    """Everything the rig produces for T frames (or one frame: the leading axis absent).

    Attributes
    ----------
    face : ndarray of shape (..., N), float64
        Weights of the face bank (``Rig.bank``), eyelid overrides applied.
    accessories : dict of str -> ndarray of shape (..., N_acc), float64
        Weights of each accessory bank.
    transforms : dict of str -> ndarray of shape (..., 4, 4), float64
        Rigid items' transforms from the neutral frame, model units.
    openings : dict of str -> ndarray of shape (...,), float64
        Each eyelid's opening factor (NaN where its markers were missing; the solve's blink was kept).
    """

    face: np.ndarray
    accessories: dict = field(default_factory=dict)
    transforms: dict = field(default_factory=dict)
    openings: dict = field(default_factory=dict)


class Rig:
    """Solved face weights -> face weights, accessory weights, eyelid overrides and rigid transforms.

    Parameters
    ----------
    bank : Bank
        The face bank whose weights the output holds (a character's bank after left-outs and splits, or
        a sub-bank set-up's blended bank).
    binding : Binding
        The markers the solve used; eyelid markers are looked up here.
    solve_names : sequence of str, optional
        Names of the solver's weights, a subset of ``bank.names`` (default: all of them). Expressions the
        solve does not see (eyelid in-betweens) start at their rest value.
    accessories : sequence of AccessoryBank
    rigid : sequence of RigidItem
    eyelids : sequence of Eyelid
    """

    def __init__(self, bank: Bank, binding: Binding, *, solve_names: Sequence[str] | None = None,
                 accessories: Sequence[AccessoryBank] = (), rigid: Sequence[RigidItem] = (),
                 eyelids: Sequence[Eyelid] = ()):
        self.bank = bank
        self.binding = binding
        self.solve_names = tuple(bank.names if solve_names is None else solve_names)
        pos = {n: i for i, n in enumerate(bank.names)}
        for n in self.solve_names:
            if n not in pos:
                raise FacebankError(f"rig: solved expression {n!r} is not in the face bank")
        self._solve_idx = np.array([pos[n] for n in self.solve_names], dtype=np.int64)
        # in a sub-bank set-up the face names are "<region>.<expr>"; drivers may name the plain expression,
        # which stands for its first region
        self._alias: dict[str, int] = {}
        for i, n in enumerate(bank.names):
            if "." in n:
                plain = n.split(".", 1)[1]
                if plain not in pos:
                    self._alias.setdefault(plain, i)
        self._driver_names = tuple(bank.names) + tuple(self._alias)
        self._alias_idx = np.array(list(self._alias.values()), dtype=np.int64)
        self.graph = DriverGraph(self._driver_names, accessories)
        self.rigid = tuple(rigid)
        for item in self.rigid:
            if len(item.anchors) < 3:
                raise FacebankError(f"accessories.{item.name}.anchors: need at least 3 anchors, "
                                    f"got {len(item.anchors)}")
        self._rigid_data = [item.anchor_data(bank) for item in self.rigid]
        self.eyelids = tuple(eyelids)
        self._lids = []
        bound = binding.points(bank.neutral)
        for lid in self.eyelids:
            for m in (lid.top, lid.bottom):
                if m not in binding.names:
                    raise FacebankError(f"eyelids.{lid.name}: marker {m!r} is not in the map")
            for n in lid.overrides:
                if n not in pos:
                    raise FacebankError(f"eyelids.{lid.name}: expression {n!r} is not in the face bank")
            kt, kb = binding.names.index(lid.top), binding.names.index(lid.bottom)
            self._lids.append((kt, kb, bound[kt], bound[kb]))

    @property
    def accessory_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.graph.accessories)

    def evaluate(self, weights: np.ndarray, displacements: np.ndarray | None = None) -> RigOutput:
        """Run the rig.

        Parameters
        ----------
        weights : ndarray of shape (..., N_solve)
            The solver's weights, in ``solve_names`` order.
        displacements : ndarray of shape (..., K, 3), optional
            The markers' displacements from the neutral (the solver's input, binding order, model
            units); needed by eyelids, which otherwise keep the solved blink.
        """
        w = np.asarray(weights, dtype=np.float64)
        if w.shape[-1] != len(self.solve_names):
            raise FacebankError(f"rig: expected {len(self.solve_names)} weights, got {w.shape[-1]}")
        lead = w.shape[:-1]
        face = np.broadcast_to(self.bank.rest, lead + (self.bank.n_expressions,)).copy()
        face[..., self._solve_idx] = w
        openings = {}
        if self._lids:
            e = None if displacements is None else np.asarray(displacements, dtype=np.float64)
            for lid, (kt, kb, pt, pb) in zip(self.eyelids, self._lids):
                if e is None:
                    o = np.full(lead, np.nan)
                else:  # D = 2 (image-plane solve) measures the lid in x and y
                    dd = e.shape[-1]
                    o = lid.factor(pt[:dd] + e[..., kt, :], pb[:dd] + e[..., kb, :])
                openings[lid.name] = o
                face = lid.apply(face, self.bank.names, o)
        return self.drive(face, openings)

    __call__ = evaluate

    def drive(self, face: np.ndarray, openings: dict | None = None) -> RigOutput:
        """What the face weights (..., N) drive: accessory weights and rigid transforms (no solve, no
        eyelid override: for re-exporting edited face weights)."""
        face = np.asarray(face, dtype=np.float64)
        if face.shape[-1] != self.bank.n_expressions:
            raise FacebankError(f"rig: expected {self.bank.n_expressions} face weights, got {face.shape[-1]}")
        ext = face if not len(self._alias_idx) else np.concatenate([face, face[..., self._alias_idx]], axis=-1)
        acc = self.graph.evaluate(ext) if self.graph.accessories else {}
        transforms = {item.name: item.transform(self.bank, face, data=d)
                      for item, d in zip(self.rigid, self._rigid_data)}
        return RigOutput(face=face, accessories=acc, transforms=transforms, openings=openings or {})

    def face_positions(self, out: RigOutput) -> np.ndarray:
        """The rebuilt face (..., V, 3), float32, with rigid items that belong to the mesh moved rigidly."""
        f = np.asarray(out.face, dtype=np.float32)
        pos = self.bank.neutral + np.tensordot(f, self.bank.deltas, axes=([-1], [0]))
        for item in self.rigid:
            if item.vertices is not None:
                pos[..., item.vertices, :] = item.positions(out.transforms[item.name]).astype(np.float32)
        return pos

    def accessory_positions(self, out: RigOutput, name: str) -> np.ndarray:
        """An accessory bank's rebuilt mesh (..., V_acc, 3) or a separate rigid item's (..., P, 3)."""
        for acc in self.graph.accessories:
            if acc.name == name:
                w = np.asarray(out.accessories[name], dtype=np.float32)
                return acc.bank.neutral + np.tensordot(w, acc.bank.deltas, axes=([-1], [0]))
        for item in self.rigid:
            if item.name == name:
                return item.positions(out.transforms[name])
        raise FacebankError(f"rig: unknown accessory {name!r}")
