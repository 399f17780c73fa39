"""Correspondence between a template bank's neutral and a target mesh: the first stage of transfer.

Same topology: vertex to vertex, after a similarity fit. Any other topology: a similarity from a few
landmark pairs, then a non-rigid registration of the template neutral onto the target
(``register_nonrigid``), then every target vertex and triangle is located on the registered template.
The result maps template quantities (deltas, deformation gradients, marker points) onto the target.
Everything is float64, in the template's frame and units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from ._geometry import TriangleLocator, edges_of, similarity_fit, triangle_normals, vertex_normals

__all__ = ["Correspondence", "Registration", "register_nonrigid", "correspond"]


@dataclass(frozen=True, eq=False)
class Registration:
    """A template neutral fitted onto a target surface (``register_nonrigid``).

    Attributes
    ----------
    positions : ndarray of shape (Vs, 3), float64
        The template's vertices moved onto the target, template frame and units.
    distance : ndarray of shape (Vs,), float64
        Distance of each to the target surface at the end (model units).
    matched : ndarray of shape (Vs,), bool
        Vertices the last data term used (close enough, normals compatible).
    factorisations : int
        Sparse factorisations made (one per stiffness level).
    """

    positions: np.ndarray
    distance: np.ndarray
    matched: np.ndarray
    factorisations: int


@dataclass(frozen=True, eq=False)
class Correspondence:
    """Where each target element lies on the template.

    The target is ``Y = scale * Y_al @ rotation.T + translation`` with ``Y_al`` its positions in the
    template's frame; transfer works on ``Y_al`` and rotates and scales its deltas back.

    Attributes
    ----------
    vertex_map : sparse matrix of shape (Vt, Vs), float64
        Row i holds the barycentric weights of target vertex i's point on the template surface
        (a one-hot row for the same topology): template deltas (Vs, 3) -> target (Vt, 3) by ``vertex_map @``.
    face_map : ndarray of shape (Ft, ), int
        Template triangle whose deformation gradient each target triangle takes.
    nearest_target : ndarray of shape (Vs,), int
        Closest target vertex of each template vertex (contacts, rigid parts).
    aligned : ndarray of shape (Vt, 3), float64
        ``Y_al``, the target neutral in the template's frame.
    scale, rotation, translation : float, (3, 3), (3,)
        The similarity template frame -> target frame.
    same_topology : bool
    registration : Registration or None
        The non-rigid fit, when the topologies differ.
    """

    vertex_map: sp.csr_matrix
    face_map: np.ndarray
    nearest_target: np.ndarray
    aligned: np.ndarray
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    same_topology: bool
    registration: Registration | None = None

    def to_target_frame(self, deltas: np.ndarray) -> np.ndarray:
        """Deltas (..., 3) in the template's frame -> the target's frame (rotated and scaled)."""
        return self.scale * deltas @ self.rotation.T


def _graph_laplacian(x: np.ndarray, tris: np.ndarray, k: int) -> sp.csr_matrix:
    """Uniform graph Laplacian over mesh edges plus links to the k nearest spatial neighbours that lie
    on another connected part: those tie separate parts (eyeballs, teeth, shells) to the skin around
    them, so they follow it, without widening the stencil (and the factorisation) within a part."""
    from ._geometry import components

    e = [edges_of(tris)]
    if k > 0:
        _, lab = components(len(x), tris)
        _, nn = cKDTree(x).query(x, k=k + 1)
        src = np.repeat(np.arange(len(x)), k)
        dst = nn[:, 1:].ravel()
        other = lab[src] != lab[dst]
        e.append(np.sort(np.stack([src[other], dst[other]], 1), axis=1))
    e = np.unique(np.concatenate(e), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    n = len(x)
    b = sp.csr_matrix((np.r_[np.ones(len(e)), -np.ones(len(e))],
                       (np.r_[np.arange(len(e)), np.arange(len(e))], np.r_[e[:, 0], e[:, 1]])),
                      shape=(len(e), n))
    return (b.T @ b).tocsr()


def register_nonrigid(template: np.ndarray, template_triangles: np.ndarray, target: np.ndarray,
                      target_triangles: np.ndarray, *, template_landmarks: np.ndarray,
                      target_landmarks: np.ndarray,
                      stiffness: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0, 0.35),
                      landmark_weight: tuple[float, ...] = (10.0, 4.0, 1.5, 0.5, 0.0),
                      iterations: int = 3, neighbours: int = 6, min_cos: float = 0.5,
                      region: np.ndarray | None = None,
                      smoothness: str = "bilaplacian") -> Registration:
    """Fit the template neutral onto the target surface: optimal-step non-rigid ICP (Amberg et al.
    2007) with a per-vertex displacement field instead of per-vertex affine maps.

    Per stiffness level alpha (decreasing) and landmark weight beta, with c the closest target points::

        minimize  alpha^2 sum_(i,j) ||d_i - d_j||^2 + sum_i m_i ||x_i + d_i - c_i||^2
                  + beta sum_l ||x_l + d_l - y_l||^2

    over the displacements d (Vs, 3); m_i = 1 where c_i is close and its triangle faces the same way.
    The matrix changes once per level (one sparse factorisation, reused by the ``iterations`` closest-
    point updates of the level). ``region`` (R,) limits the data term to those template vertices (the
    others follow through the stiffness term). Both meshes must already be in the same frame (a similarity from
    the landmarks); positions (Vs, 3) / (Vt, 3) float64, model units; landmarks (L,) int.
    """
    x0 = template
    lap = _graph_laplacian(x0, template_triangles, neighbours)
    if smoothness == "bilaplacian":
        lap = (lap.T @ lap).tocsr()
    loc = TriangleLocator(target, target_triangles)
    n = len(x0)
    lm_t = np.asarray(template_landmarks)
    lm_y = target[np.asarray(target_landmarks)]
    lm_diag = np.bincount(lm_t, minlength=n).astype(float)
    lm_rhs = np.zeros((n, 3))
    np.add.at(lm_rhs, lm_t, lm_y - x0[lm_t])
    edge = np.median(np.linalg.norm(x0[template_triangles[:, 0]] - x0[template_triangles[:, 1]], axis=1))
    d = np.zeros_like(x0)
    in_region = np.ones(n, bool)
    if region is not None:
        in_region[:] = False
        in_region[region] = True
    n_fact = 0
    matched = np.zeros(n, bool)
    dist = np.zeros(n)
    x = x0
    vn = vertex_normals(x, template_triangles)
    tri, bary, dist = loc.query(x, vn, min_cos)
    for level, (alpha, beta) in enumerate(zip(stiffness, landmark_weight)):
        # the closest points of the last iteration are those of the current positions: no new query
        far = max(10.0 * edge, 3.0 * float(np.median(dist)))
        cos = np.einsum("ij,ij->i", loc.normals[tri], vn)
        matched = (dist < far) & (cos >= min_cos) & in_region
        m = matched.astype(float)
        k = (alpha ** 2 * lap + sp.diags(m + beta * lm_diag)).tocsc()
        solve = splu(k, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True}).solve
        n_fact += 1
        for _ in range(iterations):
            c = np.einsum("ij,ijk->ik", bary, target[loc.tris[tri]])
            rhs = m[:, None] * (c - x0) + beta * lm_rhs
            d = solve(rhs)
            x = x0 + d
            vn = vertex_normals(x, template_triangles)
            tri, bary, dist = loc.query(x, vn, min_cos)
    return Registration(positions=x0 + d, distance=dist, matched=matched, factorisations=n_fact)


def _same_topology(template_triangles, target_triangles, vs, vt) -> bool:
    return vs == vt and template_triangles.shape == target_triangles.shape and \
        bool(np.array_equal(template_triangles, target_triangles))


def correspond(template: np.ndarray, template_triangles: np.ndarray, target: np.ndarray,
               target_triangles: np.ndarray, *, pairs: np.ndarray | None = None,
               registration: dict | None = None, region: np.ndarray | None = None) -> Correspondence:
    """Dense correspondence target -> template (see ``Correspondence``).

    Parameters
    ----------
    template : ndarray of shape (Vs, 3), float64
        Template neutral positions, model units.
    template_triangles : ndarray of shape (Fs, 3), int
    target : ndarray of shape (Vt, 3), float64
        Target neutral positions (any frame, any scale).
    target_triangles : ndarray of shape (Ft, 3), int
    pairs : ndarray of shape (L, 2), int, optional
        (template vertex, target vertex) landmark pairs; needed (L >= 4) when the topologies differ.
        With the same topology the similarity is fitted on every vertex (or on the pairs if given).
    registration : dict, optional
        Keyword options of ``register_nonrigid``.
    region : ndarray of shape (R,), int, optional
        Template vertices the registration may pull onto the target (default: all).
    """
    vs, vt = len(template), len(target)
    if _same_topology(template_triangles, target_triangles, vs, vt):
        if pairs is not None and len(pairs) >= 4:
            s, r, t = similarity_fit(template[pairs[:, 0]], target[pairs[:, 1]])
        else:
            s, r, t = similarity_fit(template, target)
        aligned = ((target - t) @ r) / s
        return Correspondence(vertex_map=sp.identity(vs, format="csr"), face_map=np.arange(len(target_triangles)),
                              nearest_target=np.arange(vs), aligned=aligned, scale=s, rotation=r,
                              translation=t, same_topology=True)
    s, r, t = similarity_fit(template[pairs[:, 0]], target[pairs[:, 1]])
    aligned = ((target - t) @ r) / s
    reg = register_nonrigid(template, template_triangles, aligned, target_triangles,
                            template_landmarks=pairs[:, 0], target_landmarks=pairs[:, 1],
                            region=region, **(registration or {}))
    fitted = reg.positions
    loc = TriangleLocator(fitted, template_triangles)
    # target vertices and triangle centroids located on the fitted template (normals must agree, so
    # a lower-lip vertex does not land on the upper lip that touches it)
    vn = vertex_normals(aligned, target_triangles)
    tri, bary, _ = loc.query(aligned, vn, 0.3)
    cols = template_triangles[tri]
    vmap = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(vt), 3), cols.ravel())), shape=(vt, vs))
    cent = aligned[target_triangles].mean(axis=1)
    ftri, _, _ = loc.query(cent, triangle_normals(aligned, target_triangles), 0.3)
    _, near = cKDTree(aligned).query(fitted)
    return Correspondence(vertex_map=vmap, face_map=ftri, nearest_target=near, aligned=aligned, scale=s,
                          rotation=r, translation=t, same_topology=False, registration=reg)


