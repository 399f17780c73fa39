"""Full-face rebuild: expression weights back to vertex positions, E = E0 + sum_i w_i xi_i.

The last step of a frame's path (markers -> solve -> rebuild -> export). ``Rebuilder`` compacts the bank's
deltas once (zeros and negligible deltas skipped, the rest stored as int16 with a per-shape scale) and then
rebuilds a frame from only the shapes whose weight is non-zero; ``rebuild`` is the exact dense reference.

Numeric policy: deltas and positions are stored and returned as float32 in the bank's model units; the
reference and ``Rebuilder.vertices`` accumulate in float64; the compact path accumulates in float32.

Layout of the compact deltas (what the kernels in ``_rebuild_kernels`` read): the flat (3V,) frame
(xyzxyz...) is cut into tiles of 16 components and into chunks of ``chunk`` vertices; each shape's stored
tiles form runs of consecutive tiles, split at chunk boundaries and ordered by (chunk, shape), so the runs
of shape i in chunk c are ``runs[cs_ptr[c*N + i] : cs_ptr[c*N + i + 1]]``. A run is ``run_len`` components
(a multiple of 16 except at the end of the frame) from component ``run_start`` of the frame and from
``run_off`` in ``data``; ``data * scale[i]`` are the deltas.

Batches (``Rebuilder._tile_layout``) read the same values as float32, regrouped by tile: for tile g, the
shapes whose runs cover it and their 16 deltas each, contiguous, so the kernel streams one tile's deltas
and keeps 16 frames' sums of that tile in registers.
"""

from __future__ import annotations

import numpy as np

from .bank import Bank
from .errors import FacebankError

__all__ = ["Rebuilder", "rebuild", "DEFAULT_TOLERANCE"]

#: Default bound on the rebuilt-position error, model units: 1e-3 is 0.01 mm on a centimetre model.
DEFAULT_TOLERANCE = 1e-3

_INT16_MAX = 32767
_TILE = 16        # components per tile: runs start and end on 64-byte lines of float32 output
# Gaps of at most this many tiles inside a run are stored anyway: a run costs more to start than a few
# tiles cost to add, and storing a rounded delta never adds error (see _select).
_MAX_GAP = 2
_CHUNK = 1024     # vertices per work item (a multiple of 16): 12 KB of output, stays in L1
_BLOCK = 8        # frames per batch work item
# Below this many stored components touched (about 40 µs of work), a frame runs on one thread: waking
# the second costs more than it saves.
_PARALLEL_MIN_WORK = 200_000
# Above it, serial and parallel are timed as they run and the faster is used, trying the other every
# _EXPLORE calls: on a 2-core machine shared with other work the second core is often busy, and a
# parallel region then waits a whole scheduler slice (ms) for it.
_EXPLORE = 16
_EMA = 0.25
# Batches of at least _TILE_MIN_FRAMES frames run the tile kernel (see _rebuild_kernels): blocks of 16
# frames, one register accumulator per frame, each stored delta tile read once per block. On ICT, 2 cores,
# all 57 weights non-zero it runs ~40k frames/s against ~6-13k for one dense BLAS SGEMM (the path it replaced:
# register blocking over frames on the compact deltas, 33% of the dense multiply-adds, won every case).
_TILE_MIN_FRAMES = 8  # measured on ICT: at 4 frames the sparse kernel is faster on realistic weights
_TILE_GROUP = 256  # tiles per work item: ~20 deltas x 64 bytes each, 330 KB, stays in L2 (64: slower)


def rebuild(bank: Bank, weights) -> np.ndarray:
    """Exact dense reference rebuild, accumulated in float64.

    Parameters
    ----------
    bank : Bank
    weights : array_like of shape (N,) or (T, N)
        Expression weights.

    Returns
    -------
    positions : ndarray of shape (V, 3) or (T, V, 3), float32
        E0 + sum_i w_i xi_i, model units.

    Slow by design (a float64 copy of the deltas each call, T x 3V float64 for a batch): a check for the
    fast path, not a replacement.
    """
    w = _check_weights(weights, bank.n_expressions, allow_batch=True)
    n, v = bank.n_expressions, bank.n_vertices
    d = bank.deltas.reshape(n, 3 * v).astype(np.float64)
    # one frame: einsum's own loop, not a (multi-threaded) BLAS GEMV; many frames: a BLAS GEMM
    e = np.einsum("n,nk->k", w, d) if w.ndim == 1 else w @ d
    e += bank.neutral.reshape(-1)
    return e.reshape(w.shape[:-1] + (v, 3)).astype(np.float32)


class Rebuilder:
    """Prepared full-face rebuild E = E0 + sum_i w_i xi_i.

    Parameters
    ----------
    bank : Bank
        Neutral (V, 3) and deltas (N, V, 3), float32, model units.
    tolerance : float, optional
        Bound on the error of every rebuilt position component, model units, for any weights with
        ``|w_i| <= max(1, |lo_i|, |hi_i|)`` (the bank's bounds). Default ``DEFAULT_TOLERANCE`` = 1e-3, which
        is 0.01 mm for a centimetre model. The bound covers the int16 rounding of the stored deltas plus the
        deltas left out, summed over all shapes at each vertex (a worst case, not a per-shape figure).
        ``0`` keeps every non-zero delta as float32: the only error left is float32 accumulation.
        Float32 accumulation adds about 1e-7 relative to the positions on top of the bound.
    threads : int, optional
        Most threads a call may use (numba). Default: numba's setting. ``1`` never starts a thread. A call
        that touches little data (a sparse frame) runs on one thread whatever this says; for the others
        the serial and the parallel kernel are timed as they run and the faster one is used (on a
        2-core machine shared with other work, waiting for a busy second core can cost milliseconds).

    Attributes
    ----------
    max_error : float
        The bound actually reached, model units: max over vertices and components of
        ``sum_i max(1, |lo_i|, |hi_i|) * |stored xi_i - xi_i|``; always ``<= tolerance``.
    shape_error : ndarray of shape (N,), float64
        Max per-component error of each stored delta xi_i, model units.
    storage : {"int16", "float32"}
        How the kept deltas are stored; float32 when int16 rounding alone would exceed ``tolerance``.
    density : float
        Fraction of the N x V (shape, vertex) deltas stored.
    nbytes : int
        Bytes of the compact deltas and their run tables.
    last_path : {"serial", "parallel"}
        How the last ``frame`` or ``batch`` ran: on one thread or on several.
    """

    def __init__(self, bank: Bank, *, tolerance: float | None = None, threads: int | None = None):
        if not isinstance(bank, Bank):
            raise FacebankError(f"Rebuilder: expected a Bank, got {type(bank).__name__}")
        tol = DEFAULT_TOLERANCE if tolerance is None else float(tolerance)
        if not np.isfinite(tol) or tol < 0:
            raise FacebankError(f"Rebuilder: tolerance must be a finite number >= 0, got {tolerance!r}")
        if threads is not None and (int(threads) != threads or threads < 1):
            raise FacebankError(f"Rebuilder: threads must be a positive integer, got {threads!r}")
        self.bank = bank
        self.tolerance = tol
        self.threads = None if threads is None else int(threads)
        self.n_expressions = bank.n_expressions
        self.n_vertices = v = bank.n_vertices
        self.chunk = _CHUNK
        self._neutral = np.ascontiguousarray(bank.neutral.reshape(3 * v))
        wmax = np.maximum(1.0, np.maximum(np.abs(bank.lo), np.abs(bank.hi)))
        keep, stored, scale, storage = _select(bank.deltas, wmax, tol)
        self.storage = storage
        self.scale = scale
        (self._cs_ptr, self._run_start, self._run_len, self._run_off, self._data,
         self._shape_comps, keep) = _pack(keep, stored, _CHUNK)
        self.density = float(keep.mean()) if keep.size else 0.0
        err, self.shape_error = _errors(bank.deltas, stored, scale, keep, wmax)
        self.max_error = float(err.max()) if err.size else 0.0
        assert self.max_error <= tol * (1 + 1e-9) + 1e-300, (self.max_error, tol)
        self._stats: dict = {}
        self._warm: set = set()  # (key, kernel) pairs run once: their first time is not a sample
        self._tiles = None  # the batch kernel's float32 tile layout, on first use
        self.last_path = ""
        self.nbytes = int(sum(a.nbytes for a in (self._cs_ptr, self._run_start, self._run_len,
                                                 self._run_off, self._data)))

    # -- public -------------------------------------------------------------------------------------
    def frame(self, weights, *, out: np.ndarray | None = None) -> np.ndarray:
        """Positions of one frame.

        Parameters
        ----------
        weights : array_like of shape (N,)
            Expression weights; shapes with weight 0 are not read, so a typical frame (5-20 of 57
            non-zero) costs a fraction of an all-non-zero one.
        out : ndarray of shape (V, 3), float32, C-contiguous, optional
            Written in place and returned.

        Returns
        -------
        positions : ndarray of shape (V, 3), float32, model units
        """
        from . import _rebuild_kernels as K

        w = _check_weights(weights, self.n_expressions, allow_batch=False)
        out = self._check_out(out, (self.n_vertices, 3))
        ws = (w * self.scale).astype(np.float32)
        work = int(self._shape_comps[w != 0].sum())
        if work < _PARALLEL_MIN_WORK or self.threads == 1:
            self._run(K.frame_serial, ws, out.reshape(-1))
            self.last_path = "serial"
        else:
            self._timed("frame", (K.frame_serial, K.frame_parallel), work, self._args(ws, out.reshape(-1)))
        return out

    def batch(self, weights, *, out: np.ndarray | None = None) -> np.ndarray:
        """Positions of T frames.

        A batch of at least 8 frames runs the tile kernel: blocks of 16 frames, each stored 16-component
        delta tile read once per block and multiplied into all 16 frames' register accumulators, shapes
        whose weight is zero in a whole block skipped. It reads the compact deltas (times their scale, as
        float32: a 6 MB copy on ICT, built on the first such batch), so it agrees with ``frame`` to float32
        accumulation and stays within ``max_error``. Shorter batches run the sparse per-frame kernel
        (zero weights skipped per frame).

        Parameters
        ----------
        weights : array_like of shape (T, N)
        out : ndarray of shape (T, V, 3), float32, C-contiguous, optional

        Returns
        -------
        positions : ndarray of shape (T, V, 3), float32, model units
        """
        from . import _rebuild_kernels as K

        w = _check_weights(weights, self.n_expressions, allow_batch=True)
        if w.ndim != 2:
            raise FacebankError(f"Rebuilder.batch: weights must have shape (T, {self.n_expressions}), "
                                f"got {w.shape}")
        t = w.shape[0]
        out = self._check_out(out, (t, self.n_vertices, 3))
        if t >= _TILE_MIN_FRAMES:
            self._batch_tiles(w, out.reshape(t, -1))
            return out
        work = int(self._shape_comps @ np.count_nonzero(w, axis=0))
        ws = np.ascontiguousarray((w * self.scale).astype(np.float32))
        if work < _PARALLEL_MIN_WORK or self.threads == 1:
            self._run(K.batch_serial, ws, out.reshape(t, -1), _BLOCK)
            self.last_path = "serial"
        else:
            self._timed("batch", (K.batch_serial, K.batch_parallel), work,
                        self._args(ws, out.reshape(t, -1), _BLOCK))
        return out

    def vertices(self, weights, idx) -> np.ndarray:
        """Exact positions of a vertex subset, accumulated in float64 from the bank's own deltas.

        For rigid attachments (eyes, teeth, props) that need a few vertices without the full rebuild.

        Parameters
        ----------
        weights : array_like of shape (N,) or (T, N)
        idx : array_like of int, shape (K,)
            Vertex indices, 0 <= idx < V.

        Returns
        -------
        positions : ndarray of shape (K, 3) or (T, K, 3), float32, model units
        """
        w = _check_weights(weights, self.n_expressions, allow_batch=True)
        ix = np.asarray(idx)
        if ix.ndim != 1 or not (ix.size == 0 or np.issubdtype(ix.dtype, np.integer)):
            raise FacebankError(f"Rebuilder.vertices: idx must be a 1-D integer array, "
                                f"got shape {ix.shape} dtype {ix.dtype}")
        if ix.size and (ix.min() < 0 or ix.max() >= self.n_vertices):
            bad = int(ix[(ix < 0) | (ix >= self.n_vertices)][0])
            raise FacebankError(f"Rebuilder.vertices: vertex {bad} is outside 0..{self.n_vertices - 1}")
        ix = ix.astype(np.intp)
        d = self.bank.deltas[:, ix].astype(np.float64)                  # (N, K, 3)
        # einsum without optimize runs its own loop: no multi-threaded BLAS call in a per-frame path
        e = np.einsum("...n,nkc->...kc", w, d) + self.bank.neutral[ix]
        return e.astype(np.float32)

    def __repr__(self) -> str:
        return (f"Rebuilder(V={self.n_vertices}, N={self.n_expressions}, storage={self.storage}, "
                f"density={self.density:.3f}, max_error={self.max_error:.3g}, nbytes={self.nbytes})")

    # -- private ------------------------------------------------------------------------------------
    def _tile_layout(self):
        """The batch kernel's float32 copy of the compact deltas, tile by tile (built on first use).

        Tile g is components [16 g, 16 g + 16) of the flat (3V,) frame; the shapes that store it (a run of
        the compact layout covers it) are ``tile_shape[tile_ptr[g]:tile_ptr[g+1]]`` in increasing order,
        their deltas ``tile_data[16 j : 16 j + 16]`` = the compact values times their shape's scale (so a
        batch reads the same deltas as ``frame``: the same ``max_error``), zero past the frame's end.
        """
        if self._tiles is not None:
            return self._tiles
        from . import _rebuild_kernels as K

        lanes = K.LANES
        assert lanes == _TILE                                      # runs start and end on its tiles
        ncomp = 3 * self.n_vertices
        n_tiles = max(1, -(-ncomp // lanes))
        n = self.n_expressions
        # the shape of every run: cs_ptr is ordered (chunk, shape)
        run_shape = np.repeat(np.tile(np.arange(n), (len(self._cs_ptr) - 1) // n if n else 0),
                              np.diff(self._cs_ptr)).astype(np.int64)
        t_first = self._run_start // lanes                       # runs start on a tile
        t_count = -(-self._run_len.astype(np.int64) // lanes)
        tile = np.repeat(t_first.astype(np.int64), t_count)
        first = np.cumsum(t_count) - t_count
        k = np.arange(int(t_count.sum())) - np.repeat(first, t_count)   # tile number within its run
        tile = tile + k
        shape = np.repeat(run_shape, t_count)
        src = np.repeat(self._run_off, t_count) + k * lanes      # first value of the tile in data
        order = np.lexsort((shape, tile))
        tile, shape, src = tile[order], shape[order], src[order]
        vals = np.zeros((len(tile), lanes), np.float32)
        comp = tile[:, None] * lanes + np.arange(lanes)
        inside = comp < ncomp
        idx = src[:, None] + np.arange(lanes)
        vals[inside] = (self._data[idx[inside]].astype(np.float64)
                        * np.broadcast_to(self.scale[shape][:, None], idx.shape)[inside])
        tile_ptr = np.zeros(n_tiles + 1, np.int64)
        np.cumsum(np.bincount(tile, minlength=n_tiles), out=tile_ptr[1:])
        neutral = np.zeros(n_tiles * lanes, np.float32)
        neutral[:ncomp] = self._neutral
        self._tiles = (tile_ptr, shape.astype(np.int32), vals.reshape(-1), neutral,
                       np.bincount(shape, minlength=n).astype(np.int64))
        return self._tiles

    def _batch_tiles(self, w, out2):
        """out2 (T, 3V) by the tile kernel: blocks of FRAMES frames, the shapes zero in a whole block
        skipped."""
        from . import _rebuild_kernels as K

        tile_ptr, tile_shape, tile_data, neutral, shape_tiles = self._tile_layout()
        t, n = w.shape
        nf = K.FRAMES
        nb = -(-t // nf)
        wp = np.zeros((nb * nf, n), np.float32)
        wp[:t] = w
        wp = wp.reshape(nb, nf, n)
        active = (wp != 0).any(axis=1)
        wb = np.ascontiguousarray(wp.transpose(0, 2, 1)).reshape(nb, n * nf)
        work = int(shape_tiles @ active.sum(axis=0)) * nf * K.LANES
        args = (wb, active.view(np.uint8), tile_ptr, tile_shape, tile_data, neutral, out2.reshape(-1), t,
                out2.shape[1], _TILE_GROUP)
        if work < _PARALLEL_MIN_WORK or self.threads == 1:
            self._run_args(K.tiles_serial, args)
            self.last_path = "serial"
        else:
            self._timed("tiles", (K.tiles_serial, K.tiles_parallel), work, args)

    def _timed(self, key, kernels, work, args):
        """Run the serial or the parallel kernel, whichever has been faster per unit of work lately."""
        import time

        st = self._stats.setdefault(key, [None, None, 0])   # seconds per component: serial, parallel; calls
        st[2] += 1
        if st[0] is None or st[1] is None:
            pick = 0 if st[0] is None else 1
        else:
            pick = int(st[1] < st[0])
            if st[2] % _EXPLORE == 0:
                pick = 1 - pick
        t0 = time.perf_counter()
        self._run_args(kernels[pick], args)
        sec = (time.perf_counter() - t0) / work
        if (key, pick) not in self._warm:
            # the first call of each kernel pays for compiling or loading it and for starting threads
            # (~1 s against ~30 ms for a 1000-frame batch): not a sample, or the EMA below would keep a
            # batch on the other kernel for many calls
            self._warm.add((key, pick))
            self.last_path = ("serial", "parallel")[pick]
            return
        # a faster sample is taken at once; a slower one moves the estimate by _EMA only (one preempted call)
        st[pick] = sec if st[pick] is None or sec < st[pick] else (1 - _EMA) * st[pick] + _EMA * sec
        self.last_path = ("serial", "parallel")[pick]

    def _run(self, kern, ws, out_flat, *extra):
        self._run_args(kern, self._args(ws, out_flat, *extra))

    def _args(self, ws, out_flat, *extra):
        return (ws, self._neutral, self.chunk, self.n_vertices, self._cs_ptr, self._run_start,
                self._run_len, self._run_off, self._data, out_flat) + extra

    def _run_args(self, kern, args):
        if self.threads is None:
            kern(*args)
            return
        import numba

        prev = numba.get_num_threads()
        numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))
        try:
            kern(*args)
        finally:
            numba.set_num_threads(prev)

    @staticmethod
    def _check_out(out, shape):
        if out is None:
            return np.empty(shape, np.float32)
        if not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float32 \
                or not out.flags.c_contiguous or not out.flags.writeable:
            got = (f"shape {out.shape} dtype {out.dtype}" if isinstance(out, np.ndarray)
                   else type(out).__name__)
            raise FacebankError(f"Rebuilder: out must be a writeable C-contiguous float32 array of shape "
                                f"{shape}, got {got}")
        return out


def _check_weights(weights, n: int, *, allow_batch: bool) -> np.ndarray:
    try:
        w = np.asarray(weights, dtype=np.float64)
    except (TypeError, ValueError):
        raise FacebankError(f"weights must be numeric, got {type(weights).__name__}") from None
    if w.ndim == 0 or w.ndim > (2 if allow_batch else 1) or w.shape[-1] != n:
        want = f"({n},) or (T, {n})" if allow_batch else f"({n},)"
        raise FacebankError(f"weights must have shape {want}, got {w.shape}")
    if not np.isfinite(w).all():
        bad = np.argwhere(~np.isfinite(w))[0]
        raise FacebankError(f"weights: non-finite value at index {tuple(int(b) for b in bad)}")
    return w


def _select(deltas: np.ndarray, wmax: np.ndarray, tol: float, block: int = 4096):
    """Choose which (shape, vertex) deltas to store and how.

    Returns keep (N, V) bool, stored (N, V, 3) int16 or float32 (the values the kernels will multiply by
    ``scale``), scale (N,) float64 and the storage name.

    Per vertex, deltas are dropped smallest first while sum_i wmax_i |stored_i - xi_i| stays <= tol in all
    three components. Rounding x to the nearest multiple of s never errs by more than |x| (below s/2 it
    rounds to 0), so storing a delta is never worse than dropping it: gaps filled later stay in the bound.
    """
    n, v, _ = deltas.shape
    maxabs = np.abs(deltas).max(axis=(1, 2)) if v else np.zeros(n)
    scale = np.where(maxabs > 0, maxabs / _INT16_MAX, 1.0)
    for storage in ("int16", "float32"):
        if storage == "float32" or tol == 0.0:
            storage = "float32"
            scale = np.ones(n)
        keep = np.zeros((n, v), bool)
        stored = np.zeros((n, v, 3), np.int16 if storage == "int16" else np.float32)
        ok = True
        for b0 in range(0, v, block):
            d = deltas[:, b0:b0 + block].astype(np.float64)                 # (N, B, 3)
            if storage == "int16":
                q = np.rint(d / scale[:, None, None])
                e_keep = np.abs(q * scale[:, None, None] - d) * wmax[:, None, None]
            else:
                q = d
                e_keep = np.zeros_like(d)
            e_drop = np.abs(d) * wmax[:, None, None]
            mag = np.abs(d).max(-1)                                          # (N, B)
            nz = mag > 0
            base = e_keep.sum(0)                                             # (B, 3): everything kept
            if (base > tol).any():
                ok = False
                break
            order = np.argsort(np.where(nz, mag, -1.0), axis=0, kind="stable")
            change = np.take_along_axis(e_drop - e_keep, order[:, :, None], axis=0)
            total = base[None] + np.cumsum(change, axis=0)                   # dropping the first k+1
            fits = (total <= tol).all(-1)
            last = np.where(fits, np.arange(n)[:, None], -1).max(0) if n else np.full(d.shape[1], -1)
            rank = np.empty_like(order)
            np.put_along_axis(rank, order, np.arange(n)[:, None], axis=0)
            kb = (rank > last[None]) & nz
            keep[:, b0:b0 + block] = kb
            stored[:, b0:b0 + block] = q.astype(stored.dtype)
        if ok:
            return keep, stored, scale, storage
    raise AssertionError("float32 storage always fits")  # pragma: no cover


def _pack(keep: np.ndarray, stored: np.ndarray, chunk: int):
    """Runs of kept tiles, ordered (chunk, shape), and the stored values they cover.

    A tile is _TILE consecutive components of the flat (3V,) frame; a tile of shape i is stored when it holds
    a component of a kept vertex. Runs of stored tiles (gaps of at most _MAX_GAP tiles bridged) are split at
    chunk boundaries. Fixed-width tiles let the kernels' inner loop be one vector operation without a
    scalar tail; the extra components they store are rounded true deltas, which never add error.
    Returns the run tables, the data, the components per shape and the final (N, V) stored mask.
    """
    n, v = keep.shape
    ncomp = 3 * v
    n_tiles = -(-ncomp // _TILE)
    tiles_per_chunk = chunk * 3 // _TILE
    n_chunks = max(1, -(-v // chunk))
    k3 = np.zeros((n, n_tiles * _TILE), bool)
    k3[:, :ncomp] = np.repeat(keep, 3, axis=1)
    tile_on = k3.reshape(n, n_tiles, _TILE).any(-1)                    # (N, n_tiles)
    shapes, starts, lens = [], [], []
    for i in range(n):
        k = tile_on[i]
        if not k.any():
            continue
        edges = np.diff(np.concatenate([[0], k.view(np.int8), [0]]))
        a = np.flatnonzero(edges == 1)
        b = np.flatnonzero(edges == -1)
        if len(a) > 1:
            bridge = (a[1:] - b[:-1]) <= _MAX_GAP
            a = a[np.concatenate([[True], ~bridge])]
            b = b[np.concatenate([~bridge, [True]])]
        cuts = [np.arange((x // tiles_per_chunk + 1) * tiles_per_chunk, y, tiles_per_chunk)
                for x, y in zip(a, b)]
        sa = np.concatenate([np.concatenate([[x], c]) for x, c in zip(a, cuts)])
        sb = np.concatenate([np.concatenate([c, [y]]) for y, c in zip(b, cuts)])
        shapes.append(np.full(len(sa), i))
        starts.append(sa)
        lens.append(sb - sa)
    if shapes:
        shape = np.concatenate(shapes)
        start = np.concatenate(starts)
        length = np.concatenate(lens)
    else:
        shape = start = length = np.zeros(0, np.int64)
    chunk_of = start // tiles_per_chunk
    order = np.lexsort((start, shape, chunk_of))
    shape, start, length, chunk_of = shape[order], start[order], length[order], chunk_of[order]
    counts = np.bincount(chunk_of * n + shape, minlength=n_chunks * n)
    cs_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    c0 = start * _TILE
    c1 = np.minimum((start + length) * _TILE, ncomp)                    # the last tile may be short
    run_start = c0.astype(np.int32)
    run_len = (c1 - c0).astype(np.int32)
    run_off = np.cumsum(run_len, dtype=np.int64) - run_len
    total = int(run_len.sum())
    within = np.arange(total) - np.repeat(run_off, run_len)
    comp = np.repeat(c0, run_len) + within                             # component index in the frame
    src = np.repeat(shape.astype(np.int64) * ncomp, run_len) + comp
    data = np.ascontiguousarray(stored.reshape(-1)[src])
    shape_comps = np.bincount(shape, weights=run_len, minlength=n).astype(np.int64)
    final = np.zeros((n, v), bool)
    final.reshape(-1)[np.repeat(shape.astype(np.int64) * v, run_len) + comp // 3] = True
    return cs_ptr, run_start, run_len, run_off, data, shape_comps, final


def _errors(deltas, stored, scale, keep, wmax, block: int = 4096):
    """Worst-case rebuilt error per vertex component (V, 3) and max error per stored shape (N,)."""
    n, v, _ = deltas.shape
    err = np.zeros((v, 3))
    shape_err = np.zeros(n)
    for b0 in range(0, v, block):
        d = deltas[:, b0:b0 + block].astype(np.float64)
        e = np.abs(np.where(keep[:, b0:b0 + block, None],
                            stored[:, b0:b0 + block] * scale[:, None, None], 0.0) - d)
        if d.size:
            shape_err = np.maximum(shape_err, e.max(axis=(1, 2)))
        err[b0:b0 + block] = (e * wmax[:, None, None]).sum(0)
    return err, shape_err
