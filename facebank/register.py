"""Assisted registration: bind a performer's markers to a character's neutral mesh.

From a few marker <-> vertex (or landmark) pairs picked by the user, a similarity transform (Umeyama:
scale, rotation, translation) carries the performer's neutral marker cloud onto the neutral mesh; every
marker is then bound to the closest point of the surface from its carried position (triangle +
barycentric), written out as an editable marker map. Displacements are later carried into model axes by
s R only: no warp, no snapping, so a bound point is where the marker really sits on the character's
face. The scale absorbs the size difference between performer and character. Computation in float64.

A 2D take (a camera's image plane, D = 2) is registered orthographically (weak perspective): the image is
taken to be the model's front view (model x, y; the face looks along +z), the similarity is the 2D one
from the pairs' x, y onto the paired vertices' x, y, and each marker is bound to the face surface point
under it along the viewing axis (the first triangle a ray along -z from the camera meets): the depth the
image does not measure is the bank's surface.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from dataclasses import replace as dataclass_replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .bank import Bank
from .binding import MarkerEntry, MarkerMap
from .errors import FacebankError
from .take import UNITS, Take, unit_scale

__all__ = ["umeyama", "closest_point_on_triangles", "closest_surface_points", "surface_points_along_z",
           "Registration", "register",
           "Pairs", "read_pairs", "register_take", "prepare_take", "take_linear", "with_tables"]


def umeyama(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None, *, reflect: bool = False
            ) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity: minimize sum_k w_k ||s R P_k + t - Q_k||^2 over s > 0, rotations R, t.

    Umeyama (1991), with the reflection case excluded (``reflect=True``: over reflections instead).

    Parameters
    ----------
    P, Q : ndarray of shape (K, D), D = 2 or 3, K >= D not collinear
    weights : ndarray of shape (K,), optional

    Returns
    -------
    s : float
    R : ndarray of shape (D, D)
    t : ndarray of shape (D,)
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
    S = np.ones(P.shape[1])
    if (np.linalg.det(U) * np.linalg.det(Vt) < 0) != reflect:
        S[-1] = -1.0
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


def surface_points_along_z(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The front surface point under each image-plane point: a ray cast along the model's viewing axis.

    The face looks along +z, so a camera in front of it meets, on the line through (x, y) parallel to z,
    the triangle of largest z first. A point whose line meets no triangle (outside the face's outline)
    takes the closest point of the mesh's outline in the image plane, the frontmost of equally close
    ones. Every triangle is tested (K x F), which is exact and fast for a marker set.

    Parameters
    ----------
    points : ndarray of shape (K, 2), image-plane positions (model x, y), model units
    vertices : ndarray of shape (V, 3)
    triangles : ndarray of shape (F, 3), int

    Returns
    -------
    tri_index : ndarray of shape (K,), int, index into ``triangles``
    bary : ndarray of shape (K, 3), barycentric coordinates on that triangle
    surface : ndarray of shape (K, 3), the surface points (x, y as given where the ray hits)
    distance : ndarray of shape (K,), image-plane distance from the point to the face: 0 where the ray hits
    """
    pts = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = B[:, :2] - A[:, :2], C[:, :2] - A[:, :2]
    den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # twice the projected (signed) area
    extent = float(np.ptp(V[:, :2], axis=0).max()) or 1.0
    seen = np.abs(den) > 1e-12 * extent ** 2  # triangles seen edge-on cover no area of the image
    safe = np.where(seen, den, 1.0)
    flat = lambda X: np.concatenate([X[:, :2], np.zeros((len(X), 1))], axis=1)  # noqa: E731
    A0, B0, C0 = flat(A), flat(B), flat(C)
    k = len(pts)
    tri_index = np.empty(k, np.int64)
    bary = np.empty((k, 3))
    dist = np.zeros(k)
    tol = 1e-9
    for i, p in enumerate(pts):
        d = p - A[:, :2]
        v = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / safe
        w = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / safe
        u = 1.0 - v - w
        hit = seen & (u >= -tol) & (v >= -tol) & (w >= -tol)
        if hit.any():
            z = np.where(hit, u * A[:, 2] + v * B[:, 2] + w * C[:, 2], -np.inf)
            j = int(np.argmax(z))
            b = np.array([u[j], v[j], w[j]])
        else:  # off the outline: the nearest point of the projected mesh, the front one of a tie
            p0 = np.broadcast_to(np.array([p[0], p[1], 0.0]), A0.shape)
            q, bc = closest_point_on_triangles(p0, A0, B0, C0)
            dd = np.linalg.norm(q - p0, axis=1)
            near = dd <= dd.min() + tol * extent
            z = np.where(near, (bc * np.stack([A[:, 2], B[:, 2], C[:, 2]], 1)).sum(1), -np.inf)
            j = int(np.argmax(z))
            b, dist[i] = bc[j], float(dd[j])
        b = np.clip(b, 0.0, 1.0)
        tri_index[i], bary[i] = j, b / b.sum()
    surface = bary[:, :1] * A[tri_index] + bary[:, 1:2] * B[tri_index] + bary[:, 2:] * C[tri_index]
    return tri_index, bary, surface, dist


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
        The neutral markers carried onto the mesh, mesh units (2D: at the depth of the surface under them).
    surface : ndarray of shape (K, 3)
        Their closest surface points (the bound model points), mesh units (2D: the front surface point
        along the viewing axis).
    distance : ndarray of shape (K,)
        Distance from each carried marker to the surface, mesh units (2D: in the image plane, to the
        face's outline; 0 for a marker over the face).
    correspondence_rms : float
        RMS of the similarity fit over the correspondences, mesh units (2D: in the image plane).
    dims : int
        D of the registered markers: 3, or 2 (orthographic, see ``register``).
    """

    marker_map: MarkerMap
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    transformed: np.ndarray
    surface: np.ndarray
    distance: np.ndarray
    correspondence_rms: float
    dims: int = 3

    @property
    def rms(self) -> float:
        """RMS marker-to-surface distance over all markers, mesh units."""
        return float(np.sqrt(np.mean(self.distance ** 2)))


def register(bank: Bank, names: Sequence[str], neutral_markers: np.ndarray,
             correspondences: Mapping[str, int], *, units: str,
             weights: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
             region: np.ndarray | None = None, stable: Sequence[str] | None = None,
             marker_units: str | None = None, snap: bool = False, warp: bool = False,
             where: str = "register") -> Registration:
    """Register a performer's neutral markers onto a bank's neutral mesh.

    1. Similarity from the correspondences: minimize sum_c ||s R m_c + t - E0[v_c]||^2 (Umeyama).
    2. Each carried marker s R m_k + t is projected onto the closest point of the neutral surface
       (triangle + barycentric).

    2D markers (D = 2, an image plane) are registered orthographically onto the model's front view:

    1. minimize sum_c ||s R m_c + t - P E0[v_c]||^2 over s > 0, 2D rotations R, t (P: the model's x, y;
       the face looks along +z), a weak-perspective camera whose axis is the model's z;
    2. each carried marker s R m_k + t binds to the front surface point under it along z
       (``surface_points_along_z``): the unmeasured depth is the bank's surface.

    The table's rotation is then diag(R, 1), its translation (t, 0), ``linear`` = s diag(R, 1) (a 2D solve
    uses its x, y block), ``neutral`` the bound surface points and ``dims = 2``; ``distance`` is the
    image-plane distance to the face's outline (0 for a marker over the face). A mirrored image (y down, as
    image rows, or a selfie) fits no rotation: when a reflection fits the pairs with under half the RMS
    of the rotation, the registration stops and says so. No head stabilisation (``stable``: 3D only).

    Parameters
    ----------
    bank : Bank
    names : sequence of str, length K
        Marker names, in the order of ``neutral_markers``.
    neutral_markers : ndarray of shape (K, D), D = 3 or 2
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
        Stable (skull) markers, written into the map's ``stabilise`` section (3D markers only).
    marker_units : str, optional
        Units of ``neutral_markers``; they are converted to ``units`` first, so ``scale`` is the
        performer-to-character size ratio. Default: the markers are already in ``units``.
    snap : bool
        Bind each correspondence marker to its vertex exactly instead of to the closest surface point
        of its carried position. Off by default: a pair says which feature a marker is near, and
        snapping moves the bound point away from where the marker sits (up to 12 mm on real data).
    warp : bool
        After the similarity, bend the carried cloud with a thin-plate spline through the
        correspondences. Off by default, for the same reason; kept for meshes far from the performer's
        proportions. 3D only.
    where : str
        Prefix of the error messages (``register_take`` gives the take's file).

    The map's ``[registration]`` table records ``scale``, ``rotation``, ``translation``, ``linear`` =
    scale * rotation (the map from take axes to model axes that the retarget applies to marker
    displacements, in map units) and ``neutral``: each marker's carried neutral position
    ``{name = [x, y, z]}`` in model units, from which ``take_linear`` aligns other takes of the
    performer to the registration's head frame.
    """
    names = tuple(str(n) for n in names)
    X = np.asarray(neutral_markers, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] != len(names) or X.shape[1] not in (2, 3):
        raise FacebankError(f"{where}: neutral_markers must have shape ({len(names)}, 3) or ({len(names)}, 2), "
                            f"got {X.shape}")
    dims = X.shape[1]
    if not np.isfinite(X).all():
        bad = names[int(np.nonzero(~np.isfinite(X).all(axis=1))[0][0])]
        raise FacebankError(f"{where}: marker {bad!r} has no position in the neutral frame")
    if len(set(names)) != len(names):
        raise FacebankError(f"{where}: marker names must be unique")
    if units not in UNITS:
        raise FacebankError(f"{where}: unknown units {units!r}, expected one of {', '.join(UNITS)}")
    if marker_units is not None:
        X = X * unit_scale(marker_units, units, where=f"{where}: marker_units")
    if len(correspondences) < 4:
        raise FacebankError(f"{where}: need at least 4 marker-vertex correspondences, got {len(correspondences)}")
    v = bank.n_vertices
    for n, vi in correspondences.items():
        if n not in names:
            raise FacebankError(f"{where}: correspondence names marker {n!r}, which is not among the markers")
        if not 0 <= int(vi) < v:
            raise FacebankError(f"{where}: correspondence {n!r} -> vertex {vi} is out of range 0..{v - 1}")
    ci = [names.index(n) for n in correspondences]
    P = X[ci]
    E0 = bank.neutral.astype(np.float64)
    Q = E0[np.asarray([int(x) for x in correspondences.values()])]
    sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
    if sv[1] <= 1e-6 * sv[0]:
        raise FacebankError(f"{where}: the correspondence markers are collinear; pick markers spread over the face")
    if dims == 2 and warp:
        raise FacebankError(f"{where}: warp needs 3D markers; a 2D take is carried by its similarity only")
    Qd = Q[:, :dims]  # 2D: the paired vertices in the model's front view
    s, R, t = umeyama(P, Qd)
    fit_rms = float(np.sqrt(np.mean(((s * P @ R.T + t - Qd) ** 2).sum(1))))
    if dims == 2:
        sm, Rm, tm = umeyama(P, Qd, reflect=True)
        mirror_rms = float(np.sqrt(np.mean(((sm * P @ Rm.T + tm - Qd) ** 2).sum(1))))
        if mirror_rms < 0.5 * fit_rms:
            raise FacebankError(
                f"{where}: the pairs fit a mirror image of the markers (pair RMS {mirror_rms:.3g} {units} "
                f"mirrored, {fit_rms:.3g} as they are): one image axis is flipped (y down as image rows, or "
                "a selfie camera); flip it so that +x is the subject's left as a camera facing them sees "
                "it and +y is up")
    Y = s * X @ R.T + t
    Y_similarity = Y.copy()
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
            raise FacebankError(f"{where}: no triangle of the mesh lies inside the given region")
    if dims == 3:
        ti, bary, surf, dist = closest_surface_points(Y, E0, tris)
    else:
        ti, bary, surf, dist = surface_points_along_z(Y, E0, tris)

    if weights is None:
        wk = np.ones(len(names))
    elif isinstance(weights, Mapping):
        unknown = [n for n in weights if n not in names]
        if unknown:
            raise FacebankError(f"{where}: weights name unknown markers {unknown}")
        wk = np.array([float(weights.get(n, 1.0)) for n in names])
    else:
        wk = np.asarray(weights, dtype=np.float64)
        if wk.shape != (len(names),):
            raise FacebankError(f"{where}: weights must have {len(names)} values, got {wk.shape}")
    snapped = {names.index(n): int(vi) for n, vi in correspondences.items()} if snap else {}
    entries = []
    for k, n in enumerate(names):
        if k in snapped:
            surf[k] = E0[snapped[k]]
            dist[k] = float(np.linalg.norm(Y[k] - surf[k, :dims]))
            entries.append(MarkerEntry(name=n, vertex=snapped[k], weight=float(wk[k])))
            continue
        b = np.clip(bary[k], 0.0, 1.0)
        b = b / b.sum()
        entries.append(MarkerEntry(name=n, triangle=tuple(int(x) for x in tris[ti[k]]),
                                   barycentric=tuple(float(x) for x in b), weight=float(wk[k])))
    if dims == 2:  # the image plane is the model's x, y; the depth of each marker is the surface's
        R3 = np.eye(3)
        R3[:2, :2] = R
        R, t = R3, np.append(t, 0.0)
        Y = Y_similarity = np.column_stack([Y, surf[:, 2]])
    extra: dict = {"registration": {
        "scale": s, "rotation": R.tolist(), "translation": t.tolist(), "linear": (s * R).tolist(),
        **({"dims": 2, "projection": "orthographic along the model's z, depth from the face surface"}
           if dims == 2 else {}),
        "neutral": {n: [float(x) for x in Y_similarity[k]] for k, n in enumerate(names)}}}
    if stable and dims == 2:
        raise FacebankError(f"{where}: head stabilisation needs 3D markers; a 2D take's map has no stable markers "
                            "(the solve's rigid columns take the head's motion in the image plane)")
    if stable is not None:
        missing = [n for n in stable if n not in names]
        if missing:
            raise FacebankError(f"{where}: stable markers {missing} are not among the markers")
        extra["stabilise"] = {"markers": list(stable)}
    mm = MarkerMap(markers=tuple(entries), units=units, source="<registration>", extra=extra)
    return Registration(marker_map=mm, scale=s, rotation=R, translation=t, transformed=Y, surface=surf,
                        distance=dist, correspondence_rms=fit_rms, dims=dims)


# ------------------------------------------------------------------------------------------------
# the registration protocol: a pairs file, a take's neutral, the per-take carry into model axes
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Pairs:
    """A pairs file, resolved: which vertex each paired marker stands for.

    Attributes
    ----------
    vertices : dict of str -> int
        Marker name -> vertex index of the bank's neutral mesh.
    region : tuple (start, stop) of int, or None
        Half-open vertex range the markers may bind to (the face, without eyeballs, teeth, back of head).
    stable : tuple of str, or None
        Stable (skull) markers for head stabilisation.
    source : str
    """

    vertices: dict
    region: tuple[int, int] | None = None
    stable: tuple[str, ...] | None = None
    source: str = "<pairs>"


def _landmark_table(path: Path, where: str) -> list[int]:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise FacebankError(f"{where}: cannot read the landmark file {path} ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise FacebankError(f"{where}: landmark file {path} is not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("idx_to_landmark_verts", data.get("landmarks"))
    if not isinstance(data, list) or not all(isinstance(x, int) for x in data):
        raise FacebankError(f"{where}: landmark file {path} must hold a list of vertex indices (or an object "
                            "with 'idx_to_landmark_verts')")
    return data


def read_pairs(path: str | os.PathLike, *, bank_path: str | os.PathLike | None = None) -> Pairs:
    """Read a pairs file: marker name -> vertex or landmark of the character's neutral mesh.

    ```toml
    landmarks = "vertex_indices.json"  # optional: JSON list of landmark vertex indices (or ICT-FaceKit's
                                       # {"idx_to_landmark_verts": [...]}), relative to this file; default:
                                       # vertex_indices.json in the bank folder
    region = [0, 9409]                 # optional: vertices [start, stop) the markers may bind to
    stable = ["ForeHead_L", "ForeHead_M", "ForeHead_R", "NoseTop"]   # optional
    [pairs]
    NoseHead = { landmark = 30 }       # a landmark of the table above
    Chin = { vertex = 963 }            # or a vertex
    Mouth_Up = 3456                    # a bare integer is a vertex
    ```
    """
    from .formats.maptoml import read_toml

    path = Path(path)
    data = read_toml(path)
    where = str(path)
    unknown = sorted(set(data) - {"landmarks", "region", "stable", "pairs"})
    if unknown:
        raise FacebankError(f"{where}: unknown keys {unknown}, expected landmarks, region, stable, pairs")
    raw = data.get("pairs")
    if not isinstance(raw, Mapping) or not raw:
        raise FacebankError(f"{where}: needs a [pairs] table of marker = {{ vertex = N }} or {{ landmark = N }}")
    table: list[int] | None = None
    if "landmarks" in data:
        table = _landmark_table(path.parent / str(data["landmarks"]), where)
    elif bank_path is not None and (Path(bank_path) / "vertex_indices.json").is_file():
        table = _landmark_table(Path(bank_path) / "vertex_indices.json", where)
    vertices: dict[str, int] = {}
    for name, spec in raw.items():
        key = f"{where}: pairs.{name}"
        if isinstance(spec, int) and not isinstance(spec, bool):
            spec = {"vertex": spec}
        if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in ("vertex", "landmark"):
            raise FacebankError(f"{key}: expected {{ vertex = N }} or {{ landmark = N }}, got {spec!r}")
        (kind, value), = spec.items()
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise FacebankError(f"{key}: {kind} must be an integer >= 0, got {value!r}")
        if kind == "landmark":
            if table is None:
                raise FacebankError(f"{key}: names a landmark but no landmark file is given "
                                    "(set landmarks = \"file.json\" in the pairs file)")
            if value >= len(table):
                raise FacebankError(f"{key}: landmark {value} is out of range 0..{len(table) - 1}")
            value = table[value]
        vertices[str(name)] = int(value)
    region = None
    if "region" in data:
        r = data["region"]
        if not (isinstance(r, list) and len(r) == 2 and all(isinstance(x, int) for x in r) and 0 <= r[0] < r[1]):
            raise FacebankError(f"{where}: region must be [start, stop] vertex indices with start < stop, got {r!r}")
        region = (int(r[0]), int(r[1]))
    stable = None
    if "stable" in data:
        st = data["stable"]
        if not (isinstance(st, list) and all(isinstance(x, str) for x in st)):
            raise FacebankError(f"{where}: stable must be a list of marker names, got {st!r}")
        stable = tuple(st)
    return Pairs(vertices=vertices, region=region, stable=stable, source=where)


def prepare_take(take: Take, *, units: str, stable: Sequence[str] | None = None,
                 lowpass_hz: float | None = None) -> tuple[Take, np.ndarray | None]:
    """A take as the protocol measures it: in ``units`` (a take in pixels stays in pixels), stabilised on
    ``stable`` (frame 0's head coordinates), low-passed (zero phase). Returns the take and the removed head
    poses (T, 4, 4) or None."""
    from .filter import lowpass
    from .stabilise import stabilise

    if take.units != "px":
        take = take.to_units(units)
    poses = None
    if stable:
        take, poses = stabilise(take, list(stable))
    if lowpass_hz:
        take = lowpass(take, lowpass_hz)
    return take, poses


def register_take(bank: Bank, take: Take, pairs: Pairs | Mapping[str, int], *, units: str = "cm",
                  stable: Sequence[str] | None = None, region: np.ndarray | None = None,
                  lowpass_hz: float | None = 6.0, neutral_method: str = "density",
                  bandwidth_mm: float = 3.0, frame: int = 0) -> Registration:
    """Register a take's performer: its neutral (``neutral.estimate_neutral`` on the stabilised,
    low-passed take), then ``register`` with the pairs (similarity, closest surface points).

    ``stable`` and ``region`` default to the pairs file's. The result's map carries the stable markers
    and, in ``[registration]``, how the neutral was found (``neutral_method``, ``neutral_bandwidth_mm``,
    ``neutral_frame``, ``lowpass_hz``, ``take``).

    A 2D take (x, y per marker, in length units or ``px``; +x the subject's left as a camera facing them
    sees it, +y up) is registered orthographically (see ``register``) without head stabilisation, which
    needs 3D markers: the pairs file's ``stable`` is left out of its map (an explicit ``stable`` is an
    error), and the density bandwidth of a take in pixels is in pixels.
    """
    from .neutral import estimate_neutral

    if isinstance(pairs, Pairs):
        vertices = pairs.vertices
        if stable is None and take.dims == 3:
            stable = pairs.stable
        if region is None and pairs.region is not None:
            region = np.arange(*pairs.region)
    else:
        vertices = dict(pairs)
    if take.dims not in (2, 3):
        raise FacebankError(f"{take.source}: registration needs 2D or 3D markers, the take has D = {take.dims}")
    if stable and take.dims == 2:
        raise FacebankError(f"{take.source}: head stabilisation needs 3D markers, the take is 2D; "
                            "register it without stable markers")
    prepared, _ = prepare_take(take, units=units, stable=stable, lowpass_hz=lowpass_hz)
    neutral = estimate_neutral(prepared, method=neutral_method,  # type: ignore[arg-type]
                               bandwidth=bandwidth_mm, frame=frame,
                               bandwidth_units="px" if prepared.units == "px" else "mm")
    reg = register(bank, prepared.names, neutral, vertices, units=units, region=region, stable=stable,
                   where=str(take.source))
    extra = dict(reg.marker_map.extra)
    extra["registration"] = {**extra["registration"], "neutral_method": str(neutral_method),
                             "neutral_bandwidth_mm": float(bandwidth_mm), "neutral_frame": int(frame),
                             "lowpass_hz": float(lowpass_hz or 0.0), "take": Path(str(take.source)).name}
    mm = with_tables(reg.marker_map, extra)
    return dataclass_replace(reg, marker_map=mm)


def with_tables(marker_map: MarkerMap, extra: Mapping) -> MarkerMap:
    """The same markers with new tables (``[registration]``, ``[stabilise]``, ``[calibration]``), checked anew."""
    return MarkerMap(markers=marker_map.markers, units=marker_map.units, source=marker_map.source, extra=dict(extra))


def take_linear(marker_map: MarkerMap, names: Sequence[str], neutral: np.ndarray) -> np.ndarray:
    """The take-axes -> model-axes map (3, 3) for a take of the registered performer.

    Each take is stabilised in its own frame 0's head coordinates, which differ from the registration
    take's by a rotation. With s the registration scale and n_k the map's carried neutral positions
    (``[registration] neutral``, model units), the rotation Q of

        minimize sum_k ||s Q x_k + t - n_k||^2   over rotations Q, t,   k over the stable markers

    (all markers when fewer than 3 stable ones are known), with x_k this take's neutral (map units),
    gives ``linear = s Q``. A map without a carried neutral gives its ``[registration] linear``.

    Parameters
    ----------
    marker_map : MarkerMap
    names : sequence of K str, the take's marker names
    neutral : ndarray of shape (K, 3), the take's neutral positions, map units
    """
    reg = marker_map.registration
    if reg is None:
        return np.eye(3)
    if reg.neutral:
        x = np.asarray(neutral, dtype=np.float64)
        have = [n for n in names if n in reg.neutral and np.isfinite(x[list(names).index(n)]).all()]
        if len(have) < 3:
            raise FacebankError(f"{marker_map.source}: take_linear needs 3 markers with a registered neutral, "
                                f"got {have}")
    return reg.take_linear(names, neutral, marker_map.stabilise)
