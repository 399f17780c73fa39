"""``facebank solve BANK TAKE --map MAP.toml -o OUTDIR``: retarget a recorded take onto a bank."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ._common import add_bank_arguments, load_inputs, parse_frames


def register(sub) -> None:
    p = sub.add_parser("solve", help="retarget a recorded take (TRC, C3D, CSV, recorded session) onto a bank",
                       description="Solve the expression weights of every frame of TAKE on BANK and write them.")
    add_bank_arguments(p)
    p.add_argument("take", metavar="TAKE", help="take file: .trc, .c3d, .csv or a recorded .fbrec session")
    p.add_argument("-o", "--out", default="facebank-out", metavar="OUTDIR", help="output folder (default facebank-out)")
    p.add_argument("--neutral-frame", type=int, default=0, metavar="N", help="frame of TAKE holding the neutral face")
    p.add_argument("--neutral-take", metavar="FILE", help="a separate take whose first frame is the neutral face")
    p.add_argument("--stabilise", metavar="M1,M2,...", help="stable markers for head stabilisation "
                   "(default: the map's [stabilise] markers)")
    p.add_argument("--lowpass", type=float, metavar="HZ", help="zero-phase low-pass of the markers before solving")
    p.add_argument("--smooth", type=float, default=0.0, metavar="MU", help="temporal smoothness mu (default 0)")
    p.add_argument("--temporal", metavar="MU1[,MU2]",
                   help="solve the whole take at once with first (and second) difference penalties")
    p.add_argument("--method", choices=["auto", "normal", "lsq"], default="auto", help="solver path")
    p.add_argument("--obj", action="store_true", help="also write a rebuilt OBJ for every frame")
    p.add_argument("--obj-frames", metavar="LIST", help="write rebuilt OBJs for these frames only, e.g. 0,10,20 or 0:100:5")
    p.add_argument("--glb", action="store_true", help="also write the animated character as GLB")
    p.add_argument("--arkit", action="store_true", help="write ARKit-52 names in the weights files")
    p.add_argument("--report", action="store_true", help="also write plots and a summary of the solve")
    p.add_argument("--units", help="units of a CSV take that does not declare them")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..formats import read_take
    from ..formats.weights import write_weights_csv
    from ..retarget import retarget, retarget_character

    bank, mmap, character = load_inputs(args)
    from ._common import note_first_compile

    note_first_compile()
    if mmap is None:
        raise FacebankError("solve: a marker map is needed: pass --map MAP.toml or a character file")
    opts = {"units": args.units} if args.units and args.take.lower().endswith(".csv") else {}
    take = read_take(args.take, **opts)
    neutral = read_take(args.neutral_take) if args.neutral_take else args.neutral_frame
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rig_out = None
        if character is not None and not args.map:
            res, rig_out, bank = retarget_character(character, take, neutral=neutral, lowpass_hz=args.lowpass,
                                                 progress=take.n_frames >= 2000)
        else:
            res = retarget(bank, mmap, take, neutral=neutral,
                           stabilise=args.stabilise.split(",") if args.stabilise else None,
                           lowpass_hz=args.lowpass, smoothness=args.smooth, method=args.method,
                           temporal=_temporal(args.temporal), progress=take.n_frames >= 2000)
    for w in caught:
        print(f"warning: {w.message}")
    status = res.solve.status
    ok = int((status == 0).sum())
    print(f"solved {take.n_frames} frames x {len(res.names)} expressions with {res.binding.n_markers} markers "
          f"({res.solve.path} path): {ok} optimal")
    if ok < take.n_frames:
        from ..solve import MESSAGES

        bad = np.nonzero(status != 0)[0]
        for code in sorted(set(status[bad].tolist())):
            frames = bad[status[bad] == code]
            print(f"warning: {len(frames)} frames ({', '.join(map(str, frames[:5]))}{', ...' if len(frames) > 5 else ''})"
                  f": {MESSAGES[code]}")
    paths: dict[str, Path] = {}
    paths["weights"] = write_weights_csv(out / "weights.csv", res.names, res.times, res.weights, arkit=args.arkit)
    accessories, rigid = [], []
    if rig_out is not None:
        from ..export import rig_export_parts

        accessories, rigid = rig_export_parts(character.rig(), rig_out)
        for name, acc_bank, w_acc in accessories:  # teeth, tongue: their own banks, driven by the face
            paths[f"weights {name}"] = write_weights_csv(out / f"weights_{name}.csv", acc_bank.names,
                                                          res.times, w_acc)
    frames = list(range(take.n_frames)) if args.obj else parse_frames(args.obj_frames, take.n_frames)
    if frames:
        from ..export import write_obj_sequence

        if rig_out is not None:  # the face with its rigid parts, accessory banks, rigid items
            from ..export import write_rig_obj_sequence

            files = write_rig_obj_sequence(out / "obj", character.rig(), rig_out, frames=frames,
                                           progress=len(frames) > 10)
        else:
            files = write_obj_sequence(out / "obj", bank, res.weights, frames=frames, progress=len(frames) > 10)
        paths["obj"] = files[0].parent
    if args.glb:
        from ..export import model_head_pose
        from ..formats.gltf import write_gltf

        paths["glb"] = write_gltf(out / "character.glb", bank, weights=res.weights, times=res.times,
                                  head_pose=model_head_pose(res, bank, linear=res.linear), units=mmap.units,
                                  accessories=accessories, rigid=rigid)
    if args.report:
        from ..report import write_report

        rep = write_report(out / "report", names=res.names, times=res.times, weights=res.weights,
                           residual_per_marker=res.marker_residuals(bank), marker_names=res.binding.names,
                           raw_take=res.raw_take, filtered_take=res.take, units=mmap.units)
        paths.update({f"report {k}": v for k, v in rep.items()})
    for label, p in paths.items():
        print(f"{label}: {p}")
    return 0


def _temporal(text: str | None) -> tuple[float, float] | None:
    if not text:
        return None
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise FacebankError(f"--temporal: expected MU1 or MU1,MU2 (numbers), got {text!r}") from None
    if len(parts) not in (1, 2) or min(parts) < 0:
        raise FacebankError(f"--temporal: expected one or two numbers >= 0, got {text!r}")
    return (parts[0], parts[1] if len(parts) == 2 else 0.0)

