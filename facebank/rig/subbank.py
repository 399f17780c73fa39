"""Sub-banks: the face cut into overlapping regions, each solved on its own (seed §4.2.2).

A brow raise should not be explained by a mouth shape that happens to move a brow marker a little.
Regions (eyes, brows, mouth, ...) each get their own markers and their own expressions and are solved
independently; the rebuild blends their results with per-vertex weights B_g(v) >= 0 that sum to 1 at
every vertex, soft across overlapping borders:

    E(v) = E0(v) + Σ_g B_g(v) Σ_{i in g} λ_gi ξ_i(v)

which is an ordinary rebuild of the *blended bank*: one expression ``<region>.<expression>`` per region
and expression, with deltas B_g ⊙ ξ_i. ``SubBanks.bank`` is that bank, so the rebuild, exports and
accessories need nothing new. The pipeline (``facebank.pipeline``) solves each region with its own
prepared solver over its own rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding
from ..errors import FacebankError

__all__ = ["Region", "SubBanks", "region_weights", "blend_weights"]


@dataclass(frozen=True, eq=False)
class Region:
    """One region of a sub-bank set-up.

    Attributes
    ----------
    name : str
    markers : tuple of str
        The markers solved for this region.
    expressions : tuple of str
        The expressions solved for this region.
    vertices : ndarray of shape (P,), int, or None
        The region's core vertices (full weight); grown softly by ``border``.
    paint : ndarray of shape (V,), float64, or None
        Painted raw weights >= 0 instead of ``vertices``.
    border : float
        Width of the soft border grown around ``vertices``, model units: raw weight falls from 1 to 0
        (smoothstep) over this distance from the nearest core vertex.
    """

    name: str
    markers: tuple[str, ...]
    expressions: tuple[str, ...]
    vertices: np.ndarray | None = None
    paint: np.ndarray | None = None
    border: float = 1.0


def region_weights(neutral: np.ndarray, region: Region) -> np.ndarray:
    """Raw (unnormalised) weight of one region at every vertex, shape (V,), float64 in [0, 1]."""
    v = len(neutral)
    if region.paint is not None:
        w = np.asarray(region.paint, dtype=np.float64)
        if w.shape != (v,) or not np.isfinite(w).all() or (w < 0).any():
            raise FacebankError(f"sub-bank {region.name!r}: painted weights must be {v} finite numbers >= 0")
        return w
    if region.vertices is None or len(region.vertices) == 0:
        raise FacebankError(f"sub-bank {region.name!r}: give vertices or painted weights")
    core = np.asarray(region.vertices, dtype=np.int64)
    if core.min() < 0 or core.max() >= v:
        raise FacebankError(f"sub-bank {region.name!r}: a vertex is out of range 0..{v - 1}")
    w = np.zeros(v)
    w[core] = 1.0
    if region.border > 0:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(neutral[core]).query(neutral, distance_upper_bound=region.border)
        t = np.clip(1.0 - d / region.border, 0.0, 1.0)  # inf (beyond the border) -> 0
        w = np.maximum(w, t * t * (3.0 - 2.0 * t))
    return w


def blend_weights(neutral: np.ndarray, regions: Sequence[Region]) -> np.ndarray:
    """Per-vertex blend weights B (G, V), float64: non-negative, summing to 1 at every vertex.

    Raw region weights are normalised; a vertex no region reaches takes the weights of the nearest vertex
    that one does (so the back of the head follows whatever region is closest instead of staying still
    while the face around it moves).
    """
    raw = np.stack([region_weights(neutral, r) for r in regions])
    total = raw.sum(axis=0)
    covered = total > 0
    if not covered.any():
        raise FacebankError("sub-banks: the regions cover no vertex")
    b = np.zeros_like(raw)
    b[:, covered] = raw[:, covered] / total[covered]
    if not covered.all():
        from scipy.spatial import cKDTree

        src = np.nonzero(covered)[0]
        _, j = cKDTree(neutral[src]).query(neutral[~covered])
        b[:, ~covered] = b[:, src[j]]
    return b


@dataclass(frozen=True, eq=False)
class SubBanks:
    """Regions prepared for a bank and a binding.

    Attributes
    ----------
    regions : tuple of Region
    blend : ndarray of shape (G, V), float64
        Per-vertex blend weights, summing to 1 over regions.
    bank : Bank
        The blended bank, expressions ``<region>.<expression>`` in region order, deltas B_g ⊙ ξ_i.
    columns : tuple of ndarray
        For each region, the indices of its expressions in ``bank`` (the blended bank).
    banks : tuple of Bank
        Each region's own bank (the source bank restricted to its expressions, bounds kept, unblended):
        what that region's solve sees.
    bindings : tuple of Binding
        Each region's markers.
    """

    regions: tuple[Region, ...]
    blend: np.ndarray
    bank: Bank
    columns: tuple[np.ndarray, ...]
    banks: tuple[Bank, ...]
    bindings: tuple[Binding, ...]

    @classmethod
    def build(cls, bank: Bank, binding: Binding, regions: Sequence[Region]) -> "SubBanks":
        """Check the regions against ``bank`` and ``binding`` and build the blended bank."""
        if not regions:
            raise FacebankError("sub-banks: no regions given")
        seen: set[str] = set()
        for r in regions:
            if r.name in seen:
                raise FacebankError(f"sub-banks: region {r.name!r} appears twice")
            seen.add(r.name)
            if not r.expressions:
                raise FacebankError(f"sub-bank {r.name!r}: no expressions")
            if not r.markers:
                raise FacebankError(f"sub-bank {r.name!r}: no markers")
            for m in r.markers:
                if m not in binding.names:
                    raise FacebankError(f"sub-bank {r.name!r}: unknown marker {m!r}")
        blend = blend_weights(bank.neutral, regions)
        names: list[str] = []
        deltas: list[np.ndarray] = []
        lo: list[float] = []
        hi: list[float] = []
        rest: list[float] = []
        cols = []
        banks = []
        bindings = []
        for g, r in enumerate(regions):
            sub = bank.subset(list(r.expressions))
            banks.append(sub)
            bindings.append(binding.subset(list(r.markers)))
            start = len(names)
            b = blend[g].astype(np.float32)[:, None]
            for i, n in enumerate(sub.names):
                names.append(f"{r.name}.{n}")
                deltas.append(sub.deltas[i] * b)
                lo.append(sub.lo[i])
                hi.append(sub.hi[i])
                rest.append(sub.rest[i])
            cols.append(np.arange(start, len(names)))
        blended = Bank(names=tuple(names), neutral=bank.neutral, deltas=np.stack(deltas),
                       face_sizes=bank.face_sizes, face_vertices=bank.face_vertices,
                       lo=np.array(lo), hi=np.array(hi), rest=np.array(rest), uvs=bank.uvs,
                       source=bank.source)
        blend.flags.writeable = False
        return cls(regions=tuple(regions), blend=blend, bank=blended, columns=tuple(cols),
                   banks=tuple(banks), bindings=tuple(bindings))

    @property
    def marker_names(self) -> tuple[str, ...]:
        """All markers any region uses, in first-use order."""
        out: list[str] = []
        for r in self.regions:
            out += [m for m in r.markers if m not in out]
        return tuple(out)

    def _rows(self, names: Sequence[str], g: int, dims: int) -> np.ndarray:
        """Rows of region ``g``'s markers in a solve over the markers ``names`` (marker-major, D each)."""
        pos = {n: i for i, n in enumerate(names)}
        missing = [m for m in self.regions[g].markers if m not in pos]
        if missing:
            raise FacebankError(f"sub-bank {self.regions[g].name!r}: markers {missing} are not in the input")
        k = np.array([pos[m] for m in self.regions[g].markers])
        return (k[:, None] * dims + np.arange(dims)).ravel()

    def region_weights_of(self, weights: np.ndarray, region: str) -> np.ndarray:
        """The slice of blended-bank weights (..., N_blended) that belongs to ``region``."""
        names = [r.name for r in self.regions]
        if region not in names:
            raise FacebankError(f"sub-banks: unknown region {region!r}")
        return np.asarray(weights)[..., self.columns[names.index(region)]]
