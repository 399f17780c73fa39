"""The expression bank: a neutral mesh E0 and N expressions stored as deltas xi_i = E_i - E0.

Every other part of facebank reads the bank: the binding samples its deltas at the markers, the solver
finds weights for them and the rebuild turns weights back into a whole face E0 + sum_i w_i xi_i.
Positions and deltas are stored as float32 in the model's units; solves run in float64.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import FacebankError, did_you_mean

__all__ = ["Bank", "triangulate"]


def triangulate(face_sizes: np.ndarray, face_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given in CSR form.

    Parameters
    ----------
    face_sizes : ndarray of shape (F,), int
        Number of corners of each polygon (3 or more).
    face_vertices : ndarray of shape (sum(face_sizes),), int
        Vertex indices of all polygons, one after the other.

    Returns
    -------
    triangles : ndarray of shape (Ft, 3), int32
    tri_face : ndarray of shape (Ft,), int32
        Index of the polygon each triangle comes from.
    """
    sizes = np.asarray(face_sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    ntri = sizes - 2
    tri_face = np.repeat(np.arange(len(sizes), dtype=np.int32), ntri)
    # corner j of the fan for the t-th triangle of polygon f: (0, t+1, t+2)
    local = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    base = np.repeat(starts, ntri)
    fv = np.asarray(face_vertices, dtype=np.int32)
    triangles = np.stack([fv[base], fv[base + local + 1], fv[base + local + 2]], axis=1)
    return triangles.astype(np.int32), tri_face


@dataclass(frozen=True, eq=False)
class Bank:
    """A neutral face and N expressions of the same topology.

    Attributes
    ----------
    names : tuple of str, length N
        Expression names (the file stem for a folder of OBJs).
    neutral : ndarray of shape (V, 3), float32
        Neutral positions E0, model units.
    deltas : ndarray of shape (N, V, 3), float32
        Expression deltas xi_i = E_i - E0, model units.
    face_sizes : ndarray of shape (F,), int32
        Corners per polygon of the original mesh.
    face_vertices : ndarray of shape (sum(face_sizes),), int32
        Vertex indices of the polygons, concatenated.
    triangles : ndarray of shape (Ft, 3), int32
        The polygons fan-triangulated, for barycentric binding and export.
    lo, hi : ndarray of shape (N,), float64
        Bounds of each weight; default [0, 1].
    rest : ndarray of shape (N,), float64
        Value held by an expression the markers cannot see; default 0.
    uvs : ndarray of shape (V, 2), float32, or None
        Per-vertex texture coordinates when the source had them.
    source : str
        Where the bank came from, for messages.
    """

    names: tuple[str, ...]
    neutral: np.ndarray
    deltas: np.ndarray
    face_sizes: np.ndarray
    face_vertices: np.ndarray
    lo: np.ndarray = field(default=None)  # type: ignore[assignment]
    hi: np.ndarray = field(default=None)  # type: ignore[assignment]
    rest: np.ndarray = field(default=None)  # type: ignore[assignment]
    uvs: np.ndarray | None = None
    source: str = "<memory>"
    triangles: np.ndarray = field(init=False, repr=False)
    tri_face: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        neutral = np.ascontiguousarray(self.neutral, dtype=np.float32)
        deltas = np.ascontiguousarray(self.deltas, dtype=np.float32)
        names = tuple(str(n) for n in self.names)
        if neutral.ndim != 2 or neutral.shape[1] != 3:
            raise FacebankError(f"{self.source}: neutral must have shape (V, 3), got {neutral.shape}")
        v = neutral.shape[0]
        if deltas.ndim != 3 or deltas.shape[1:] != (v, 3) or deltas.shape[0] != len(names):
            raise FacebankError(
                f"{self.source}: deltas must have shape ({len(names)}, {v}, 3), got {deltas.shape}")
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise FacebankError(f"{self.source}: expression name {dup!r} appears twice")
        if not np.isfinite(neutral).all():
            raise FacebankError(f"{self.source}: neutral has non-finite positions")
        if not np.isfinite(deltas).all():
            bad = int(np.nonzero(~np.isfinite(deltas).all(axis=(1, 2)))[0][0])
            raise FacebankError(f"{self.source}: expression {names[bad]!r} has non-finite positions")
        sizes = np.ascontiguousarray(self.face_sizes, dtype=np.int32)
        fverts = np.ascontiguousarray(self.face_vertices, dtype=np.int32)
        if sizes.sum() != len(fverts):
            raise FacebankError(f"{self.source}: face sizes sum to {sizes.sum()}, "
                                f"but {len(fverts)} face indices are given")
        if len(sizes) and sizes.min() < 3:
            raise FacebankError(f"{self.source}: face {int(np.argmin(sizes))} has fewer than 3 corners")
        if len(fverts) and (fverts.min() < 0 or fverts.max() >= v):
            raise FacebankError(f"{self.source}: a face refers to a vertex outside 0..{v - 1}")
        n = len(names)
        lo = np.zeros(n) if self.lo is None else np.asarray(self.lo, dtype=np.float64).copy()
        hi = np.ones(n) if self.hi is None else np.asarray(self.hi, dtype=np.float64).copy()
        rest = np.zeros(n) if self.rest is None else np.asarray(self.rest, dtype=np.float64).copy()
        for label, arr in (("lo", lo), ("hi", hi), ("rest", rest)):
            if arr.shape != (n,):
                raise FacebankError(f"{self.source}: {label} must have shape ({n},), got {arr.shape}")
        if np.any(lo > hi):
            bad = int(np.nonzero(lo > hi)[0][0])
            raise FacebankError(f"{self.source}: expression {names[bad]!r} has lo {lo[bad]} > hi {hi[bad]}")
        rest = np.clip(rest, lo, hi)
        tris, tri_face = triangulate(sizes, fverts)
        for arr in (neutral, deltas, sizes, fverts, lo, hi, rest, tris, tri_face):
            arr.flags.writeable = False
        set_ = object.__setattr__
        set_(self, "names", names)
        set_(self, "neutral", neutral)
        set_(self, "deltas", deltas)
        set_(self, "face_sizes", sizes)
        set_(self, "face_vertices", fverts)
        set_(self, "lo", lo)
        set_(self, "hi", hi)
        set_(self, "rest", rest)
        set_(self, "triangles", tris)
        set_(self, "tri_face", tri_face)
        if self.uvs is not None:
            uvs = np.ascontiguousarray(self.uvs, dtype=np.float32)
            if uvs.shape != (v, 2):
                raise FacebankError(f"{self.source}: uvs must have shape ({v}, 2), got {uvs.shape}")
            set_(self, "uvs", uvs)

    @property
    def n_vertices(self) -> int:
        """V, the number of vertices."""
        return self.neutral.shape[0]

    @property
    def n_expressions(self) -> int:
        """N, the number of expressions."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of expression ``name``; a FacebankError naming the close matches if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise FacebankError(f"{self.source}: unknown expression {name!r}"
                                f"{did_you_mean(name, self.names, n=3)}") from None

    def expression(self, name_or_index: str | int) -> np.ndarray:
        """Positions E_i of one expression, shape (V, 3), float32."""
        i = self.index(name_or_index) if isinstance(name_or_index, str) else int(name_or_index)
        return self.neutral + self.deltas[i]

    def with_bounds(self, lo: Sequence[float] | np.ndarray | None = None,
                    hi: Sequence[float] | np.ndarray | None = None,
                    rest: Sequence[float] | np.ndarray | None = None) -> "Bank":
        """A copy with other per-expression bounds or rest values (None keeps the current ones)."""
        return dataclasses.replace(
            self,
            lo=self.lo if lo is None else np.asarray(lo, dtype=np.float64),
            hi=self.hi if hi is None else np.asarray(hi, dtype=np.float64),
            rest=self.rest if rest is None else np.asarray(rest, dtype=np.float64),
        )

    def subset(self, names: Sequence[str]) -> "Bank":
        """A bank holding only the named expressions, in the given order."""
        idx = [self.index(n) for n in names]
        return dataclasses.replace(
            self, names=tuple(self.names[i] for i in idx), deltas=self.deltas[idx],
            lo=self.lo[idx], hi=self.hi[idx], rest=self.rest[idx])

    def with_expressions(self, names: Sequence[str], deltas: np.ndarray) -> "Bank":
        """A bank whose expressions are replaced by ``names`` and ``deltas`` (N', V, 3), bounds [0, 1]."""
        return Bank(names=tuple(names), neutral=self.neutral, deltas=deltas,
                    face_sizes=self.face_sizes, face_vertices=self.face_vertices,
                    uvs=self.uvs, source=self.source)
