"""Deformation transfer: the template's per-triangle deformation gradients carried onto the target.

Second stage of transfer, after ``correspondence``. For every expression the target's displacements D
(Vt, 3) solve one sparse SPD system whose matrix depends only on the target neutral, so it is factorised
once and reused for every expression (Sumner & Popovic 2004, in the gradient-domain form of Botsch et
al. 2006). Rigid parts (eyeballs, teeth) are moved by the template part's rigid motion; contact pairs
across openings (eyelids, lips) keep the template's open/closed state. Float64, template frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from ._geometry import components, edges_of, gradient_operator, kabsch, triangle_areas, vertex_areas
from .correspondence import Correspondence

__all__ = ["RigidPart", "ContactPairs", "rigid_parts", "contact_pairs", "deformation_transfer",
           "TransferTiming", "source_gradients"]


@dataclass(frozen=True, eq=False)
class RigidPart:
    """A part moved rigidly: ``target`` (M,) target vertices follow ``template`` (P,) template vertices."""

    target: np.ndarray
    template: np.ndarray


@dataclass(frozen=True, eq=False)
class ContactPairs:
    """Vertex pairs across an opening whose open/closed state the template changes.

    ``template`` (P, 2) template vertices and ``target`` (P, 2) the target vertices standing for them;
    ``threshold`` (model units): a template pair closer than this counts as closed.
    """

    template: np.ndarray
    target: np.ndarray
    threshold: float


@dataclass
class TransferTiming:
    """Seconds spent: building the system, the one factorisation, K^-1 B^T for the contact pairs (with
    those factors), and each expression's solve."""

    setup: float = 0.0
    factorisation: float = 0.0
    contacts: float = 0.0
    per_expression: list[float] = field(default_factory=list)


def rigid_parts(template: np.ndarray, template_triangles: np.ndarray, deltas: np.ndarray,
                corr: Correspondence, target_triangles: np.ndarray, *, tol: float = 5e-3) -> list[RigidPart]:
    """Connected components that every template expression moves rigidly (to ``tol`` x the part's
    size: ICT-FaceKit's teeth and eyeballs, not its corneas, which its gaze shapes bend by 9 %), and the
    target components that stand for them (>= 90 % of their points on that part)."""
    n_c, lab = components(len(template), template_triangles)
    rigid_labels = {}
    for c in range(n_c):
        idx = np.nonzero(lab == c)[0]
        if len(idx) < 4 or len(idx) > 0.5 * len(template):
            continue
        p = template[idx]
        size = float(np.linalg.norm(np.ptp(p, axis=0)))
        ok = True
        for e in range(len(deltas)):
            q = p + deltas[e, idx]
            if not np.any(deltas[e, idx]):
                continue
            r, t = kabsch(p, q)
            if np.abs(p @ r.T + t - q).max() > tol * size:
                ok = False
                break
        if ok:
            rigid_labels[c] = idx
    if not rigid_labels:
        return []
    if corr.same_topology:
        return [RigidPart(target=idx, template=idx) for idx in rigid_labels.values()]
    n_t, lab_t = components(len(corr.aligned), target_triangles)
    dominant = np.asarray(corr.vertex_map.argmax(axis=1)).ravel()
    out = []
    for c in range(n_t):
        tv = np.nonzero(lab_t == c)[0]
        tl = lab[dominant[tv]]
        vals, counts = np.unique(tl, return_counts=True)
        best = int(vals[np.argmax(counts)])
        if best in rigid_labels and counts.max() >= 0.9 * len(tv):
            out.append(RigidPart(target=tv, template=rigid_labels[best]))
    return out


def _ring_neighbours(n: int, tris: np.ndarray, rings: int) -> sp.csr_matrix:
    e = edges_of(tris)
    a = sp.csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    a = a + sp.identity(n, format="csr")
    out = a
    for _ in range(rings - 1):
        out = (out @ a).tocsr()
        out.data[:] = 1.0
    return out


def contact_pairs(template: np.ndarray, template_triangles: np.ndarray, deltas: np.ndarray,
                  corr: Correspondence, *, exclude: np.ndarray | None = None, threshold: float | None = None,
                  rings: int = 4, spacing_edges: float = 1.0, max_pairs: int = 4000) -> ContactPairs:
    """Pairs of template vertices, more than ``rings`` edges apart, that are closer than ``threshold``
    in some expression and more than twice as far in the neutral: the rims of the eyelids, and of the
    lips where the neutral's mouth is open. Pairs are kept ``spacing_edges`` median edges apart. ``threshold`` defaults to a quarter of the
    median edge length."""
    n = len(template)
    if threshold is None:
        e = edges_of(template_triangles)
        threshold = 0.25 * float(np.median(np.linalg.norm(template[e[:, 0]] - template[e[:, 1]], axis=1)))
    moving = np.abs(deltas).max(axis=(0, 2)) > threshold
    if exclude is not None:
        moving[exclude] = False
    idx = np.nonzero(moving)[0]
    if len(idx) < 2:
        return ContactPairs(np.zeros((0, 2), int), np.zeros((0, 2), int), threshold)
    cand = set()
    for e in range(len(deltas)):
        q = template[idx] + deltas[e, idx]
        pr = cKDTree(q).query_pairs(threshold, output_type="ndarray")
        cand.update(map(tuple, idx[pr].tolist()))
    if not cand:
        return ContactPairs(np.zeros((0, 2), int), np.zeros((0, 2), int), threshold)
    pairs = np.array(sorted(cand))
    near = _ring_neighbours(n, template_triangles, rings)
    far_apart = np.asarray(near[pairs[:, 0], pairs[:, 1]]).ravel() == 0
    pairs = pairs[far_apart]
    rel0 = template[pairs[:, 0]] - template[pairs[:, 1]]
    rel = rel0[None] + deltas[:, pairs[:, 0]] - deltas[:, pairs[:, 1]]
    gaps = np.concatenate([np.linalg.norm(rel0, axis=1)[None], np.linalg.norm(rel, axis=2)])
    # open in the neutral, closed in some expression (the eyelids in a blink); pairs closed in the neutral
    # (ICT's lips) are left to the gradients, which open them as the template does
    changes = gaps[0] > 2 * threshold
    pairs, gmin = pairs[changes], gaps.min(axis=0)[changes]
    # one pair per ``spacing`` along a rim: closing those closes the rim between them (the correction is
    # smooth), and the closing solve costs in proportion to the pairs kept
    e = edges_of(template_triangles)
    spacing = spacing_edges * float(np.median(np.linalg.norm(template[e[:, 0]] - template[e[:, 1]], axis=1)))
    tree = cKDTree(template)
    blocked = np.zeros(n, bool)
    keep = []
    for k in np.argsort(gmin, kind="stable"):
        a, b = pairs[k]
        if not blocked[a] and not blocked[b]:
            for v in (a, b):
                blocked[tree.query_ball_point(template[v], spacing)] = True
            keep.append(k)
        if len(keep) >= max_pairs:
            break
    tp = pairs[np.array(keep, dtype=int)].reshape(-1, 2)
    tg = corr.nearest_target[tp]
    ok = tg[:, 0] != tg[:, 1]
    return ContactPairs(template=tp[ok], target=tg[ok], threshold=threshold)


def _frames(p: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Sumner's triangle frames (F, 3, 3): columns = two edges and the scaled normal n / sqrt|n|."""
    e1 = p[tris[:, 1]] - p[tris[:, 0]]
    e2 = p[tris[:, 2]] - p[tris[:, 0]]
    n = np.cross(e1, e2)
    n = n / np.sqrt(np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))
    return np.stack([e1, e2, n], axis=2)


def _rest_inverse(x: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = _frames(x, tris)
    det = np.linalg.det(v)
    ok = np.abs(det) > 1e-18 * max(float(np.abs(x).max()), 1.0) ** 3
    vinv = np.zeros_like(v)
    vinv[ok] = np.linalg.inv(v[ok])
    return vinv, ok


def source_gradients(x: np.ndarray, xd: np.ndarray, tris: np.ndarray, rest=None) -> np.ndarray:
    """Deformation gradients S (F, 3, 3) taking each rest triangle of ``x`` to ``xd`` (Sumner's frame:
    two edges and the scaled normal n / sqrt|n|); identity on degenerate triangles. ``rest`` is
    ``_rest_inverse(x, tris)``, computed once for every expression."""
    vinv, ok = rest if rest is not None else _rest_inverse(x, tris)
    s = _frames(xd, tris) @ vinv
    s[~ok] = np.eye(3)
    return s


def deformation_transfer(template: np.ndarray, template_triangles: np.ndarray, deltas: np.ndarray,
                         corr: Correspondence, target_triangles: np.ndarray, *,
                         rigid: list[RigidPart] = (), contacts: ContactPairs | None = None,
                         anchor: float = 0.1, patch_radius: float = 3.0, progress=None) -> tuple[np.ndarray, TransferTiming]:
    """Carry N template expressions onto the target; returns deltas (N, Vt, 3), template frame.

    For expression e, with G_t the target triangle t's gradient operator, J_t = G_t Y its rest
    Jacobian, S_t the deformation gradient of its template triangle, a_t its area, m_i the vertex areas,
    and D_hat = vertex_map @ xi_e the template deltas at the target's points::

        minimize  sum_t a_t ||G_t D - J_t (S_t - I)^T||^2 + (anchor / h^2) sum_i m_i ||D_i - D_hat_i||^2
        subject to  (y_a + D_a) - (y_b + D_b) = (x_a + xi_a) - (x_b + xi_b)  for the contact pairs the
                    template closes in expression e

    over the non-rigid target vertices (h: the target's mean edge length). The matrix K of the
    objective is factorised once; the constraints are met by the smallest K-energy correction on a
    patch of ``patch_radius`` x h around the pairs (its own small factorisation, also made once): a
    P x P Schur-complement solve on K_pp^-1 B^T per expression. The anchor fixes each part's translation (the
    gradients alone leave it free); when the target is the template (or a similarity of it) every
    term is zero at the template's own deltas, so those come back exactly.
    """
    t0 = time.perf_counter()
    timing = TransferTiming()
    y = corr.aligned
    vt = len(y)
    n_expr = len(deltas)
    free = np.ones(vt, bool)
    for part in rigid:
        free[part.target] = False
    keep_tri = free[target_triangles].all(axis=1)
    tris = target_triangles[keep_tri]
    fmap = corr.face_map[keep_tri]
    g = gradient_operator(y, tris)
    area = triangle_areas(y, tris)
    ga = g.T @ sp.diags(np.repeat(area, 3))
    k = (ga @ g).tocsr()
    e = edges_of(target_triangles)
    h = float(np.mean(np.linalg.norm(y[e[:, 0]] - y[e[:, 1]], axis=1)))
    w_anchor = anchor / h ** 2
    mass = vertex_areas(y, target_triangles)
    mass = np.where(mass > 0, mass, h ** 2)
    k = k + sp.diags(w_anchor * mass)
    cp = contacts if contacts is not None and len(contacts.target) else None
    if cp is not None:
        ok = free[cp.target].all(axis=1)
        cp = ContactPairs(cp.template[ok], cp.target[ok], cp.threshold) if ok.any() else None
    fidx = np.nonzero(free)[0]
    kf = k[fidx][:, fidx].tocsc()
    jac = (g @ y).reshape(-1, 3, 3)  # J_t: rows = gradient direction, columns = coordinate
    used = np.unique(fmap)
    timing.setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    lu = splu(kf, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    timing.factorisation = time.perf_counter() - t1
    if cp is not None:
        # the closing correction is local: it lives on a patch around the pairs (zero at its border), so
        # Z = K_pp^-1 B^T is one small factorisation made once; closing an expression's pairs is then a
        # P x P solve (the smallest change of the K-energy that closes them)
        t2 = time.perf_counter()
        ends = np.unique(cp.target.ravel())
        near = cKDTree(y[fidx]).query_ball_point(y[ends], r=patch_radius * h)
        patch = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))  # into fidx
        pos = -np.ones(vt, np.int64)
        pos[fidx[patch]] = np.arange(len(patch))
        m = len(cp.target)
        bmat = sp.csr_matrix((np.r_[np.ones(m), -np.ones(m)],
                              (np.r_[np.arange(m), np.arange(m)], np.r_[pos[cp.target[:, 0]], pos[cp.target[:, 1]]])),
                             shape=(m, len(patch)))
        lu_p = splu(kf[patch][:, patch].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True})
        z = lu_p.solve(np.ascontiguousarray(bmat.T.toarray()))
        schur = bmat @ z
        patch_vertices = fidx[patch]
        timing.contacts = time.perf_counter() - t2
    out = np.zeros((n_expr, vt, 3))
    x = template
    rest_frame_tris = template_triangles[used]
    pos_in_used = np.searchsorted(used, fmap)
    rest = _rest_inverse(x, rest_frame_tris)
    if cp is not None:
        p0 = x[cp.template[:, 0]] - x[cp.template[:, 1]]
        n0 = np.linalg.norm(p0, axis=1)
    for ei in range(n_expr):
        te = time.perf_counter()
        xi = deltas[ei]
        s = source_gradients(x, x + xi, rest_frame_tris, rest)[pos_in_used]
        s[:, [0, 1, 2], [0, 1, 2]] -= 1.0
        bt = np.einsum("tab,tcb->tac", jac, s).reshape(-1, 3)  # J_t (S_t - I)^T
        rhs = ga @ bt
        dhat = corr.vertex_map @ xi
        rhs += (w_anchor * mass)[:, None] * dhat
        d = np.zeros((vt, 3))
        d[fidx] = lu.solve(np.ascontiguousarray(rhs[fidx]))
        if cp is not None:
            pe = p0 + xi[cp.template[:, 0]] - xi[cp.template[:, 1]]
            closing = np.nonzero((n0 >= 2 * cp.threshold) & (np.linalg.norm(pe, axis=1) < cp.threshold))[0]
            if len(closing):
                a, b = cp.target[closing, 0], cp.target[closing, 1]
                # where the template closes, the target's pair gets the template's (closed) offset
                miss = (pe[closing] - (y[a] - y[b])) - (d[a] - d[b])
                lam = np.linalg.solve(schur[np.ix_(closing, closing)], miss)
                d[patch_vertices] += z[:, closing] @ lam
        for part in rigid:
            p = x[part.template]
            q = p + xi[part.template]
            if np.any(xi[part.template]):
                rot, tr = kabsch(p, q)
            else:
                rot, tr = np.eye(3), np.zeros(3)
            ys = y[part.target]
            cs = (corr.vertex_map[part.target] @ x).mean(axis=0)
            ct = ys.mean(axis=0)
            # the template's own departure from rigidity (ICT's lower teeth: 0.4 % of their size) rides
            # along, so the template onto itself stays exact and a rigid template part stays rigid
            full = np.zeros_like(x)
            full[part.template] = q - (p @ rot.T + tr)
            d[part.target] = (ys - ct) @ rot.T + ct + (rot @ cs + tr - cs) - ys + corr.vertex_map[part.target] @ full
        out[ei] = d
        timing.per_expression.append(time.perf_counter() - te)
        if progress is not None:
            progress(ei)
    return out, timing
