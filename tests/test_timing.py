"""Per-shape timing (facebank.timing, ``[filter.shapes]``, ``SolveOptions.shape_hz``): the table's rules, the
per-marker filters it sets offline and live, its errors, and the blink it lets through (benchmarks/timing.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from facebank import FacebankError
from facebank.character import load_character
from facebank.filter import ConstantVelocityKalman, OneEuro, lowpass, lowpass_curves
from facebank.options import SolveOptions
from facebank.take import Take
from facebank.timing import NOTICEABLE, ShapeTiming, match_shapes

from test_character import bank_dir, marker_tables, write  # noqa: F401 - bank_dir is a fixture

REPO = Path(__file__).resolve().parents[1]
NAMES = ("eyeBlink_L", "eyeBlink_R", "jawOpen", "mouthSmile_L", "mouthSmile_R", "mouthClose")


# ---- the table's rules ----------------------------------------------------------------------------

def test_exact_names_beat_globs_and_longer_globs_beat_shorter():
    hz = match_shapes([("*", 6.0), ("mouth*", 4.0), ("mouthSmile_*", 3.0), ("mouthClose", 9.0)], NAMES)
    np.testing.assert_array_equal(hz, [6, 6, 6, 3, 3, 9])
    hz = match_shapes([("eyeBlink_?", 15.0)], NAMES)
    assert hz[:2].tolist() == [15, 15] and np.isnan(hz[2:]).all()
    # a sub-bank's "<region>.<expression>" matches on the expression too
    assert match_shapes([("eyeBlink_*", 12.0)], ("eyes.eyeBlink_L", "mouth.jawOpen"))[0] == 12


@pytest.mark.parametrize("table, message", [
    ([("eyeBlnk_*", 15.0)], r'here\."eyeBlnk_\*": matches no expression'),
    ([("eyeBlink", 15.0)], r'here\."eyeBlink": unknown expression \(did you mean "eyeBlink_[LR]"\?\)$'),
    ([("mouth*", 0.0)], r'here\."mouth\*": the cutoff must be a number > 0 \(Hz\), got 0.0'),
    ([("mouth*", -3)], r'here\."mouth\*": the cutoff must be a number > 0'),
    ([("mouthS*", 4.0), ("*mile_L", 5.0)], r'mouthSmile_L is matched by "mouthS\*" \(4 Hz\) and "\*mile_L" \(5 Hz\)'),
])
def test_bad_tables_name_the_entry(table, message):
    with pytest.raises(FacebankError, match=message):
        match_shapes(table, NAMES, where="here")


def _design(motion: np.ndarray) -> np.ndarray:
    """(N, K) motion magnitudes along x -> a design (K*3, N), marker-major rows."""
    n, k = motion.shape
    a = np.zeros((n, k, 3))
    a[:, :, 0] = motion
    return a.reshape(n, -1).T


def test_markers_take_the_fastest_shape_that_moves_them_and_slow_shapes_are_smoothed():
    # markers: lid, chin, corner, brow; shapes: blink (lid, a trace at the chin), jaw (chin, corner),
    # smile (corner), brow (brow, lid), and one that moves nothing
    motion = np.array([[1.0, 0.5 * NOTICEABLE, 0, 0],
                       [0, 1.0, 0.5, 0],
                       [0, 0, 1.0, 0],
                       [0.3, 0, 0, 1.0],
                       [0, 0, 0, 0]])
    names = ("blink", "jaw", "smile", "brow", "ghost")
    t = ShapeTiming.prepare([("blink", 15.0), ("smile", 4.0)], names, _design(motion), 3, 6.0)
    np.testing.assert_array_equal(t.shape_hz, [15, 6, 4, 6, 6])
    np.testing.assert_array_equal(t.marker_hz, [15, 6, 6, 6])  # the blink's trace at the chin is not noticed
    np.testing.assert_array_equal(t.smooth, [False, False, True, True, False])  # brow shares the fast lid
    np.testing.assert_array_equal(t.marker_speed, [2.5, 1, 1, 1])
    np.testing.assert_array_equal(t.take_cutoffs(["m2", "Head", "m0"], ["m0", "m1", "m2", "m3"]), [6, 6, 15])


# ---- the filters it drives ------------------------------------------------------------------------

def test_lowpass_per_marker_equals_one_lowpass_per_cutoff():
    rng = np.random.default_rng(0)
    pos = np.cumsum(rng.normal(size=(300, 3, 3)), axis=0)
    pos[40:50, 1] = np.nan
    take = Take(names=("a", "b", "c"), positions=pos.astype(np.float32), rate=60.0)
    out = lowpass(take, np.array([4.0, 15.0, 4.0]))
    np.testing.assert_array_equal(out.positions[:, [0, 2]], lowpass(take.select(["a", "c"]), 4.0).positions)
    np.testing.assert_array_equal(out.positions[:, 1], lowpass(take.select(["b"]), 15.0).positions[:, 0])
    with pytest.raises(FacebankError, match=r"cutoff 31 Hz must lie in \(0, 30\)"):
        lowpass(take, np.array([4.0, 31.0, 4.0]))
    w = pos[:, :, 0]
    np.testing.assert_allclose(lowpass_curves(w[:, [0, 2]], np.array([4.0, 4.0]), 60.0),
                               lowpass(take.select(["a", "c"]), 4.0).positions[:, :, 0], atol=1e-3)


@pytest.mark.parametrize("speed", [2.0, 0.5])
def test_one_euro_speed_is_a_time_scale(speed):
    """Marker k at speed s filters a signal as the base filter filters it played s times slower."""
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.normal(size=(200, 2, 3)), axis=0)
    times = np.arange(200) / 60.0
    kw = dict(min_cutoff=1.3, beta=0.2, d_cutoff=0.8)
    fast = OneEuro((2, 3), speed=np.array([speed, 1.0]), **kw).run(x, times)
    np.testing.assert_allclose(fast[:, 0], OneEuro((2, 3), **kw).run(x, times * speed)[:, 0], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(fast[:, 1], OneEuro((2, 3), **kw).run(x, times)[:, 1], rtol=1e-12)


def _response(filt, hz: float, rate: float = 240.0) -> complex:
    """The steady-state complex response of a (1, 1) causal filter to a sine of ``hz`` Hz."""
    t = np.arange(int(20 * rate)) / rate
    x = np.sin(2 * np.pi * hz * t)
    y = filt.run(x[:, None, None], t)[:, 0, 0]
    s = slice(len(t) // 2, None)
    z = np.exp(-2j * np.pi * hz * t[s])
    return complex((y[s] * z).sum() / (x[s] * z).sum())


def test_kalman_speed_scales_its_bandwidth():
    """accel_std s^2: at s times the frequency the filter answers as the base filter does (continuous-time
    natural frequency (q / r dt)^(1/4) times s; 240 Hz keeps the discrete filter close to it)."""
    kw = dict(accel_std=40.0, noise_std=0.5)  # natural frequency ~5.6 Hz at 240 Hz
    base = _response(ConstantVelocityKalman((1, 1), **kw), 5.0)
    fast = _response(ConstantVelocityKalman((1, 1), speed=np.array([2.0]), **kw), 10.0)
    plain = _response(ConstantVelocityKalman((1, 1), **kw), 10.0)
    assert abs(fast) == pytest.approx(abs(base), rel=0.05)
    assert np.angle(fast) == pytest.approx(np.angle(base), rel=0.12)
    assert abs(np.angle(plain) - np.angle(base)) > 0.3  # the unscaled filter lags far more
    with pytest.raises(FacebankError, match="speed must be numbers > 0"):
        ConstantVelocityKalman((2, 3), speed=np.array([1.0, 0.0]))


# ---- options and the character file ---------------------------------------------------------------

def test_options_check_the_table():
    o = SolveOptions(lowpass_hz=6, shape_hz={"eyeBlink_*": 15, "mouth*": 4})
    assert o.shape_hz == (("eyeBlink_*", 15.0), ("mouth*", 4.0))
    hash(o)
    with pytest.raises(FacebankError, match="options: shape_hz needs lowpass_hz"):
        SolveOptions(shape_hz={"eyeBlink_*": 15})
    with pytest.raises(FacebankError, match=r'options: shape_hz."mouth\*": the cutoff must be a number > 0'):
        SolveOptions(lowpass_hz=6, shape_hz={"mouth*": 0})
    with pytest.raises(FacebankError, match='options: shape_hz: "a" is given twice'):
        SolveOptions(lowpass_hz=6, shape_hz=[("a", 1.0), ("a", 2.0)])


GRID = """
[bank]
source = "face"
leave_out = ["extra", "blinkHalf_L"]
[filter]
{filter}
{markers}
"""


def _grid(root, bank, filt: str):
    return load_character(write(root, GRID.format(filter=filt, markers=marker_tables(bank))))


SHAPES = 'lowpass_hz = 6\n[filter.shapes]\n'


@pytest.mark.parametrize("filt, message", [
    (SHAPES + '"blnk_*" = 15', r'c.toml: filter\.shapes\."blnk_\*": matches no expression'),
    (SHAPES + '"blink" = 15', r'c.toml: filter\.shapes\."blink": unknown expression \(did you mean "blink_L"'),
    (SHAPES + '"blink_*" = 0', r'c.toml: filter\.shapes\."blink_\*": expected a number > 0, got 0'),
    (SHAPES + '"blink_*" = "fast"', r'c.toml: filter\.shapes\."blink_\*": expected a finite number'),
    ('[filter.shapes]\n"blink_*" = 15', r"c.toml: filter.shapes: needs filter.lowpass_hz"),
    ('lowpass_hz = 6\nshapes = 3', r"c.toml: filter.shapes: expected a table"),
])
def test_bad_shape_tables_name_the_file_and_field(bank_dir, filt, message):
    root, bank = bank_dir
    with pytest.raises(FacebankError, match=message):
        _grid(root, bank, filt)


def _blink_take(bank, character, noise: float, seed: int = 0):
    """Markers of the character driven by a 100 ms blink while the jaw moves slowly, 60 Hz."""
    binding, sb = character.binding(), character.solve_bank()
    t = np.arange(240) / 60.0
    w = np.zeros((len(t), sb.n_expressions))
    w[:, sb.index("jawOpen")] = 0.3 + 0.2 * np.sin(2 * np.pi * 0.4 * t)
    u = (t - 2.0) / 0.1
    w[:, sb.index("blink_L")] = np.where(np.abs(u) < 0.5, 0.5 * (1 + np.cos(2 * np.pi * u)), 0.0)
    neutral = binding.points(sb.neutral)
    pos = neutral + (w @ binding.design(sb).T).reshape(len(t), -1, 3)
    pos = pos + np.random.default_rng(seed).normal(scale=noise, size=pos.shape)
    rest = Take(names=binding.names, positions=neutral[None].astype(np.float32), rate=60.0, units="cm")
    return Take(names=binding.names, positions=pos.astype(np.float32), rate=60.0, units="cm"), rest, neutral


def test_the_character_table_reaches_every_path(bank_dir):
    root, bank = bank_dir
    ch = _grid(root, bank, 'lowpass_hz = 4\ncausal = "one-euro"\nmin_cutoff = 1.0\n'
                           '[filter.shapes]\n"blink_*" = 20\n"smile_*" = 2')
    assert ch.options().shape_hz == (("blink_*", 20.0), ("smile_*", 2.0))
    pipe = ch.pipeline()
    timing = pipe.timing()
    lid = pipe.binding.names.index("lidTop")
    assert timing.marker_hz[lid] == 20 and timing.marker_hz[pipe.binding.names.index("chin")] == 4
    take, rest, neutral = _blink_take(bank, ch, noise=0.0)
    opts = pipe.options.override(neutral=rest, stabilise=())
    glob = SolveOptions(lowpass_hz=4, neutral=rest, stabilise=(), causal="one-euro",
                        causal_params=(("min_cutoff", 1.0),))
    blink = ch.solve_bank().index("blink_L")
    offline = pipe.take(take, opts).weights[:, blink].max()
    assert offline > pipe.take(take, glob).weights[:, blink].max() + 0.1
    # live: the lid marker's filter runs 5 times faster, the smile's weights pass their own low-pass
    stream = pipe.stream(neutral=neutral, options=opts)
    assert stream.filter.speed[lid] == 5 and stream.filter.min_cutoff == 1.0
    assert stream.weight_smoother is not None
    assert [pipe.solve_names()[c] for c in stream._smooth_cols] == [n for n, s in zip(timing.names, timing.smooth) if s]
    live = max(stream.step(take.positions[i], float(take.times[i])).weights[blink] for i in range(take.n_frames))
    ref = pipe.stream(neutral=neutral, options=glob)
    live0 = max(ref.step(take.positions[i], float(take.times[i])).weights[blink] for i in range(take.n_frames))
    assert live > live0 + 0.1
    # no causal filter live: the stream filters nothing, the table included
    bare = pipe.stream(neutral=neutral, options=dataclass_replace(opts, causal="none", causal_params=()))
    assert bare.filter is None and bare.weight_smoother is None


def dataclass_replace(o, **kw):
    import dataclasses

    return dataclasses.replace(o, **kw)


def test_a_table_at_the_base_cutoff_is_the_global_low_pass(bank_dir):
    root, bank = bank_dir
    ch = _grid(root, bank, 'lowpass_hz = 5\n[filter.shapes]\n"*" = 5')
    pipe = ch.pipeline()
    take, rest, _ = _blink_take(bank, ch, noise=0.02)
    per = pipe.take(take, pipe.options.override(neutral=rest, stabilise=())).weights
    glob = pipe.take(take, SolveOptions(lowpass_hz=5, neutral=rest, stabilise=())).weights
    np.testing.assert_array_equal(per, glob)
    with pytest.raises(FacebankError, match=r'synthetic: shape_hz "\*" = 31 Hz must lie below 30 Hz'):
        pipe.take(dataclass_replace(take, source="synthetic"),
                  SolveOptions(lowpass_hz=5, neutral=rest, stabilise=(), shape_hz={"*": 31}))


# ---- the measurement ------------------------------------------------------------------------------

def test_the_blink_gets_through_and_the_jaw_stays_calm(ict_dir):
    """benchmarks/timing.py: per-shape timing raises the blink's peak on every path (offline zero-phase,
    live Kalman and One-Euro) and leaves jawOpen's jitter no worse."""
    spec = importlib.util.spec_from_file_location("facebank_benchmark_timing", REPO / "benchmarks" / "timing.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.measure(seconds=6.0, seed=0)
    by = {(r["path"], r["filter"], r["timing"]): r for r in rows}
    for path, filt in (("offline", "zero-phase"), ("live", "kalman"), ("live", "one-euro")):
        g, p = by[(path, filt, "global")], by[(path, filt, "per-shape")]
        assert p["peak"] > g["peak"], (path, filt, g, p)
        assert p["lag_peak"] <= g["lag_peak"], (path, filt, g, p)
        # within 2 %: the lid markers' extra noise reaches jawOpen through the shared solve at ~0.5 %
        assert p["jaw_jitter"] <= g["jaw_jitter"] * 1.02, (path, filt, g, p)
