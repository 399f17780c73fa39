"""Expression transfer of ICT-FaceKit's 57 expressions onto new heads: speed, accuracy, semantics.

    python benchmarks/transfer.py [--seed 0] [--quick]

Targets, all made from ICT-FaceKit's own identity modes (a new person = generic_neutral +
sum c_i (identity_i - generic_neutral), c_i drawn in +-3):
  * the new identity, same topology (26,719 vertices): correspondence vertex to vertex;
  * the same identity remeshed to a different 26k-vertex topology (1-to-4 subdivision, then quadric
    decimation by fast-simplification): 68 landmark pairs + non-rigid registration;
  * the same identity decimated to 70 % of its faces (18.7k vertices).
The peer is ICT-FaceKit's own linear model (neutral_new + the template's deltas), run in the same process:
distances to it per shape (face region, mm), its own flipped triangles, and the weights a take gives.
Speed: the whole transfer (correspondence included), the one factorisation, and the per-expression
solve, against factorising once per expression (what a transfer without the shared factor would pay).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
FACE = np.arange(9409)  # ICT-FaceKit's face region


def identity(bank, seed):
    from facebank.formats.obj import read_obj

    g = bank.neutral.astype(np.float64)
    c = np.random.default_rng(seed).uniform(-3, 3, 8)
    return g + sum(ci * (read_obj(SHARED / "ict-identities" / f"identity00{i}.obj").vertices - g)
                   for i, ci in enumerate(c)), c


def subdivide(x, tris):
    """Midpoint 1-to-4 subdivision: (V + E, 3) positions, (4F, 3) triangles."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel()
    mid = len(x) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
    pos = np.r_[x, 0.5 * (x[uniq[:, 0]] + x[uniq[:, 1]])]
    a, b, c = tris.T
    m01, m12, m20 = mid.T
    new = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1), np.stack([m20, m12, c], 1),
                          np.stack([m01, m12, m20], 1)])
    return pos, new


def sample_back(y_true, pts, faces, deltas):
    """Deltas of a remeshed bank at the template vertices' true places on its surface: (N, R, 3)."""
    from facebank.transfer._geometry import closest_points

    tri, bary, dist = closest_points(y_true, pts, faces)
    return np.einsum("qj,nqjd->nqd", bary, deltas[:, faces[tri]]), dist


def per_shape(new_deltas, ref_deltas):
    d = np.linalg.norm(new_deltas.astype(np.float64) - ref_deltas, axis=2) * 10.0  # cm -> mm
    return d.mean(axis=1), np.percentile(d, 99, axis=1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="skip the remeshed targets")
    args = ap.parse_args()
    if not (SHARED / "ict-facekit").is_dir():
        print(f"ICT-FaceKit not found at {SHARED / 'ict-facekit'}", file=sys.stderr)
        return 2
    import facebank
    from facebank.transfer import ict_landmarks, transfer, transfer_map, triangle_quality

    warnings.simplefilter("ignore")
    t = time.perf_counter()
    bank = facebank.load_bank(SHARED / "ict-facekit", neutral="generic_neutral_mesh")
    print(f"ICT-FaceKit: {bank.n_vertices} vertices, {bank.n_expressions} expressions "
          f"(loaded in {time.perf_counter() - t:.2f} s)")
    y, c = identity(bank, args.seed)
    print(f"new identity (seed {args.seed}): c = {np.round(c, 2).tolist()}")
    mesh = (y, bank.face_sizes, bank.face_vertices)

    # ---- same topology ------------------------------------------------------------------------
    transfer(bank, mesh)  # warm-up (imports, first-touch)
    t = time.perf_counter()
    res = transfer(bank, mesh)
    wall = time.perf_counter() - t
    tm = res.timing
    print(f"\n[same topology, {res.bank.n_vertices} vertices] wall {wall:.2f} s: correspondence "
          f"{res.correspondence_seconds:.3f} s, rigid parts + contact pairs {res.analysis_seconds:.2f} s, "
          f"setup {tm.setup:.2f} s, factorisation {tm.factorisation:.3f} s, contact patch {tm.contacts:.2f} s, "
          f"expressions {sum(tm.per_expression):.2f} s ({np.mean(tm.per_expression) * 1e3:.1f} ms mean, "
          f"{np.max(tm.per_expression) * 1e3:.1f} ms max)")
    print(f"  {len(res.rigid)} rigid parts, {len(res.contacts.target)} contact pairs")
    rp = res.repair
    print(f"  triangle repair: {int(rp.flagged.sum())} triangle-expressions flipped or collapsed by the solve where "
          f"the template's are not, in {int((rp.flagged > 0).sum())} expressions; {int(rp.remaining.sum())} left "
          f"after it ({int(rp.rounds.max())} rounds at most); {tm.repair:.2f} s")
    from scipy.sparse.linalg import splu

    # peer: one factorisation per expression instead of one for all (the same matrix, timed once)
    from facebank.transfer._geometry import gradient_operator, triangle_areas
    import scipy.sparse as sp

    g = gradient_operator(y, bank.triangles)
    k = (g.T @ sp.diags(np.repeat(triangle_areas(y, bank.triangles), 3)) @ g + sp.identity(len(y)) * 1e-3).tocsc()
    t = time.perf_counter()
    splu(k, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    one = time.perf_counter() - t
    print(f"  peer: a factorisation per expression would add {one * (bank.n_expressions - 1):.2f} s "
          f"({bank.n_expressions} x {one * 1e3:.0f} ms)")
    mean, p99 = per_shape(res.bank.deltas[:, FACE], bank.deltas[:, FACE])
    print("  distance to ICT's linear model (neutral_new + template delta), face region, mm:")
    print(f"    per-shape mean: median {np.median(mean):.3f}, max {mean.max():.3f} "
          f"({bank.names[int(np.argmax(mean))]}); per-shape p99: median {np.median(p99):.3f}, max {p99.max():.3f} "
          f"({bank.names[int(np.argmax(p99))]})")
    for i in np.argsort(p99)[::-1][:6]:
        print(f"    {bank.names[i]:18s} mean {mean[i]:.3f}  p99 {p99[i]:.3f}")
    lin = facebank.Bank(names=bank.names, neutral=y, deltas=bank.deltas, face_sizes=bank.face_sizes,
                        face_vertices=bank.face_vertices)
    raw = transfer(bank, mesh, repair=False)
    for label, b in (("transfer", res.bank), ("without repair", raw.bank), ("linear model", lin)):
        q_all = triangle_quality(b, region=FACE)
        q_new = triangle_quality(b, region=FACE, reference=bank)
        print(f"  {label:13s}: flipped {int(q_all['flipped'].sum())} / collapsed {int(q_all['collapsed'].sum())} "
              f"triangle-expressions in the face region; not flipped / collapsed in the template's own "
              f"expression: {int(q_new['flipped'].sum())} / {int(q_new['collapsed'].sum())} "
              f"(of {q_all['triangles']} x {bank.n_expressions})")
        q_head = triangle_quality(b, reference=bank)
        q_tiny = triangle_quality(b, reference=bank, collapse=1e-3)
        print(f"  {'':13s}  whole head, new: flipped {int(q_head['flipped'].sum())}, collapsed "
              f"{int(q_head['collapsed'].sum())} (area < 1/20 of neutral), {int(q_tiny['collapsed'].sum())} (< 1e-3)")
    q0 = triangle_quality(bank, region=FACE)
    print(f"  (the template itself: flipped {int(q0['flipped'].sum())}, collapsed {int(q0['collapsed'].sum())})")

    # ---- semantics: takes onto the template and onto the new bank --------------------------------
    anim = SHARED / "animface"
    if anim.is_dir():
        ch = facebank.load_character(REPO / "examples" / "animface-ict-character.toml")
        keep = [n for n in bank.names if n not in ch.leave_out]
        mmap = facebank.read_map(REPO / "examples" / "animface-ict.toml")
        new_map = transfer_map(mmap, bank, res)
        for take_name in ("CheeksMoCap.c3d", "EyebrowsMoCap.c3d"):
            take = facebank.read_take(anim / take_name)
            w0 = facebank.retarget(bank.subset(keep), mmap, take, lowpass_hz=6).weights
            w1 = facebank.retarget(res.bank.subset(keep), new_map, take, lowpass_hz=6).weights
            print(f"  semantics, AnimFace {take_name} ({len(take.times)} frames, {len(keep)} shapes): weights RMS "
                  f"new bank vs template {np.sqrt(np.mean((w1 - w0) ** 2)):.4f}, max per shape "
                  f"{np.sqrt(np.mean((w1 - w0) ** 2, axis=0)).max():.4f} (ICT's linear model: 0 by construction)")
    if args.quick:
        return 0

    # ---- other topologies ---------------------------------------------------------------------
    import fast_simplification as fs
    from scipy.spatial import cKDTree

    lm = ict_landmarks(SHARED / "ict-facekit")
    sub_x, sub_t = subdivide(y, bank.triangles)
    for label, (px, pt, red) in (("remeshed 26k", (sub_x, sub_t, 0.75)), ("decimated 70 %", (y, bank.triangles, 0.3))):
        pts, faces = fs.simplify(np.array(px), np.array(pt, np.int32), target_reduction=red)
        _, tl = cKDTree(pts).query(y[lm])
        t = time.perf_counter()
        rr = transfer(bank, (pts, np.full(len(faces), 3), faces.ravel()), pairs=np.stack([lm, tl], 1))
        wall = time.perf_counter() - t
        tm = rr.timing
        reg = rr.correspondence.registration
        print(f"\n[{label}: {len(pts)} vertices, {len(faces)} triangles] wall {wall:.2f} s: correspondence "
              f"{rr.correspondence_seconds:.2f} s ({reg.factorisations} registration factorisations), analysis "
              f"{rr.analysis_seconds:.2f} s, factorisation {tm.factorisation:.3f} s, contact patch {tm.contacts:.2f} s, "
              f"expressions {sum(tm.per_expression):.2f} s ({np.mean(tm.per_expression) * 1e3:.1f} ms mean)")
        sampled, dist = sample_back(y[FACE], pts, faces, rr.bank.deltas.astype(np.float64))
        d = np.linalg.norm(sampled - res.bank.deltas[:, FACE], axis=2) * 10
        print(f"  topology independence (face region, sampled back at the template vertices, the remesh "
              f"{dist.mean() * 10:.3f} mm off the surface on average): mean {d.mean():.3f} mm vs the same-topology "
              f"transfer; worst shape mean {d.mean(axis=1).max():.3f} mm ({bank.names[int(np.argmax(d.mean(axis=1)))]}), "
              f"p99 {np.percentile(d, 99):.3f} mm")
        mean, p99 = per_shape(sampled, bank.deltas[:, FACE])
        print(f"  vs ICT's linear model: per-shape mean median {np.median(mean):.3f} max {mean.max():.3f} mm, "
              f"p99 median {np.median(p99):.3f} max {p99.max():.3f} mm")
        q = triangle_quality(rr.bank)
        print(f"  flipped {int(q['flipped'].sum())}, collapsed {int(q['collapsed'].sum())} triangle-expressions "
              f"(whole head, of {q['triangles']} x {bank.n_expressions}; another topology: no repair by default)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
