"""Compiled kernels of the full-face rebuild (see ``facebank.rebuild`` for the data layout).

The kernels trust their inputs: ``facebank.rebuild.Rebuilder`` validates shapes and dtypes once.
Each kernel exists twice, serial and ``prange`` over vertex chunks, because launching two threads costs
more than a sparse frame takes; the caller picks one per call.
"""

from __future__ import annotations

import types

import numpy as np

from . import _setup_numba_cache

_setup_numba_cache()  # before the decorators below: where their cache lives

import numba as nb  # noqa: E402
from numba import prange  # noqa: E402

__all__ = ["frame_serial", "frame_parallel", "batch_serial", "batch_parallel"]


@nb.njit(inline="always", boundscheck=False)
def _axpy(w, data, o, out, s, m):
    """out[s:s+m] += w * data[o:o+m]."""
    # Views, not out[s + k]: an index LLVM cannot prove non-negative gets numba's wraparound select on
    # every element and the loop is no longer vectorised. np.float32(): int16 * float32 must not widen
    # to float64. (A fixed 16-wide inner loop measured 2.5x slower: LLVM left it scalar.)
    ov = out[s:s + m]
    dv = data[o:o + m]
    for k in range(m):
        ov[k] += w * np.float32(dv[k])


def _frame(ws, neutral, chunk, n_vertices, cs_ptr, run_start, run_len, run_off, data, out):
    # ws (N,) float32: weight * scale per shape; neutral/out flat (3V,) float32
    n = ws.shape[0]
    n_chunks = (n_vertices + chunk - 1) // chunk
    active = np.empty(n, np.int64)
    na = 0
    for i in range(n):
        if ws[i] != 0.0:
            active[na] = i
            na += 1
    for c in prange(n_chunks):
        lo = 3 * c * chunk
        hi = min(3 * (c + 1) * chunk, 3 * n_vertices)
        oc = out[lo:hi]
        nc = neutral[lo:hi]
        for k in range(hi - lo):
            oc[k] = 0.0
        for a in range(na):
            i = active[a]
            w = ws[i]
            for r in range(cs_ptr[c * n + i], cs_ptr[c * n + i + 1]):
                s = run_start[r]
                o = run_off[r]
                m = run_len[r]
                _axpy(w, data, o, out, s, m)
        # deltas are summed first and the neutral added last: fewer roundings at position magnitude
        for k in range(hi - lo):
            oc[k] += nc[k]


def _batch(ws, neutral, chunk, n_vertices, cs_ptr, run_start, run_len, run_off, data, out, block):
    # ws (T, N) float32; out (T, 3V) float32. Work item = (vertex chunk, block of frames), frame after
    # frame inside it: one frame's output chunk stays in L1 and the chunk's deltas in L2. (Shape-outer
    # order, reusing each run across the block, measured slower: 8 output chunks no longer fit L1.)
    t_frames, n = ws.shape
    n_chunks = (n_vertices + chunk - 1) // chunk
    n_blocks = (t_frames + block - 1) // block
    for item in prange(n_chunks * n_blocks):
        c = item % n_chunks
        b = item // n_chunks
        lo = 3 * c * chunk
        hi = min(3 * (c + 1) * chunk, 3 * n_vertices)
        nc = neutral[lo:hi]
        for t in range(b * block, min(b * block + block, t_frames)):
            ot = out[t]
            oc = ot[lo:hi]
            for k in range(hi - lo):
                oc[k] = 0.0
            for i in range(n):
                w = ws[t, i]
                if w == 0.0:
                    continue
                for r in range(cs_ptr[c * n + i], cs_ptr[c * n + i + 1]):
                    _axpy(w, data, run_off[r], ot, run_start[r], run_len[r])
            for k in range(hi - lo):
                oc[k] += nc[k]


def _named(f, name):
    # numba's on-disk cache is keyed by the function's qualified name, not by parallel=...: the serial
    # and the parallel build of one body need distinct names or one would load the other's machine code.
    g = types.FunctionType(f.__code__.replace(co_name=name, co_qualname=name), f.__globals__, name)
    g.__qualname__ = name
    return g


_opts = dict(nogil=True, cache=True, boundscheck=False)
frame_serial = nb.njit(**_opts)(_named(_frame, "frame_serial"))
frame_parallel = nb.njit(parallel=True, **_opts)(_named(_frame, "frame_parallel"))
batch_serial = nb.njit(**_opts)(_named(_batch, "batch_serial"))
batch_parallel = nb.njit(parallel=True, **_opts)(_named(_batch, "batch_parallel"))
