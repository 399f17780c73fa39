"""Benchmark of the per-frame bounded least-squares solve against peers run in the same process.

Peers: scipy ``lsq_linear(method="bvls")`` on W A, and DAQP as a QP on H = (WA)^T WA, f = -(WA)^T W e
(its f and, with gaps, its H are computed per frame with single-threaded numpy, as a caller must).
Problems are bank-like: each expression moves a region of the face (sparse deltas at the markers), the
weights follow smooth animation curves with about half of them at 0 at any time, markers carry noise.

    python benchmarks/solve.py           # full run
    python benchmarks/solve.py --quick   # a short run
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facebank.solve import Solver  # noqa: E402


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


def scipy_peer(A, rw, lo, hi):
    from scipy.optimize import lsq_linear

    WA = rw[:, None] * A

    def solve(e):
        ok = ~np.isnan(e)
        return lsq_linear(WA[ok], (rw * e)[ok], bounds=(lo, hi), method="bvls", tol=1e-12).x

    return solve


def daqp_peer(A, rw, lo, hi):
    import daqp

    WA = rw[:, None] * A
    H = WA.T @ WA
    C = np.zeros((0, A.shape[1]))
    sense = np.zeros(A.shape[1], dtype=np.int32)
    w2 = rw * rw

    def solve(e):
        ok = ~np.isnan(e)
        if ok.all():
            Hk, f = H, -(A.T @ (w2 * e))
        else:
            Ak = WA[ok]
            Hk, f = Ak.T @ Ak, -(Ak.T @ (rw * e)[ok])
        x, fval, flag, info = daqp.solve(Hk, f, C, hi.copy(), lo.copy(), sense)
        return x

    return solve


def stats(us: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(us)), float(np.percentile(us, 99)), 1e6 / float(np.mean(us))


def run_case(label, A, rw, Ec, T_scipy, T_batch, lo=None, hi=None):
    """Time facebank and its peers on one case and print its row."""
    s = Solver(A, row_weights=rw, lo=lo, hi=hi)
    assert s.path == "normal", (label, s.path, s.condition)
    s.solve_take(Ec[:50])  # compile / warm caches
    s.reset()
    us = timed(s.solve, Ec)
    med, p99, fps = stats(us)
    s.reset()
    cpu = float(np.median(cpu_timed(s.solve, Ec)))
    lo, hi = s.lo.copy(), s.hi.copy()
    dq = daqp_peer(A, rw, lo, hi)
    timed(dq, Ec[:50])
    dq_med = stats(timed(dq, Ec))[0]
    dq_cpu = float(np.median(cpu_timed(dq, Ec)))
    sp = scipy_peer(A, rw, lo, hi)
    sel = Ec[:: max(1, len(Ec) // T_scipy)][:T_scipy]
    sp_us = np.empty(len(sel))
    worst = 0.0
    s.reset()
    for i, e in enumerate(sel):
        t0 = time.perf_counter()
        x = sp(e)
        sp_us[i] = (time.perf_counter() - t0) * 1e6
        ok = ~np.isnan(e)
        r_ref = (rw * (A @ x - e))[ok]
        res = s.solve(e)
        r = (rw * (A @ res.weights - e))[ok]
        ref = r_ref @ r_ref
        den = max(ref, 1e-30)  # frame 0 of a real take is the neutral: an exact fit
        worst = max(worst, (r @ r - ref) / den, abs(res.objective - ref) / den)
    sp_med = float(np.median(sp_us))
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
    row = (f"{label:<22}{med:>10.2f}{p99:>9.2f}{fps:>11,.0f}{cpu:>8.2f}{dq_med:>9.2f}{dq_cpu:>9.2f}"
           f"{sp_med:>10.0f}{dq_med / med:>8.1f}{sp_med / med:>9.0f}{bfps:>11,.0f}{worst:>13.1e}")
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
    keep = np.linalg.norm(A, axis=0) > 1e-9 * np.linalg.norm(A, axis=0).max()  # PupilDilate: unseen
    return A[:, keep], res.binding.row_weights(), E


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and sizes")
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    T = 2000 if args.quick else 5000
    T_scipy = 20 if args.quick else 100
    T_batch = 100_000 if args.quick else 200_000
    sizes = [(30, 52), (100, 52), (150, 52), (30, 60), (100, 60), (150, 60)]
    import numba

    print(f"facebank solve benchmark: {T} frames per case, scipy on {T_scipy}, batch on {T_batch} frames, "
          f"numba threads {numba.get_num_threads()}")
    head = (f"{'case':<22}{'median us':>10}{'p99 us':>9}{'frames/s':>11}{'cpu us':>8}{'DAQP us':>9}"
            f"{'DAQP cpu':>9}{'scipy us':>10}{'x DAQP':>8}{'x scipy':>9}{'batch f/s':>11}{'max rel obj':>13}")
    print(head)
    print("-" * len(head))
    rows = []
    with threadpool_limits(1):
        for K, N in sizes:
            A, rw, E, Wtrue = bank_problem(K, N, T)
            cases = [(f"K={K} N={N}", E)]
            if (K, N) == (100, 52):
                cases.append((f"K={K} N={N} occl 5/30f", occlude(E, K, 5, 30)))
                cases.append((f"K={K} N={N} occl 5/1f", occlude(E, K, 5, 1)))
            for label, Ec in cases:
                rows.append(run_case(label, A, rw, Ec, T_scipy, T_batch))
        real = real_case()
        if real is not None:
            A, rw, E = real
            rows.append(run_case("AnimFace->ICT K=41 N=55", A, rw, E, T_scipy, T_batch))
    print("\nmedian/p99/frames/s: wall clock per Solver.solve call (Python call included); 'cpu us': median "
          "thread CPU time per call, the cost without other processes' share of the core.")
    print("'x DAQP' / 'x scipy': peer median / facebank median, wall clock (higher is better for facebank).")
    print("'max rel obj': worst relative excess of facebank's objective over scipy's (and of its reported "
          "objective) on the scipy frames.")
    targets = {"K=100 N=52": ("median", 4.0), "K=100 N=52 occl 5/30f": ("median", 15.0)}
    for label, med, p99, fps, bfps in rows:
        if label in targets:
            print(f"target {label}: median {med:.2f} us <= {targets[label][1]} us: "
                  f"{'met' if med <= targets[label][1] else 'NOT met'}")
        if label == "K=100 N=52":
            print(f"target batch {label}: {bfps:,.0f} frames/s >= 400,000: {'met' if bfps >= 4e5 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
