"""Per-shape timing on a synthetic blink: one cutoff for all markers vs ``[filter.shapes]``, offline and live.

A bank-driven performance on the ICT-FaceKit bank through the AnimFace character's 41 markers
(``examples/animface-ict-character.toml``: its bank, leave-outs, binding and motion ratios, its ``l1``;
no head motion, so no stabilisation or registration; the neutral is the clean rest face): the jaw and the
smile move slowly (0.3-0.4 Hz) while both eyes blink, each blink a raised cosine of 120 ms full width, peak
1.0; the markers are the bank's bound points plus 0.3 mm Gaussian noise per axis, 60 Hz. Solved through
``FramePipeline`` offline (``take``: zero-phase, ``lowpass_hz = 6``) and live (``stream().step``: the causal
filter), each with one cutoff for every marker ("global") and with the per-shape table ``eyeBlink_* = 15,
mouth* = 4``.
The solve's per-frame smoothness term (the character's ``smoothness = 1``, one mu for every shape and
causal) is left out (``--smoothness`` puts it back): it holds the blink back on its own, whatever the filter.

Per blink (both eyes, mean over blinks): the peak eyeBlink reached, the lag in frames from the true peak
to the solved peak, and the 50 %-rise lag (frames from the true curve's crossing of half its peak to the
solved curve's; "-" where it never gets there); for the mouth, jawOpen's jitter (RMS of its second
difference, weight units per frame^2; the truth's own is ~2e-4) and its RMS error, and mouthSmile_L's jitter
(the table's "mouth*" = 4 smooths it after the solve).

    python benchmarks/timing.py                 # the table
    python benchmarks/timing.py --seconds 20 --seed 3 --smoothness 1
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CHARACTER = REPO / "examples" / "animface-ict-character.toml"

RATE = 60.0
NOISE_MM = 0.3
BLINK_S = 0.120                       # full width of one blink
TABLE = (("eyeBlink_*", 15.0), ("mouth*", 4.0))
BASE_HZ = 6.0
#: the live filters, tuned to calm the mouth at this noise (the Kalman's default accel_std of 500 cm/s^2
#: barely filters 0.3 mm: jawOpen's jitter 0.009)
CAUSAL = {"kalman": (("accel_std", 50.0), ("noise_std", 0.5)), "one-euro": (("min_cutoff", 1.5), ("beta", 0.5))}


def performance(names, *, seconds: float = 10.0, seed: int = 0):
    """True weights (T, N) over ``names`` and the blink peak frames: slow jaw and smile, blinks every ~2 s."""
    t = np.arange(int(seconds * RATE)) / RATE
    w = np.zeros((len(t), len(names)))
    rng = np.random.default_rng(seed)
    col = {n: i for i, n in enumerate(names)}
    w[:, col["jawOpen"]] = 0.25 + 0.2 * np.sin(2 * np.pi * 0.4 * t + rng.uniform(0, 2 * np.pi))
    smile = 0.2 + 0.15 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 2 * np.pi))
    w[:, col["mouthSmile_L"]] = smile
    w[:, col["mouthSmile_R"]] = smile
    centres = np.arange(1.0, seconds - 0.5, 2.0) + rng.uniform(-0.3, 0.3, size=len(np.arange(1.0, seconds - 0.5, 2.0)))
    blink = np.zeros(len(t))
    for c in centres:
        u = (t - c) / BLINK_S
        blink = np.maximum(blink, np.where(np.abs(u) < 0.5, 0.5 * (1 + np.cos(2 * np.pi * u)), 0.0))
    w[:, col["eyeBlink_L"]] = blink
    w[:, col["eyeBlink_R"]] = blink
    peaks = [int(np.argmax(np.where(np.abs(t - c) < BLINK_S, blink, -1))) for c in centres]
    return t, w, peaks


def setup(seconds: float = 10.0, seed: int = 0, smoothness: float = 0.0):
    """The pipeline (no stabilisation, no registration), the noisy take, the truth and the blink peaks."""
    from facebank import load_character
    from facebank.options import SolveOptions
    from facebank.pipeline import FramePipeline
    from facebank.take import Take

    ch = load_character(CHARACTER)
    binding, bank = ch.binding(), ch.solve_bank()
    base = ch.options()
    t, w, peaks = performance(bank.names, seconds=seconds, seed=seed)
    neutral = binding.points(bank.neutral)  # (K, 3) cm
    rest = Take(names=binding.names, positions=neutral[None].astype(np.float32), rate=RATE,
                units=ch.marker_map.units, source="rest face")
    opts = SolveOptions(lowpass_hz=BASE_HZ, l1=base.l1, smoothness=smoothness, stabilise=(), neutral=rest)
    pipe = FramePipeline(bank, binding, dims=3, units=ch.marker_map.units, options=opts, name="timing")
    clean = neutral + (w @ binding.design(bank).T).reshape(len(t), binding.n_markers, 3)
    noise_units = NOISE_MM / 10.0 if ch.marker_map.units == "cm" else NOISE_MM
    rng = np.random.default_rng(seed + 1)
    pos = clean + rng.normal(scale=noise_units, size=clean.shape)
    take = Take(names=binding.names, positions=pos.astype(np.float32), rate=RATE, units=ch.marker_map.units,
                source="synthetic blink")
    return pipe, take, neutral, w, peaks


def blink_scores(truth: np.ndarray, solved: np.ndarray, peaks) -> tuple[float, float, float]:
    """(mean peak reached, mean frames true peak -> solved peak, mean 50 %-rise lag or NaN) over the
    blinks and both columns of (T, 2) curves."""
    half = int(round(BLINK_S * RATE))
    reach, lag_peak, lag_rise = [], [], []
    for p in peaks:
        a, b = max(p - 2 * half, 0), min(p + 2 * half + 1, len(truth))
        for c in range(truth.shape[1]):
            x, y = truth[a:b, c], solved[a:b, c]
            reach.append(float(y.max()))
            lag_peak.append(float(np.argmax(y) - np.argmax(x)))
            level = 0.5 * x.max()
            rx = int(np.argmax(x >= level))
            up = np.nonzero(y >= level)[0]
            lag_rise.append(float(up[0] - rx) if up.size else np.nan)
    rise = np.array(lag_rise)
    return float(np.mean(reach)), float(np.mean(lag_peak)), float(np.mean(rise)) if np.isfinite(rise).all() else np.nan


def jitter_rms(x: np.ndarray) -> float:
    """RMS of the second difference of a curve (T,), weight units per frame^2."""
    d2 = x[2:] - 2 * x[1:-1] + x[:-2]
    return float(np.sqrt(np.mean(d2 * d2)))


def _live(pipe, take, neutral, opts) -> np.ndarray:
    stream = pipe.stream(neutral=neutral, options=opts)
    out = np.empty((take.n_frames, len(pipe.names)))
    for i in range(take.n_frames):
        out[i] = stream.step(take.positions[i], float(take.times[i])).weights
    return out


def measure(seconds: float = 10.0, seed: int = 0, smoothness: float = 0.0) -> list[dict]:
    """One row per (path, filter, timing): blink peak, peak lag, rise lag, jawOpen jitter and error."""
    pipe, take, neutral, truth, peaks = setup(seconds, seed, smoothness)
    names = pipe.names
    blink = [names.index("eyeBlink_L"), names.index("eyeBlink_R")]
    jaw, smile = names.index("jawOpen"), names.index("mouthSmile_L")
    runs = [("offline", "zero-phase", None)] + [("live", k, k) for k in CAUSAL]
    rows = []
    skip = int(RATE / 2)  # the live filter's start-up
    for path, label, causal in runs:
        for timing in ("global", "per-shape"):
            opts = pipe.options.override(shape_hz=TABLE if timing == "per-shape" else None)
            if causal is not None:
                opts = opts.override(causal=causal, causal_params=CAUSAL[causal])
            w = pipe.take(take, opts).weights if path == "offline" else _live(pipe, take, neutral, opts)
            peak, lag_peak, lag_rise = blink_scores(truth[:, blink], w[:, blink], peaks)
            rows.append(dict(path=path, filter=label, timing=timing, peak=peak, lag_peak=lag_peak, lag_rise=lag_rise,
                             jaw_jitter=jitter_rms(w[skip:, jaw]),
                             jaw_err=float(np.sqrt(np.mean((w[skip:, jaw] - truth[skip:, jaw]) ** 2))),
                             smile_jitter=jitter_rms(w[skip:, smile])))
    rows.append(dict(path="truth", filter="-", timing="-", peak=1.0, lag_peak=0.0, lag_rise=0.0,
                     jaw_jitter=jitter_rms(truth[skip:, jaw]), jaw_err=0.0,
                     smile_jitter=jitter_rms(truth[skip:, smile])))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--smoothness", type=float, default=0.0, help="the solve's per-frame mu (the character's: 1)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = measure(args.seconds, args.seed, args.smoothness)
    print(f"synthetic blink ({BLINK_S * 1000:.0f} ms, both eyes) on the ICT bank, {NOISE_MM} mm marker noise, "
          f"{RATE:g} Hz, {args.seconds:g} s, smoothness {args.smoothness:g}; global = every marker at "
          f"{BASE_HZ:g} Hz, per-shape = "
          + ", ".join(f"{p} = {h:g}" for p, h in TABLE))
    print()
    print("| path | filter | timing | eyeBlink peak | peak lag (frames) | 50 % rise lag (frames) | jawOpen jitter "
          "| jawOpen RMS err | mouthSmile_L jitter |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rise = "-" if not np.isfinite(r["lag_rise"]) else f"{r['lag_rise']:+.1f}"
        print(f"| {r['path']} | {r['filter']} | {r['timing']} | {r['peak']:.2f} | {r['lag_peak']:+.1f} | {rise} | "
              f"{r['jaw_jitter']:.5f} | {r['jaw_err']:.4f} | {r['smile_jitter']:.5f} |")
    print(f"\n({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
