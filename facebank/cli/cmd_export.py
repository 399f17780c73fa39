"""``facebank export WEIGHTS --bank BANK -o OUT --glb``: re-export (edited) weights without re-solving."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ..export import parse_frames
from ._common import add_interchange_arguments, add_source_arguments, interchange_formats


def register(sub) -> None:
    p = sub.add_parser("export", help="write GLB/glTF, OBJ, CSV or JSON from a weights file, without solving",
                       description="Read a weights file (.csv 'frame,time,<names>' or .json; ARKit names are "
                                   "mapped onto the bank's through the alias table) and export it.")
    p.add_argument("weights", metavar="WEIGHTS", help="weights file (.csv or .json) written by solve or edited")
    p.add_argument("--bank", required=True, metavar="BANK",
                   help="folder of OBJ expressions, a .glb/.gltf, or a character .toml (its split shapes, "
                        "sub-banks and accessories are exported too)")
    p.add_argument("--head", metavar="HEAD.csv",
                   help="head motion to animate (default: head.csv beside WEIGHTS when present)")
    add_source_arguments(p)
    p.add_argument("-o", "--out", default="facebank-out/export", metavar="OUTDIR", help="output folder")
    p.add_argument("--glb", action="store_true", help="the animated character as GLB (the default; an avatar "
                   "bank: the avatar itself with the animation added)")
    p.add_argument("--head-node", metavar="NAME", help="avatar: the node (or neck bone) that carries the head motion")
    p.add_argument("--gltf", action="store_true", help="the animated character as .gltf + .bin")
    add_interchange_arguments(p)
    p.add_argument("--obj", action="store_true", help="a rebuilt OBJ per frame (see --obj-frames)")
    p.add_argument("--obj-frames", metavar="LIST", help="OBJ frames only, e.g. 0,10,20 or 0:100:5 (implies --obj)")
    p.add_argument("--json", action="store_true", help="the weights as JSON")
    p.add_argument("--csv", action="store_true", help="the weights as CSV (with --arkit: renamed)")
    p.add_argument("--arkit", action="store_true", help="ARKit-52 names in the written weights files")
    p.add_argument("--units", help="units of the bank, for glTF's metres (default: the character's, else cm)")
    p.add_argument("--name", default="face", help="node name and file stem of the glTF (default face)")
    p.set_defaults(func=run)


def _some(names, k: int = 8) -> str:
    more = f" and {len(names) - k} more" if len(names) > k else ""
    return ", ".join(names[:k]) + more


def run(args: argparse.Namespace) -> int:
    from ..export import export_take
    from ..formats.weights import read_weights
    from ..names import conform_weights
    from ._common import check_output_dir, final_paths, load_face, staged_output

    out = check_output_dir(args.out)
    interchange = interchange_formats(args)
    names, times, weights = read_weights(args.weights)
    bank, character = load_face(args.bank, args.neutral, args.mesh)
    w, dropped, undriven = conform_weights(names, weights, bank.names)
    if len(undriven) == bank.n_expressions:
        raise FacebankError(f"{args.weights}: none of its {len(names)} columns ({', '.join(names[:4])}...) "
                            f"name an expression of {args.bank} ({', '.join(bank.names[:4])}...)")
    if dropped:
        print(f"warning: {len(dropped)} columns match no expression of the bank and are ignored: "
              f"{_some(dropped)}")
    if undriven:
        print(f"warning: {len(undriven)} expressions have no column and stay at 0: {_some(undriven)}")
    head = _head(args, times)
    formats = [f for f in ("csv", "json", "glb", "gltf") if getattr(args, f)] + interchange
    frames = parse_frames(args.obj_frames, len(w)) if args.obj_frames else None
    if args.obj or frames:
        formats.append("obj")
    if not formats:
        formats = ["glb"]
    units = args.units or (character.marker_map.units if character is not None else "cm")
    with staged_output(out) as stage:
        paths = export_take(stage, bank, w, times, head_pose=head, formats=formats, arkit=args.arkit,
                            obj_frames=frames, name=args.name, units=units, progress=True,
                            rig=None if character is None else character.rig(), head_node=args.head_node)
    print(f"exported {len(w)} frames x {bank.n_expressions} expressions from {args.weights}"
          + ("" if head is None else " with the head motion"))
    for label, p in final_paths(paths, stage, out).items():
        print(f"{label}: {p}")
    return 0


def _head(args: argparse.Namespace, times: np.ndarray):
    from ..formats.headpose import read_head_csv

    path = Path(args.head) if args.head else Path(args.weights).with_name("head.csv")
    if not path.is_file():
        if args.head:
            raise FacebankError(f"--head {path}: no such file")
        return None
    t, poses = read_head_csv(path)
    if len(t) != len(times) or not np.allclose(t, times, atol=1e-5):
        raise FacebankError(f"{path}: {len(t)} head poses at times that do not match the {len(times)} frames "
                            f"of {args.weights}")
    return poses
