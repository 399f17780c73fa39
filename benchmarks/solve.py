"""Benchmark of the per-frame bounded least-squares solve against peers run in the same process.

Peers: scipy ``lsq_linear(method="bvls")`` on W A, and DAQP as a QP on H = (WA)^T WA, f = -(WA)^T W e
(its f and, with gaps, its H are computed per frame with single-threaded numpy, as a caller must).
Problems are bank-like: each expression moves a region of the face (sparse deltas at the markers), the
weights follow smooth animation curves with about half of them at 0 at any time, markers carry noise.

The real case (AnimFace Cheeks on ICT through examples/animface-ict.toml) also runs with the solve terms:
the L1 prior (beta = 0.03 cm^2) and the six nuisance rigid columns, and with jawForward allowed down to
-0.5 (an L1 kink variable). Their peers solve the same problem: scipy's BVLS on [WA WR] with the L1 term
absorbed into the right-hand side per orthant of the weights allowed below 0 (exact: B has full column
rank), DAQP on the QP (rows with a kink: '-', the split QP is only semi-definite).

    python benchmarks/solve.py                    # full run
    python benchmarks/solve.py --quick            # a short run
    python benchmarks/solve.py --baseline HEAD    # also time the solver of a git revision, same run
"""

from __future__ import annotations

import argparse
import itertools
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import warnings  # noqa: E402

from facebank.solve import Solver, rigid_columns  # noqa: E402


def bank_problem(K: int, N: int, T: int, seed: int = 0):
    """A (3K, N) design, row weights (3K,), displacements E (T, 3K) and the true weights (T, N)."""
    rng = np.random.default_rng(seed)
    markers = rng.normal(size=(K, 3)) * [1.0, 1.2, 0.4]  # points on a face-sized blob
    centers = markers[rng.integers(0, K, N)]
    radius = rng.uniform(0.6, 1.4, N)
    dist = np.linalg.norm(markers[None] - centers[:, None], axis=2)  # (N, K)
    fall = np.clip(1 - (dist / radius[:, None]) ** 2, 0, None)  # zero outside the region
    direction = rng.normal(size=(N, 1, 3))
    deltas = fall[:, :, None] * (direction + 0.3 * rng.normal(size=(N, K, 3)))  # (N, K, 3), model units
    A = np.ascontiguousarray(deltas.reshape(N, 3 * K).T)
    rw = np.repeat(rng.uniform(0.5, 2.0, K), 3)
    t = np.arange(T)[:, None] / 120.0  # 120 fps
    freq = rng.uniform(0.2, 1.5, N)
    phase = rng.uniform(0, 2 * np.pi, N)
    W = np.clip(0.9 * np.sin(2 * np.pi * freq * t + phase) + 0.05 * np.sin(13 * t + phase), 0, 1)
    E = W @ A.T + 0.003 * rng.normal(size=(T, 3 * K))
    return A, rw, E, W


def occlude(E: np.ndarray, K: int, n_gone: int, span: int, seed: int = 1) -> np.ndarray:
    """Drop ``n_gone`` markers at a time, the set changing every ``span`` frames."""
    rng = np.random.default_rng(seed)
    E = E.copy()
    for t0 in range(0, len(E), span):
        for k in rng.choice(K, n_gone, replace=False):
            E[t0:t0 + span, 3 * k:3 * k + 3] = np.nan
    return E


def timed(fn, frames, clock=time.perf_counter) -> np.ndarray:
    out = np.empty(len(frames))
    for i, f in enumerate(frames):
        t0 = clock()
        fn(f)
        out[i] = clock() - t0
    return out * 1e6


def cpu_timed(fn, frames) -> np.ndarray:
    """Per-frame thread CPU time: what a frame costs when the shared machine is busy (wall time then
    also counts the time other processes hold the core)."""
    return timed(fn, frames, time.thread_time)


def scipy_peer(A, rw, lo, hi, beta=0.0, R=None):
    """scipy's BVLS; with the solve terms on B = [WA WR] (nu unbounded), the L1 term c = beta*sign(w)
    absorbed per orthant of the weights allowed below 0: ||Bx - b||^2 + c.x = ||Bx - (b - u)||^2 + const
    with B^T u = c/2. Returns the full x (weights, then nu)."""
    from scipy.optimize import lsq_linear

    beta = np.broadcast_to(beta, A.shape[1]).astype(float)
    B = rw[:, None] * (A if R is None else np.hstack([A, R]))
    nr = 0 if R is None else R.shape[1]
    kink = np.nonzero((beta > 0) & (lo < 0) & (hi > 0))[0]
    l_all = np.concatenate([lo, np.full(nr, -np.inf)])
    h_all = np.concatenate([hi, np.full(nr, np.inf)])
    base = np.concatenate([np.where(lo >= 0, beta, np.where(hi <= 0, -beta, 0.0)), np.zeros(nr)])
    plain = not beta.any()

    def solve(e):
        ok = ~np.isnan(e)
        Bk, b = B[ok], (rw * e)[ok]
        if plain:
            return lsq_linear(Bk, b, bounds=(l_all, h_all), method="bvls", tol=1e-12).x
        G = np.linalg.inv(Bk.T @ Bk)
        best = None
        for signs in itertools.product([1.0, -1.0], repeat=len(kink)):
            c, ll, hh = base.copy(), l_all.copy(), h_all.copy()
            for j, sgn in zip(kink, signs):
                c[j] = sgn * beta[j]
                (ll if sgn > 0 else hh)[j] = 0.0
            x = lsq_linear(Bk, b - Bk @ (G @ c) / 2, bounds=(ll, hh), method="bvls", tol=1e-12).x
            r = Bk @ x - b
            f = r @ r + beta @ np.abs(x[:len(lo)])
            if best is None or f < best[0]:
                best = (f, x)
        return best[1]

    return solve


def daqp_peer(A, rw, lo, hi, beta=0.0, R=None):
    import daqp

    beta = np.broadcast_to(beta, A.shape[1]).astype(float)
    if np.any((beta > 0) & (lo < 0) & (hi > 0)):
        return None
    nr = 0 if R is None else R.shape[1]
    A = A if R is None else np.hstack([A, R])
    WA = rw[:, None] * A
    H = WA.T @ WA
    C = np.zeros((0, A.shape[1]))
    sense = np.zeros(A.shape[1], dtype=np.int32)
    w2 = rw * rw
    c = np.concatenate([np.where(lo >= 0, beta, -beta), np.zeros(nr)]) / 2
    lo = np.concatenate([lo, np.full(nr, -1e30)])
    hi = np.concatenate([hi, np.full(nr, 1e30)])

    def solve(e):
        ok = ~np.isnan(e)
        if ok.all():
            Hk, f = H, c - (A.T @ (w2 * e))
        else:
            Ak = WA[ok]
            Hk, f = Ak.T @ Ak, c - (Ak.T @ (rw * e)[ok])
        x, fval, flag, info = daqp.solve(Hk, f, C, hi.copy(), lo.copy(), sense)
        return x

    return solve


def baseline_solver(rev: str):
    """The Solver class of git revision ``rev`` (its solve.py, _bvls.py, errors.py as a package)."""
    import importlib

    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="facebank_baseline_"))
    pkg = tmp / "facebank_baseline"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("solve.py", "_bvls.py", "errors.py"):
        src = subprocess.run(["git", "show", f"{rev}:facebank/{name}"], cwd=root, check=True,
                             capture_output=True, text=True).stdout
        (pkg / name).write_text(src)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("facebank_baseline.solve").Solver


def stats(us: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(us)), float(np.percentile(us, 99)), 1e6 / float(np.mean(us))


def _time_solver(s, Ec, T_batch):
    """(median us, p99 us, frames/s, median cpu us, batch frames/s) of one solver on one case."""
    s.solve_take(Ec[:50])  # compile / warm caches
    s.reset()
    us = timed(s.solve, Ec)
    med, p99, fps = stats(us)
    s.reset()
    cpu = float(np.median(cpu_timed(s.solve, Ec)))
    # batch: a long take, chunks in parallel
    reps = -(-T_batch // len(Ec))
    Eb = np.ascontiguousarray(np.concatenate([Ec] * reps)[:T_batch])
    s.reset()
    s.solve_take(Eb[:1000])
    s.reset()
    t0 = time.perf_counter()
    tk = s.solve_take(Eb)
    bfps = len(Eb) / (time.perf_counter() - t0)
    assert (tk.status == 0).all(), tk.message
    return med, p99, fps, cpu, bfps


def run_case(label, A, rw, Ec, T_scipy, T_batch, lo=None, hi=None, *, l1=0.0, points=None, before=None):
    """Time facebank and its peers on one case and print its row; ``points`` adds the rigid columns,
    ``before`` (a baseline Solver class) times that solver too, in the same run."""
    rigid = points is not None
    s = Solver(A, row_weights=rw, lo=lo, hi=hi, l1=l1, rigid=rigid, points=points)
    assert s.path == "normal", (label, s.path, s.condition)
    med, p99, fps, cpu, bfps = _time_solver(s, Ec, T_batch)
    lo, hi = s.lo.copy(), s.hi.copy()
    beta = s.l1.copy()
    R = rigid_columns(points, A.shape[0] // len(points)) if rigid else None
    dq = daqp_peer(A, rw, lo, hi, beta, R)
    if dq is not None:
        timed(dq, Ec[:50])
        dq_med = stats(timed(dq, Ec))[0]
        dq_cpu = float(np.median(cpu_timed(dq, Ec)))
    else:
        dq_med = dq_cpu = float("nan")
    sp = scipy_peer(A, rw, lo, hi, beta, R)
    sel = Ec[:: max(1, len(Ec) // T_scipy)][:T_scipy]
    sp_us = np.empty(len(sel))
    worst = 0.0
    s.reset()
    N = A.shape[1]

    def full_objective(e, w, nu):
        ok = ~np.isnan(e)
        r = (rw * (A @ w + (R @ nu if rigid else 0.0) - e))[ok]
        return r @ r + beta @ np.abs(w)

    # frame 0 of a real take is the neutral, an exact fit: the floor keeps its 1e-18 off the ratio
    floor = 1e-12 * float(np.mean([np.nansum((rw * e) ** 2) for e in sel]))
    for i, e in enumerate(sel):
        t0 = time.perf_counter()
        x = sp(e)
        sp_us[i] = (time.perf_counter() - t0) * 1e6
        res = s.solve(e)
        ref = full_objective(e, x[:N], x[N:])
        den = max(ref, floor, 1e-30)
        got = full_objective(e, res.weights, res.rigid)
        # facebank above the optimum scipy found, or its reported objective off its own weights' (with the
        # L1 term scipy's answer carries cond(B) round-off from the absorbed rhs: being lower is no error)
        worst = max(worst, (got - ref) / den, abs(res.objective - got) / den)
    sp_med = float(np.median(sp_us))
    row = (f"{label:<26}{med:>10.2f}{p99:>9.2f}{fps:>11,.0f}{cpu:>8.2f}{dq_med:>9.2f}{dq_cpu:>9.2f}"
           f"{sp_med:>10.0f}{dq_med / med:>8.1f}{sp_med / med:>9.0f}{bfps:>11,.0f}{worst:>13.1e}")
    if before is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            b = before(A, row_weights=rw, lo=lo, hi=hi)
        bmed, _, _, bcpu, bbfps = _time_solver(b, Ec, T_batch)
        row += (f"{bmed:>10.2f}{bcpu:>8.2f}{bbfps:>11,.0f}{med / bmed:>7.2f}{cpu / bcpu:>7.2f}"
                f"{bfps / bbfps:>7.2f}")
    print(row, flush=True)
    return (label, med, p99, fps, bfps)


def real_case():
    """The AnimFace Cheeks take on the ICT-FaceKit bank (K=41, N=57), when ../shared/data is present."""
    import warnings

    import facebank

    data = Path(__file__).resolve().parents[2] / "shared" / "data"
    if not (data / "ict-facekit").exists():
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank = facebank.load_bank(data / "ict-facekit", neutral="generic_neutral_mesh")
        mmap = facebank.read_map(Path(__file__).resolve().parents[1] / "examples" / "animface-ict.toml")
        res = facebank.retarget(bank, mmap, facebank.read_take(data / "animface" / "CheeksMoCap.c3d"))
    E = np.ascontiguousarray(res.displacements.reshape(len(res.displacements), -1))
    A = res.binding.design(bank)
    # PupilDilate_L/R: (almost) unseen, norms 3e-8 and 3e-5 of the largest; kept, they make cond(H) 4e15
    keep = np.linalg.norm(A, axis=0) > 1e-3 * np.linalg.norm(A, axis=0).max()
    names = [n for n, k in zip(bank.names, keep) if k]
    return A[:, keep], res.binding.row_weights(), E, res.binding.points(bank.neutral), names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and sizes")
    ap.add_argument("--baseline", metavar="REV", help="also time the solver of this git revision (e.g. HEAD)")
    ap.add_argument("--only-real", action="store_true", help="only the real-data rows")
    args = ap.parse_args(argv)
    before = baseline_solver(args.baseline) if args.baseline else None
    from threadpoolctl import threadpool_limits

    T = 2000 if args.quick else 5000
    T_scipy = 20 if args.quick else 100
    T_batch = 100_000 if args.quick else 200_000
    sizes = [(30, 52), (100, 52), (150, 52), (30, 60), (100, 60), (150, 60)]
    import numba

    print(f"facebank solve benchmark: {T} frames per case, scipy on {T_scipy}, batch on {T_batch} frames, "
          f"numba threads {numba.get_num_threads()}")
    head = (f"{'case':<26}{'median us':>10}{'p99 us':>9}{'frames/s':>11}{'cpu us':>8}{'DAQP us':>9}"
            f"{'DAQP cpu':>9}{'scipy us':>10}{'x DAQP':>8}{'x scipy':>9}{'batch f/s':>11}{'max rel obj':>13}")
    if before is not None:
        head += f"{'before us':>10}{'bef cpu':>8}{'bef batch':>11}{'med/b':>7}{'cpu/b':>7}{'bat/b':>7}"
    print(head)
    print("-" * len(head))
    rows = []
    with threadpool_limits(1):
        for K, N in ([] if args.only_real else sizes):
            A, rw, E, Wtrue = bank_problem(K, N, T)
            cases = [(f"K={K} N={N}", E)]
            if (K, N) == (100, 52):
                cases.append((f"K={K} N={N} occl 5/30f", occlude(E, K, 5, 30)))
                cases.append((f"K={K} N={N} occl 5/1f", occlude(E, K, 5, 1)))
            for label, Ec in cases:
                rows.append(run_case(label, A, rw, Ec, T_scipy, T_batch, before=before))
        real = real_case()
        if real is not None:
            A, rw, E, pts, names = real
            rows.append(run_case("AnimFace->ICT K=41 N=55", A, rw, E, T_scipy, T_batch, before=before))
            rows.append(run_case("  + L1 0.03", A, rw, E, T_scipy, T_batch, l1=0.03))
            rows.append(run_case("  + rigid", A, rw, E, T_scipy, T_batch, points=pts))
            rows.append(run_case("  + L1 0.03 + rigid", A, rw, E, T_scipy, T_batch, l1=0.03, points=pts))
            lo = np.zeros(A.shape[1])
            lo[names.index("jawForward")] = -0.5
            rows.append(run_case("  + L1 + rigid, jawFwd>=-.5", A, rw, E, T_scipy, T_batch, lo=lo, l1=0.03,
                                 points=pts))
    print("\nmedian/p99/frames/s: wall clock per Solver.solve call (Python call included); 'cpu us': median "
          "thread CPU time per call, the cost without other processes' share of the core.")
    print("'x DAQP' / 'x scipy': peer median / facebank median, wall clock (higher is better for facebank).")
    print("'max rel obj': worst relative excess of facebank's objective over scipy's, and of facebank's "
          "reported objective over that of its weights, on the scipy frames.")
    if before is not None:
        print(f"'before': the solver of {args.baseline} on the same case in the same run; 'med/b', 'cpu/b': "
              "after / before (lower is better), 'bat/b': batch frames/s after / before (higher is better).")
    targets = {"K=100 N=52": ("median", 4.0), "K=100 N=52 occl 5/30f": ("median", 15.0),
               "  + L1 0.03 + rigid": ("median", 10.0)}
    for label, med, p99, fps, bfps in rows:
        if label in targets:
            print(f"target {label}: median {med:.2f} us <= {targets[label][1]} us: "
                  f"{'met' if med <= targets[label][1] else 'NOT met'}")
        if label == "K=100 N=52":
            print(f"target batch {label}: {bfps:,.0f} frames/s >= 400,000: {'met' if bfps >= 4e5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
