"""Rebuild: the compact Rebuilder against the dense float64 reference, on random banks and on ICT."""

from __future__ import annotations

import numpy as np
import pytest

from facebank import Bank, FacebankError
from facebank.rebuild import DEFAULT_TOLERANCE, Rebuilder, rebuild


def random_bank(seed=0, n=9, v=700, *, sparse=0.6, lo=None, hi=None) -> Bank:
    """A bank whose deltas are zero on a random `sparse` fraction, with some tiny values and a zero shape."""
    rng = np.random.default_rng(seed)
    neutral = rng.uniform(-10, 10, (v, 3)).astype(np.float32)
    deltas = rng.normal(0, 0.5, (n, v, 3))
    # zeros and tiny deltas come in patches of 20 vertices, as on a real face
    patch = np.repeat(rng.random((n, -(-v // 20))), 20, axis=1)[:, :v]
    deltas[patch < sparse] = 0.0
    tiny = (patch >= sparse) & (patch < sparse + 0.1)
    deltas[tiny] *= 1e-4                          # below the default tolerance: candidates for dropping
    # contiguous regions, as real shapes have: shape 1 only moves the first third of the vertices
    deltas[1, v // 3:] = 0.0
    deltas[2] = 0.0                               # a shape that moves nothing
    return Bank(names=tuple(f"e{i}" for i in range(n)), neutral=neutral, deltas=deltas.astype(np.float32),
                face_sizes=np.array([3]), face_vertices=np.array([0, 1, 2]), lo=lo, hi=hi)


def exact(bank, w):
    """float64 reference, not rounded to float32 (to measure errors below float32 resolution)."""
    w = np.asarray(w, np.float64)
    return bank.neutral.astype(np.float64) + np.tensordot(w, bank.deltas.astype(np.float64), axes=(-1, 0))


# float32 rounding of positions of magnitude <= ~15 plus float32 accumulation
F32 = 1e-5


@pytest.fixture(scope="module")
def bank():
    return random_bank()


@pytest.fixture(scope="module")
def rb(bank):
    return Rebuilder(bank)


def test_reference_matches_float64(bank):
    rng = np.random.default_rng(1)
    w = rng.uniform(-1, 1, bank.n_expressions)
    e = rebuild(bank, w)
    assert e.shape == (bank.n_vertices, 3) and e.dtype == np.float32
    np.testing.assert_allclose(e, exact(bank, w), atol=F32, rtol=0)
    manual = bank.neutral.astype(np.float64) + sum(w[i] * bank.deltas[i].astype(np.float64)
                                                   for i in range(bank.n_expressions))
    np.testing.assert_allclose(e, manual, atol=F32, rtol=0)


def test_compaction_reports_its_error(bank, rb):
    assert rb.tolerance == DEFAULT_TOLERANCE
    assert 0 < rb.max_error <= rb.tolerance
    assert rb.storage == "int16"
    assert rb.density < 0.4                       # zeros (60%) and tiny deltas (10%) are not stored
    assert rb.nbytes < bank.deltas.nbytes / 4
    assert rb.shape_error.shape == (bank.n_expressions,)
    assert rb.shape_error[2] == 0.0               # the empty shape
    assert np.all(rb.shape_error <= rb.max_error)


@pytest.mark.parametrize("seed", range(6))
def test_frame_within_tolerance(bank, rb, seed):
    rng = np.random.default_rng(seed)
    w = rng.uniform(0, 1, bank.n_expressions)
    w[rng.random(bank.n_expressions) < 0.5] = 0.0
    e = rb.frame(w)
    assert e.shape == (bank.n_vertices, 3) and e.dtype == np.float32
    err = np.abs(e - exact(bank, w)).max()
    assert err <= rb.max_error + F32


def test_worst_case_weights_reach_at_most_the_bound(bank, rb):
    # all weights at their bound 1: every dropped delta and every rounding contributes
    w = np.ones(bank.n_expressions)
    assert np.abs(rb.frame(w) - exact(bank, w)).max() <= rb.max_error + F32


def test_negative_weights(bank):
    b = bank.with_bounds(lo=-np.ones(bank.n_expressions))
    r = Rebuilder(b)
    w = np.random.default_rng(3).uniform(-1, 1, b.n_expressions)
    assert np.abs(r.frame(w) - exact(b, w)).max() <= r.max_error + F32


def test_wider_bounds_tighten_the_compaction(bank):
    # weights allowed up to 4 must still be within tolerance: fewer deltas may be dropped
    wide = Rebuilder(bank.with_bounds(hi=np.full(bank.n_expressions, 4.0)))
    assert wide.max_error <= wide.tolerance
    w = np.full(bank.n_expressions, 4.0)
    assert np.abs(wide.frame(w) - exact(bank, w)).max() <= wide.max_error + 4 * F32


def test_zero_weight_shapes_are_skipped(bank, rb):
    w = np.zeros(bank.n_expressions)
    np.testing.assert_array_equal(rb.frame(w), bank.neutral)
    w[4] = 0.7
    e = rb.frame(w)
    moved = np.any(bank.deltas[4] != 0, axis=1)
    # only the vertices shape 4 moves can change, and they match that one shape
    np.testing.assert_array_equal(e[~moved], bank.neutral[~moved])
    assert np.abs(e - exact(bank, w)).max() <= rb.max_error + F32


def _garbage_bank():
    """A random bank whose shape 0 has huge deltas: it must contribute nothing at weight 0."""
    b = random_bank(5)
    d = b.deltas.copy()
    d[0] = 1e6
    return b.with_expressions(b.names, d)


def test_zero_weight_skips_garbage_shape():
    # a shape with huge deltas must contribute nothing, not 0 * huge with rounding, when its weight is 0
    b = _garbage_bank()
    r = Rebuilder(b)
    w = np.zeros(b.n_expressions)
    w[3] = 0.5
    assert np.abs(r.frame(w) - exact(b, w)).max() <= r.max_error + F32


def test_out_argument(bank, rb):
    w = np.random.default_rng(7).uniform(0, 1, bank.n_expressions)
    out = np.full((bank.n_vertices, 3), np.nan, np.float32)
    got = rb.frame(w, out=out)
    assert got is out
    np.testing.assert_array_equal(out, rb.frame(w))
    outb = np.full((3, bank.n_vertices, 3), np.nan, np.float32)
    assert rb.batch(np.tile(w, (3, 1)), out=outb) is outb
    np.testing.assert_array_equal(outb[1], out)


@pytest.mark.parametrize("t", [1, 7, 8, 9, 50])
def test_batch_equals_per_frame(bank, rb, t):
    rng = np.random.default_rng(t)
    w = rng.uniform(0, 1, (t, bank.n_expressions))
    w[rng.random(w.shape) < 0.6] = 0.0
    e = rb.batch(w)
    assert e.shape == (t, bank.n_vertices, 3) and e.dtype == np.float32
    for k in range(t):
        np.testing.assert_allclose(e[k], rb.frame(w[k]), atol=F32, rtol=0)
    assert np.abs(e - exact(bank, w)).max() <= rb.max_error + F32
    np.testing.assert_allclose(rebuild(bank, w), exact(bank, w), atol=F32, rtol=0)


def test_vertices_is_exact_and_matches_frame(bank, rb):
    rng = np.random.default_rng(11)
    w = rng.uniform(0, 1, bank.n_expressions)
    idx = np.array([0, 5, 5, bank.n_vertices - 1, 123])
    got = rb.vertices(w, idx)
    assert got.shape == (5, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, exact(bank, w)[idx], atol=F32, rtol=0)
    np.testing.assert_allclose(got, rb.frame(w)[idx], atol=rb.max_error + F32, rtol=0)
    wt = rng.uniform(0, 1, (4, bank.n_expressions))
    np.testing.assert_allclose(rb.vertices(wt, idx), exact(bank, wt)[:, idx], atol=F32, rtol=0)
    assert rb.vertices(w, np.array([], int)).shape == (0, 3)


@pytest.mark.parametrize("threads", [1, 2])
def test_threads_give_the_same_answer(bank, rb, threads):
    w = np.random.default_rng(2).uniform(0, 1, (5, bank.n_expressions))
    r = Rebuilder(bank, threads=threads)
    np.testing.assert_array_equal(r.batch(w), rb.batch(w))
    np.testing.assert_array_equal(r.frame(w[0]), rb.frame(w[0]))


def test_parallel_and_serial_frame_kernels_agree(bank, rb):
    from facebank import _rebuild_kernels as K

    w = (np.random.default_rng(4).uniform(0, 1, bank.n_expressions) * rb.scale).astype(np.float32)
    outs = []
    for kern in (K.frame_serial, K.frame_parallel):
        out = np.empty(3 * bank.n_vertices, np.float32)
        rb._run(kern, w, out)
        outs.append(out)
    np.testing.assert_array_equal(*outs)


def test_tolerance_zero_is_float32_exact(bank):
    r = Rebuilder(bank, tolerance=0)
    assert r.storage == "float32" and r.max_error == 0.0
    w = np.random.default_rng(9).uniform(0, 1, bank.n_expressions)
    np.testing.assert_allclose(r.frame(w), exact(bank, w), atol=F32, rtol=0)
    # only exact zeros are left out
    assert r.density == pytest.approx(np.any(bank.deltas != 0, axis=2).mean(), abs=0.05)


def test_tight_tolerance_falls_back_to_float32(bank):
    r = Rebuilder(bank, tolerance=1e-6)
    assert r.storage == "float32" and r.max_error <= 1e-6
    loose = Rebuilder(bank, tolerance=0.5)
    assert loose.storage == "int16" and loose.max_error <= 0.5 and loose.density < Rebuilder(bank).density


def test_large_random_bank_uses_runs_across_chunks():
    # more vertices than one chunk, long runs split at chunk boundaries
    b = random_bank(12, n=6, v=2000, sparse=0.2)
    r = Rebuilder(b)
    w = np.random.default_rng(0).uniform(0, 1, (9, 6))
    assert np.abs(r.batch(w) - exact(b, w)).max() <= r.max_error + F32
    assert np.abs(r.frame(w[0]) - exact(b, w[0])).max() <= r.max_error + F32


def test_bad_input_messages(bank, rb):
    n, v = bank.n_expressions, bank.n_vertices
    with pytest.raises(FacebankError, match=rf"weights must have shape \({n},\), got \({n + 1},\)"):
        rb.frame(np.zeros(n + 1))
    with pytest.raises(FacebankError, match=rf"weights must have shape \(T, {n}\), got \({n},\)"):
        rb.batch(np.zeros(n))
    with pytest.raises(FacebankError, match=r"non-finite value at index \(3,\)"):
        rb.frame(np.where(np.arange(n) == 3, np.nan, 0.0))
    with pytest.raises(FacebankError, match=rf"out must be .* shape \({v}, 3\), got shape \({v}, 3\) dtype float64"):
        rb.frame(np.zeros(n), out=np.zeros((v, 3)))
    with pytest.raises(FacebankError, match=rf"vertex {v} is outside 0..{v - 1}"):
        rb.vertices(np.zeros(n), [0, v])
    with pytest.raises(FacebankError, match="idx must be a 1-D integer array"):
        rb.vertices(np.zeros(n), [0.5])
    with pytest.raises(FacebankError, match="tolerance must be a finite number >= 0, got -1"):
        Rebuilder(bank, tolerance=-1)
    with pytest.raises(FacebankError, match="threads must be a positive integer, got 0"):
        Rebuilder(bank, threads=0)
    with pytest.raises(FacebankError, match="expected a Bank, got ndarray"):
        Rebuilder(bank.deltas)


def _has_load_bank() -> bool:
    import facebank

    return hasattr(facebank, "load_bank")


@pytest.mark.skipif(not _has_load_bank(), reason="facebank.load_bank not available yet")
def test_ict_full_head(ict_bank):
    b = ict_bank
    assert (b.n_vertices, b.n_expressions) == (26719, 57)
    r = Rebuilder(b)
    assert r.max_error <= DEFAULT_TOLERANCE and r.storage == "int16"
    assert r.density < 0.35                       # 43% of the deltas are non-zero, 23% above 0.01 mm
    rng = np.random.default_rng(0)
    w = np.zeros((4, b.n_expressions))
    for k in range(3):                            # realistic: a few active shapes a frame
        on = rng.choice(b.n_expressions, 12, replace=False)
        w[k, on] = rng.uniform(0, 1, 12)
    w[3] = rng.uniform(0, 1, b.n_expressions)     # everything at once
    ref = exact(b, w)
    assert np.abs(r.batch(w) - ref).max() <= r.max_error + 1e-5
    wt = np.concatenate([np.repeat(w, 5, axis=0), w[:1]])   # 21 frames: the tile kernel
    assert np.abs(r.batch(wt) - exact(b, wt)).max() <= r.max_error + 1e-5
    for k in range(4):
        assert np.abs(r.frame(w[k]) - ref[k]).max() <= r.max_error + 1e-5
    idx = np.arange(0, b.n_vertices, 997)
    np.testing.assert_allclose(r.vertices(w[0], idx), ref[0, idx], atol=1e-5, rtol=0)


def test_adaptive_threading_tries_both_kernels_and_agrees(bank, monkeypatch):
    import facebank.rebuild as R

    monkeypatch.setattr(R, "_PARALLEL_MIN_WORK", 0)
    r = Rebuilder(bank)
    serial = Rebuilder(bank, threads=1)
    rng = np.random.default_rng(8)
    used = set()
    for _ in range(2 * R._EXPLORE + 2):
        w = rng.uniform(0, 1, bank.n_expressions)
        np.testing.assert_array_equal(r.frame(w), serial.frame(w))
        used.add(r.last_path)
    assert used == {"serial", "parallel"}
    s, p, calls = r._stats["frame"]
    assert s > 0 and p > 0 and calls == 2 * R._EXPLORE + 2
    wt = rng.uniform(0, 1, (10, bank.n_expressions))
    for _ in range(3):
        np.testing.assert_array_equal(r.batch(wt), serial.batch(wt))


@pytest.mark.parametrize("threads", [1, None])
@pytest.mark.parametrize("t", [8, 16, 37])
def test_tile_batch_path(bank, monkeypatch, threads, t):
    # T a multiple of the 16-frame block or not; 3V = 2100 is not a multiple of the 16-component tile
    import facebank.rebuild as R

    assert (3 * bank.n_vertices) % 16 != 0
    r = Rebuilder(bank, threads=threads)
    rng = np.random.default_rng(13 + t)
    w = rng.uniform(-1, 1, (t, bank.n_expressions))
    w[rng.random(w.shape) < 0.3] = 0.0
    out = np.full((t, bank.n_vertices, 3), np.nan, np.float32)
    assert r.batch(w, out=out) is out
    assert r.last_path in ("serial", "parallel")
    assert np.abs(out - exact(bank, w)).max() <= r.max_error + F32
    for k in (0, t - 1):                               # the same stored deltas as the frame kernel
        np.testing.assert_allclose(out[k], r.frame(w[k]), atol=F32, rtol=0)
    monkeypatch.setattr(R, "_TILE_MIN_FRAMES", 10**9)   # force the sparse batch kernel
    np.testing.assert_allclose(r.batch(w), out, atol=F32, rtol=0)


def test_tile_batch_zero_frames_and_zero_blocks():
    # frames with every weight zero are the neutral exactly; a shape zero over a whole 16-frame block is
    # skipped there (a garbage shape at weight 0 contributes nothing) and used in the next block
    b = _garbage_bank()
    r = Rebuilder(b)
    rng = np.random.default_rng(3)
    w = rng.uniform(0, 1, (40, b.n_expressions))
    w[:, 0] = 0.0
    w[:16, 5] = 0.0                                   # shape 5 off in block 0, on in blocks 1 and 2
    w[[3, 17, 39]] = 0.0
    e = r.batch(w)
    for k in (3, 17, 39):
        np.testing.assert_array_equal(e[k], b.neutral)
    assert np.abs(e - exact(b, w)).max() <= r.max_error + F32
    assert np.abs(r.batch(np.zeros((9, b.n_expressions))) - b.neutral).max() == 0.0


@pytest.mark.parametrize("v", [3, 5, 16, 32, 1500])
def test_tile_batch_frame_lengths(v):
    # 3V below one tile, exactly whole tiles (v = 16, 32), more than one work item of tiles (v = 1500)
    import facebank.rebuild as R

    assert 3 * 1500 > 16 * R._TILE_GROUP
    b = random_bank(21, n=5, v=v, sparse=0.3)
    r = Rebuilder(b)
    w = np.random.default_rng(v).uniform(0, 1, (19, 5))
    out = np.full((19, v, 3), np.nan, np.float32)
    r.batch(w, out=out)
    assert np.abs(out - exact(b, w)).max() <= r.max_error + F32


def test_tile_batch_one_expression():
    rng = np.random.default_rng(4)
    b = Bank(names=("a",), neutral=rng.uniform(-1, 1, (1500, 3)).astype(np.float32),
             deltas=rng.normal(0, 0.3, (1, 1500, 3)).astype(np.float32), face_sizes=np.array([3]),
             face_vertices=np.array([0, 1, 2]))
    r = Rebuilder(b)
    w = rng.uniform(-1, 1, (20, 1))
    assert np.abs(r.batch(w) - exact(b, w)).max() <= r.max_error + F32


def test_tile_batch_threads_agree_exactly(bank):
    w = np.random.default_rng(22).uniform(0, 1, (45, bank.n_expressions))
    a = Rebuilder(bank, threads=1).batch(w)
    np.testing.assert_array_equal(Rebuilder(bank, threads=2).batch(w), a)
    np.testing.assert_array_equal(Rebuilder(bank).batch(w), a)


def test_tile_batch_neutral_far_from_origin():
    # the tile kernel adds the neutral last, after the float32 sum of the deltas: within a float32 sum of
    # N+1 terms also 100 units away from the origin
    b = random_bank(5, n=12, v=900, sparse=0.3)
    b = Bank(names=b.names, neutral=(b.neutral + 100.0).astype(np.float32), deltas=b.deltas,
             face_sizes=b.face_sizes, face_vertices=b.face_vertices)
    r = Rebuilder(b, tolerance=0)
    rng = np.random.default_rng(2)
    w = rng.uniform(0, 1, (16 * 3 + 7, b.n_expressions))
    got = r.batch(w)
    ref = exact(b, w)
    terms = np.abs(b.neutral.astype(np.float64)) + np.tensordot(np.abs(w), np.abs(b.deltas.astype(np.float64)),
                                                               axes=(-1, 0))
    bound = (b.n_expressions + 2) * np.finfo(np.float32).eps * terms   # a float32 sum of N+1 terms, rounded
    assert (np.abs(got - ref) <= bound).all()
