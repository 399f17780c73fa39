"""Marker-placement advisor: where to glue K markers so the solve is best conditioned.

Given a bank, a budget of K markers and regions where markers may not go, it picks vertices greedily
by an optimal-design criterion on the information matrix of the solve, M = Σ_k A_kᵀ A_k + ε I (A_k the
D x N block of the bank's deltas at vertex k; ε a small ridge, 1e-6 of the mean column energy, so
the first picks are defined):

* ``"D"`` (default): maximise log det M. Adding vertex v changes it by log det(I_D + A_v M⁻¹ A_vᵀ), so
  every candidate is scored with a D x D determinant (the rank-D determinant lemma); M⁻¹ and every
  candidate's S_v = A_v M⁻¹ A_vᵀ are downdated by Woodbury after each pick, so a step costs
  O(C D² N) for C candidates instead of O(C D N²).
* ``"E"``: maximise the smallest eigenvalue of M (the worst-determined direction). The D-criterion's
  best few dozen candidates are shortlisted each step and the exact smallest eigenvalue decides.

Candidates are the vertices that move (peak displacement over the bank above ``move_tol`` of the
largest), minus forbidden ones, optionally thinned to a minimum spacing between chosen markers, and
inside the face region where the bank, the character or the map defines one (``face_region``: a bank's
own face vertices, sub-bank regions, the skin around a map's markers, less rigid items' vertices), so
that neither ``advise`` nor ``facebank check``'s suggestions put a marker on the back of the head, the
teeth or an eyeball.
``evaluate`` compares two maps on the condition number and on synthetic recovery error. Pure
computation; float64 throughout.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from .bank import Bank
from .binding import Binding, MarkerEntry, MarkerMap
from .errors import FacebankError

__all__ = ["Advice", "advise", "candidate_vertices", "region_names", "FaceRegion", "face_region",
           "character_face_region", "bank_face_vertices", "Evaluation", "evaluate"]

Criterion = Literal["D", "E"]


@dataclass(frozen=True, eq=False)
class Advice:
    """The advisor's pick.

    Attributes
    ----------
    vertices : ndarray of shape (K,), int32
        Chosen vertices in the order they were picked.
    criterion : str
    scores : ndarray of shape (K,), float64
        The criterion after each pick (log det M for D, λ_min(M) for E).
    condition : float
        Condition number of the design A at the chosen vertices over the expressions considered
        (ridge excluded).
    n_candidates : int
    ignored : tuple of str
        Expressions left out of the criterion because they barely move any candidate vertex (peak
        below ``move_tol`` of the bank's largest displacement): no placement can see them, and chasing
        their faint traces would waste markers. ICT-FaceKit's PupilDilate_L/R move only the eyeballs.
    """

    vertices: np.ndarray
    criterion: str
    scores: np.ndarray
    condition: float
    n_candidates: int
    ignored: tuple[str, ...] = ()
    names: tuple[str, ...] = ()

    def marker_map(self, *, units: str = "cm", prefix: str | None = None, source: str = "<advisor>") -> MarkerMap:
        """The choice as a marker map bound to the chosen vertices.

        Markers are named by face region (``names``: ``Brow_L1``, ``Mouth_M1``, ...); with ``prefix``
        they are numbered instead (``M00``, ``M01``, ...).
        """
        if prefix is not None or len(self.names) != len(self.vertices):
            width = max(2, len(str(len(self.vertices) - 1)))
            names = [f"{prefix or 'M'}{i:0{width}d}" for i in range(len(self.vertices))]
        else:
            names = list(self.names)
        entries = tuple(MarkerEntry(name=n, vertex=int(v)) for n, v in zip(names, self.vertices))
        return MarkerMap(markers=entries, units=units, source=source)


#: face regions by the leading word of an expression's name (ARKit and ICT-FaceKit spellings)
_REGIONS = {"brow": "Brow", "eye": "Eye", "pupil": "Eye", "cheek": "Cheek", "nose": "Nose", "mouth": "Mouth",
            "lip": "Mouth", "tongue": "Mouth", "jaw": "Jaw", "chin": "Chin"}


def region_names(bank: Bank, vertices: Sequence[int]) -> tuple[str, ...]:
    """A readable marker name per vertex: the face region whose expressions move it most, its side and a
    number counted from the top (``Brow_L1``, ``Mouth_M2``, ``Jaw_R1``).

    The region is the leading word of the expression names (brow, eye, cheek, nose, mouth, jaw: the ARKit
    and ICT-FaceKit convention), summed over the expressions that move the vertex; "Face" when no name
    says. The side follows the model's axes, +x the character's left, within 3 % of the face's width
    of the centre line counting as the middle (M).
    """
    import re

    v = np.asarray(vertices, dtype=np.int64)
    if len(v) == 0:
        return ()
    words = []
    for n in bank.names:
        m = re.match(r"[A-Za-z][a-z]*", n)
        words.append(_REGIONS.get(m.group(0).lower() if m else "", "Face"))
    move = np.linalg.norm(bank.deltas[:, v].astype(np.float64), axis=2)  # (N, K)
    regions = sorted(set(words))
    score = np.stack([move[[i for i, w in enumerate(words) if w == r]].sum(axis=0) for r in regions])
    region = [regions[i] if score[i, j] > 0 else "Face" for j, i in enumerate(np.argmax(score, axis=0))]
    x = bank.neutral.astype(np.float64)
    centre = (x[:, 0].min() + x[:, 0].max()) / 2
    tol = 0.03 * max(x[:, 0].max() - x[:, 0].min(), 1e-12)
    side = ["L" if x[i, 0] > centre + tol else "R" if x[i, 0] < centre - tol else "M" for i in v]
    order = np.argsort(-x[v, 1], kind="stable")  # top to bottom
    count: dict[str, int] = {}
    out = [""] * len(v)
    for j in order:
        key = f"{region[j]}_{side[j]}"
        count[key] = count.get(key, 0) + 1
        out[j] = f"{key}{count[key]}"
    return tuple(out)


#: the bank folder's vertex table (ICT-FaceKit's ``vertex_indices.json``) and its list of face vertices
FACE_FILE, FACE_KEY = "vertex_indices.json", "idx_to_fitting_verts"


@dataclass(frozen=True, eq=False)
class FaceRegion:
    """Where a marker may go (``face_region``).

    Attributes
    ----------
    vertices : ndarray of shape (R,), int32, sorted
    sources : tuple of str
        What defined it, each narrowing the last ("the 7801 face vertices of the bank's vertex_indices.json", ...).
    """

    vertices: np.ndarray
    sources: tuple[str, ...]

    def describe(self, n_vertices: int) -> str:
        return f"{len(self.vertices)} of {n_vertices} vertices: " + "; ".join(self.sources)


def bank_face_vertices(folder: str | os.PathLike | None, n_vertices: int) -> np.ndarray | None:
    """The face vertices a bank folder names: ``idx_to_fitting_verts`` of its ``vertex_indices.json``
    (ICT-FaceKit's table: the face skin, without scalp, neck, sockets, teeth or eyes), or None when the
    folder has no such table. Raises FacebankError for a table that is not a list of vertex indices."""
    if folder is None or not (Path(folder) / FACE_FILE).is_file():
        return None
    path = Path(folder) / FACE_FILE
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FacebankError(f"{path}: cannot read it as JSON ({exc})") from None
    if not isinstance(data, dict) or FACE_KEY not in data:
        return None
    idx = data[FACE_KEY]
    if not (isinstance(idx, list) and idx and all(isinstance(i, int) and 0 <= i < n_vertices for i in idx)):
        raise FacebankError(f"{path}: {FACE_KEY}: expected a list of vertex indices in 0..{n_vertices - 1}")
    return np.unique(np.asarray(idx, dtype=np.int32))


def _mesh_parts(bank: Bank) -> np.ndarray:
    """The connected part of the mesh each vertex belongs to, (V,) int (the face, each eyeball, the teeth...)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    sizes = np.asarray(bank.face_sizes, dtype=np.int64)
    verts = np.asarray(bank.face_vertices, dtype=np.int64)
    start = np.repeat(np.concatenate([[0], np.cumsum(sizes)[:-1]]), sizes)
    nxt = np.arange(len(verts)) + 1
    nxt[np.cumsum(sizes) - 1] = start[np.cumsum(sizes) - 1]  # each polygon's last corner closes on its first
    v = bank.n_vertices
    graph = coo_matrix((np.ones(len(verts)), (verts, verts[nxt])), shape=(v, v))
    return connected_components(graph, directed=False)[1]


def face_region(bank: Bank, *, binding: Binding | None = None, reach: float | None = 2.0,
                face_vertices: np.ndarray | None = None, regions: Sequence = (),
                exclude: np.ndarray | None = None) -> FaceRegion | None:
    """The vertices a marker may go on, as far as the bank, the character and the map say; each source
    given narrows it:

    * ``face_vertices``: the bank's own face vertices (``bank_face_vertices``);
    * ``regions``: a character's sub-bank regions (``rig.subbank.Region``): the vertices one weighs;
    * ``binding``: the mesh parts the map's markers lie on (not an eyeball or the teeth, which are parts
      of their own), and with ``reach`` the skin within ``reach`` times the markers' typical spacing (the
      median distance from a marker to its nearest neighbour, on the neutral) of a marker: around and
      between the markers, never the back of the head;
    * ``exclude``: vertices no marker may go on (the bank's own vertices of a rigid item: eyeballs).

    Returns None when no source is given. Limit: a mouth or eye socket joined to the skin in one mesh
    part stays a candidate unless ``face_vertices`` or ``regions`` leave it out.
    """
    ok = np.ones(bank.n_vertices, bool)
    sources: list[str] = []
    if face_vertices is not None:
        ok[:] = False
        ok[_check_vertices(face_vertices, bank.n_vertices, "face")] = True
        sources.append(f"the {len(np.unique(face_vertices))} face vertices of the bank's {FACE_FILE}")
    if len(regions):
        from .rig.subbank import region_weights

        inside = np.zeros(bank.n_vertices, bool)
        for r in regions:
            inside |= region_weights(bank.neutral, r) > 0
        ok &= inside
        sources.append(f"the sub-bank regions ({', '.join(r.name for r in regions)})")
    if binding is not None and binding.n_markers:
        parts = _mesh_parts(bank)
        ok &= np.isin(parts, np.unique(parts[np.asarray(binding.triangles).ravel()]))
        where = "the mesh parts the map's markers lie on"
        if reach is not None:
            from scipy.spatial import cKDTree

            pts = binding.points(bank.neutral)
            tree = cKDTree(pts)
            spacing = float(np.median(tree.query(pts, k=2)[0][:, 1])) if len(pts) > 1 else 0.0
            if spacing > 0:
                ok &= tree.query(bank.neutral.astype(np.float64))[0] <= reach * spacing
                where = (f"within {reach * spacing:.3g} model units ({reach:g} x their median spacing) of the "
                         f"map's {binding.n_markers} markers, on the mesh parts they lie on")
        sources.append(where)
    if exclude is not None and len(exclude):
        ok[_check_vertices(exclude, bank.n_vertices, "excluded")] = False
        sources.append(f"less the rigid items' own vertices ({len(np.unique(exclude))})")
    if not sources:
        return None
    return FaceRegion(vertices=np.nonzero(ok)[0].astype(np.int32), sources=tuple(sources))


def character_face_region(character, *, binding: Binding | None = None, reach: float | None = 2.0) -> FaceRegion | None:
    """``face_region`` of a character's solve bank: its bank folder's face vertices, its sub-bank regions,
    less its rigid items' own vertices, and ``binding``'s markers when given."""
    bank = character.solve_bank()
    own = [np.asarray(r.vertices) for r in character.rigid if getattr(r, "vertices", None) is not None]
    return face_region(bank, binding=binding, reach=reach,
                       face_vertices=bank_face_vertices(character.bank_source.path, bank.n_vertices),
                       regions=character.subbanks, exclude=np.concatenate(own) if own else None)


def candidate_vertices(bank: Bank, *, move_tol: float = 0.01, allowed: Sequence[int] | np.ndarray | None = None,
                       forbidden: Sequence[int] | np.ndarray | None = None,
                       forbidden_spheres: Sequence[tuple[Sequence[float], float]] = ()) -> np.ndarray:
    """Vertices a marker may go on: those that move, minus forbidden ones.

    Parameters
    ----------
    move_tol : float
        A vertex moves when its largest displacement over the bank exceeds this fraction of the bank's
        largest displacement.
    allowed : ndarray of int, optional
        Restrict to these vertices (the skin, say: ICT-FaceKit's face region is 0..9408).
    forbidden : ndarray of int, optional
        Vertices where no marker may go (eyelids of a performer who blinks markers off, the lips' inside).
    forbidden_spheres : sequence of (centre (3,), radius)
        Balls, model units, where no marker may go.
    """
    peak = np.sqrt((bank.deltas.astype(np.float64) ** 2).sum(axis=2)).max(axis=0)  # (V,)
    ok = peak > move_tol * peak.max() if peak.max() > 0 else np.zeros(bank.n_vertices, bool)
    if allowed is not None:
        mask = np.zeros(bank.n_vertices, bool)
        mask[_check_vertices(allowed, bank.n_vertices, "allowed")] = True
        ok &= mask
    if forbidden is not None and len(forbidden):
        ok[_check_vertices(forbidden, bank.n_vertices, "forbidden")] = False
    for c, r in forbidden_spheres:
        ok &= np.linalg.norm(bank.neutral - np.asarray(c, dtype=np.float64), axis=1) > r
    return np.nonzero(ok)[0].astype(np.int32)


def _check_vertices(idx, v: int, what: str) -> np.ndarray:
    idx = np.asarray(idx, dtype=np.int64).ravel()
    if len(idx) and (idx.min() < 0 or idx.max() >= v):
        bad = idx[(idx < 0) | (idx >= v)][0]
        raise FacebankError(f"advise: {what} vertex {bad} is out of range 0..{v - 1}")
    return idx


def advise(bank: Bank, k: int, *, criterion: Criterion = "D", dims: int = 3,
           candidates: np.ndarray | None = None, min_spacing: float = 0.0,
           fixed: Sequence[int] = (), shortlist: int = 48, move_tol: float = 0.01) -> Advice:
    """Choose k marker vertices greedily.

    Parameters
    ----------
    bank : Bank
    k : int
        Markers to place (including ``fixed``).
    criterion : {"D", "E"}
    dims : int
        2 or 3 axes per marker, as in the solve.
    candidates : ndarray of int, optional
        Vertices to choose from; default ``candidate_vertices(bank)``.
    min_spacing : float
        No two chosen markers closer than this on the neutral, model units (physical markers need room).
    fixed : sequence of int
        Vertices that already carry markers (kept, counted in k).
    shortlist : int
        For "E": how many of the D-criterion's best candidates get an exact eigenvalue each step.
    move_tol : float
        Expressions whose peak displacement over the candidates is below this fraction of the bank's
        largest are ignored by the criterion (``Advice.ignored``).
    """
    if criterion not in ("D", "E"):
        raise FacebankError(f"advise: unknown criterion {criterion!r}, expected D or E")
    if dims not in (2, 3):
        raise FacebankError(f"advise: dims must be 2 or 3, got {dims}")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise FacebankError(f"advise: k must be a positive integer, got {k!r}")
    cand = candidate_vertices(bank) if candidates is None else np.asarray(candidates, dtype=np.int64)
    cand = _check_vertices(cand, bank.n_vertices, "candidate")
    fixed = list(_check_vertices(list(fixed), bank.n_vertices, "fixed"))
    if k < len(fixed):
        raise FacebankError(f"advise: k = {k} is smaller than the {len(fixed)} fixed markers")
    if k - len(fixed) > len(cand):
        raise FacebankError(f"advise: k = {k} markers but only {len(cand)} candidate vertices")
    peak_all = float(np.sqrt((bank.deltas.astype(np.float64) ** 2).sum(axis=2)).max())
    peak = np.sqrt((bank.deltas[:, cand].astype(np.float64) ** 2).sum(axis=2)).max(axis=1)  # (N,)
    cols = np.nonzero(peak > move_tol * peak_all)[0]
    if len(cols) == 0:
        raise FacebankError("advise: no expression moves any candidate vertex")
    ignored = tuple(bank.names[i] for i in range(bank.n_expressions) if i not in set(cols.tolist()))
    n = len(cols)
    # blocks A_v: (C, D, N)
    blocks = np.ascontiguousarray(np.transpose(bank.deltas[cols][:, cand, :dims], (1, 2, 0)), dtype=np.float64)
    energy = (blocks ** 2).sum(axis=(0, 1))  # per-expression column energy over all candidates
    eps = 1e-6 * max(float(energy.mean()) / max(len(cand), 1) * k, 1e-30)
    minv = np.eye(n) / eps
    mat = np.eye(n) * eps
    pos = bank.neutral.astype(np.float64)
    alive = np.ones(len(cand), bool)
    chosen: list[int] = []
    scores: list[float] = []
    logdet = n * np.log(eps)

    # S_v = A_v M⁻¹ A_vᵀ for every candidate, kept current by the same rank-D downdate as M⁻¹ and
    # recomputed exactly now and then so rounding cannot pile up
    flat = blocks.reshape(-1, n)

    def exact_s() -> np.ndarray:
        return np.einsum("cdm,cem->cde", (flat @ minv).reshape(blocks.shape), blocks)

    s_all = exact_s()

    def take(v: int, blk: np.ndarray) -> None:
        nonlocal minv, mat, logdet, s_all
        # Woodbury: (M + BᵀB)⁻¹ = M⁻¹ - M⁻¹Bᵀ (I + B M⁻¹ Bᵀ)⁻¹ B M⁻¹ = M⁻¹ - Q Qᵀ
        mb = minv @ blk.T
        s = np.eye(blk.shape[0]) + blk @ mb
        logdet += float(np.linalg.slogdet(s)[1])
        q = np.linalg.solve(np.linalg.cholesky(s), mb.T).T  # mb L⁻ᵀ, (N, D)
        minv = minv - q @ q.T
        minv = (minv + minv.T) / 2
        mat = mat + blk.T @ blk
        chosen.append(int(v))
        if len(chosen) % 12 == 0:
            s_all = exact_s()
        else:
            bq = (flat @ q).reshape(len(cand), dims, -1)
            s_all -= np.einsum("cdk,cek->cde", bq, bq)
        if min_spacing > 0:
            alive[np.linalg.norm(pos[cand] - pos[v], axis=1) < min_spacing] = False
        alive[cand == v] = False

    for v in fixed:
        take(v, bank.deltas[cols, v, :dims].T.astype(np.float64))
        scores.append(logdet if criterion == "D" else float(np.linalg.eigvalsh(mat)[0]))
    eye = np.eye(dims)
    while len(chosen) < k:
        idx = np.nonzero(alive)[0]
        if len(idx) == 0:
            raise FacebankError(f"advise: ran out of candidates after {len(chosen)} markers "
                                f"(min_spacing {min_spacing} leaves no room for {k})")
        gain = np.linalg.slogdet(s_all[idx] + eye)[1]  # log det(I + A_v M⁻¹ A_vᵀ): the D-gain of v
        if criterion == "D":
            best = idx[int(np.argmax(gain))]
        else:
            top = idx[np.argsort(-gain)[:shortlist]]
            lam = [np.linalg.eigvalsh(mat + blocks[c].T @ blocks[c])[0] for c in top]
            best = top[int(np.argmax(lam))]
        take(int(cand[best]), blocks[best])
        scores.append(logdet if criterion == "D" else float(np.linalg.eigvalsh(mat)[0]))
    a = _design(bank, np.array(chosen), dims)[:, cols]
    sv = np.linalg.svd(a, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if len(a) >= n and sv[-1] > 0 else float("inf")
    return Advice(vertices=np.array(chosen, dtype=np.int32), criterion=criterion, scores=np.array(scores),
                  condition=cond, n_candidates=len(cand), ignored=ignored, names=region_names(bank, chosen))


def _design(bank: Bank, vertices: np.ndarray, dims: int) -> np.ndarray:
    a = bank.deltas[:, vertices, :dims].astype(np.float64)  # (N, K, D)
    return a.reshape(bank.n_expressions, -1).T


@dataclass(frozen=True)
class Evaluation:
    """How well a marker layout recovers weights (``evaluate``).

    Attributes
    ----------
    name : str
    n_markers : int
    rank : int
    condition : float
        Condition number of W A (inf when rank-deficient).
    weight_rmse : float
        RMS error of recovered weights over all expressions and frames.
    weight_max : float
        Largest absolute weight error.
    vertex_rmse : float
        RMS vertex error of the rebuilt full mesh, model units.
    """

    name: str
    n_markers: int
    rank: int
    condition: float
    weight_rmse: float
    weight_max: float
    vertex_rmse: float


def evaluate(bank: Bank, binding: Binding, *, frames: int = 200, noise: float = 0.01, active: float = 0.3,
             dims: int = 3, seed: int = 0, name: str = "") -> Evaluation:
    """Synthetic recovery test of a marker layout.

    ``frames`` random weight vectors (each expression active with probability ``active``, weight uniform
    in its bounds clipped to [0, 1]) drive the markers; Gaussian noise of ``noise`` model units is added to
    every coordinate; ``facebank.solve.Solver`` recovers the weights.
    """
    from .solve import Solver

    rng = np.random.default_rng(seed)
    n = bank.n_expressions
    lo, hi = np.clip(bank.lo, 0, 1), np.clip(bank.hi, 0, 1)
    w = rng.uniform(lo, hi, size=(frames, n)) * (rng.random((frames, n)) < active)
    w = np.clip(w, bank.lo, bank.hi)
    a = binding.design(bank, dims)
    e = w @ a.T + rng.normal(0.0, noise, size=(frames, a.shape[0]))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solver = Solver.from_binding(bank, binding, dims=dims)
    got = solver.solve_take(e).weights
    err = got - w
    aw = a * binding.row_weights(dims)[:, None]
    sv = np.linalg.svd(aw, compute_uv=False)
    tol = max(aw.shape) * np.finfo(float).eps * sv[0]
    rank = int((sv > tol).sum())
    cond = float(sv[0] / sv[-1]) if rank == n else float("inf")
    # full-mesh vertex error: ||Σ err_i ξ_i|| per vertex, through the Gram matrix of the deltas
    flat = bank.deltas.reshape(n, -1).astype(np.float64)
    gram = flat @ flat.T
    vrmse = float(np.sqrt(np.einsum("tn,nm,tm->", err, gram, err) / (frames * bank.n_vertices)))
    return Evaluation(name=name or binding.source, n_markers=binding.n_markers, rank=rank, condition=cond,
                      weight_rmse=float(np.sqrt(np.mean(err ** 2))), weight_max=float(np.abs(err).max()),
                      vertex_rmse=vrmse)
