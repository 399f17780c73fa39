"""Compiled kernels of the full-face rebuild (see ``facebank.rebuild`` for the data layout).

The kernels trust their inputs: ``facebank.rebuild.Rebuilder`` validates shapes and dtypes once.
Each kernel exists twice, serial and ``prange`` over vertex chunks, because launching two threads costs
more than a sparse frame takes; the caller picks one per call.

``tiles_serial``/``tiles_parallel`` (the batch kernel) hold a block of ``FRAMES`` frames' accumulators in
vector registers: numba has no vector type, so ``_Acc`` is one, an LLVM ``[FRAMES x <16 x float>]`` value,
with three intrinsics (zero, broadcast-FMA of one shape's tile into every frame, store). LLVM keeps such a
value in ``FRAMES`` zmm registers (plain numba loops over a 16-float tile stay scalar: LLVM cannot prove
the accumulator array and the deltas do not alias).
"""

from __future__ import annotations

import types

import numpy as np

from . import _setup_numba_cache

_setup_numba_cache()  # before the decorators below: where their cache lives

import numba as nb  # noqa: E402
from llvmlite import ir  # noqa: E402
from numba import prange  # noqa: E402
from numba.core import cgutils  # noqa: E402
from numba.core import types as nbt  # noqa: E402
from numba.extending import intrinsic, models, register_model  # noqa: E402

__all__ = ["frame_serial", "frame_parallel", "batch_serial", "batch_parallel", "tiles_serial",
           "tiles_parallel", "FRAMES", "LANES"]

#: Frames per block of the tile kernel: 16 accumulators + 1 delta tile fit AVX-512's 32 vector registers
#: (on AVX2's 16 LLVM spills some; still correct). Measured on ICT, 2 cores: 8 -> 34k, 16 -> 38k frames/s.
FRAMES = 16
#: Components per tile of the tile kernel (one 64-byte vector of float32).
LANES = 16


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


# -- the tile kernel's register accumulator ------------------------------------------------------------
_VEC = ir.VectorType(ir.FloatType(), LANES)
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)


class _AccType(nbt.Type):
    def __init__(self):
        super().__init__(name=f"RebuildAcc{FRAMES}x{LANES}")


_acc_t = _AccType()


@register_model(_AccType)
class _AccModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, ir.ArrayType(_VEC, FRAMES))


def _elem_ptr(context, builder, aty, aval, idx, ity):
    # &a[idx] of a C-contiguous 1-D array: no wraparound, no bounds check (the kernels trust their input)
    a = context.make_array(aty)(context, builder, aval)
    return builder.gep(a.data, [context.cast(builder, idx, ity, nbt.intp)])


@intrinsic
def _acc_zero(typingctx):
    def cg(context, builder, sig, args):
        return ir.Constant(ir.ArrayType(_VEC, FRAMES), None)
    return _acc_t(), cg


@intrinsic
def _acc_fma(typingctx, acc, w, wo, d, do):
    """acc[f] += w[wo + f] * d[do : do + LANES] for every frame f of the block (one FMA each, the weight
    broadcast from memory)."""
    def cg(context, builder, sig, args):
        acc_v, w_a, wo_v, d_a, do_v = args
        dp = builder.bitcast(_elem_ptr(context, builder, sig.args[3], d_a, do_v, sig.args[4]),
                             _VEC.as_pointer())
        dv = builder.load(dp, align=4)
        wp = _elem_ptr(context, builder, sig.args[1], w_a, wo_v, sig.args[2])
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_VEC, [_VEC] * 3),
                                             f"llvm.fma.v{LANES}f32")
        undef = ir.Constant(_VEC, ir.Undefined)
        splat = ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES)
        for f in range(FRAMES):
            x = builder.load(builder.gep(wp, [ir.Constant(_I64, f)]))
            b = builder.shuffle_vector(builder.insert_element(undef, x, ir.Constant(_I32, 0)), undef, splat)
            r = builder.call(fma, [b, dv, builder.extract_value(acc_v, f)])
            acc_v = builder.insert_value(acc_v, r, f)
        return acc_v
    return _acc_t(acc, nbt.float32[::1], nbt.intp, nbt.float32[::1], nbt.intp), cg


@intrinsic
def _acc_store(typingctx, acc, out, o, stride, nv, no, rows, m):
    """out[o + f*stride : ... + m] = acc[f] + nv[no : no + m] for the first ``rows`` frames of the block;
    m <= LANES components (m < LANES only in the frame's last tile)."""
    def cg(context, builder, sig, args):
        acc_v, out_a, o_v, st_v, nv_a, no_v, rows_v, m_v = args
        nvec = builder.load(builder.bitcast(_elem_ptr(context, builder, sig.args[4], nv_a, no_v, sig.args[5]),
                                            _VEC.as_pointer()), align=4)
        base = _elem_ptr(context, builder, sig.args[1], out_a, o_v, sig.args[2])
        st = context.cast(builder, st_v, sig.args[3], nbt.intp)
        rows = context.cast(builder, rows_v, sig.args[6], nbt.intp)
        m = context.cast(builder, m_v, sig.args[7], nbt.int32)
        full = builder.icmp_signed("==", m, ir.Constant(_I32, LANES))
        for f in range(FRAMES):
            with builder.if_then(builder.icmp_signed("<", ir.Constant(_I64, f), rows), likely=True):
                v = builder.fadd(builder.extract_value(acc_v, f), nvec)
                p = builder.gep(base, [builder.mul(st, ir.Constant(_I64, f))])
                with builder.if_else(full, likely=True) as (yes, no):
                    with yes:
                        builder.store(v, builder.bitcast(p, _VEC.as_pointer()), align=4)
                    with no:   # the frame's last, short tile: lane by lane
                        for k in range(LANES - 1):
                            with builder.if_then(builder.icmp_signed("<", ir.Constant(_I32, k), m)):
                                builder.store(builder.extract_element(v, ir.Constant(_I32, k)),
                                              builder.gep(p, [ir.Constant(_I64, k)]))
        return context.get_dummy_value()
    return nbt.none(acc, nbt.float32[::1], nbt.intp, nbt.intp, nbt.float32[::1], nbt.intp, nbt.intp,
                    nbt.intp), cg


def _tiles(wb, active, tile_ptr, tile_shape, tile_data, neutral, out, t_frames, n_comp, group):
    # wb (B, N*FRAMES) float32: block b's weight of shape i for its frame f at [b, i*FRAMES + f] (frames
    # past T are zero); active (B, N) uint8: shape i has a non-zero weight in block b. Tile g (components
    # LANES*g ...) of the frame holds shapes tile_shape[tile_ptr[g]:tile_ptr[g+1]], their deltas at
    # tile_data[LANES*j:], neutral (padded to whole tiles) at neutral[LANES*g:]. out flat (T*n_comp,).
    # Work item = `group` consecutive tiles (their deltas stay in L2) for every block of frames; per tile
    # and block, FRAMES accumulators in registers, one broadcast-FMA per (frame, shape), each output tile
    # written once (neutral added last, as in the other kernels).
    n_blocks = wb.shape[0]
    n_tiles = tile_ptr.shape[0] - 1
    n_items = (n_tiles + group - 1) // group
    for item in prange(n_items):
        g0 = item * group
        g1 = min(g0 + group, n_tiles)
        for b in range(n_blocks):
            wt = wb[b]
            act = active[b]
            f0 = b * FRAMES
            rows = min(FRAMES, t_frames - f0)
            for g in range(g0, g1):
                acc = _acc_zero()
                for j in range(tile_ptr[g], tile_ptr[g + 1]):
                    i = tile_shape[j]
                    if act[i]:
                        acc = _acc_fma(acc, wt, i * FRAMES, tile_data, j * LANES)
                c0 = g * LANES
                _acc_store(acc, out, f0 * n_comp + c0, n_comp, neutral, c0, rows, min(LANES, n_comp - c0))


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
tiles_serial = nb.njit(**_opts)(_named(_tiles, "tiles_serial"))
tiles_parallel = nb.njit(parallel=True, **_opts)(_named(_tiles, "tiles_parallel"))
