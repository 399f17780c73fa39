"""Bank diagnostics: can these markers tell these expressions apart? (seed §4.2.1)

Run before a session (``facebank check CHARACTER``). The solve minimises ||W (A w - e)||^2 with
A = binding.design(bank) (K*D rows, N columns); what it can recover is decided by A alone:

* zero rows: marker axes no expression moves (dead weight in the solve);
* zero columns: expressions no marker sees (held at rest by the solver: *unidentifiable*);
* rank and condition number of W A, raw and with unit-norm columns (the latter ignores how far each
  shape moves and measures only how distinct the shapes look at the markers);
* expressions lost in the span of the others: sin of the angle between column i and the span of the
  rest, s_i = 1 / sqrt((Â^T Â)^-1_ii) for unit columns Â; 0 means the others can fake it exactly;
* nearly indistinguishable pairs: |cos| of the angle between two columns (the principal angle of two
  one-dimensional spaces) above a threshold.

Each finding comes with a plain-language suggestion: add a marker near the vertex that would tell the
shapes apart, merge the pair, or bound one of them. Pure computation; ``Diagnostics.text()`` makes the
report that the CLI prints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bank import Bank
from .binding import Binding

__all__ = ["Diagnostics", "PairFinding", "diagnose", "describe_vertex"]

#: an entry of A at most this fraction of max |A| counts as zero
ZERO = 1e-9


@dataclass(frozen=True)
class PairFinding:
    """Two expressions that look alike at the markers.

    Attributes
    ----------
    a, b : str
    cosine : float
        cos of the angle between their columns of W A: near 1, the same motion up to scale; near -1,
        opposite motions (the non-negative bounds tell those apart, but not their sum).
    angle_deg : float
        The principal angle between the two column spaces, degrees (arccos |cos|).
    vertex : int
        The vertex where the two shapes differ most (a marker there would separate them).
    """

    a: str
    b: str
    cosine: float
    angle_deg: float
    vertex: int


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """The identifiability report of a bank under a binding.

    Attributes
    ----------
    names : tuple of str, length N
    markers : tuple of str, length K
    dims : int
    rank : int
        Numerical rank of W A (zero columns included), tolerance max(M, N) * eps * s_max.
    n_rows, n_columns : int
    condition : float
        s_max / s_min of W A over the non-zero columns (inf when rank-deficient).
    condition_normalised : float
        The same with every non-zero column scaled to unit norm.
    singular_values : ndarray of shape (min(M, N'),), float64
        Of the unit-column W A.
    zero_rows : tuple of (str, str)
        (marker, axis) pairs no expression moves.
    dead_markers : tuple of str
        Markers with all their axes zero.
    zero_columns : tuple of str
        Expressions no marker sees.
    unidentifiable : tuple of str
        Zero columns plus expressions the others reproduce exactly (s_i below ``span_tol``).
    weak : tuple of (str, float)
        Expressions with s_i below ``weak_tol`` (poorly determined), with s_i; most fragile first.
    faint : tuple of (str, float)
        Expressions the markers barely see: column norm below ``faint_tol`` of the median column, with
        that ratio.
    pairs : tuple of PairFinding
        Pairs with cos above the threshold (the same motion at the markers), most similar first.
    opposites : tuple of PairFinding
        Pairs with cos below minus the threshold (opposite motions, jawLeft / jawRight).
    separation : ndarray of shape (N,), float64
        s_i for every expression (0 for zero columns).
    suggestions : tuple of str
    source : str
    """

    names: tuple[str, ...]
    markers: tuple[str, ...]
    dims: int
    rank: int
    n_rows: int
    n_columns: int
    condition: float
    condition_normalised: float
    singular_values: np.ndarray
    zero_rows: tuple[tuple[str, str], ...]
    dead_markers: tuple[str, ...]
    zero_columns: tuple[str, ...]
    unidentifiable: tuple[str, ...]
    weak: tuple[tuple[str, float], ...]
    faint: tuple[tuple[str, float], ...]
    pairs: tuple[PairFinding, ...]
    opposites: tuple[PairFinding, ...]
    separation: np.ndarray
    suggestions: tuple[str, ...]
    threshold: float = 0.95
    source: str = ""

    @property
    def ok(self) -> bool:
        """True when every expression is identifiable and no pair is nearly indistinguishable."""
        return not self.unidentifiable and not self.pairs

    def text(self) -> str:
        """A plain-text report."""
        n, k = len(self.names), len(self.markers)
        out = [f"bank diagnostics{(' for ' + self.source) if self.source else ''}",
               f"  {k} markers x {self.dims} axes = {self.n_rows} rows, {n} expressions",
               f"  rank {self.rank} of {n}",
               f"  condition number {_fmt(self.condition)} "
               f"(with unit-norm columns {_fmt(self.condition_normalised)})"]
        if self.dead_markers:
            out.append(f"  markers no expression moves ({len(self.dead_markers)}): {', '.join(self.dead_markers)}")
        partial = [f"{m}.{ax}" for m, ax in self.zero_rows if m not in self.dead_markers]
        if partial:
            out.append(f"  marker axes no expression moves ({len(partial)}): {', '.join(partial)}")
        if self.zero_columns:
            out.append(f"  expressions no marker sees ({len(self.zero_columns)}): {', '.join(self.zero_columns)}")
        other = [x for x in self.unidentifiable if x not in self.zero_columns]
        if other:
            out.append(f"  expressions the others reproduce exactly ({len(other)}): {', '.join(other)}")
        if self.weak:
            out.append(f"  poorly determined expressions ({len(self.weak)}; separation from the others' span, "
                       "1 = independent):")
            out += [f"    {name:<24s} {s:.3f}" for name, s in self.weak]
        if self.faint:
            out.append(f"  expressions the markers barely see ({len(self.faint)}; column norm / median):")
            out += [f"    {name:<24s} {r:.2g}" for name, r in self.faint]
        if self.pairs:
            out.append(f"  nearly indistinguishable pairs (cos > {self.threshold:g}; {len(self.pairs)}):")
            out += [f"    {p.a} ~ {p.b}: cos {p.cosine:.4f} (angle {p.angle_deg:.1f} deg)" for p in self.pairs]
        if self.opposites:
            out.append(f"  opposite pairs (cos < -{self.threshold:g}; told apart by the bounds; "
                       f"{len(self.opposites)}):")
            out += [f"    {p.a} ~ -{p.b}: cos {p.cosine:.4f} (angle {p.angle_deg:.1f} deg)" for p in self.opposites]
        if not (self.unidentifiable or self.weak or self.pairs or self.dead_markers or self.faint):
            out.append("  every expression is identifiable and distinct at the markers")
        if self.suggestions:
            out.append("suggestions:")
            out += [f"  - {s}" for s in self.suggestions]
        return "\n".join(out)


def _fmt(x: float) -> str:
    return "inf" if not np.isfinite(x) else f"{x:.4g}"


def describe_vertex(neutral: np.ndarray, v: int) -> str:
    """Where vertex v sits on the face, in words: "vertex 1234 (left, upper, front; at x, y, z)".

    Sides follow the model's axes about the neutral's bounding-box centre: +x left (the character's),
    +y up, +z front — the convention of ICT-FaceKit and ARKit.
    """
    x = np.asarray(neutral, dtype=np.float64)
    c = (x.min(axis=0) + x.max(axis=0)) / 2
    half = (x.max(axis=0) - x.min(axis=0)) / 2
    rel = (x[v] - c) / np.where(half > 0, half, 1)
    words = []
    for r, (pos, neg) in zip(rel, (("left", "right"), ("upper", "lower"), ("front", "back"))):
        if abs(r) > 0.08:
            words.append(pos if r > 0 else neg)
        elif pos == "left":
            words.append("centre")
    p = ", ".join(f"{t:.2f}" for t in x[v])
    return f"vertex {v} ({', '.join(words)}; at {p})"


def diagnose(bank: Bank, binding: Binding, *, dims: int = 3, threshold: float = 0.95,
             weak_tol: float = 0.1, span_tol: float = 1e-6, faint_tol: float = 0.01,
             candidates: np.ndarray | None = None,
             max_pairs: int = 40) -> Diagnostics:
    """Identifiability of ``bank``'s expressions at ``binding``'s markers.

    Parameters
    ----------
    bank : Bank
    binding : Binding
    dims : int
        2 or 3: axes per marker, as in the solve.
    threshold : float
        |cos| above which a pair is reported as nearly indistinguishable.
    weak_tol : float
        Separation s_i below which an expression is reported as poorly determined.
    span_tol : float
        Separation below which an expression counts as unidentifiable (others reproduce it).
    faint_tol : float
        Column norm, as a fraction of the median column norm, below which an expression is "barely seen".
    candidates : ndarray of int, optional
        Vertices where a new marker may go, for the suggestions (default: all).
    """
    from .errors import FacebankError

    if dims not in (2, 3):
        raise FacebankError(f"diagnose: dims must be 2 or 3, got {dims}")
    names = bank.names
    a = binding.design(bank, dims) * binding.row_weights(dims)[:, None]  # (M, N)
    m, n = a.shape
    scale = np.abs(a).max() if a.size else 0.0
    tiny = ZERO * scale if scale > 0 else np.inf
    axes = "xyz"[:dims]
    zr = np.nonzero(np.abs(a).max(axis=1) <= tiny)[0] if n else np.arange(m)
    zero_rows = tuple((binding.names[r // dims], axes[r % dims]) for r in zr)
    dead = tuple(binding.names[kk] for kk in range(binding.n_markers)
                 if all((binding.names[kk], ax) in set(zero_rows) for ax in axes))
    norms = np.linalg.norm(a, axis=0)
    zc = np.nonzero(norms <= tiny * np.sqrt(max(m, 1)))[0]
    live = np.setdiff1d(np.arange(n), zc)
    zero_columns = tuple(names[i] for i in zc)

    sep = np.zeros(n)
    sv = np.zeros(0)
    cond = cond_n = np.inf
    rank = 0
    if len(live) and m:
        al = a[:, live]
        an = al / norms[live]
        s_raw = np.linalg.svd(al, compute_uv=False)
        sv = np.linalg.svd(an, compute_uv=False)
        tol = max(m, n) * np.finfo(float).eps
        rank = int((s_raw > tol * s_raw[0]).sum())
        full = len(live) <= m and rank == len(live)
        cond = float(s_raw[0] / s_raw[-1]) if full else np.inf
        cond_n = float(sv[0] / sv[-1]) if full and sv[-1] > 0 else np.inf
        # separation of each column from the span of the others, from the QR-free projector form
        sep[live] = _separation(an)
    unid = list(zero_columns) + [names[i] for i in live if sep[i] < span_tol]
    weak_idx = [i for i in live if span_tol <= sep[i] < weak_tol]
    weak_idx.sort(key=lambda i: sep[i])
    weak = tuple((names[i], float(sep[i])) for i in weak_idx)

    med = float(np.median(norms[live])) if len(live) else 0.0
    faint = tuple((names[i], float(norms[i] / med)) for i in live if norms[i] < faint_tol * med)

    pairs: list[PairFinding] = []
    opposites: list[PairFinding] = []
    if len(live) > 1 and m:
        an = a[:, live] / norms[live]
        c = an.T @ an
        iu = np.triu_indices(len(live), 1)
        cu = c[iu]
        for sign, dest in ((1.0, pairs), (-1.0, opposites)):
            hit = np.nonzero(sign * cu > threshold)[0]
            for h in hit[np.argsort(-sign * cu[hit])][:max_pairs]:
                i, j = live[iu[0][h]], live[iu[1][h]]
                cs = float(np.clip(cu[h], -1.0, 1.0))
                dest.append(PairFinding(names[i], names[j], cs, float(np.degrees(np.arccos(abs(cs)))),
                                        _separating_vertex(bank, i, j, dims, candidates)))

    sugg = _suggest(bank, binding, dims, zero_columns, unid, weak, faint, pairs, opposites, dead, candidates)
    return Diagnostics(names=names, markers=binding.names, dims=dims, rank=rank, n_rows=m, n_columns=n,
                       condition=cond, condition_normalised=cond_n, singular_values=sv,
                       zero_rows=zero_rows, dead_markers=dead, zero_columns=zero_columns,
                       unidentifiable=tuple(unid), weak=weak, faint=faint, pairs=tuple(pairs),
                       opposites=tuple(opposites), separation=sep,
                       suggestions=tuple(sugg), threshold=threshold, source=binding.source)


def _separation(an: np.ndarray) -> np.ndarray:
    """sin of the angle between each unit column of ``an`` and the span of the others (0 if inside)."""
    m, n = an.shape
    if n == 1:
        return np.ones(1)
    g = an.T @ an
    w, v = np.linalg.eigh(g)
    tol = max(m, n) * np.finfo(float).eps * max(w[-1], 1e-300)
    pos = w > tol
    # (G^-1)_ii over the range; a column that touches the null space of G has infinite (G^-1)_ii
    null_part = (v[:, ~pos] ** 2).sum(axis=1)
    ginv_ii = (v[:, pos] ** 2 / w[pos]).sum(axis=1)
    s = 1.0 / np.sqrt(ginv_ii)
    s[null_part > 1e-8] = 0.0
    return np.clip(s, 0.0, 1.0)


def _moving(bank: Bank, i: int, candidates) -> tuple[np.ndarray, np.ndarray]:
    idx = np.arange(bank.n_vertices) if candidates is None else np.asarray(candidates)
    return idx, bank.deltas[i, idx].astype(np.float64)


def _separating_vertex(bank: Bank, i: int, j: int, dims: int, candidates) -> int:
    """The vertex where shapes i and j (each at unit size) differ most."""
    idx, di = _moving(bank, i, candidates)
    _, dj = _moving(bank, j, candidates)
    ni, nj = np.abs(di).max(), np.abs(dj).max()
    diff = di[:, :dims] / (ni or 1) - dj[:, :dims] / (nj or 1)
    # compare their shapes, not their size: flip j when it points the other way on average
    if (di[:, :dims] * dj[:, :dims]).sum() < 0:
        diff = di[:, :dims] / (ni or 1) + dj[:, :dims] / (nj or 1)
    return int(idx[np.argmax(np.linalg.norm(diff, axis=1))])


def _same_shape(bank: Bank, i: int, j: int, dims: int) -> bool:
    """Whether shapes i and j are proportional at every vertex (no placement separates them)."""
    di = bank.deltas[i, :, :dims].astype(np.float64).ravel()
    dj = bank.deltas[j, :, :dims].astype(np.float64).ravel()
    ni, nj = np.linalg.norm(di), np.linalg.norm(dj)
    if ni == 0 or nj == 0:
        return False
    return abs(float(di @ dj)) / (ni * nj) > 1 - 1e-9


def _best_vertex(bank: Bank, i: int, dims: int, candidates) -> int:
    idx, di = _moving(bank, i, candidates)
    return int(idx[np.argmax(np.linalg.norm(di[:, :dims], axis=1))])


def _suggest(bank, binding, dims, zero_columns, unid, weak, faint, pairs, opposites, dead,
             candidates) -> list[str]:
    out = []
    for name in zero_columns:
        i = bank.index(name)
        if not np.any(bank.deltas[i]):
            out.append(f"{name} moves no vertex at all: leave it out of the character")
            continue
        v = _best_vertex(bank, i, dims, candidates)
        out.append(f"{name} is invisible to the markers: add a marker near {describe_vertex(bank.neutral, v)}, "
                   f"where it moves most, or leave it out (the solve holds it at rest)")
    for name in unid:
        if name in zero_columns:
            continue
        out.append(f"{name} is reproduced exactly by other expressions at the markers: add a marker where it "
                   f"differs from them, leave it out, or bound it (hi = rest)")
    for name, s in weak:
        i = bank.index(name)
        v = _best_vertex(bank, i, dims, candidates)
        out.append(f"{name} is poorly determined (separation {s:.3f}): add a marker near "
                   f"{describe_vertex(bank.neutral, v)}, or narrow its bounds")
    for name, r in faint:
        v = _best_vertex(bank, bank.index(name), dims, candidates)
        out.append(f"{name} barely moves the markers ({r:.2g} of a typical expression): add a marker near "
                   f"{describe_vertex(bank.neutral, v)}, or leave it out (noise will drive it)")
    for p in opposites:
        out.append(f"{p.a} and {p.b} move the markers in opposite directions (cos {p.cosine:.3f}): the bounds "
                   f"keep them apart, but not both at once; add a marker near "
                   f"{describe_vertex(bank.neutral, p.vertex)}, or bound one while the other is active")
    for p in pairs:
        if _same_shape(bank, bank.index(p.a), bank.index(p.b), dims):
            out.append(f"{p.a} and {p.b} are the same shape (proportional deltas at every vertex): no marker "
                       f"can tell them apart; leave one of them out of the character")
            continue
        out.append(f"{p.a} and {p.b} look alike at the markers (cos {p.cosine:.3f}): add a marker near "
                   f"{describe_vertex(bank.neutral, p.vertex)}, where they differ most; or merge them into "
                   f"one expression; or bound one of them (hi = 0) so the other takes the motion")
    for name in dead:
        out.append(f"marker {name} does not move in any expression: check its binding, or drop it "
                   f"(it adds rows but no information)")
    return out
