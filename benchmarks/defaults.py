"""The default solve against the best flags and the plain least squares (issue 23).

Two measurements, each run through the commands a user types (``facebank.cli.main`` in this process):

1. A synthetic performer with known weights: another ICT-FaceKit identity than the character
   (``ict-identities/identity00N.obj``), moved by ICT-FaceKit's own expression deltas with known weights
   (a few shapes at a time, most of the take at rest), the AnimFace marker set bound on it, a rigid head
   motion (+-4 degrees, +-8 mm), 0.3 mm of marker noise, in mm. A training take registers and calibrates it
   exactly as the README's new performer (``register`` -> ``calibrate --character`` on the file register
   wrote); a test take, starting mid-gesture, is then solved

   - by default, on the character file ``register`` wrote (the example character as template), and
     with ``--plain`` and the best flags below on that file;
   - by default, on the bank and the calibrated map (``solve BANK TAKE --map MAP``: all 57 shapes);
   - with ``--plain`` (the plain bounded least squares that was the default before);
   - with the best flags of the issue on the plain solve (``--plain --l1 0.03 --rigid --neutral-method
     density``).

   Printed: the weight RMSE over every frame and shape of the character's solve bank, and the share of
   the frames with a shape above 0.2 whose largest solved weight is the true largest.

2. The shared AnimFace takes (no known weights), solved on ICT-FaceKit with the shipped calibrated map
   by default and with ``--plain``: marker residual RMS (mm, of the full model), the share of frames with
   a weight at a bound, the eye/brow mass on Cheeks and the jaw mass on Eyebrows (the measures of
   ``benchmarks/quality.py``; mass = mean per frame of sum |w| over those shapes).

3. ``transfer``: the example character carried onto another head (``transfer CHARACTER --to
   identity00N.obj``), Cheeks solved on the new character file as written (the template's [bounds],
   [filter], [solve], [neutral] carried) and with ``--plain`` (what the tables' absence gave), against the
   template character on its own head: the marker residual RMS (mm) of ``solve --report``.

    python benchmarks/defaults.py [--shared ../shared/data] [--identity 3] [--seconds 20] [--keep DIR]
                                  [--commands] [--skip-animface] [--skip-transfer]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CHARACTER = REPO / "examples" / "animface-ict-character.toml"
MAP = REPO / "examples" / "animface-ict.toml"
PAIRS = REPO / "examples" / "animface-ict-pairs.toml"
ACTIVE = 0.2  # a frame counts for "right top shape" when its true largest weight exceeds this
BEST = ["--plain", "--l1", "0.03", "--rigid", "--neutral-method", "density"]


def cli(argv: list[str], log: list[str]) -> str:
    """Run one facebank command here; returns (and logs) what it printed."""
    from facebank.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(argv)
    text = buf.getvalue()
    log.append("$ facebank " + " ".join(argv) + "\n" + text)
    if rc != 0:
        raise SystemExit(f"facebank {' '.join(argv)} exited with {rc}:\n{text}")
    return text


# ---------------------------------------------------------------------------------------------- performer

def gestures(names: tuple[str, ...], frames: int, rate: float, rng, *, start_mid: bool) -> np.ndarray:
    """Known weights (T, N): gestures of one to three shapes (amplitude 0.3-1, 0.25 s ramps, 0.3-0.8 s
    holds) separated by 0.6-1.5 s of rest; ``start_mid`` begins the take inside a gesture."""
    W = np.zeros((frames, len(names)))
    # shapes a performer makes on their own (the others only in combination with these)
    solo = [i for i, n in enumerate(names) if not n.startswith(("cheekPuff", "jawForward", "mouthRoll"))]
    t = 0 if start_mid else int(rng.uniform(0.6, 1.5) * rate)
    ramp = int(0.25 * rate)
    while t < frames:
        hold = int(rng.uniform(0.3, 0.8) * rate)
        shapes = rng.choice(solo, size=rng.integers(1, 4), replace=False)
        amp = rng.uniform(0.3, 1.0, len(shapes))
        env = np.r_[np.linspace(0, 1, ramp), np.ones(hold), np.linspace(1, 0, ramp)]
        if start_mid and t == 0:
            env = env[ramp + hold // 2:]  # frame 0 is mid-gesture: not a neutral face
        seg = slice(t, min(frames, t + len(env)))
        W[seg, shapes] = np.maximum(W[seg, shapes], env[: seg.stop - seg.start, None] * amp[None])
        t = seg.stop + int(rng.uniform(0.6, 1.5) * rate)
    return W


def head_motion(frames: int, rate: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """A slow rigid head motion: rotations (T, 3, 3) within +-4 degrees, translations (T, 3) within +-8 mm."""
    from scipy.spatial.transform import Rotation

    t = np.arange(frames) / rate
    f = rng.uniform(0.05, 0.25, (2, 3))
    ph = rng.uniform(0, 2 * np.pi, (2, 3))
    ang = 4.0 * np.sin(2 * np.pi * f[0] * t[:, None] + ph[0])
    shift = 8.0 * np.sin(2 * np.pi * f[1] * t[:, None] + ph[1])
    return Rotation.from_euler("xyz", ang, degrees=True).as_matrix(), shift


def performer_take(bank, identity: np.ndarray, binding, W: np.ndarray, rate: float, rng, source: str):
    """The AnimFace markers on the performer (identity + sum_i w_i delta_i), moved with the head, in mm."""
    from facebank.take import Take

    p0 = binding.points(identity[None])[0]              # (K, 3) cm
    d = binding.points(bank.deltas)                      # (N, K, 3) cm: ICT-FaceKit's deltas are linear
    pos = (p0[None] + np.einsum("tn,nkd->tkd", W, d)) * 10.0  # mm
    R, s = head_motion(len(W), rate, rng)
    c = pos[0].mean(axis=0)
    pos = np.einsum("tij,tkj->tki", R, pos - c) + c + s[:, None]
    pos = pos + rng.normal(0.0, 0.3, pos.shape)
    return Take(names=binding.names, positions=pos.astype(np.float32), rate=rate, units="mm", source=source)


def score(weights_csv: Path, names: tuple[str, ...], truth: np.ndarray) -> tuple[float, float]:
    from facebank.formats.weights import read_weights_csv

    got_names, _, w = read_weights_csv(weights_csv)
    col = {n: i for i, n in enumerate(got_names)}
    W = np.stack([w[:, col[n]] if n in col else np.zeros(len(w)) for n in names], axis=1)
    rmse = float(np.sqrt(np.mean((W - truth) ** 2)))
    active = truth.max(axis=1) > ACTIVE
    right = float((W[active].argmax(axis=1) == truth[active].argmax(axis=1)).mean())
    return rmse, right


def synthetic(shared: Path, work: Path, *, identity: int, seconds: float, log: list[str]) -> dict:
    from facebank.character import load_character
    from facebank.formats.obj import read_obj
    from facebank.formats.trc import write_trc

    ict = shared / "ict-facekit"
    ch = load_character(CHARACTER)
    bank, names = ch.solve_bank(), ch.solve_bank().names
    ident = read_obj(shared / "ict-identities" / f"identity{identity:03d}.obj").vertices.astype(np.float64)
    binding = ch.marker_map.bind(bank)  # the AnimFace marker set, where the example binds it
    rate = 60.0
    frames = int(seconds * rate)
    rng = np.random.default_rng(identity)
    W_train = gestures(names, frames, rate, rng, start_mid=False)
    W_test = gestures(names, frames, rate, rng, start_mid=True)
    train = write_trc(work / "rom.trc", performer_take(bank, ident, binding, W_train, rate, rng, "rom"))
    test = write_trc(work / "take.trc", performer_take(bank, ident, binding, W_test, rate, rng, "take"))
    m, c = work / "my-map.toml", work / "my-map-character.toml"
    cli(["register", str(train), "--bank", str(CHARACTER), "--pairs", str(PAIRS), "-o", str(m)], log)
    cli(["calibrate", str(m), str(train), "--character", str(c), "-o", str(m)], log)
    runs = {
        "default (register's character file)": [str(c), str(test)],
        "--plain (character file)": [str(c), str(test), "--plain"],
        "best flags (character file)": [str(c), str(test), *BEST],
        "default (bank + calibrated map)": [str(ict), str(test), "--neutral", "generic_neutral_mesh", "--map", str(m)],
        "--plain (bank + map)": [str(ict), str(test), "--neutral", "generic_neutral_mesh", "--map", str(m), "--plain"],
        "best flags (" + " ".join(BEST) + ")": [str(ict), str(test), "--neutral", "generic_neutral_mesh", "--map",
                                                  str(m), *BEST],
    }
    out = {}
    for i, (label, argv) in enumerate(runs.items()):
        t0 = time.perf_counter()
        cli(["solve", *argv, "-o", str(work / f"out{i}")], log)
        out[label] = (*score(work / f"out{i}" / "weights.csv", names, W_test), time.perf_counter() - t0)
    return out


# ---------------------------------------------------------------------------------------------- AnimFace

def animface(shared: Path) -> dict:
    """The shared takes on the bank and the shipped map, by default and ``--plain``, with the options
    ``facebank solve`` builds (``options.protocol`` for the map's units; ``SolveOptions.plain``)."""
    from facebank import load_bank, read_map
    from facebank.formats import read_take
    from facebank.options import protocol
    from facebank.pipeline import FramePipeline

    bank = load_bank(shared / "ict-facekit", neutral="generic_neutral_mesh")
    mmap = read_map(MAP)
    out = {}
    for take_name in ("CheeksMoCap", "EyebrowsMoCap"):
        take = read_take(shared / "animface" / f"{take_name}.c3d")
        for label, opts in (("default", protocol(mmap.units)), ("--plain", protocol(mmap.units).plain())):
            pipe = FramePipeline.from_map(bank, mmap, options=opts)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = pipe.take(take)
            w = res.weights
            span = np.where(np.isfinite(bank.hi - bank.lo), bank.hi - bank.lo, 1.0)
            at = (np.abs(w - bank.hi) <= 1e-6 * span) | ((np.abs(w - bank.lo) <= 1e-6 * span) & (bank.lo < 0))
            pick = ("eye", "brow") if take_name.startswith("Cheeks") else ("jaw",)
            cols = [i for i, n in enumerate(res.names) if n.startswith(pick)]
            out[(take_name, label)] = {
                "residual_mm": float(np.sqrt(np.nanmean(res.marker_residuals() ** 2))) * 10.0,
                "pegged": float(at.any(axis=1).mean()),
                "mass": float(np.abs(w[:, cols]).sum(axis=1).mean()),
                "mass_of": "eye/brow" if pick != ("jaw",) else "jaw",
            }
    return out


def transferred(shared: Path, work: Path, *, identity: int, log: list[str]) -> dict:
    """Cheeks on the example character, and on it transferred onto ``identity00N`` by default and ``--plain``:
    (marker residual RMS mm, seconds) of each solve."""
    import json

    take = shared / "animface" / "CheeksMoCap.c3d"
    head = shared / "ict-identities" / f"identity{identity:03d}.obj"
    cli(["transfer", str(CHARACTER), "--to", str(head), "-o", str(work / "newhead")], log)
    runs = {"template character on its own head": [str(CHARACTER)],
            "transferred character (tables carried)": [str(work / "newhead" / "newhead.toml")],
            "transferred character --plain (no tables)": [str(work / "newhead" / "newhead.toml"), "--plain"]}
    out = {}
    for i, (label, argv) in enumerate(runs.items()):
        t0 = time.perf_counter()
        cli(["solve", argv[0], str(take), *argv[1:], "--report", "-o", str(work / f"cheeks{i}")], log)
        summary = json.loads((work / f"cheeks{i}" / "report" / "summary.json").read_text())
        out[label] = (summary["residual_rms_mm"], time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--identity", type=int, default=3, help="ICT identity of the performer (default 3)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each synthetic take (default 20)")
    ap.add_argument("--keep", type=Path, help="keep the synthetic performer's files here")
    ap.add_argument("--commands", action="store_true", help="print every command and its output")
    ap.add_argument("--skip-animface", action="store_true")
    ap.add_argument("--skip-transfer", action="store_true")
    args = ap.parse_args()
    if not (args.shared / "ict-identities").is_dir() or not (args.shared / "animface").is_dir():
        raise SystemExit(f"{args.shared}: needs ict-identities/, ict-facekit/ and animface/ (the shared data)")
    log: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        syn = synthetic(args.shared, work, identity=args.identity, seconds=args.seconds, log=log)
        tr = None if args.skip_transfer else transferred(args.shared, work, identity=args.identity, log=log)
    if args.commands:
        print("\n".join(log))
    print(f"synthetic performer: ICT identity{args.identity:03d}, known weights, {args.seconds:g} s takes at 60 Hz, "
          "registered and calibrated on a training take, solved on a test take that starts mid-gesture")
    print(f"  {'solve':<66} {'weight RMSE':>11} {'right top shape':>16} {'time':>7}")
    for label, (rmse, right, sec) in syn.items():
        print(f"  {label:<66} {rmse:>11.3f} {right:>15.0%} {sec:>6.1f}s")
    for label, best in (("default (register's character file)", "best flags (character file)"),
                        ("default (bank + calibrated map)", "best flags (" + " ".join(BEST) + ")")):
        print(f"  {label}: {syn[label][0] - syn[best][0]:+.3f} RMSE against the best flags")
    if tr is not None:
        print(f"transfer: examples/animface-ict-character.toml onto identity{args.identity:03d}, CheeksMoCap solved")
        for label, (mm, sec) in tr.items():
            print(f"  {label:<44} residual {mm:.3f} mm {sec:>6.1f}s")
    if args.skip_animface:
        return
    af = animface(args.shared)
    print("AnimFace takes on ICT-FaceKit with examples/animface-ict.toml (solve BANK TAKE --map MAP)")
    print(f"  {'take':<16} {'solve':<10} {'residual mm':>11} {'frames at a bound':>18} {'mass':>16}")
    for (take, label), m in af.items():
        print(f"  {take:<16} {label:<10} {m['residual_mm']:>11.3f} {m['pegged']:>17.0%} "
              f"{m['mass']:>8.3f} {m['mass_of']:>7}")


if __name__ == "__main__":
    main()
