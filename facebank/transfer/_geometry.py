"""Mesh kernels of expression transfer: closest points on triangles, per-triangle gradients, components.

The public functions of ``facebank.transfer`` validate their inputs; these kernels trust them.
Everything here is float64.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

__all__ = ["similarity_fit", "apply_similarity", "closest_points", "triangle_normals", "vertex_normals",
           "gradient_operator", "triangle_areas", "vertex_areas", "components", "edges_of", "kabsch"]


def similarity_fit(src: np.ndarray, dst: np.ndarray, *, scale: bool = True):
    """Umeyama: (s, R, t) minimising sum ||s R src_k + t - dst_k||^2 for (K, 3) point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, sig, vt = np.linalg.svd(b.T @ a)
    d = np.ones(3)
    if np.linalg.det(u @ vt) < 0:
        d[2] = -1.0
    r = (u * d) @ vt
    s = float((sig * d).sum() / (a ** 2).sum()) if scale else 1.0
    return s, r, mu_d - s * r @ mu_s


def apply_similarity(x: np.ndarray, s: float, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    return s * x @ r.T + t


def kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) with R src + t ~ dst."""
    _, r, t = similarity_fit(src, dst, scale=False)
    return r, t


def triangle_normals(x: np.ndarray, tris: np.ndarray, *, unit: bool = True) -> np.ndarray:
    n = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    if unit:
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return n


def triangle_areas(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    return 0.5 * np.linalg.norm(triangle_normals(x, tris, unit=False), axis=1)


def vertex_areas(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Lumped (barycentric) area per vertex; isolated vertices get 0."""
    a = triangle_areas(x, tris) / 3.0
    return np.bincount(tris.ravel(), np.repeat(a, 3), minlength=len(x))


def vertex_normals(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    n = triangle_normals(x, tris, unit=False)
    vn = np.zeros_like(x)
    for k in range(3):
        np.add.at(vn, tris[:, k], n)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)


def edges_of(tris: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2), i < j."""
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def components(n_vertices: int, tris: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the mesh: (count, label per vertex)."""
    e = edges_of(tris)
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return connected_components(a, directed=False)


def gradient_operator(x: np.ndarray, tris: np.ndarray) -> sp.csr_matrix:
    """G of shape (3F, V): rows 3t..3t+2 give the gradient (in R^3) of a piecewise-linear function on
    triangle t. Degenerate triangles get zero rows."""
    i, j, k = tris[:, 0], tris[:, 1], tris[:, 2]
    n = triangle_normals(x, tris, unit=False)
    dbl = np.linalg.norm(n, axis=1)  # twice the area
    ok = dbl > 1e-14 * max(float(np.ptp(x)), 1.0) ** 2
    nu = np.where(ok[:, None], n / np.where(ok, dbl, 1.0)[:, None], 0.0)
    inv = np.where(ok, 1.0 / np.where(ok, dbl, 1.0), 0.0)[:, None]
    # grad phi_i = n x (x_k - x_j) / (2A), and cyclically
    gi = np.cross(nu, x[k] - x[j]) * inv
    gj = np.cross(nu, x[i] - x[k]) * inv
    gk = np.cross(nu, x[j] - x[i]) * inv
    f = len(tris)
    rows = (3 * np.arange(f)[:, None] + np.arange(3)[None, :])  # (F, 3)
    r = np.concatenate([rows.ravel()] * 3)
    c = np.concatenate([np.repeat(i, 3), np.repeat(j, 3), np.repeat(k, 3)])
    v = np.concatenate([gi.ravel(), gj.ravel(), gk.ravel()])
    return sp.csr_matrix((v, (r, c)), shape=(3 * f, len(x)))


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point of each p (Q, 3) on triangle (a, b, c) (Q, 3 each): barycentrics (Q, 3) (Ericson)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    q = len(p)
    bary = np.empty((q, 3))
    # interior
    den = va + vb + vc
    den = np.where(np.abs(den) > 0, den, 1.0)
    v = vb / den
    w = vc / den
    bary[:] = np.stack([1 - v - w, v, w], axis=1)
    done = np.zeros(q, bool)

    def put(mask, vals):
        nonlocal done
        m = mask & ~done
        bary[m] = vals[m] if vals.ndim == 2 else vals
        done |= m

    one = np.ones(q)
    zero = np.zeros(q)
    put((d1 <= 0) & (d2 <= 0), np.stack([one, zero, zero], 1))
    put((d3 >= 0) & (d4 <= d3), np.stack([zero, one, zero], 1))
    put((d6 >= 0) & (d5 <= d6), np.stack([zero, zero, one], 1))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.stack([1 - t, t, zero], 1))
        t = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.stack([1 - t, zero, t], 1))
        t = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), np.stack([zero, 1 - t, t], 1))
    return bary


class TriangleLocator:
    """Closest points on a triangle mesh: k nearest triangle centroids, then exact point-triangle
    distances; with normals, candidates facing away (cos < ``min_cos``) lose unless no other is left."""

    def __init__(self, x: np.ndarray, tris: np.ndarray, k: int = 10):
        self.x, self.tris = x, tris
        self.k = min(k, len(tris))
        self.tree = cKDTree(x[tris].mean(axis=1))
        self.normals = triangle_normals(x, tris)

    def query(self, p: np.ndarray, normals: np.ndarray | None = None, min_cos: float = 0.0):
        """(triangle index (Q,), barycentric (Q, 3), distance (Q,)) of the closest surface points."""
        _, cand = self.tree.query(p, k=self.k)
        cand = cand.reshape(len(p), -1)
        q, k = cand.shape
        t = self.tris[cand.ravel()]
        pr = np.repeat(p, k, axis=0)
        bary = _closest_on_triangles(pr, self.x[t[:, 0]], self.x[t[:, 1]], self.x[t[:, 2]])
        pts = np.einsum("ij,ijk->ik", bary, self.x[t])
        dist = np.linalg.norm(pts - pr, axis=1).reshape(q, k)
        score = dist.copy()
        if normals is not None:
            cos = np.einsum("ij,ij->i", self.normals[cand.ravel()], np.repeat(normals, k, axis=0)).reshape(q, k)
            score = score + np.where(cos < min_cos, 1e30, 0.0)
        best = np.argmin(score, axis=1)
        rows = np.arange(q)
        flat = rows * k + best
        return cand[rows, best], bary[flat], dist[rows, best]


def closest_points(p, x, tris, normals=None, *, k: int = 10, min_cos: float = 0.0):
    """One-off closest points of p on mesh (x, tris); see ``TriangleLocator``."""
    return TriangleLocator(x, tris, k).query(p, normals, min_cos)
