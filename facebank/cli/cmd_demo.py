"""``facebank demo``: build the embedded demo character and take, retarget it, show the result."""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np


DEMO_CHARACTER = """# the demo character: bank + map + filter + eyelids (see facebank/character.py for the schema)
name = "demo"
map = "map.toml"

[bank]
source = "bank"
neutral = "neutral"

[filter]
lowpass_hz = 6.0

[eyelids.left]
top = "Eyelid_L_Upper"
bottom = "Eyelid_L_Lower"
shapes = [{ at = 0.0, expression = "eyeBlink_L" }, { at = 1.0 }]

[eyelids.right]
top = "Eyelid_R_Upper"
bottom = "Eyelid_R_Lower"
shapes = [{ at = 0.0, expression = "eyeBlink_R" }, { at = 1.0 }]
"""


def register(sub) -> None:
    p = sub.add_parser("demo", help="solve the embedded demo performance and write weights, OBJs and a plot",
                       description="Builds a demo character (head mesh, expressions, marker map) and a scripted "
                                   "performance as a tracker would give it, retargets it and reports the error.")
    p.add_argument("-o", "--out", default="facebank-out/demo", metavar="OUTDIR", help="output folder")
    p.add_argument("--frames", type=int, default=600, help="length of the scripted take (default 600 = 10 s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the performance, noise and occlusions")
    p.add_argument("--lowpass", type=float, default=6.0, metavar="HZ",
                   help="zero-phase low-pass of the markers before the solve (default 6 Hz; 0 = off)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ._common import check_output_dir

    check_output_dir(args.out)
    from .. import filter as _filter  # noqa: F401  (imported before the timing below)
    from ..demo import build_demo
    from ..export import write_obj_sequence
    from ..formats.maptoml import write_map
    from ..formats.obj import write_obj
    from ..formats.trc import write_trc
    from ..formats.weights import write_weights_csv
    from ..rebuild import Rebuilder
    from ..report import plot_true_vs_solved
    from ..retarget import retarget

    from ._common import note_first_compile

    note_first_compile()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    demo = build_demo(seed=args.seed, frames=args.frames)
    bank, take = demo.bank, demo.take
    print(f"demo character: {bank.n_vertices} vertices, {bank.n_expressions} expressions, "
          f"{len(demo.marker_map.markers)} markers; take: {take.n_frames} frames at {take.rate:g} Hz, "
          f"{(~take.mask).mean() * 100:.1f}% samples occluded")
    # the inputs, so the same job can be run with `facebank solve` on files
    inputs = out / "inputs"
    (inputs / "bank").mkdir(parents=True, exist_ok=True)
    write_obj(inputs / "bank" / "neutral.obj", bank.neutral, bank.face_sizes, bank.face_vertices)
    for i, name in enumerate(bank.names):
        write_obj(inputs / "bank" / f"{name}.obj", bank.neutral + bank.deltas[i], bank.face_sizes, bank.face_vertices)
    write_map(inputs / "map.toml", demo.marker_map, header="marker map of the facebank demo character")
    write_trc(inputs / "take.trc", take)
    (inputs / "character.toml").write_text(DEMO_CHARACTER)

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = retarget(bank, demo.marker_map, take)
        t0 = time.perf_counter()
        res = retarget(bank, demo.marker_map, take, lowpass_hz=args.lowpass or None)
    dt = time.perf_counter() - t0
    err = res.weights - demo.true_weights
    raw_rmse = float(np.sqrt(np.mean((raw.weights - demo.true_weights) ** 2)))
    # one thread: 600 mostly-sparse frames take milliseconds either way, and a first run then compiles only
    # the serial rebuild kernel (the parallel one is another ~1 s)
    rb = Rebuilder(bank, threads=1)
    solved_mesh = rb.batch(res.weights.astype(np.float32))
    true_mesh = rb.batch(demo.true_weights.astype(np.float32))
    vrmse_mm = float(np.sqrt(np.mean(np.sum((solved_mesh - true_mesh) ** 2, axis=2)))) * 10.0
    paths = {
        "weights": write_weights_csv(out / "weights.csv", res.names, res.times, res.weights),
        "true weights": write_weights_csv(out / "true_weights.csv", res.names, res.times, demo.true_weights),
    }
    activity = demo.true_weights.sum(axis=1)
    frames = sorted({0, *np.argsort(activity)[-3:].tolist()})
    objs = write_obj_sequence(out / "obj", bank, res.weights, frames=frames)
    paths["obj"] = objs[0].parent
    paths["plot"] = plot_true_vs_solved(out / "weights.png", res.names, res.times, demo.true_weights, res.weights)
    paths["inputs"] = inputs
    print(f"solved in {dt * 1e3:.1f} ms ({take.n_frames / dt:,.0f} frames/s incl. binding and filtering), "
          f"path: {res.solve.path}")
    if args.lowpass:
        print(f"without the {args.lowpass:g} Hz low-pass: weight RMSE {raw_rmse:.4f}")
    print(f"recovery error: weight RMSE {np.sqrt(np.mean(err ** 2)):.4f}, max |error| {np.abs(err).max():.4f}, "
          f"full-face vertex RMSE {vrmse_mm:.3f} mm")
    for label, p in paths.items():
        print(f"{label}: {p}")
    plain = "--plain" + (f" --lowpass {args.lowpass:g}" if args.lowpass else "")  # the demo's own solve
    print(f"re-run from files: facebank solve {inputs / 'bank'} {inputs / 'take.trc'} --map {inputs / 'map.toml'} "
          f"{plain} -o {out / 'solve'}")
    print(f"           or with the character file: facebank solve {inputs / 'character.toml'} {inputs / 'take.trc'} -o {out / 'solve'}")
    return 0
