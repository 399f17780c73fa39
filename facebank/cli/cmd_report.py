"""``facebank report WEIGHTS [--take TAKE [--bank BANK --map MAP]] -o OUT``: plots and a summary."""

from __future__ import annotations

import argparse
import dataclasses
import warnings
from pathlib import Path

from ..errors import FacebankError

from ._common import add_source_arguments


def register(sub) -> None:
    p = sub.add_parser("report", help="plots and a summary of a weights file (and of its take's fit)",
                       description="Weight curves, jitter and top shapes from WEIGHTS; with --take, missing "
                                   "markers and markers before/after --lowpass; with --take, --bank and --map, "
                                   "the per-marker residual of these weights (e.g. after hand edits).")
    p.add_argument("weights", metavar="WEIGHTS", help="weights file (.csv or .json)")
    p.add_argument("--take", metavar="TAKE", help="the take the weights were solved from (.trc, .c3d, .csv)")
    p.add_argument("--bank", metavar="BANK", help="folder of OBJ expressions, a .glb/.gltf or a character .toml "
                   "(for residuals)")
    add_source_arguments(p)
    p.add_argument("--map", metavar="MAP.toml", help="marker map (for residuals)")
    p.add_argument("--neutral-frame", type=int, metavar="N", help="frame of TAKE holding the neutral face")
    p.add_argument("--stabilise", metavar="M1,M2,...", help="stable markers (default: the map's)")
    p.add_argument("--lowpass", type=float, metavar="HZ", help="low-pass used in the solve (for the filter plot)")
    p.add_argument("--truth", metavar="WEIGHTS", help="known weights to compare with (synthetic takes)")
    p.add_argument("-o", "--out", default="facebank-out/report", metavar="OUTDIR", help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..formats.weights import read_weights
    from ._common import check_output_dir

    check_output_dir(args.out)
    from ..report import write_report

    names, times, weights = read_weights(args.weights)
    sheet = None
    kw: dict = {"residual_per_marker": None, "marker_names": (), "units": "mm"}
    if args.truth:
        tn, _, tw = read_weights(args.truth)
        from ..names import conform_weights

        kw["true_weights"], _, _ = conform_weights(tn, tw, names)
        if kw["true_weights"].shape != weights.shape:
            raise FacebankError(f"{args.truth}: {len(tw)} frames, {args.weights} has {len(weights)}")
    is_char = bool(args.bank) and Path(args.bank).suffix.lower() == ".toml"
    if (args.bank or args.map) and not (args.bank and (args.map or is_char) and args.take):
        raise FacebankError("report: residuals need --take and --bank with --map (or a character file as --bank)")
    if args.take:
        from ..formats import read_take

        take = read_take(args.take)
        if take.n_frames != len(weights):
            raise FacebankError(f"{args.take}: {take.n_frames} frames, but {args.weights} has {len(weights)}")
        kw["raw_take"] = take
        kw["marker_names"] = take.names
        if args.lowpass:
            from ..filter import lowpass

            kw["filtered_take"] = lowpass(take, args.lowpass)
        if args.bank:
            from ..names import conform_weights
            from ..pipeline import FramePipeline
            from ._common import load_bank_any

            if Path(args.bank).suffix.lower() == ".toml" and Path(args.bank).is_file():
                from ..character import load_character

                if args.map:
                    raise FacebankError(f"--map: {args.bank} is a character file and brings its own map")
                ch = load_character(args.bank)
                pipe = FramePipeline.from_character(ch)
            else:
                from ..formats.maptoml import read_map
                from ..options import protocol

                mmap = read_map(args.map)
                pipe = FramePipeline.from_map(load_bank_any(args.bank, args.neutral, args.mesh), mmap,
                                              dims=min(take.dims, 3), options=protocol(mmap.units))
            opts = pipe.options.override(
                neutral=args.neutral_frame, lowpass_hz=args.lowpass,
                stabilise=tuple(args.stabilise.split(",")) if args.stabilise else None)
            w, _, _ = conform_weights(names, weights, pipe.names)
            # the same pipeline as the solve, so the residual is measured on the same displacements
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = pipe.take(take, opts)
            res = dataclasses.replace(res, weights=w)
            sheet = (res, pipe)
            kw.update(residual_per_marker=res.marker_residuals(), marker_names=res.binding.names,
                      units=pipe.units, dims=pipe.dims)
            names = pipe.names
            weights = w
            if "true_weights" in kw:
                kw["true_weights"], _, _ = conform_weights(tn, tw, names)
    from ._common import final_paths, staged_output

    with staged_output(args.out) as stage:
        paths = write_report(stage, names=names, times=times, weights=weights, **kw)
        if sheet is not None:  # the face at the frames of largest motion beside the performer's markers
            from ..report import write_take_contact_sheet

            paths["contact_sheet"] = write_take_contact_sheet(Path(stage) / "contact_sheet.png", *sheet)
        print(Path(paths["summary_txt"]).read_text(), end="")
    for label, p in final_paths(paths, stage, Path(args.out)).items():
        print(f"{label}: {p}")
    return 0
