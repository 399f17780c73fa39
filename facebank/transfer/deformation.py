"""Deformation transfer: the template's per-triangle deformation gradients carried onto the target.

Second stage of transfer, after ``correspondence``. For every expression the target's displacements D
(Vt, 3) solve one sparse SPD system whose matrix depends only on the target neutral, so it is factorised
once and reused for every expression (Sumner & Popovic 2004, in the gradient-domain form of Botsch et
al. 2006). Rigid parts (eyeballs, teeth) are moved by the template part's rigid motion; contact pairs
across openings (eyelids, lips) keep the template's open/closed state; triangles an expression flips or
collapses where the template's does not are re-solved locally (``_repair``). Float64, template frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu, spsolve
from scipy.spatial import cKDTree

from ._geometry import (components, edges_of, gradient_operator, kabsch, triangle_areas, triangle_normals,
                        vertex_areas)
from .correspondence import Correspondence

__all__ = ["RigidPart", "ContactPairs", "rigid_parts", "contact_pairs", "deformation_transfer",
           "TransferTiming", "TriangleRepair", "source_gradients"]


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
    repair: float = 0.0


@dataclass(frozen=True, eq=False)
class TriangleRepair:
    """What the triangle repair of ``deformation_transfer`` did, per expression.

    ``flagged`` (N,) int: target triangles that came out of the solve flipped or collapsed while the
    template's own triangle is not; ``remaining`` (N,) int: those still flipped or collapsed after the
    repair (0 is success); ``rounds`` (N,) int: local re-solves made. ``collapse``: the area fraction below
    which a triangle counts as collapsed.
    """

    flagged: np.ndarray
    remaining: np.ndarray
    rounds: np.ndarray
    collapse: float

    @property
    def success(self) -> bool:
        return not self.remaining.any()


def rigid_parts(template: np.ndarray, template_triangles: np.ndarray, deltas: np.ndarray,
                corr: Correspondence, target_triangles: np.ndarray, *, tol: float = 5e-3,
                deforming: float = 0.05) -> list[RigidPart]:
    """Connected components that the template's expressions move rigidly (to ``tol`` x the part's size;
    leaving a part still counts), all but a few: at most ``max(1, deforming x N)`` of the N expressions,
    and fewer than half, may deform it. ICT-FaceKit: the teeth, and the eyeballs, which only
    PupilDilate_L/R deform; not its corneas, which 14 of its 57 shapes bend (the gaze by 9 %). An
    expression that deforms a rigid part keeps that deformation: ``deformation_transfer`` carries the
    part's non-rigid residual over. Returns the parts with the target components that stand for them
    (>= 90 % of their points on that part)."""
    n_c, lab = components(len(template), template_triangles)
    allowed = min(max(1, int(deforming * len(deltas))), (len(deltas) - 1) // 2)
    rigid_labels = {}
    for c in range(n_c):
        idx = np.nonzero(lab == c)[0]
        if len(idx) < 4 or len(idx) > 0.5 * len(template):
            continue
        p = template[idx]
        size = float(np.linalg.norm(np.ptp(p, axis=0)))
        deformed = 0
        for e in range(len(deltas)):
            q = p + deltas[e, idx]
            if not np.any(deltas[e, idx]):
                continue
            r, t = kabsch(p, q)
            if np.abs(p @ r.T + t - q).max() > tol * size:
                deformed += 1
                if deformed > allowed:
                    break
        if deformed <= allowed:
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


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotations (M, 3, 3) taking unit vectors a (M, 3) to b (M, 3) (Rodrigues)."""
    v = np.cross(a, b)
    c = np.einsum("ij,ij->i", a, b)
    # opposite vectors: a half turn about any axis normal to a
    anti = c < -1 + 1e-9
    if anti.any():
        axis = np.cross(a[anti], np.where(np.abs(a[anti, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    k = np.zeros((len(a), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    r = np.eye(3) + k + (k @ k) / np.maximum(1 + c, 1e-12)[:, None, None]
    if anti.any():
        r[anti] = 2 * axis[:, :, None] * axis[:, None, :] - np.eye(3)
    return r


def _rigid_targets(x: np.ndarray, xd: np.ndarray, stris: np.ndarray, y: np.ndarray, ttris: np.ndarray) -> np.ndarray:
    """Rotation-only deformation gradients (M, 3, 3) for target triangles ``ttris`` from their template
    triangles ``stris`` (rest ``x``, deformed ``xd``).

    R is the rotation of the template triangle: it takes the rest normal to the deformed one exactly and
    best aligns the edges about it (Procrustes with the normal weighted heavily), so it turns the normal
    as far as the template does, never further (a polar factor of S can: S's shear). It is carried into
    the target triangle's own plane, Q R Q^T with Q the smallest rotation from the template's rest normal
    to the target's, so the target triangle, moved by it, turns its normal exactly as the template's."""
    e = np.stack([x[stris[:, 1]] - x[stris[:, 0]], x[stris[:, 2]] - x[stris[:, 0]]], axis=1)
    f = np.stack([xd[stris[:, 1]] - xd[stris[:, 0]], xd[stris[:, 2]] - xd[stris[:, 0]]], axis=1)
    n0 = np.cross(e[:, 0], e[:, 1])
    n1 = np.cross(f[:, 0], f[:, 1])
    n0 /= np.maximum(np.linalg.norm(n0, axis=1, keepdims=True), 1e-300)
    n1 /= np.maximum(np.linalg.norm(n1, axis=1, keepdims=True), 1e-300)
    scale = np.linalg.norm(e, axis=2).sum(axis=1) + np.linalg.norm(f, axis=2).sum(axis=1)
    wn = 1e3 * scale[:, None]
    m = np.einsum("tki,tkj->tij", f, e) + np.einsum("ti,tj->tij", wn * n1, wn * n0)
    u, _, vt = np.linalg.svd(m)
    dd = np.ones((len(m), 3))
    dd[:, 2] = np.sign(np.linalg.det(u @ vt))
    r = (u * dd[:, None, :]) @ vt
    nt = np.cross(y[ttris[:, 1]] - y[ttris[:, 0]], y[ttris[:, 2]] - y[ttris[:, 0]])
    nt /= np.maximum(np.linalg.norm(nt, axis=1, keepdims=True), 1e-300)
    q = _rotation_between(n0, nt)
    return q @ r @ np.transpose(q, (0, 2, 1))


#: area fraction below which a template triangle's normal is not a direction to keep
_ERASED = 1e-3


class _TriangleCheck:
    """Flipped / collapsed triangles of a deformed mesh against its rest shape.

    A triangle is flipped when its normal turns by more than 90 degrees, collapsed when its area falls
    below ``collapse`` x its rest area (``triangle_quality``'s definitions). ``bad`` flags the target
    triangles that are flipped or collapsed while the template triangle standing for them is not, with a
    small margin (``cos_margin``, ``area_margin``) so that a triangle just past the line does not tip over
    when the bank is stored in float32; a triangle no worse than its template triangle is never flagged,
    so a target equal to the template (or a similarity of it) is never touched.
    """

    def __init__(self, rest: np.ndarray, tris: np.ndarray, collapse: float,
                 cos_margin: float = 0.02, area_margin: float = 1.05):
        self.tris = tris
        self.n0 = triangle_normals(rest, tris, unit=False)
        self.a0 = np.linalg.norm(self.n0, axis=1)
        self.ok = self.a0 > 0
        self.a0s = np.where(self.ok, self.a0, 1.0)
        self.collapse, self.cos_margin, self.area_margin = collapse, cos_margin, area_margin

    def measure(self, pos: np.ndarray, idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(cosine of the normal's turn, area / rest area) of triangles ``idx`` (default all)."""
        sl = slice(None) if idx is None else idx
        n1 = triangle_normals(pos, self.tris[sl], unit=False)
        a1 = np.linalg.norm(n1, axis=1)
        cos = np.einsum("ij,ij->i", self.n0[sl], n1) / (self.a0s[sl] * np.maximum(a1, 1e-300))
        return np.where(a1 > 0, cos, -1.0), a1 / self.a0s[sl]

    def bad(self, cos, ratio, ok, ref_cos, ref_ratio):
        # a target triangle turning as the template's does (or moved rigidly as it turns) is on the
        # safe side of both lines
        flip_line = np.minimum(self.cos_margin, 0.5 * ref_cos)
        area_line = np.minimum(self.area_margin * self.collapse, np.maximum(self.collapse, ref_ratio * (1 - 1e-6)))
        # a triangle the template's own expression all but erases has no direction left to keep: its
        # normal is rounding noise (ICT's pupil in PupilDilate: 1e-5 of its area)
        flips = (ref_cos >= 0) & (ref_ratio >= _ERASED) & (cos < flip_line)
        collapses = (ref_ratio >= self.collapse) & (ratio < area_line)
        return ok & (flips | collapses)


def _reference_near(ref_cos, ref_ratio, pos_in_used, stris, near_s, ttris):
    """For a target of another topology: the template's worst (cos, area ratio) near each target
    triangle, over the template triangle under it and those around the template points its corners stand
    on (``near_s`` (Vt, Vs): the pattern of the vertex map). A target triangle straddling a fold the
    template makes is no worse than the template there, even where its own template triangle is fine."""
    nv = near_s.shape[1]
    out = []
    for r in (ref_cos, ref_ratio):
        top = float(r.max()) + 1.0
        per_v = np.full(nv, top)
        np.minimum.at(per_v, stris.ravel(), np.repeat(r, 3))
        per_t = top - np.asarray(near_s.multiply((top - per_v)[None, :]).max(axis=1).toarray()).ravel()
        out.append(np.minimum(r[pos_in_used], per_t[ttris].min(axis=1)))
    return out


def _repair(d, y, g, area, jac, bt, x, xi, stris, bad0, check, ref_cos, ref_ratio, ring_adj, tri_of_vertex,
            w_anchor, mass, dhat, *, rings: int = 2, max_rounds: int = 12):
    """Re-solve the deformation locally around the ``bad0`` target triangles until none is flipped or
    collapsed; returns (d, rounds, remaining).

    On the patch P (the free vertices within ``rings`` edges of a flagged triangle), with every other
    vertex held where the global solve put it, one Gauss-Newton step a round of::

        minimize  sum_{t touching P} w_t ||G_t D - J_t (S'_t - I)^T||^2 + (anchor / h^2) sum_{i in P} m_i ||D_i - D_hat_i||^2
                  + (boost / a_med) sum_{t flagged} (n_t . n'_t(D) - g_t)^2

    where S'_t = S_t and w_t = a_t except on the flagged triangles, which get the template triangle's
    rotation R_t (``_rigid_targets``: it keeps their area and turns their normal as far as the
    template's, no further) and at least the median triangle area a_med as weight. The last term is the
    flip itself, linearised at the current solution: n_t the target triangle's rest unit normal, n'_t
    its deformed (area-weighted) normal, g_t a goal a little past the flip and collapse lines (and never
    below where the triangle already is). A gradient target alone cannot hold a sliver: its normal
    turns with a tiny change of its vertices, so the normal is constrained directly. Each round that
    leaves a triangle bad adds it to the flagged ones, grows the patch by a ring and multiplies the boost
    by 10; the patch system is small (3 x |P| unknowns) and solved afresh each round.
    """
    med = float(np.median(area))
    flagged = bad0.copy()
    boost = 1.0
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        ft = np.nonzero(flagged)[0]
        verts = np.zeros(len(y), bool)
        verts[check.tris[ft].ravel()] = True
        for _ in range(rings):
            verts = (ring_adj @ verts.astype(np.float64)) > 0
        pv = np.nonzero(verts)[0]
        pt = np.unique(tri_of_vertex[pv].indices)  # triangles touching the patch
        w = area[pt].copy()
        b = bt[pt].copy()  # (T, 3, 3): J_t (S_t - I)^T
        fl = flagged[pt]
        ft_ = pt[fl]
        rot = _rigid_targets(x, x + xi, stris[ft_], y, check.tris[ft_])
        rot[:, [0, 1, 2], [0, 1, 2]] -= 1.0
        b[fl] = np.einsum("tab,tcb->tac", jac[ft_], rot)
        w[fl] = np.maximum(w[fl], med)
        rows = (3 * pt[:, None] + np.arange(3)).ravel()
        gp = g[rows]
        inside = np.zeros(len(y), bool)
        inside[pv] = True
        col = -np.ones(len(y), np.int64)  # vertex -> its place in the patch
        col[pv] = np.arange(len(pv))
        gpp = gp[:, pv]
        rhs_t = b.reshape(-1, 3) - gp[:, ~inside] @ d[~inside]
        wr = sp.diags(np.repeat(w, 3))
        # a vertex whose triangles are all degenerate (a remesher's) is held by its anchor alone: a floor
        # on its mass keeps the patch system well posed next to the boosted terms
        wm = w_anchor * np.maximum(mass[pv], 1e-2 * med)
        kp = (gpp.T @ wr @ gpp + sp.diags(wm)).tocsr()
        rhs = gpp.T @ (wr @ rhs_t) + wm[:, None] * dhat[pv]
        # the flagged triangles' normals, linearised at the current solution: n_r . n'(D) >= goal
        p = y + d
        tv = check.tris[ft_]
        e1, e2 = p[tv[:, 1]] - p[tv[:, 0]], p[tv[:, 2]] - p[tv[:, 0]]
        nr = check.n0[ft_] / check.a0s[ft_, None]
        nc = np.cross(e1, e2)
        cur = np.einsum("ij,ij->i", nr, nc)
        lc = np.minimum(check.cos_margin, 0.5 * ref_cos[ft_])
        al = np.where(ref_ratio[ft_] >= check.collapse,
                      1.5 * np.minimum(check.area_margin * check.collapse, np.maximum(check.collapse, ref_ratio[ft_])),
                      0.5 * ref_ratio[ft_])
        goal = np.maximum.reduce([cur, 1.5 * lc * np.linalg.norm(nc, axis=1), al * check.a0[ft_]])
        cb, cc = np.cross(e2, nr), np.cross(nr, e1)
        coef = np.stack([-cb - cc, cb, cc], axis=1)  # (M, 3 corners, 3)
        m = len(ft_)
        crow = np.repeat(np.arange(m), 9)
        ccol = (3 * col[tv][:, :, None] + np.arange(3)).reshape(m, 9)
        okc = (ccol >= 0).ravel()
        cm = sp.csr_matrix((coef.ravel()[okc], (crow[okc], ccol.ravel()[okc])), shape=(m, 3 * len(pv)))
        d0 = d[pv].ravel()
        target = goal - cur + cm @ d0
        wc = boost / med
        big = sp.kron(kp, sp.identity(3), format="csr") + wc * (cm.T @ cm)
        rb = rhs.ravel() + wc * (cm.T @ target)
        d = d.copy()
        d[pv] = spsolve(big.tocsc(), rb).reshape(-1, 3)
        cos, ratio = check.measure(y + d, pt)
        now = check.bad(cos, ratio, check.ok[pt], ref_cos[pt], ref_ratio[pt])
        if not now.any():
            return d, rounds, 0
        flagged[pt[now]] = True
        boost *= 10.0
        rings += 1
    cos, ratio = check.measure(y + d)
    return d, rounds, int(check.bad(cos, ratio, check.ok, ref_cos, ref_ratio).sum())


def deformation_transfer(template: np.ndarray, template_triangles: np.ndarray, deltas: np.ndarray,
                         corr: Correspondence, target_triangles: np.ndarray, *,
                         rigid: list[RigidPart] = (), contacts: ContactPairs | None = None,
                         anchor: float = 0.1, patch_radius: float = 3.0, repair: bool = True,
                         collapse: float = 0.05, progress=None
                         ) -> tuple[np.ndarray, TransferTiming, TriangleRepair]:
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

    With ``repair``, every solved expression is checked for target triangles that are flipped (normal
    turned past 90 degrees) or collapsed (area below ``collapse`` x the neutral's) where the template's
    own triangle is not, and those are re-solved locally (``_repair``: rotation-only gradients on the
    offending triangles, more weight, a growing patch) until none remains. A triangle no worse than its
    template triangle is never flagged, so the exact cases above stay exact; what was flagged and what
    remains is in the returned ``TriangleRepair``.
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
    flagged, remaining, rounds = (np.zeros(n_expr, np.int64) for _ in range(3))
    if repair:
        t3 = time.perf_counter()
        check_t = _TriangleCheck(y, tris, collapse)
        check_s = _TriangleCheck(x, rest_frame_tris, collapse)
        nf = len(tris)
        tri_of_vertex = sp.csr_matrix((np.ones(3 * nf), (tris.ravel(), np.repeat(np.arange(nf), 3))),
                                      shape=(vt, nf))
        ring_adj = _ring_neighbours(vt, tris, 1)
        if not corr.same_topology:
            near_s = corr.vertex_map.tocsr(copy=True)
            near_s.data[:] = 1.0
        timing.repair += time.perf_counter() - t3
    for ei in range(n_expr):
        te = time.perf_counter()
        xi = deltas[ei]
        s = source_gradients(x, x + xi, rest_frame_tris, rest)[pos_in_used]
        s[:, [0, 1, 2], [0, 1, 2]] -= 1.0
        bt3 = np.einsum("tab,tcb->tac", jac, s)  # J_t (S_t - I)^T
        rhs = ga @ bt3.reshape(-1, 3)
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
            # the template's own departure from rigidity rides along (ICT's lower teeth: 0.4 % of their
            # size; its eyeballs in PupilDilate: the whole dilation), so the template onto itself stays
            # exact, a rigid template part stays rigid and a deformed one keeps its deformation
            full = np.zeros_like(x)
            full[part.template] = q - (p @ rot.T + tr)
            d[part.target] = (ys - ct) @ rot.T + ct + (rot @ cs + tr - cs) - ys + corr.vertex_map[part.target] @ full
        if repair:
            t3 = time.perf_counter()
            ref_cos, ref_ratio = check_s.measure(x + xi)
            if corr.same_topology:
                ref_cos, ref_ratio = ref_cos[pos_in_used], ref_ratio[pos_in_used]
            else:
                ref_cos, ref_ratio = _reference_near(ref_cos, ref_ratio, pos_in_used, rest_frame_tris, near_s, tris)
            cos, ratio = check_t.measure(y + d)
            bad = check_t.bad(cos, ratio, check_t.ok, ref_cos, ref_ratio)
            flagged[ei] = int(bad.sum())
            if flagged[ei]:
                d, rounds[ei], remaining[ei] = _repair(d, y, g, area, jac, bt3, x, xi, rest_frame_tris[pos_in_used],
                                                       bad, check_t, ref_cos,
                                                       ref_ratio, ring_adj, tri_of_vertex, w_anchor, mass, dhat)
            timing.repair += time.perf_counter() - t3
        out[ei] = d
        timing.per_expression.append(time.perf_counter() - te)
        if progress is not None:
            progress(ei)
    return out, timing, TriangleRepair(flagged=flagged, remaining=remaining, rounds=rounds, collapse=collapse)
