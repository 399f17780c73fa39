"""Split expressions: one shape becomes a left and a right half (seed §4.2.2).

A split gives the solve one more column, so an asymmetric performance (a one-sided pucker) can be
matched by a symmetric sculpt. The cut is a plane — by default the mid-sagittal plane found from the
neutral's own mirror symmetry — softened by a blend band. The halves sum exactly (bit for bit, in
float32) to the original at every vertex. Halves are named ``X_L`` and ``X_R`` (the ARKit / ICT-FaceKit
convention); ``_L`` is the side the plane's normal points to, the character's left (+x in ICT-FaceKit).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from ..bank import Bank
from ..errors import FacebankError

__all__ = ["Plane", "symmetry_plane", "side_weights", "split_deltas", "split_expression",
           "split_expressions", "split_names"]


@dataclass(frozen=True)
class Plane:
    """A cutting plane: points x with ``dot(x - point, normal) = 0``.

    Attributes
    ----------
    point : ndarray of shape (3,), float64
        A point on the plane, model units.
    normal : ndarray of shape (3,), float64
        Unit normal; it points to the side whose half is named ``_L``.
    residual : float
        For a fitted symmetry plane, the RMS distance (model units) between the mirrored sample and its
        nearest neighbours: small when the neutral really is symmetric. NaN for a given plane.
    """

    point: np.ndarray
    normal: np.ndarray
    residual: float = float("nan")

    def __post_init__(self) -> None:
        p = np.asarray(self.point, dtype=np.float64).reshape(3)
        n = np.asarray(self.normal, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(n)
        if not (np.isfinite(p).all() and np.isfinite(norm) and norm > 0):
            raise FacebankError(f"split plane: point {p.tolist()} and normal {n.tolist()} must be finite, "
                                "normal non-zero")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "normal", n / norm)

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """Signed distance of points x (..., 3) to the plane, positive on the ``_L`` side."""
        return (np.asarray(x, dtype=np.float64) - self.point) @ self.normal

    def reflect(self, x: np.ndarray) -> np.ndarray:
        """Mirror images of points x (..., 3)."""
        x = np.asarray(x, dtype=np.float64)
        return x - 2.0 * self.signed_distance(x)[..., None] * self.normal


def symmetry_plane(neutral: np.ndarray, *, sample: int = 4000, iterations: int = 60,
                   seed: int = 0) -> Plane:
    """The mirror plane of a (nearly) symmetric mesh.

    PCA gives three candidate planes through the centroid; the one whose reflection lands closest to the
    mesh wins, and a few ICP-style rounds refine it (each mirrored point is paired with its nearest
    vertex; the plane becomes the perpendicular bisector of the pairs). The normal is oriented to the
    positive side of its largest axis, so in a +x-left model ``_L`` is the character's left.

    Parameters
    ----------
    neutral : ndarray of shape (V, 3)
        Neutral positions, model units.
    sample : int
        Vertices used for the fit (a random subset; all when V is smaller).
    """
    from scipy.spatial import cKDTree

    x = np.asarray(neutral, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(x), size=min(sample, len(x)), replace=False)
    s = x[idx]
    tree = cKDTree(x)
    c = s.mean(axis=0)
    _, _, vt = np.linalg.svd(s - c, full_matrices=False)

    def score(plane: Plane) -> float:
        d, _ = tree.query(plane.reflect(s))
        return float(np.sqrt(np.mean(d ** 2)))

    # models are usually modelled axis-aligned, so the coordinate planes are candidates beside PCA's
    cands = [Plane(c, n) for n in np.vstack([vt, np.eye(3)])]
    scores = [score(p) for p in cands]
    best, best_score = cands[int(np.argmin(scores))], min(scores)
    plane = best
    for _ in range(iterations):
        dist, j = tree.query(plane.reflect(s))
        diff = s - x[j]
        # mirror pairs (s, q) straddle the plane: their differences lie along its normal, their midpoints
        # on it; the dominant direction of the differences is sign-free
        big = ((np.linalg.norm(diff, axis=1) > 1e-9 * (1 + np.abs(s).max()))
               & (dist <= np.quantile(dist, 0.8)))  # trimmed: drop the worst-matched fifth
        if big.sum() < 3:
            break
        _, _, dv = np.linalg.svd(diff[big], full_matrices=False)
        plane = Plane(((s + x[j]) / 2)[big].mean(axis=0), dv[0])
        sc = score(plane)
        if sc < best_score:
            best, best_score = plane, sc
    n = best.normal
    if n[np.argmax(np.abs(n))] < 0:
        n = -n
    return Plane(best.point, n, residual=best_score)


def side_weights(neutral: np.ndarray, plane: Plane, width: float) -> np.ndarray:
    """Per-vertex share of the ``_L`` half: 1 on the ``_L`` side, 0 on the other, a smoothstep across the
    band of ``width`` (model units) centred on the plane; 0.5 on the plane.

    Returns ndarray of shape (V,), float64, in [0, 1].
    """
    s = plane.signed_distance(neutral)
    if width <= 0:
        return np.where(s > 0, 1.0, np.where(s < 0, 0.0, 0.5))
    with np.errstate(over="ignore"):  # a band far narrower than the mesh is a hard cut
        t = np.clip(0.5 + s / width, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def split_deltas(delta: np.ndarray, w_left: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split one expression's deltas (V, 3) into halves that sum exactly to it in float32.

    The larger share at each vertex is rounded from ``w * delta``; the smaller is the exact difference
    ``delta - larger`` (Sterbenz: the subtraction of two floats within a factor two is exact), so
    ``left + right == delta`` holds bit for bit.
    """
    d = np.asarray(delta, dtype=np.float32)
    w = np.asarray(w_left, dtype=np.float64)[:, None]
    big_left = w >= 0.5
    share = np.where(big_left, w, 1.0 - w)
    big = (share * d).astype(np.float32)
    small = d - big
    left = np.where(big_left, big, small).astype(np.float32)
    right = np.where(big_left, small, big).astype(np.float32)
    return left, right


def split_names(name: str) -> tuple[str, str]:
    """The names of the two halves of ``name``: ``(name_L, name_R)``."""
    return f"{name}_L", f"{name}_R"


def split_expression(bank: Bank, name: str, *, plane: Plane | None = None, width: float = 1.0,
                     unsplittable: Iterable[str] = ()) -> Bank:
    """A bank in which expression ``name`` is replaced by its halves ``name_L`` then ``name_R``.

    Parameters
    ----------
    bank : Bank
    name : str
        Expression to split; it must not be in ``unsplittable`` and its half names must be free.
    plane : Plane, optional
        The cut; default the symmetry plane of the neutral.
    width : float
        Blend band width in model units (0 for a hard cut).
    unsplittable : iterable of str
        Expressions marked as not to be split (jawOpen, say); splitting one is an error.

    Returns
    -------
    Bank with N + 1 expressions; both halves keep the original's bounds and rest value.
    """
    return split_expressions(bank, [name], plane=plane, width=width, unsplittable=unsplittable)


def split_expressions(bank: Bank, names: Sequence[str], *, plane: Plane | None = None,
                      width: float = 1.0, unsplittable: Iterable[str] = ()) -> Bank:
    """Split several expressions at once (see ``split_expression``); the plane is fitted once."""
    unsplittable = set(unsplittable)
    if not np.isfinite(width) or width < 0:
        raise FacebankError(f"split: width must be a finite number >= 0, got {width}")
    todo = []
    for n in names:
        if n in unsplittable:
            raise FacebankError(f"split: expression {n!r} is marked unsplittable")
        bank.index(n)
        if n in todo:
            raise FacebankError(f"split: expression {n!r} is listed twice")
        for half in split_names(n):
            if half in bank.names:
                raise FacebankError(f"split: cannot split {n!r}, the bank already has {half!r}")
        todo.append(n)
    if not todo:
        return bank
    if plane is None:
        plane = symmetry_plane(bank.neutral)
    w = side_weights(bank.neutral, plane, width)
    out_names: list[str] = []
    deltas: list[np.ndarray] = []
    lo: list[float] = []
    hi: list[float] = []
    rest: list[float] = []
    for i, n in enumerate(bank.names):
        if n in todo:
            left, right = split_deltas(bank.deltas[i], w)
            out_names += list(split_names(n))
            deltas += [left, right]
            lo += [bank.lo[i]] * 2
            hi += [bank.hi[i]] * 2
            rest += [bank.rest[i]] * 2
        else:
            out_names.append(n)
            deltas.append(bank.deltas[i])
            lo.append(bank.lo[i])
            hi.append(bank.hi[i])
            rest.append(bank.rest[i])
    return dataclasses.replace(bank, names=tuple(out_names), deltas=np.stack(deltas),
                               lo=np.array(lo), hi=np.array(hi), rest=np.array(rest))
