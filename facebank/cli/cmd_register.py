"""``facebank register TAKE --bank BANK --pairs pairs.toml -o map.toml``: bind a performer's markers."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import FacebankError


def register(sub) -> None:
    p = sub.add_parser("register", help="register a performer's take onto a bank: write a marker map",
                       description="Find the take's neutral (stabilised, low-passed, density peak per marker), "
                                   "fit a similarity from the marker-vertex pairs and bind every marker to the "
                                   "closest point of the face surface. A 2D take (x, y per marker) is registered "
                                   "orthographically: a 2D similarity onto the bank's front view (x, y), each "
                                   "marker bound to the front surface point under it along z, no stabilisation. "
                                   "Writes an editable marker map and, beside it, a character file naming the "
                                   "bank and the map with the solve's tables (a template character's, else the "
                                   "marker protocol), ready for calibrate --character and solve.")
    p.add_argument("take", metavar="TAKE", help="the performer's take (TRC, C3D, CSV, .fbrec), 3D or 2D markers")
    p.add_argument("--bank", required=True, metavar="BANK",
                   help="folder of OBJs, a .glb/.gltf, or a template character .toml (its bank; the new character "
                        "takes its leave-outs and [bounds]/[filter]/[solve]/[neutral])")
    p.add_argument("--neutral", default="neutral", metavar="NAME",
                   help="stem of the neutral OBJ in BANK (default: neutral; ICT-FaceKit: generic_neutral_mesh)")
    p.add_argument("--pairs", required=True, metavar="PAIRS.toml",
                   help="marker -> vertex/landmark pairs (see facebank.register.read_pairs)")
    p.add_argument("--units", help="units of the bank model (default cm; a template character's map's)")
    p.add_argument("--lowpass", type=float, default=6.0, metavar="HZ",
                   help="zero-phase low-pass before the neutral is found (default 6 Hz; 0 = none)")
    p.add_argument("--neutral-method", choices=["density", "frame"], default="density",
                   help="density: each marker's density peak nearest its start frame (default); frame: a frame")
    p.add_argument("--bandwidth", type=float, default=3.0, metavar="MM",
                   help="Gaussian bandwidth of the density neutral, millimetres (default 3)")
    p.add_argument("--frame", type=int, default=0, help="start (density) or neutral (frame) frame (default 0)")
    p.add_argument("-o", "--out", required=True, metavar="MAP.toml")
    p.add_argument("--character", metavar="CHARACTER.toml",
                   help="the character file written beside the map (default: MAP-character.toml)")
    p.set_defaults(func=run)


def _bank(args):
    """(bank, its source path, neutral stem, meshes, leave-outs, tables, units) from ``--bank``: a bank, or
    a template character (its source bank and the tables the new character carries)."""
    from ..character.write import protocol_tables, template_tables
    from ._common import load_bank_any

    path = Path(args.bank)
    if path.suffix.lower() == ".toml" and path.is_file():
        from ..character import load_character

        ch = load_character(path)
        src, units = ch.bank_source, ch.marker_map.units
        if args.units and args.units != units:
            raise FacebankError(f"--units {args.units}: the template {path} is in {units!r} (its map's units)")
        return ch.bank, src.path, src.neutral, src.mesh, ch.leave_out, template_tables(path), units
    units = args.units or "cm"
    return load_bank_any(path, args.neutral), path, args.neutral, (), (), protocol_tables(units), units


def run(args: argparse.Namespace) -> int:
    from ..formats import read_take
    from ..formats.maptoml import write_map
    from ..character.write import write_character
    from ..register import read_pairs, register_take
    from ._common import check_output_file

    out_path = check_output_file(args.out, suffixes=(".toml",))
    bank, bank_path, neutral, mesh, leave_out, tables, units = _bank(args)
    args.units = units
    char_path = check_output_file(args.character or out_path.with_name(out_path.stem + "-character.toml"),
                                  "--character", suffixes=(".toml",))
    pairs = read_pairs(args.pairs, bank_path=bank_path if bank_path.is_dir() else None)
    take = read_take(args.take)
    reg = register_take(bank, take, pairs, units=args.units, lowpass_hz=args.lowpass or None,
                        neutral_method=args.neutral_method, bandwidth_mm=args.bandwidth, frame=args.frame)
    k = len(reg.distance)
    worst = reg.marker_map.names[int(reg.distance.argmax())]
    if reg.dims == 2:
        off = [n for n, d in zip(reg.marker_map.names, reg.distance) if d > 0]
        if pairs.stable:
            print(f"note: {args.take} is 2D: no head stabilisation, the pairs file's stable markers are not used")
        per = f"{args.units} per px" if take.units == "px" else "character size / performer size"
        print(f"2D similarity onto the bank's front view: scale {reg.scale:.4g} ({per}), "
              f"pair RMS {reg.correspondence_rms:.3f} {args.units} in the image plane; {k} markers bound to the "
              f"face surface under them along z" + (f", {len(off)} outside the face's outline (max "
              f"{reg.distance.max():.3f} {args.units}, {worst}) bound to its edge" if off else ""))
    else:
        print(f"similarity: scale {reg.scale:.4f} (character size / performer size), pair RMS "
              f"{reg.correspondence_rms:.3f} {args.units}; {k} markers bound, distance to the surface RMS "
              f"{reg.rms:.3f}, max {reg.distance.max():.3f} {args.units} ({worst})")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out = write_map(out_path, reg.marker_map, header=(
        f"made by: facebank register {args.take} --bank {args.bank} --pairs {args.pairs}\n" +
        ("(2D similarity from the pairs onto the front view, each marker bound to the face surface under it "
         "along z; no gains)" if reg.dims == 2 else
         "(similarity from the pairs, each marker bound to its closest face-surface point; no gains)")))
    print(f"wrote the map to {out}")
    how = f"the tables of {args.bank}" if Path(args.bank).suffix.lower() == ".toml" else "the marker protocol"
    if reg.dims == 2:  # the take's own dimensions: a 3D character solved in the image plane
        tables = {**tables, "solve": {**tables.get("solve", {}), "dims": 2}}
    ch = write_character(char_path, bank=bank_path, map=out, neutral=neutral, mesh=mesh, leave_out=leave_out,
                         tables=tables, header=f"made by: facebank register {args.take} --bank {args.bank}\n"
                         f"(the bank, the map and the solve: {how})")
    print(f"wrote the character file to {ch} (solve: {how}); next: facebank calibrate {out} TAKE... "
          f"--character {ch} -o {out}")
    return 0
