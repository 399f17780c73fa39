"""Full-face rebuild on the ICT-FaceKit head: facebank.Rebuilder against a dense float32 GEMV in the same run.

    python benchmarks/rebuild.py [--quick] [--data ../shared/data/ict-facekit]

Prints median µs per frame, frames/s and the ratio to the dense peer (x > 1: facebank faster; single
frame: ratio to the faster of the two peer settings) for one frame (realistic sparse weights: 5-20 of 57
non-zero; and all 57 non-zero) and for a batch of T frames, plus the max error against the float64
reference. The dense peer runs with one BLAS thread and with the default thread count. Batch rows also give
the tile kernel's multiply-adds a frame, their rate and the output bandwidth (12 bytes a vertex a frame),
to read against the FMA peak and the memory's write bandwidth. The machine is
shared: run it twice and read the load average (`uptime`) before trusting a number.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facebank import Bank  # noqa: E402
from facebank.rebuild import Rebuilder  # noqa: E402

DEFAULT_DATA = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data" / "ict-facekit"


def _read_obj_vertices(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        rows = [line[2:] for line in f if line.startswith(b"v ")]
    return np.array(b" ".join(rows).split(), dtype=np.float64).reshape(-1, 3)


def load_ict(folder: Path) -> Bank:
    """The ICT bank; facebank.load_bank when it exists, else the OBJs' `v ` lines (faces left out)."""
    import facebank

    if hasattr(facebank, "load_bank"):
        return facebank.load_bank(folder, neutral="generic_neutral_mesh")
    neutral = _read_obj_vertices(folder / "generic_neutral_mesh.obj")
    names = sorted(p.stem for p in folder.glob("*.obj") if p.stem != "generic_neutral_mesh")
    deltas = np.stack([_read_obj_vertices(folder / f"{n}.obj") - neutral for n in names])
    return Bank(names=tuple(names), neutral=neutral.astype(np.float32), deltas=deltas.astype(np.float32),
                face_sizes=np.array([3]), face_vertices=np.array([0, 1, 2]), source=str(folder))


def realistic_weights(rng, t: int, n: int) -> np.ndarray:
    """T frames of smooth animation where 5-20 of the N shapes are non-zero at a time."""
    w = np.zeros((t, n))
    k = rng.integers(5, 21)
    on = rng.choice(n, k, replace=False)
    for f in range(t):
        if f % 25 == 0:  # every 25 frames a few shapes fade out and others come in
            swap = rng.choice(k, max(1, k // 4), replace=False)
            on[swap] = rng.choice(np.setdiff1d(np.arange(n), on), len(swap), replace=False)
            target = rng.uniform(0.1, 1.0, n)
        w[f, on] = target[on] * (0.6 + 0.4 * np.sin(0.1 * f + on))
    return w


def mostly(paths) -> str:
    """The path most of the timed calls took (the Rebuilder tries the other kernel now and then)."""
    return max(set(paths), key=paths.count) if paths else "?"


def tile_multiply_adds(rb, w) -> float:
    """Multiply-adds a frame the batch tile kernel does on weights w: per block of 16 frames, 16 per stored
    (shape, 16-component tile) of the shapes non-zero somewhere in the block."""
    from facebank import _rebuild_kernels as K

    shape_tiles = rb._tile_layout()[4]
    t = len(w)
    nb = -(-t // K.FRAMES)
    wp = np.zeros((nb * K.FRAMES, w.shape[1]))
    wp[:t] = w
    active = (wp.reshape(nb, K.FRAMES, -1) != 0).any(axis=1)
    return float(shape_tiles @ active.sum(axis=0)) * K.FRAMES * K.LANES / t


def timeit(fn, reps: int, rounds: int = 5, warm: int = 1) -> tuple[float, float]:
    """Median over rounds of the mean wall seconds per call of `reps` calls, and the least CPU seconds of
    this thread per call (robust to other work on a shared machine; meaningful for one-thread rows), after
    `warm` calls (the Rebuilder times its serial and parallel kernel on its first calls)."""
    for _ in range(warm):
        fn()
    wall, cpu = [], []
    for _ in range(rounds):
        c = time.thread_time()
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        wall.append((time.perf_counter() - t) / reps)
        cpu.append((time.thread_time() - c) / reps)
    return float(np.median(wall)), float(min(cpu))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and T=200")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = ap.parse_args(argv)
    if not args.data.exists():
        print(f"ICT-FaceKit not found at {args.data} (use --data)", file=sys.stderr)
        return 2
    reps, t_batch = (50, 200) if args.quick else (300, 1000)

    t0 = time.perf_counter()
    bank = load_ict(args.data)
    t1 = time.perf_counter()
    rb = Rebuilder(bank)
    t2 = time.perf_counter()
    n, v = bank.n_expressions, bank.n_vertices
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"ICT bank: V={v}, N={n}, deltas {bank.deltas.nbytes / 1e6:.1f} MB float32 "
          f"(loaded in {t1 - t0:.2f} s)")
    print(f"Rebuilder: prepared in {t2 - t1:.2f} s; {rb.storage}, {rb.density:.1%} of deltas stored, "
          f"{rb.nbytes / 1e6:.2f} MB; error bound max_error = {rb.max_error:.2e} model units "
          f"(tolerance {rb.tolerance:g})")

    rng = np.random.default_rng(0)
    dense = np.ascontiguousarray(bank.deltas.reshape(n, 3 * v).T)      # (3V, N) float32
    neutral = bank.neutral.reshape(-1)
    w_sparse = realistic_weights(rng, t_batch, n)
    w_full = rng.uniform(0.05, 1.0, (t_batch, n))
    exact = lambda w: bank.neutral.astype(np.float64) + np.tensordot(  # noqa: E731
        w, bank.deltas.astype(np.float64), axes=(-1, 0))

    rows = []

    def report(label, sec, peer_sec, frames=1):
        (sec, cpu), peer_sec = sec, peer_sec[0]
        us = sec / frames * 1e6
        rows.append((label, us, 1e6 / us, peer_sec / sec))
        print(f"  {label:<48s} {us:9.1f} µs/frame {1e6 / us:10.0f} frames/s   x{peer_sec / sec:6.2f}"
              f"   (cpu {cpu / frames * 1e6:8.1f} µs)")

    out = np.empty((v, 3), np.float32)
    pout = np.empty(3 * v, np.float32)
    for name, w in (("sparse (realistic)", w_sparse[t_batch // 2]), ("all non-zero", w_full[0])):
        w32 = w.astype(np.float32)
        print(f"\nsingle frame, {name}: {int(np.count_nonzero(w))} of {n} weights non-zero")
        peers = {}
        for th in (1, None):
            with threadpool_limits(limits=th, user_api="blas"):
                def peer():
                    np.matmul(dense, w32, out=pout)
                    pout.__iadd__(neutral)
                peers[th] = timeit(peer, reps)
        peer_best = min(peers.values(), key=lambda p: p[0])
        report("dense float32 GEMV, 1 BLAS thread", peers[1], peer_best)
        report("dense float32 GEMV, default BLAS threads", peers[None], peer_best)
        for threads in (1, None):
            r = rb if threads is None else Rebuilder(bank, threads=threads)
            paths = []
            sec = timeit(lambda: paths.append(r.frame(w, out=out) is not None and r.last_path), reps)
            report(f"Rebuilder.frame, threads={threads or 'auto'} ({mostly(paths)})", sec, peer_best)
        err = np.abs(rb.frame(w) - exact(w)).max()
        print(f"  max error vs float64 reference: {err:.2e} (bound {rb.max_error:.2e})")

    for name, w in (("sparse (realistic)", w_sparse), ("all non-zero", w_full)):
        print(f"\nbatch T={t_batch}, {name}: mean {np.count_nonzero(w, axis=1).mean():.1f} of {n} non-zero")
        w32 = np.ascontiguousarray(w.astype(np.float32))
        bout = np.empty((t_batch, v, 3), np.float32)
        pbout = np.empty((t_batch, 3 * v), np.float32)

        def peer_batch():
            np.matmul(w32, dense.T, out=pbout)
            pbout.__iadd__(neutral)
        peer_sec = timeit(peer_batch, 1, rounds=3)
        report("dense float32 GEMM, default BLAS threads", peer_sec, peer_sec, t_batch)
        for threads in (1, None):
            r = rb if threads is None else Rebuilder(bank, threads=threads)
            paths = []
            sec = timeit(lambda: paths.append(r.batch(w, out=bout) is not None and r.last_path), 1, rounds=3,
                         warm=5)
            report(f"Rebuilder.batch, threads={threads or 'auto'} ({mostly(paths[5:])})", sec, peer_sec,
                   t_batch)
        fma = tile_multiply_adds(rb, w)
        fps = rows[-1][2]
        print(f"  tile kernel: {fma / 1e6:.2f} M multiply-adds a frame ({fma / (n * 3 * v):.0%} of dense), "
              f"{fma * fps / 1e9:.1f} G/s at threads=auto; output {12 * v * fps / 1e9:.1f} GB/s written")
        sample = np.arange(0, t_batch, max(1, t_batch // 20))
        err = np.abs(bout[sample] - exact(w[sample])).max()
        print(f"  max error vs float64 reference (20 frames): {err:.2e} (bound {rb.max_error:.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
