"""Virtual markers: model points that follow nearby real markers and join the solve (seed §4.1).

A sparse marker set leaves parts of the face unseen (the lips between two markers, the cheek above a
corner). A zone — an ellipsoid around a real marker's bound point — says how far that marker's motion
reaches. Chosen model vertices inside zones become virtual markers: each one's displacement is built from
the real markers whose zones enclose it, and it enters the solve as extra rows with its own weight.

Falloff. With d the normalised ellipsoid distance of a point to a zone's centre (d = 1 on the ellipsoid
surface, 0 at its centre), the zone's influence is f(d) = exp(-d² / (2 σ²)) inside the ellipsoid and 0
outside ("gaussian", the default); "linear" 1 - d, "smooth" 1 - (3d² - 2d³) and "constant" 1 are the
others.

Displacement. For virtual marker j with influences f_jk from zones on real markers k,

    e_j = (Σ_k f_jk e_k / Σ_k f_jk) · max_k f_jk

the influence-weighted average of the enclosing markers' displacements, scaled by the strongest
influence: a point inside one zone moves as that marker times the falloff; a point that several zones
reach fully moves as their average. A missing real marker (NaN) drops out of the sums for that frame;
a virtual marker whose markers are all missing is NaN and the solver drops its rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..bank import Bank
from ..binding import Binding
from ..errors import FacebankError, did_you_mean

__all__ = ["Zone", "VirtualMarkers", "FALLOFFS", "falloff"]

Falloff = Literal["gaussian", "linear", "smooth", "constant"]
FALLOFFS = ("gaussian", "linear", "smooth", "constant")


def falloff(d: np.ndarray, kind: str = "gaussian", sigma: float = 0.5) -> np.ndarray:
    """Influence of a zone at normalised ellipsoid distance d (any shape, float64); 0 where d > 1."""
    d = np.asarray(d, dtype=np.float64)
    if kind == "gaussian":
        f = np.exp(-0.5 * (d / sigma) ** 2)
    elif kind == "linear":
        f = 1.0 - d
    elif kind == "smooth":
        f = 1.0 - d * d * (3.0 - 2.0 * d)
    elif kind == "constant":
        f = np.ones_like(d)
    else:
        raise FacebankError(f"virtual zone: unknown falloff {kind!r}, expected one of {', '.join(FALLOFFS)}")
    return np.where(d <= 1.0, f, 0.0)


@dataclass(frozen=True)
class Zone:
    """An ellipsoidal zone of influence around one real marker.

    Attributes
    ----------
    marker : str
        The real marker whose motion the zone spreads.
    radii : tuple of 3 float
        Semi-axes of the ellipsoid, model units, along the rotated x, y, z axes.
    offset : tuple of 3 float
        Centre relative to the marker's bound point on the neutral, model units.
    rotation : ndarray of shape (3, 3), float64
        Orientation: columns are the ellipsoid's axes in model coordinates (identity: axis-aligned).
    falloff : {"gaussian", "linear", "smooth", "constant"}
    sigma : float
        Width of the Gaussian falloff in normalised distance.
    weight : float
        Row weight of the virtual markers this zone drives (blended by influence where zones overlap).
    """

    marker: str
    radii: tuple[float, float, float]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: np.ndarray | None = None
    falloff: Falloff = "gaussian"
    sigma: float = 0.5
    weight: float = 0.5

    def __post_init__(self) -> None:
        where = f"virtual zone on {self.marker!r}"
        r = np.asarray(self.radii, dtype=np.float64)
        if r.shape != (3,) or not (np.isfinite(r).all() and (r > 0).all()):
            raise FacebankError(f"{where}: radii must be 3 positive numbers, got {np.asarray(self.radii).tolist()}")
        o = np.asarray(self.offset, dtype=np.float64)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise FacebankError(f"{where}: offset must be 3 finite numbers, got {np.asarray(self.offset).tolist()}")
        rot = np.eye(3) if self.rotation is None else np.asarray(self.rotation, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6):
            raise FacebankError(f"{where}: rotation must be an orthonormal 3x3 matrix")
        if self.falloff not in FALLOFFS:
            raise FacebankError(f"{where}: unknown falloff {self.falloff!r}, expected one of {', '.join(FALLOFFS)}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise FacebankError(f"{where}: sigma must be > 0, got {self.sigma}")
        if not (np.isfinite(self.weight) and self.weight >= 0):
            raise FacebankError(f"{where}: weight must be >= 0, got {self.weight}")
        object.__setattr__(self, "radii", tuple(float(x) for x in r))
        object.__setattr__(self, "offset", tuple(float(x) for x in o))
        object.__setattr__(self, "rotation", rot)

    def distance(self, centre: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Normalised ellipsoid distance of points (P, 3) from the zone placed at ``centre`` (3,)."""
        local = (np.asarray(points, dtype=np.float64) - (centre + np.asarray(self.offset))) @ self.rotation
        return np.sqrt(((local / np.asarray(self.radii)) ** 2).sum(axis=-1))


@dataclass(frozen=True, eq=False)
class VirtualMarkers:
    """J virtual markers bound to vertices, driven by the K real markers of a binding.

    Attributes
    ----------
    vertices : ndarray of shape (J,), int32
        The model vertices that act as virtual markers.
    names : tuple of str, length J
        ``virtual.<vertex>``.
    real : tuple of str, length K
        Names of the real markers, in the order of the displacements ``displacements`` expects.
    influence : ndarray of shape (J, K), float64
        f_jk: the strongest falloff of any zone on marker k at virtual marker j (0 where none reaches).
    weights : ndarray of shape (J,), float64
        Row weight of each virtual marker.
    """

    vertices: np.ndarray
    names: tuple[str, ...]
    real: tuple[str, ...]
    influence: np.ndarray
    weights: np.ndarray

    @property
    def n_virtual(self) -> int:
        return len(self.vertices)

    @classmethod
    def build(cls, bank: Bank, binding: Binding, zones: Sequence[Zone], *,
              vertices: Sequence[int] | None = None, per_zone: int = 0, seed: int = 0) -> "VirtualMarkers":
        """Place zones on the binding's bound points and pick the virtual marker vertices.

        Parameters
        ----------
        bank : Bank
        binding : Binding
            The real markers (K); every zone's marker must be one of them.
        zones : sequence of Zone
        vertices : sequence of int, optional
            Chosen vertices; each must lie inside at least one zone.
        per_zone : int
            Instead of (or besides) ``vertices``: this many vertices per zone, spread by farthest-point
            sampling over the vertices the zone encloses (its real marker's own vertices excluded).
        """
        if not zones:
            raise FacebankError("virtual markers: no zones given")
        v = bank.n_vertices
        centres = binding.points(bank.neutral)  # (K, 3)
        kidx = []
        for z in zones:
            if z.marker not in binding.names:
                raise FacebankError(f'virtual zone: unknown marker "{z.marker}"{did_you_mean(z.marker, binding.names)}')
            kidx.append(binding.names.index(z.marker))
        chosen: list[int] = []
        if vertices is not None:
            for x in vertices:
                if not 0 <= int(x) < v:
                    raise FacebankError(f"virtual markers: vertex {x} is out of range 0..{v - 1}")
                chosen.append(int(x))
        if per_zone:
            bound = set(binding.triangles.ravel().tolist())
            rng = np.random.default_rng(seed)
            for z, k in zip(zones, kidx):
                inside = np.nonzero(z.distance(centres[k], bank.neutral) <= 1.0)[0]
                inside = np.array([i for i in inside if i not in bound and i not in chosen], dtype=np.int64)
                chosen += _farthest_points(bank.neutral, inside, per_zone, rng)
        if not chosen:
            raise FacebankError("virtual markers: no vertices chosen (give vertices or per_zone)")
        if len(set(chosen)) != len(chosen):
            dup = next(x for x in chosen if chosen.count(x) > 1)
            raise FacebankError(f"virtual markers: vertex {dup} is chosen twice")
        vert = np.asarray(chosen, dtype=np.int32)
        pos = bank.neutral[vert].astype(np.float64)
        k_all = binding.n_markers
        infl = np.zeros((len(vert), k_all))
        wnum = np.zeros(len(vert))
        wden = np.zeros(len(vert))
        for z, k in zip(zones, kidx):
            f = falloff(z.distance(centres[k], pos), z.falloff, z.sigma)
            infl[:, k] = np.maximum(infl[:, k], f)
            wnum += f * z.weight
            wden += f
        outside = np.nonzero(infl.max(axis=1) <= 0)[0]
        if len(outside):
            raise FacebankError(f"virtual markers: vertex {int(vert[outside[0]])} lies outside every zone")
        return cls(vertices=vert, names=tuple(f"virtual.{int(x)}" for x in vert), real=binding.names,
                   influence=infl, weights=wnum / wden)

    def displacements(self, real: np.ndarray) -> np.ndarray:
        """Virtual marker displacements from the real ones.

        real : ndarray of shape (..., K, D), the real markers' displacements (NaN where missing)
        -> ndarray of shape (..., J, D), float64
        """
        e = np.asarray(real, dtype=np.float64)
        if e.shape[-2] != len(self.real):
            raise FacebankError(f"virtual markers: expected displacements of {len(self.real)} markers, "
                                f"got {e.shape[-2]}")
        present = np.isfinite(e).all(axis=-1)  # (..., K)
        f = self.influence  # (J, K)
        if present.all():
            num = np.einsum("jk,...kd->...jd", f, e)
            den = f.sum(axis=1)
            mx = f.max(axis=1)
            return num * (mx / den)[:, None]
        pf = present[..., None, :] * f  # (..., J, K)
        num = np.einsum("...jk,...kd->...jd", pf, np.where(present[..., None], e, 0.0))
        den = pf.sum(axis=-1)
        mx = pf.max(axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = num * (mx / den)[..., None]
        out[den <= 0] = np.nan
        return out

    def mixing(self) -> np.ndarray:
        """The linear map of ``displacements`` when no marker is missing: G (J, K), e_virtual = G e_real."""
        f = self.influence
        return f * (f.max(axis=1) / f.sum(axis=1))[:, None]

    def extend(self, binding: Binding) -> Binding:
        """The binding with the virtual markers appended as vertex bindings (K + J markers)."""
        if binding.names != self.real:
            raise FacebankError("virtual markers: the binding's markers differ from those the zones were built on")
        j = self.n_virtual
        return Binding(
            names=binding.names + self.names,
            triangles=np.vstack([binding.triangles, np.repeat(self.vertices[:, None], 3, axis=1)]),
            barycentric=np.vstack([binding.barycentric, np.tile([1.0, 0.0, 0.0], (j, 1))]),
            weights=np.concatenate([binding.weights, self.weights]),
            gains=np.vstack([binding.gains, np.ones((j, 3))]),
            source=binding.source,
            scales=None if binding.scales is None else np.concatenate([binding.scales, np.ones(j)]),
            relative=None if binding.relative is None else np.concatenate([binding.relative, np.zeros(j, bool)]),
            spans=None if binding.spans is None else np.concatenate([binding.spans, np.zeros(j, bool)]),
            axis_weights=binding.axis_weights,
            only=None if binding.only is None else tuple(binding.only) + (None,) * j,
        )

    def augment(self, real: np.ndarray) -> np.ndarray:
        """Real displacements (..., K, D) followed by the virtual ones: (..., K + J, D), float64."""
        e = np.asarray(real, dtype=np.float64)
        return np.concatenate([e, self.displacements(e)], axis=-2)

    def design_rows(self, bank: Bank, dims: int = 3) -> np.ndarray:
        """The virtual markers' rows of A: shape (J*D, N), float64, marker-major."""
        a = bank.deltas[:, self.vertices, :dims].astype(np.float64)  # (N, J, D)
        return np.ascontiguousarray(a.reshape(bank.n_expressions, -1).T)


def _farthest_points(x: np.ndarray, pool: np.ndarray, n: int, rng: np.random.Generator) -> list[int]:
    """Up to n indices of ``pool`` spread by farthest-point sampling over positions x."""
    if len(pool) == 0:
        return []
    p = x[pool].astype(np.float64)
    first = int(rng.integers(len(pool)))
    out = [first]
    d = np.linalg.norm(p - p[first], axis=1)
    while len(out) < min(n, len(pool)):
        nxt = int(np.argmax(d))
        out.append(nxt)
        d = np.minimum(d, np.linalg.norm(p - p[nxt], axis=1))
    return [int(pool[i]) for i in out]
