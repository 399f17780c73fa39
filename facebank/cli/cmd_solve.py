"""``facebank solve BANK TAKE --map MAP.toml -o OUTDIR``: retarget a recorded take onto a bank or a character."""

from __future__ import annotations

import argparse

import numpy as np

from ..errors import FacebankError
from ..export import parse_frames
from ._common import (add_bank_arguments, add_interchange_arguments, add_solve_options, check_output_dir,
                      final_paths, interchange_formats, load_inputs, solve_options, staged_output)


def register(sub) -> None:
    p = sub.add_parser("solve", help="retarget a recorded take (TRC, C3D, CSV, recorded session) onto a bank",
                       description="Solve the expression weights of every frame of TAKE on BANK (or a character "
                                   "file) and write them, with the head motion and a per-frame confidence.")
    add_bank_arguments(p)
    p.add_argument("take", metavar="TAKE", help="take file: .trc, .c3d, .csv or a recorded .fbrec session")
    p.add_argument("-o", "--out", default="facebank-out", metavar="OUTDIR", help="output folder (default facebank-out)")
    add_solve_options(p)
    p.add_argument("--obj", action="store_true", help="also write a rebuilt OBJ for every frame")
    p.add_argument("--obj-frames", metavar="LIST", help="write rebuilt OBJs for these frames only, e.g. 0,10,20 or 0:100:5")
    p.add_argument("--glb", action="store_true", help="also write the animated character as GLB (for an avatar "
                   "bank: the avatar itself, unchanged, with the animation added)")
    p.add_argument("--head-node", metavar="NAME", help="avatar: the node (or neck bone) that carries the head motion")
    p.add_argument("--head", metavar="HEAD.csv",
                   help="export this head motion (a head.csv, e.g. facebank track's TAKE.head.csv) instead of the "
                        "one head stabilisation found; one row per frame of TAKE")
    add_interchange_arguments(p)
    p.add_argument("--arkit", action="store_true", help="write ARKit-52 names in the weights files")
    p.add_argument("--report", action="store_true", help="also write plots and a summary of the solve")
    p.add_argument("--units", help="units of a CSV take that does not declare them")
    p.add_argument("--poses", metavar="POSES.toml",
                   help="an animator's poses on frames of TAKE ([[pose]] frame or time, [pose.weights]): each posed "
                        "frame reaches its pose and the frames around it follow smoothly")
    p.add_argument("--spread", type=float, metavar="SECONDS",
                   help="how far a pose reaches either side of its frame (default 0.25 s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..export import write_solved_take
    from ..formats import read_take
    from ..pipeline import FramePipeline
    from ._common import note_first_compile

    out = check_output_dir(args.out)
    interchange = interchange_formats(args)
    bank, mmap, character = load_inputs(args)
    if mmap is None:
        raise FacebankError("solve: a marker map is needed: pass --map MAP.toml or a character file")
    if args.units and not args.take.lower().endswith(".csv"):
        raise FacebankError(f"--units: only a CSV take may lack units; {args.take} declares its own")
    take = read_take(args.take, **({"units": args.units} if args.units else {}))
    frames = list(range(take.n_frames)) if args.obj else parse_frames(args.obj_frames, take.n_frames)
    head = None
    if args.head:
        from ..formats.headpose import read_head_csv

        _, head = read_head_csv(args.head)
        if len(head) != take.n_frames:
            raise FacebankError(f"{args.head}: {len(head)} head poses, the take {args.take} has {take.n_frames} "
                                "frames: expected one pose a frame")
    if character is not None:
        pipe = FramePipeline.from_character(character)
    else:
        from ..options import protocol

        pipe = FramePipeline.from_map(bank, mmap, dims=min(take.dims, 3), options=protocol(mmap.units))
    opts = solve_options(args, pipe.options)
    poses = ()
    if args.poses:
        from ..poses import read_poses

        poses = read_poses(args.poses, rate=take.rate, n_frames=take.n_frames)
    elif args.spread is not None:
        raise FacebankError("--spread: it sets how far --poses reach; give --poses POSES.toml too")
    note_first_compile()
    res = pipe.take(take, opts, progress=take.n_frames >= 2000, poses=poses, spread=args.spread)
    if poses:
        from ..poses import DEFAULT_SPREAD_S

        print(f"poses: {len(poses)} frames of {args.poses} posed, spread "
              f"{DEFAULT_SPREAD_S if args.spread is None else args.spread:g} s either side")

    status = np.asarray(res.solve.status)
    ok = int((status == 0).sum())
    virtual = f" (+{pipe.n_virtual} virtual)" if pipe.n_virtual else ""
    used = res.binding.n_markers - len(res.missing)
    print(f"solved {take.n_frames} frames x {len(res.names)} expressions with {used} markers{virtual} "
          f"({res.solve.path} path): {ok} optimal")
    if ok < take.n_frames:
        bad = np.nonzero(status != 0)[0]
        for code in sorted(set(status[bad].tolist())):
            fr = bad[status[bad] == code]
            print(f"warning: {len(fr)} frames ({', '.join(map(str, fr[:5]))}{', ...' if len(fr) > 5 else ''})"
                  f": {res.status_message(code)}")
    held = res.confidence.held.any(axis=1)
    if held.any():
        print(f"note: {int(held.sum())} frames hold expressions no present marker sees (confidence.csv)")

    formats = ["csv"] + (["glb"] if args.glb else []) + interchange
    with staged_output(out) as stage:
        paths = write_solved_take(stage, pipe, res, formats=formats, report=args.report, obj_frames=frames,
                                  arkit=args.arkit, head_node=args.head_node, progress=len(frames) > 10,
                                  head_pose=head)
    labels = {"csv": "weights", "glb": "glb", "obj": "obj"}
    for label, p in final_paths(paths, stage, out).items():
        label = labels.get(label, label.replace("csv ", "weights "))
        print(f"{label}: {p}")
    return 0
