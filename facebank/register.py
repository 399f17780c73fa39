"""Assisted registration: bind a performer's markers to a character's neutral mesh.

From a few marker <-> vertex correspondences picked by the user, a similarity transform (Umeyama: scale,
rotation, translation) carries the performer's neutral marker cloud onto the neutral mesh; every marker
is then projected onto the closest point of the surface, giving a triangle + barycentric binding that is
written out as an editable marker map. The scale absorbs the size difference between performer and
character. Computation in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .bank import Bank
from .binding import MarkerEntry, MarkerMap
from .errors import FacebankError
from .take import UNITS, unit_scale

__all__ = ["umeyama", "closest_point_on_triangles", "closest_surface_points", "Registration", "register"]


def umeyama(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None
            ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity: minimize sum_k w_k ||s R P_k + t - Q_k||^2 over s > 0, rotations R, t.

    Umeyama (1991), with the reflection case excluded.

    Parameters
    ----------
    P, Q : ndarray of shape (K, 3), K >= 3 not collinear
    weights : ndarray of shape (K,), optional

    Returns
    -------
    s : float
    R : ndarray of shape (3, 3)
    t : ndarray of shape (3,)
        So that Q ~= s * P @ R.T + t.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mp, mq = w @ P, w @ Q
    Pc, Qc = P - mp, Q - mq
    cov = (Qc * w[:, None]).T @ Pc
    var_p = float(w @ (Pc ** 2).sum(axis=1))
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float((D * S).sum() / var_p)
    t = mq - s * R @ mp
    return s, R, t


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each triangle (a, b, c) to the point p, all arrays of shape (M, 3).

    Vectorised form of Ericson's region test (Real-Time Collision Detection, 5.1.5).

    Returns
    -------
    q : ndarray of shape (M, 3), the closest points
    bary : ndarray of shape (M, 3), their barycentric coordinates (u, v, w), q = u a + v b + w c
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v_in = np.where(den != 0, vb / den, 1 / 3)
        w_in = np.where(den != 0, vc / den, 1 / 3)
        bary = np.stack([1 - v_in - w_in, v_in, w_in], axis=1)
        # regions in reverse priority, so the first matching test of Ericson's order wins
        e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bary = np.where(e_bc[:, None], np.stack([0 * w_bc, 1 - w_bc, w_bc], 1), bary)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        w_ac = d2 / (d2 - d6)
        bary = np.where(e_ac[:, None], np.stack([1 - w_ac, 0 * w_ac, w_ac], 1), bary)
        v_c = (d6 >= 0) & (d5 <= d6)
        bary = np.where(v_c[:, None], np.array([0.0, 0.0, 1.0]), bary)
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v_ab = d1 / (d1 - d3)
        bary = np.where(e_ab[:, None], np.stack([1 - v_ab, v_ab, 0 * v_ab], 1), bary)
        v_b = (d3 >= 0) & (d4 <= d3)
        bary = np.where(v_b[:, None], np.array([0.0, 1.0, 0.0]), bary)
        v_a = (d1 <= 0) & (d2 <= 0)
        bary = np.where(v_a[:, None], np.array([1.0, 0.0, 0.0]), bary)
    bary = np.nan_to_num(bary, nan=1 / 3)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return q, bary


def closest_surface_points(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact closest surface point of each query point on a triangle mesh.

    A cKDTree over triangle centroids finds the candidates: with d0 the distance to the triangle of the
    nearest centroid, every triangle within d0 + (the largest centroid-to-corner distance) is tested, so
    the answer is exact, not a heuristic.

    Parameters
    ----------
    points : ndarray of shape (K, 3)
    vertices : ndarray of shape (V, 3)
    triangles : ndarray of shape (F, 3), int

    Returns
    -------
    tri_index : ndarray of shape (K,), int, index into ``triangles``
    bary : ndarray of shape (K, 3), barycentric coordinates on that triangle
    closest : ndarray of shape (K, 3)
    distance : ndarray of shape (K,)
    """
    pts = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cen = (A + B + C) / 3
    rmax = float(np.sqrt(np.max([((X - cen) ** 2).sum(1).max() for X in (A, B, C)])))
    tree = cKDTree(cen)
    _, near = tree.query(pts)
    q0, _ = closest_point_on_triangles(pts, A[near], B[near], C[near])
    d0 = np.linalg.norm(q0 - pts, axis=1)
    cand = tree.query_ball_point(pts, d0 + rmax + 1e-12)
    k = len(pts)
    tri_index = np.empty(k, np.int64)
    bary = np.empty((k, 3))
    closest = np.empty((k, 3))
    dist = np.empty(k)
    for i in range(k):
        idx = np.asarray(cand[i], dtype=np.int64)
        p = np.broadcast_to(pts[i], (len(idx), 3))
        q, bc = closest_point_on_triangles(p, A[idx], B[idx], C[idx])
        d = np.linalg.norm(q - p, axis=1)
        j = int(np.argmin(d))
        tri_index[i], bary[i], closest[i], dist[i] = idx[j], bc[j], q[j], d[j]
    return tri_index, bary, closest, dist


@dataclass(frozen=True, eq=False)
class Registration:
    """Result of ``register``.

    Attributes
    ----------
    marker_map : MarkerMap
        One triangle + barycentric entry per marker, in the given order (edit it, write it with
        ``formats.maptoml.write_map``).
    scale : float
        s of the similarity marker -> mesh (mesh units per marker unit).
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,), mesh units
        x_mesh = scale * rotation @ x_marker + translation.
    transformed : ndarray of shape (K, 3)
        The neutral markers carried onto the mesh, mesh units.
    surface : ndarray of shape (K, 3)
        Their closest surface points (the bound model points), mesh units.
    distance : ndarray of shape (K,)
        Distance from each carried marker to the surface, mesh units.
    correspondence_rms : float
        RMS of the similarity fit over the correspondences, mesh units.
    """

    marker_map: MarkerMap
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    transformed: np.ndarray
    surface: np.ndarray
    distance: np.ndarray
    correspondence_rms: float

    @property
    def rms(self) -> float:
        """RMS marker-to-surface distance over all markers, mesh units."""
        return float(np.sqrt(np.mean(self.distance ** 2)))


def register(bank: Bank, names: Sequence[str], neutral_markers: np.ndarray,
             correspondences: Mapping[str, int], *, units: str,
             weights: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
             region: np.ndarray | None = None, stable: Sequence[str] | None = None,
             marker_units: str | None = None, snap: bool = True, warp: bool = False) -> Registration:
    """Register a performer's neutral markers onto a bank's neutral mesh.

    1. Similarity from the correspondences: minimize sum_c ||s R m_c + t - E0[v_c]||^2 (Umeyama).
    2. Each carried marker s R m_k + t is projected onto the closest point of the neutral surface
       (triangle + barycentric).

    Parameters
    ----------
    bank : Bank
    names : sequence of str, length K
        Marker names, in the order of ``neutral_markers``.
    neutral_markers : ndarray of shape (K, 3)
        The markers in the performer's neutral frame (any length units: the scale absorbs them).
    correspondences : mapping marker name -> vertex index, at least 4, not all collinear
    units : str
        Length units of the bank; written into the map.
    weights : mapping name -> weight, or sequence of K weights, optional
        Marker importance written into the map (default 1).
    region : ndarray of int, optional
        Vertex indices the markers may bind to (e.g. the face, leaving out eyeballs and the back of the
        head); a triangle is a candidate when all its corners are in the region.
    stable : sequence of str, optional
        Stable (skull) markers, written into the map's ``stabilise`` section.
    marker_units : str, optional
        Units of ``neutral_markers``; they are converted to ``units`` first, so ``scale`` is the
        performer-to-character size ratio. Default: the markers are already in ``units``.
    snap : bool
        Bind each correspondence marker to its vertex exactly (the user said so), instead of to the
        closest surface point of its carried position.
    warp : bool
        After the similarity, bend the carried cloud with a thin-plate spline through the
        correspondences (they land exactly on their vertices and their neighbours follow), for
        performers whose proportions differ from the character's, not only their size.

    The map's ``[registration]`` table records ``scale``, ``rotation``, ``translation`` and
    ``linear`` = scale * rotation, the map from take axes to model axes that the retarget applies to
    marker displacements (in map units).
    """
    names = tuple(str(n) for n in names)
    X = np.asarray(neutral_markers, dtype=np.float64)
    if X.shape != (len(names), 3):
        raise FacebankError(f"register: neutral_markers must have shape ({len(names)}, 3), got {X.shape}")
    if not np.isfinite(X).all():
        bad = names[int(np.nonzero(~np.isfinite(X).all(axis=1))[0][0])]
        raise FacebankError(f"register: marker {bad!r} has no position in the neutral frame")
    if len(set(names)) != len(names):
        raise FacebankError("register: marker names must be unique")
    if units not in UNITS:
        raise FacebankError(f"register: unknown units {units!r}, expected one of {', '.join(UNITS)}")
    if marker_units is not None:
        X = X * unit_scale(marker_units, units, where="register: marker_units")
    if len(correspondences) < 4:
        raise FacebankError(f"register: need at least 4 marker-vertex correspondences, got {len(correspondences)}")
    v = bank.n_vertices
    for n, vi in correspondences.items():
        if n not in names:
            raise FacebankError(f"register: correspondence names marker {n!r}, which is not among the markers")
        if not 0 <= int(vi) < v:
            raise FacebankError(f"register: correspondence {n!r} -> vertex {vi} is out of range 0..{v - 1}")
    ci = [names.index(n) for n in correspondences]
    P = X[ci]
    E0 = bank.neutral.astype(np.float64)
    Q = E0[np.asarray([int(x) for x in correspondences.values()])]
    sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
    if sv[1] <= 1e-6 * sv[0]:
        raise FacebankError("register: the correspondence markers are collinear; pick markers spread over the face")
    s, R, t = umeyama(P, Q)
    fit_rms = float(np.sqrt(np.mean(((s * P @ R.T + t - Q) ** 2).sum(1))))
    Y = s * X @ R.T + t
    if warp:
        from scipy.interpolate import RBFInterpolator

        try:
            rbf = RBFInterpolator(Y[ci], Q - Y[ci], kernel="thin_plate_spline", degree=1)
        except (ValueError, np.linalg.LinAlgError):  # coplanar correspondences: no linear term
            rbf = RBFInterpolator(Y[ci], Q - Y[ci], kernel="thin_plate_spline", degree=0)
        Y = Y + rbf(Y)

    tris = bank.triangles
    if region is not None:
        allowed = np.zeros(v, bool)
        allowed[np.asarray(region, dtype=np.int64)] = True
        tris = tris[allowed[tris].all(axis=1)]
        if len(tris) == 0:
            raise FacebankError("register: no triangle of the mesh lies inside the given region")
    ti, bary, surf, dist = closest_surface_points(Y, E0, tris)

    if weights is None:
        wk = np.ones(len(names))
    elif isinstance(weights, Mapping):
        unknown = [n for n in weights if n not in names]
        if unknown:
            raise FacebankError(f"register: weights name unknown markers {unknown}")
        wk = np.array([float(weights.get(n, 1.0)) for n in names])
    else:
        wk = np.asarray(weights, dtype=np.float64)
        if wk.shape != (len(names),):
            raise FacebankError(f"register: weights must have {len(names)} values, got {wk.shape}")
    snapped = {names.index(n): int(vi) for n, vi in correspondences.items()} if snap else {}
    entries = []
    for k, n in enumerate(names):
        if k in snapped:
            surf[k] = E0[snapped[k]]
            dist[k] = float(np.linalg.norm(Y[k] - surf[k]))
            entries.append(MarkerEntry(name=n, vertex=snapped[k], weight=float(wk[k])))
            continue
        b = np.clip(bary[k], 0.0, 1.0)
        b = b / b.sum()
        entries.append(MarkerEntry(name=n, triangle=tuple(int(x) for x in tris[ti[k]]),
                                   barycentric=tuple(float(x) for x in b), weight=float(wk[k])))
    extra: dict = {"registration": {
        "scale": s, "rotation": R.tolist(), "translation": t.tolist(), "linear": (s * R).tolist()}}
    if stable is not None:
        missing = [n for n in stable if n not in names]
        if missing:
            raise FacebankError(f"register: stable markers {missing} are not among the markers")
        extra["stabilise"] = {"markers": list(stable)}
    mm = MarkerMap(markers=tuple(entries), units=units, source="<registration>", extra=extra)
    return Registration(marker_map=mm, scale=s, rotation=R, translation=t, transformed=Y, surface=surf,
                        distance=dist, correspondence_rms=fit_rms)
