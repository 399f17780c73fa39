"""Benchmark of the per-frame bounded least-squares solve against peers run in the same process.

Peers: scipy ``lsq_linear(method="bvls")`` on W A; DAQP as a QP on H = (WA)^T WA, f = -(WA)^T W e, warm
(one ``daqp.Model``: ``update`` + ``solve`` per frame) and cold (``daqp.solve`` per frame); proxsuite's
dense ProxQP warm-started (``init`` once, ``update`` + ``solve``). The QP peers' f and, with gaps, their H
are computed per frame with single-threaded numpy, as a caller must. facebank is timed per call (Python
included) and kernel-only (its compiled frame kernel in a compiled loop over the frames).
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
    python benchmarks/solve.py --profile          # where one frame's time goes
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


def _qp_data(A, rw, lo, hi, beta, R):
    """H, the linear term's L1 part c, full bounds and the weighted design of the QP peers (None: an L1
    kink variable, which makes the split QP only semi-definite)."""
    beta = np.broadcast_to(beta, A.shape[1]).astype(float)
    if np.any((beta > 0) & (lo < 0) & (hi > 0)):
        return None
    nr = 0 if R is None else R.shape[1]
    A = A if R is None else np.hstack([A, R])
    WA = rw[:, None] * A
    H = WA.T @ WA
    c = np.concatenate([np.where(lo >= 0, beta, -beta), np.zeros(nr)]) / 2
    lo = np.concatenate([lo, np.full(nr, -1e30)])
    hi = np.concatenate([hi, np.full(nr, 1e30)])
    return A, WA, H, c, lo, hi


def _qp_frame(A, WA, H, c, rw, e):
    """(H, f) of one frame with single-threaded numpy, as a caller must: f = c - (WA)^T W e, and with gaps
    the H of the present rows."""
    ok = ~np.isnan(e)
    if ok.all():
        return H, c - (A.T @ (rw * rw * e)), True
    Ak = WA[ok]
    return Ak.T @ Ak, c - (Ak.T @ (rw * e)[ok]), False


def daqp_peer(A, rw, lo, hi, beta=0.0, R=None):
    """DAQP cold: ``daqp.solve(H, f, ...)`` every frame (a fresh workspace, no warm start)."""
    import daqp

    d = _qp_data(A, rw, lo, hi, beta, R)
    if d is None:
        return None
    A, WA, H, c, lo, hi = d
    C = np.zeros((0, A.shape[1]))
    sense = np.zeros(A.shape[1], dtype=np.int32)

    def solve(e):
        Hk, f, _ = _qp_frame(A, WA, H, c, rw, e)
        x, fval, flag, info = daqp.solve(Hk, f, C, hi.copy(), lo.copy(), sense)
        return x

    return solve


def daqp_warm_peer(A, rw, lo, hi, beta=0.0, R=None):
    """DAQP warm, as its documentation shows for a sequence of problems: one ``daqp.Model`` set up once,
    then per frame ``update(f=...)`` (and ``H`` when the frame has gaps) and ``solve()``; the model keeps
    the previous frame's active set."""
    import daqp

    d = _qp_data(A, rw, lo, hi, beta, R)
    if d is None:
        return None
    A, WA, H, c, lo, hi = d
    C = np.zeros((0, A.shape[1]))
    model = daqp.Model()
    model.setup(H, c.copy(), C, hi.copy(), lo.copy(), np.zeros(A.shape[1], dtype=np.int32))
    state = {"full": True}

    def solve(e):
        Hk, f, full = _qp_frame(A, WA, H, c, rw, e)
        if full and state["full"]:
            model.update(f=f)
        else:
            model.update(H=Hk, f=f)
        state["full"] = full
        x, fval, flag, info = model.solve()
        return x

    return solve


def proxsuite_peer(A, rw, lo, hi, beta=0.0, R=None):
    """proxsuite's dense ProxQP with box constraints: ``init`` once, then per frame ``update(g=...)`` (and
    ``H`` with gaps) and ``solve()``, warm-started from the previous result; eps_abs 1e-9, eps_rel 0 (its
    defaults, 1e-5 absolute, leave the objective visibly off)."""
    from proxsuite import proxqp

    d = _qp_data(A, rw, lo, hi, beta, R)
    if d is None:
        return None
    A, WA, H, c, lo, hi = d
    n = A.shape[1]
    qp = proxqp.dense.QP(n, 0, 0, True)
    qp.settings.eps_abs = 1e-9
    qp.settings.eps_rel = 0.0
    qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
    qp.init(H, c.copy(), None, None, None, None, None, lo.copy(), hi.copy())
    qp.solve()  # (an update before the first solve crashes proxsuite 0.8.0)
    state = {"full": True}

    def solve(e):
        Hk, f, full = _qp_frame(A, WA, H, c, rw, e)
        if full and state["full"]:
            qp.update(g=f)
        else:
            qp.update(H=Hk, g=f)
        state["full"] = full
        qp.solve()
        return qp.results.x

    return solve


def kernel_only(s, Ec, reps: int = 3) -> float:
    """Median us per frame of the solver's compiled frame kernel called from a compiled loop over the
    frames (no Python per frame): what the kernel costs without the call from Python."""
    loop = _kernel_loop()
    W = np.empty((len(Ec), s._N + s._nr))
    best = np.inf
    args = _kernel_args(s)
    for _ in range(reps + 1):
        s.reset()
        t0 = time.perf_counter()
        loop(s._frame, Ec, W, args)
        best = min(best, time.perf_counter() - t0)
    s.reset()
    return best / len(Ec) * 1e6


_LOOP = []


def _kernel_loop():
    if not _LOOP:
        from numba import njit

        @njit
        def loop(frame, E, W, args):
            for f in range(E.shape[0]):
                frame(E[f], W[f], *args)

        _LOOP.append(loop)
    return _LOOP[0]


def _kernel_args(s):
    """The frame kernel's arguments after (e, out): (S, SI, fw, iw), and since the kernel also serves the
    batch path an empty ge (a baseline solver's kernel may not take it)."""
    base = (s._S, s._SI, s._fw, s._iw)
    return base + (np.zeros(0),) if hasattr(s, "_r0") else base


def baseline_solver(rev: str):
    """The Solver class of git revision ``rev`` (its solve.py, _bvls.py, errors.py as a package)."""
    import importlib

    root = Path(__file__).resolve().parents[1]
    tmp = Path(tempfile.mkdtemp(prefix="facebank_baseline_"))
    pkg = tmp / "facebank_baseline"
    pkg.mkdir()
    # the kernels' module asks the package where numba caches them: the baseline's own __pycache__ here
    (pkg / "__init__.py").write_text("def _setup_numba_cache():\n    pass\n")
    for name in ("solve.py", "_bvls.py", "errors.py"):
        src = subprocess.run(["git", "show", f"{rev}:facebank/{name}"], cwd=root, check=True,
                             capture_output=True, text=True).stdout
        (pkg / name).write_text(src)
    sys.path.insert(0, str(tmp))
    return importlib.import_module("facebank_baseline.solve").Solver


def stats(us: np.ndarray) -> tuple[float, float, float]:
    return float(np.median(us)), float(np.percentile(us, 99)), 1e6 / float(np.mean(us))


def _time_solver(s, Ec, T_batch):
    """(kernel-only us, median us, p99 us, median cpu us, batch frames/s) of one solver on one case."""
    s.solve_take(Ec[:50])  # compile / warm caches
    kern = kernel_only(s, Ec)
    s.reset()
    us = timed(s.solve, Ec)
    med, p99, _ = stats(us)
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
    return kern, med, p99, cpu, bfps


def _peer_us(peer, Ec):
    if peer is None:
        return float("nan")
    timed(peer, Ec[:50])
    return stats(timed(peer, Ec))[0]


def run_case(label, A, rw, Ec, T_scipy, T_batch, lo=None, hi=None, *, l1=0.0, points=None, before=None):
    """Time facebank and its peers on one case and print its row; ``points`` adds the rigid columns,
    ``before`` (a baseline Solver class) times that solver too, in the same run."""
    rigid = points is not None
    s = Solver(A, row_weights=rw, lo=lo, hi=hi, l1=l1, rigid=rigid, points=points)
    assert s.path == "normal", (label, s.path, s.condition)
    kern, med, p99, cpu, bfps = _time_solver(s, Ec, T_batch)
    lo, hi = s.lo.copy(), s.hi.copy()
    beta = s.l1.copy()
    R = rigid_columns(points, A.shape[0] // len(points)) if rigid else None
    dqw = daqp_warm_peer(A, rw, lo, hi, beta, R)
    dqw_us = _peer_us(dqw, Ec)
    dq_us = _peer_us(daqp_peer(A, rw, lo, hi, beta, R), Ec)
    px = proxsuite_peer(A, rw, lo, hi, beta, R)
    px_us = _peer_us(px, Ec)
    sp = scipy_peer(A, rw, lo, hi, beta, R)
    sel = Ec[:: max(1, len(Ec) // T_scipy)][:T_scipy]
    sp_us = np.empty(len(sel))
    worst = 0.0
    peer_worst = 0.0
    s.reset()
    N = A.shape[1]

    def full_objective(e, w, nu):
        ok = ~np.isnan(e)
        r = (rw * (A @ w + (R @ nu if rigid else 0.0) - e))[ok]
        return r @ r + beta @ np.abs(w)

    # the warm peers' objective on the scipy frames, each having run the case's frames in order
    # (their warm start follows the take): re-run them on the selected frames in order
    peer_x = {}
    for name, mk in (("daqp", daqp_warm_peer), ("prox", proxsuite_peer)):
        pr = mk(A, rw, lo, hi, beta, R)
        if pr is not None:
            xs = [np.asarray(pr(e), dtype=float).copy() for e in sel]
            peer_x[name] = [np.concatenate([np.clip(x[:N], lo, hi), x[N:]]) for x in xs]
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
        for xs in peer_x.values():
            peer_worst = max(peer_worst, (full_objective(e, xs[i][:N], xs[i][N:]) - ref) / den)
    sp_med = float(np.median(sp_us))
    best_peer = np.nanmin([dqw_us, px_us, dq_us, sp_med])
    row = (f"{label:<26}{kern:>8.2f}{med:>8.2f}{p99:>8.2f}{cpu:>8.2f}{dqw_us:>9.2f}{dq_us:>9.2f}{px_us:>9.2f}"
           f"{sp_med:>9.0f}{best_peer / med:>7.1f}{bfps:>11,.0f}{worst:>10.1e}{peer_worst:>10.1e}")
    if before is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            b = before(A, row_weights=rw, lo=lo, hi=hi, l1=beta, rigid=rigid, points=points)
        bkern, bmed, _, bcpu, bbfps = _time_solver(b, Ec, T_batch)
        row += (f"{bkern:>9.2f}{bmed:>9.2f}{bbfps:>11,.0f}{kern / bkern:>7.2f}{med / bmed:>7.2f}"
                f"{bfps / bbfps:>7.2f}")
    print(row, flush=True)
    return (label, med, p99, kern, bfps)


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


def profile(label, A, rw, E, reps: int = 3) -> None:
    """Where one frame's time goes: per-call wall time regressed on the pivoting rounds (subsolves) and
    the refactorisations of the stable block of that frame, with the kernel-only time, the numba call
    and the Python around it, and g's data term (WA)^T W e timed alone."""
    import numba
    from numba import njit

    from facebank import _bvls

    s = Solver(A, row_weights=rw)
    s.solve_take(E[:50])
    m, n = s._SI[1], s._SI[2]
    om = 6 * n + m
    T, I, R = [], [], []
    for _ in range(reps):
        s.reset()
        for e in E:
            v0 = s._iw[om + 6]
            t0 = time.perf_counter()
            r = s.solve(e)
            T.append((time.perf_counter() - t0) * 1e6)
            I.append(r.iterations)
            R.append(s._iw[om + 6] - v0)
    T, I, R = map(np.array, (T, I, R))
    ok = T < np.percentile(T, 90)  # calls another process preempted
    coef = np.linalg.lstsq(np.c_[np.ones(ok.sum()), I[ok], R[ok]], T[ok], rcond=None)[0]
    kern = kernel_only(s, E)
    out = np.empty(s._N)

    args = _kernel_args(s)

    @njit(_nrt=False)
    def nothing(e, out, S, SI, fw, iw, ge):
        return 0, 0, 0.0

    nothing(E[0], out, *args)
    nothing_entry = nothing.compile(tuple(numba.typeof(a) for a in (E[0], out) + args))

    def best(fn):  # least thread CPU time per frame over 3 passes
        us = np.inf
        for _ in range(3):
            s.reset()
            t0 = time.thread_time()
            for e in E:
                fn(e, out, *args)
            us = min(us, (time.thread_time() - t0) / len(E) * 1e6)
        return us

    disp = best(nothing)
    disp_entry = best(nothing_entry)
    direct = best(s._frame)
    entry = best(_bvls.compiled(s._frame))
    s.reset()
    t0 = time.thread_time()
    for e in E:
        s.solve(e)
    call = (time.thread_time() - t0) / len(E) * 1e6
    rows = s._SI[8:8 + m]
    Ew = np.ascontiguousarray(np.nan_to_num(E[:, rows] * rw[rows]))

    @njit(fastmath=True)
    def gloop(Ew, Aw, g):
        for f in range(Ew.shape[0]):
            for j in range(g.shape[0]):
                g[j] = 0.0
            for k in range(Ew.shape[1]):
                v = Ew[f, k]
                for j in range(g.shape[0]):
                    g[j] += v * Aw[k, j]

    g = np.empty(n)
    gloop(Ew[:5], s._Aw, g)
    t0 = time.thread_time()
    gloop(Ew, s._Aw, g)
    g_us = (time.thread_time() - t0) / len(E) * 1e6
    t0 = time.thread_time()
    Ew @ s._Aw
    gemm_us = (time.thread_time() - t0) / len(E) * 1e6
    print(f"{label}: m={m} n={n}; per call median {np.median(T):.2f} us = {coef[0]:.2f} fixed + {coef[1]:.2f} "
          f"per pivoting round x {I.mean():.2f} rounds + {coef[2]:.2f} per refactorisation of the stable "
          f"block x {R.mean():.2f}/frame")
    print(f"  kernel-only {kern:.2f} us; numba call of an empty kernel with the same arguments {disp:.2f} us "
          f"through the dispatcher, {disp_entry:.2f} us to its compiled entry; the kernel through the "
          f"dispatcher {direct:.2f} us, to its entry (as Solver.solve) {entry:.2f} us; Solver.solve {call:.2f} us "
          "(CPU time, mean)")
    print(f"  g's data term alone: {g_us:.2f} us a frame frame by frame, {gemm_us:.2f} us a frame as one GEMM "
          f"({2 * m * n / gemm_us / 1e3:.1f} GFlop/s; W A is {m * n * 8 / 1024:.0f} KB)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and sizes")
    ap.add_argument("--baseline", metavar="REV", help="also time the solver of this git revision (e.g. HEAD)")
    ap.add_argument("--only-real", action="store_true", help="only the real-data rows")
    ap.add_argument("--profile", action="store_true", help="where a frame's time goes (no peers)")
    args = ap.parse_args(argv)
    if args.profile:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            A, rw, E, _ = bank_problem(100, 52, 5000)
            profile("K=100 N=52", A, rw, E)
            profile("K=100 N=52 occl 5/1f", A, rw, occlude(E, 100, 5, 1))
            real = real_case()
            if real is not None:
                profile("AnimFace->ICT K=41 N=55", real[0], real[1], real[2])
        return 0
    before = baseline_solver(args.baseline) if args.baseline else None
    from threadpoolctl import threadpool_limits

    T = 2000 if args.quick else 5000
    T_scipy = 20 if args.quick else 100
    T_batch = 100_000 if args.quick else 200_000
    sizes = [(30, 52), (100, 52), (150, 52), (30, 60), (100, 60), (150, 60)]
    import numba

    print(f"facebank solve benchmark: {T} frames per case, scipy on {T_scipy}, batch on {T_batch} frames, "
          f"numba threads {numba.get_num_threads()}")
    head = (f"{'case':<26}{'kern us':>8}{'call us':>8}{'p99 us':>8}{'cpu us':>8}{'DAQP-w':>9}{'DAQP-c':>9}"
            f"{'prox-w':>9}{'scipy':>9}{'x peer':>7}{'batch f/s':>11}{'rel obj':>10}{'peer obj':>10}")
    if before is not None:
        head += f"{'bef kern':>9}{'bef call':>9}{'bef batch':>11}{'kern/b':>7}{'call/b':>7}{'bat/b':>7}"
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
            rows.append(run_case("  + L1 0.03", A, rw, E, T_scipy, T_batch, l1=0.03, before=before))
            rows.append(run_case("  + rigid", A, rw, E, T_scipy, T_batch, points=pts, before=before))
            rows.append(run_case("  + L1 0.03 + rigid", A, rw, E, T_scipy, T_batch, l1=0.03, points=pts,
                                 before=before))
            lo = np.zeros(A.shape[1])
            lo[names.index("jawForward")] = -0.5
            rows.append(run_case("  + L1 + rigid, jawFwd>=-.5", A, rw, E, T_scipy, T_batch, lo=lo, l1=0.03,
                                 points=pts, before=before))
    print("\nAll times in us per frame. 'kern us': the compiled frame kernel called from a compiled loop over "
          "the frames (best of 4 passes; no Python); 'call us', 'p99 us': wall clock per Solver.solve call "
          "(median, 99th percentile; the Python call included); 'cpu us': median thread CPU time per call "
          "(without other processes' share of the core).")
    print("Peers, median wall clock per frame, each computing its f (and with gaps its H) with "
          "single-threaded numpy: 'DAQP-w' one daqp.Model set up once, update(f) + solve() per frame "
          "(warm: its active set carries over); 'DAQP-c' daqp.solve cold every frame; 'prox-w' proxsuite "
          "dense ProxQP, init once, update(g) + solve() warm-started from the previous result (eps_abs "
          "1e-9); 'scipy' lsq_linear bvls (cold). 'x peer': fastest peer / facebank call (higher is better "
          "for facebank).")
    print("'rel obj': worst relative excess of facebank's objective over scipy's, and of facebank's reported "
          "objective over that of its weights, on the scipy frames; 'peer obj': the same excess for the "
          "two warm QP peers (their stopping tolerances).")
    if before is not None:
        print(f"'bef': the solver of {args.baseline} on the same case in the same run; 'kern/b', 'call/b': "
              "after / before (lower is better), 'bat/b': batch frames/s after / before (higher is better).")
    targets = {"K=100 N=52": ("median", 4.0), "K=100 N=52 occl 5/1f": ("median", 15.0),
               "AnimFace->ICT K=41 N=55": ("median", 3.0), "  + L1 0.03 + rigid": ("median", 10.0)}
    batch_targets = {"K=100 N=52": 400_000, "AnimFace->ICT K=41 N=55": 600_000}
    for label, med, p99, kern, bfps in rows:
        if label in targets:
            print(f"target {label}: median {med:.2f} us <= {targets[label][1]} us: "
                  f"{'met' if med <= targets[label][1] else 'NOT met'}")
        if label in batch_targets:
            print(f"target batch {label}: {bfps:,.0f} frames/s >= {batch_targets[label]:,}: "
                  f"{'met' if bfps >= batch_targets[label] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
