"""Accessories: what the face carries along (seed §4.3).

Two kinds. A *rigid item* (an eyeball, glasses, a hat) follows a few anchor vertices of the face: each
frame its transform is the least-squares rigid motion (Kabsch, no scale) from the anchors' neutral
positions to their rebuilt ones, applied to the item's mesh. An *accessory bank* (teeth, tongue) is a
bank of its own whose weights are driven by the face's weights through a dependency graph:

    λ_acc_j = clip(Σ_i c_ij λ_i, lo_j, hi_j)

where λ_i is a face weight or an upstream accessory weight ("tongue.up" driven by "teeth.open").
The graph is checked once (unknown names, cycles) and evaluated in topological order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError, did_you_mean

__all__ = ["kabsch", "RigidItem", "Driver", "AccessoryBank", "DriverGraph"]


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion taking ``source`` onto ``target``: target ≈ source @ R.T + t.

    Parameters
    ----------
    source : ndarray of shape (A, 3)
        Anchor positions at rest.
    target : ndarray of shape (..., A, 3)
        Anchor positions per frame.
    weights : ndarray of shape (A,), optional

    Returns
    -------
    R : ndarray of shape (..., 3, 3), float64, a proper rotation (det +1)
    t : ndarray of shape (..., 3), float64
    """
    from ..stabilise import kabsch_batch  # the one Kabsch of the package

    p = np.asarray(source, dtype=np.float64)
    q = np.asarray(target, dtype=np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    lead = q.shape[:-2]
    qb = q.reshape(-1, len(p), 3)
    r, t = kabsch_batch(np.broadcast_to(p, qb.shape), qb, np.broadcast_to(w, qb.shape[:2]))
    return r.reshape(lead + (3, 3)), t.reshape(lead + (3,))


@dataclass(frozen=True, eq=False)
class RigidItem:
    """A rigid accessory.

    Attributes
    ----------
    name : str
    anchors : ndarray of shape (A,), int32
        Face vertices the item follows (A >= 3, not collinear).
    rest : ndarray of shape (P, 3), float64
        The item's mesh vertices at rest, model units (in the face's neutral frame).
    vertices : ndarray of shape (P,), int32, or None
        When the item is part of the bank's own mesh (ICT-FaceKit's eyeballs), the vertices it replaces
        in the rebuild; None for a separate mesh.
    faces : ndarray of shape (F, 3), int32, or None
        Triangles of a separate mesh, for export.
    """

    name: str
    anchors: np.ndarray
    rest: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None

    def anchor_data(self, bank: Bank) -> tuple[np.ndarray, np.ndarray]:
        """The anchors' neutral positions (A, 3) and deltas (N, A*3), float64: what a frame reads."""
        rest = bank.neutral[self.anchors].astype(np.float64)
        return rest, bank.deltas[:, self.anchors].astype(np.float64).reshape(bank.n_expressions, -1)

    def transform(self, bank: Bank, weights: np.ndarray, *, data=None) -> np.ndarray:
        """The item's rigid transform per frame: weights (..., N) -> (..., 4, 4) float64 homogeneous.

        ``data``: ``anchor_data(bank)``, precomputed once for a per-frame loop.
        """
        w = np.asarray(weights, dtype=np.float64)
        rest, deltas = self.anchor_data(bank) if data is None else data
        anchors_now = rest + (w @ deltas).reshape(w.shape[:-1] + rest.shape)
        r, t = kabsch(rest, anchors_now)
        m = np.zeros(w.shape[:-1] + (4, 4))
        m[..., :3, :3] = r
        m[..., :3, 3] = t
        m[..., 3, 3] = 1.0
        return m

    def positions(self, transform: np.ndarray) -> np.ndarray:
        """The item's mesh under transforms (..., 4, 4): (..., P, 3) float64."""
        m = np.asarray(transform)
        return np.einsum("...ij,pj->...pi", m[..., :3, :3], self.rest) + m[..., None, :3, 3]


@dataclass(frozen=True)
class Driver:
    """One edge set of the graph: ``target = clip(Σ coefficient * source)``.

    Attributes
    ----------
    target : str
        An expression of the accessory bank.
    sources : tuple of (str, float)
        Face expressions, or other accessories' expressions as ``"<accessory>.<expression>"``, with their
        coefficients c.
    """

    target: str
    sources: tuple[tuple[str, float], ...]


@dataclass(frozen=True, eq=False)
class AccessoryBank:
    """An accessory with its own expression bank, driven by the face (and other accessories).

    Attributes
    ----------
    name : str
    bank : Bank
        Its own neutral and expressions (bounds from the bank clip the driven weights).
    drivers : tuple of Driver
        Expressions without a driver stay at their rest value.
    """

    name: str
    bank: Bank
    drivers: tuple[Driver, ...]


class DriverGraph:
    """The accessory banks' drivers checked and ordered: evaluates λ_acc from face weights.

    Parameters
    ----------
    face_names : sequence of str, length N
        The face weights' names.
    accessories : sequence of AccessoryBank
    """

    def __init__(self, face_names: Sequence[str], accessories: Sequence[AccessoryBank]):
        self.face_names = tuple(face_names)
        self.accessories = tuple(accessories)
        face_pos = {n: i for i, n in enumerate(self.face_names)}
        nodes: dict[str, tuple[int, int]] = {}  # "acc.expr" -> (accessory index, expression index)
        for a, acc in enumerate(self.accessories):
            for j, n in enumerate(acc.bank.names):
                nodes[f"{acc.name}.{n}"] = (a, j)
        # edges: target node -> list of (source kind, index, coefficient)
        edges: dict[str, list[tuple[str, object, float]]] = {}
        for acc in self.accessories:
            seen: set[str] = set()
            for d, drv in enumerate(acc.drivers):
                where = f"accessories.{acc.name}.drivers[{d}]"
                if drv.target not in acc.bank.names:
                    raise FacebankError(f'{where}: unknown target "{drv.target}"{did_you_mean(drv.target, acc.bank.names)}')
                if drv.target in seen:
                    raise FacebankError(f'{where}: target "{drv.target}" is driven twice')
                seen.add(drv.target)
                lst = []
                for src, c in drv.sources:
                    if not np.isfinite(c):
                        raise FacebankError(f'{where}: coefficient of "{src}" must be finite, got {c}')
                    if src in face_pos:
                        lst.append(("face", face_pos[src], float(c)))
                    elif src in nodes:
                        lst.append(("acc", src, float(c)))
                    else:
                        pool = list(self.face_names) + list(nodes)
                        raise FacebankError(f'{where}: unknown expression "{src}"{did_you_mean(src, pool)}')
                edges[f"{acc.name}.{drv.target}"] = lst
        self._order = _toposort(edges)
        self._edges = edges
        self._nodes = nodes

    @property
    def names(self) -> tuple[str, ...]:
        """All accessory weights' names ``<accessory>.<expression>``, in output order."""
        return tuple(f"{acc.name}.{n}" for acc in self.accessories for n in acc.bank.names)

    def evaluate(self, face: np.ndarray) -> dict[str, np.ndarray]:
        """Accessory weights from face weights.

        face : ndarray of shape (..., N), float64
        -> {accessory name: ndarray of shape (..., N_acc)}, float64, clipped to each bank's bounds;
        undriven expressions hold their rest value.
        """
        face = np.asarray(face, dtype=np.float64)
        if face.shape[-1] != len(self.face_names):
            raise FacebankError(f"accessories: expected {len(self.face_names)} face weights, got {face.shape[-1]}")
        lead = face.shape[:-1]
        out = {acc.name: np.broadcast_to(acc.bank.rest, lead + (acc.bank.n_expressions,)).copy()
               for acc in self.accessories}
        for node in self._order:
            a, j = self._nodes[node]
            acc = self.accessories[a]
            val = np.zeros(lead)
            for kind, idx, c in self._edges[node]:
                if kind == "face":
                    val = val + c * face[..., idx]
                else:
                    sa, sj = self._nodes[idx]
                    val = val + c * out[self.accessories[sa].name][..., sj]
            out[acc.name][..., j] = np.clip(val, acc.bank.lo[j], acc.bank.hi[j])
        return out




def _toposort(edges: Mapping[str, list]) -> list[str]:
    """Driven nodes in an order where every accessory source comes before its target; cycles are errors."""
    state: dict[str, int] = {}
    order: list[str] = []

    def visit(node: str, path: list[str]) -> None:
        s = state.get(node, 0)
        if s == 2:
            return
        if s == 1:
            cyc = path[path.index(node):] + [node]
            raise FacebankError(f"accessories: drivers form a cycle: {' <- '.join(cyc)} "
                               "(each is driven by the next)")
        state[node] = 1
        for kind, idx, _ in edges.get(node, ()):
            if kind == "acc" and idx in edges:
                visit(idx, path + [node])
        state[node] = 2
        order.append(node)

    for node in edges:
        visit(node, [])
    return order
