"""``facebank check CHARACTER``: load a character (or a bank and a map) and print its diagnostics."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import FacebankError

from ._common import add_source_arguments


def register(sub) -> None:
    p = sub.add_parser("check", help="validate a character file and print the bank diagnostics",
                       description="Load CHARACTER (a character .toml, or a bank with --map), check it and "
                                   "report what the markers can and cannot tell apart.")
    p.add_argument("character", metavar="CHARACTER",
                   help="character .toml, or a bank (folder of OBJs, .glb) together with --map")
    p.add_argument("--map", metavar="MAP.toml", help="marker map, when CHARACTER is a bank")
    add_source_arguments(p)
    p.add_argument("--dims", type=int, choices=[2, 3], help="axes per marker (default: the character's, else 3)")
    p.add_argument("--threshold", type=float, default=0.95,
                   help="|cos| above which two expressions count as nearly indistinguishable (default 0.95)")
    p.add_argument("-o", "--out", metavar="REPORT.txt", help="also write the report to this file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..advisor import bank_face_vertices, character_face_region, face_region
    from ..diagnostics import diagnose
    from ._common import check_output_file

    if args.out:
        check_output_file(args.out)
    path = Path(args.character)
    if path.suffix.lower() == ".toml" and not path.is_file():
        raise FacebankError(f"{path}: no such character file")
    if path.suffix.lower() == ".toml":
        from ..character import load_character

        ch = load_character(path)
        if args.map:
            from ..formats.maptoml import read_map

            binding = read_map(args.map).bind(ch.solve_bank())
        else:
            binding = ch.solve_binding()
        bank = ch.solve_bank()
        dims = args.dims or ch.solve.dims
        head = (f"character {ch.name!r} ({path}): {ch.bank.n_expressions} source expressions, "
                f"{bank.n_expressions} solved, {binding.n_markers} markers"
                + (f" ({ch.virtual_markers().n_virtual} virtual)" if ch.virtual is not None else ""))
        extras = []
        if ch.split.expressions:
            extras.append(f"split: {', '.join(ch.split.expressions)}")
        if ch.subbanks:
            extras.append(f"sub-banks: {', '.join(s.name for s in ch.subbanks)}")
        if ch.accessories or ch.rigid:
            extras.append(f"accessories: {', '.join([a.name for a in ch.accessories] + [r.name for r in ch.rigid])}")
        if ch.eyelids:
            extras.append(f"eyelids: {', '.join(e.name for e in ch.eyelids)}")
        if extras:
            head += "\n  " + "; ".join(extras)
        ch.rig()  # builds the accessory graph and eyelids: a bad set-up fails here, not in a session
        region = character_face_region(ch, binding=binding)
    else:
        from ._common import load_bank_any

        if not args.map:
            raise FacebankError(f"check: {path} is not a character .toml; give a bank with --map MAP.toml")
        from ..formats.maptoml import read_map

        bank = load_bank_any(path, args.neutral, args.mesh)
        binding = read_map(args.map).bind(bank)
        dims = args.dims or 3
        head = f"bank {path}: {bank.n_expressions} expressions, map {args.map}: {binding.n_markers} markers"
        region = face_region(bank, binding=binding,
                             face_vertices=bank_face_vertices(path if path.is_dir() else None, bank.n_vertices))
    if region is not None:
        head += f"\n  suggestions inside the face region: {region.describe(bank.n_vertices)}"
    diag = diagnose(bank, binding, dims=dims, threshold=args.threshold,
                    candidates=None if region is None else region.vertices)
    report = head + "\n" + diag.text()
    print(report)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(report + "\n")
        print(f"wrote the report to {out}")
    else:
        print("(report printed above; -o FILE also writes it to a file)")
    return 0
