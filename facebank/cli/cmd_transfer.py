"""``facebank transfer TEMPLATE --to TARGET -o NEW_BANK``: give a new head mesh the template's expressions."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import FacebankError


def register(sub) -> None:
    p = sub.add_parser("transfer", help="carry a template bank's expressions onto a new head mesh",
                       description="Carry every expression of TEMPLATE onto the neutral mesh --to TARGET by "
                                   "deformation transfer, and write the new bank as a folder of OBJs, a "
                                   "character file (the template's marker map carried over; a template "
                                   "character's [bounds], [filter], [solve] and [neutral] too, else the marker "
                                   "protocol) and optionally a GLB.")
    p.add_argument("template", metavar="TEMPLATE",
                   help="template bank: folder of OBJs, .glb/.gltf, or a character .toml (brings its map)")
    p.add_argument("--neutral", default="neutral", metavar="NAME",
                   help="neutral OBJ stem of a template folder (ICT-FaceKit: generic_neutral_mesh)")
    p.add_argument("--to", dest="target", required=True, metavar="TARGET.obj|.glb",
                   help="the new head's neutral mesh (the template's units)")
    p.add_argument("-o", "--out", required=True, metavar="NEW_BANK", help="output folder")
    p.add_argument("--pairs", metavar="PAIRS.toml",
                   help="landmark pairs, needed when the topologies differ: pairs = [[template, target], ...], "
                        "or target = [...] alone for the template's vertex_indices.json landmarks (ICT-FaceKit)")
    p.add_argument("--map", metavar="MAP.toml", help="marker map of the template, carried onto the new bank")
    p.add_argument("--region", metavar="A:B[,C:D]",
                   help="template vertex ranges (half-open) the registration fits onto the target; the rest "
                        "follows (e.g. 0:11248 for ICT-FaceKit's skin when the target is a scan)")
    p.add_argument("--rigid", choices=["auto", "none"], default="auto",
                   help="move the template's rigid parts (eyeballs, teeth) rigidly (default auto: found as "
                        "connected components every expression moves rigidly)")
    p.add_argument("--no-contacts", action="store_true",
                   help="do not keep the template's open/closed state across eyelids and lips")
    p.add_argument("--name", help="character name (default: the output folder's name)")
    p.add_argument("--glb", action="store_true", help="also write NAME.glb with morph targets")
    p.set_defaults(func=run)


def _ranges(text: str) -> np.ndarray:
    out = []
    for part in text.split(","):
        try:
            a, b = (int(x) for x in part.split(":"))
        except ValueError:
            raise FacebankError(f"--region: {part!r} is not a vertex range START:STOP") from None
        if not 0 <= a < b:
            raise FacebankError(f"--region: range {part!r} must have 0 <= START < STOP")
        out.append(np.arange(a, b))
    return np.concatenate(out)


def _load_template(args):
    path = Path(args.template)
    if path.suffix.lower() == ".toml":
        if not path.is_file():
            raise FacebankError(f"{path}: no such character file")
        from ..character import load_character
        from ..character.write import template_tables

        ch = load_character(path)
        return ch.bank, ch.marker_map, tuple(ch.leave_out), path, template_tables(path)
    from ._common import load_bank_any

    return load_bank_any(path, args.neutral), None, (), path, None


def _load_target(path: Path):
    if not path.is_file():
        raise FacebankError(f"{path}: no such target mesh")
    if path.suffix.lower() == ".obj":
        from ..formats.obj import read_obj

        return read_obj(path)
    if path.suffix.lower() in (".glb", ".gltf"):
        from ..formats.gltf import read_bank_gltf

        return read_bank_gltf(path)
    raise FacebankError(f"{path}: expected the target neutral as .obj, .glb or .gltf")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..formats.maptoml import read_map, read_toml
    from ..transfer import ict_landmarks, read_pairs, transfer, transfer_map, triangle_quality, write_transfer
    from ._common import check_output_dir, final_paths, staged_output

    out = check_output_dir(args.out)
    template, mmap, leave_out, tpath, tables = _load_template(args)
    if args.map:
        mmap = read_map(args.map)
    if tables is None:  # a bank template: the new character is solved with the protocol
        from ..character.write import protocol_tables

        tables = protocol_tables(mmap.units if mmap else "cm")
    target = _load_target(Path(args.target))
    pairs = None
    if args.pairs:
        data = read_toml(args.pairs)
        if "target" in data and "template" not in data and "pairs" not in data:
            folder = Path(template.source)
            lm = ict_landmarks(folder) if folder.is_dir() else None
            if lm is None:
                raise FacebankError(f"{args.pairs}: target alone needs the template's landmarks "
                                    f"({folder}/vertex_indices.json not found); give template = [...] too")
            tgt = data["target"]
            if not isinstance(tgt, list) or len(tgt) != len(lm):
                raise FacebankError(f"{args.pairs}: target: expected {len(lm)} vertices (the template's "
                                    f"landmarks), got {len(tgt) if isinstance(tgt, list) else repr(tgt)}")
            pairs = np.stack([lm, np.asarray(tgt, dtype=np.int64)], axis=1)
        else:
            pairs = read_pairs(args.pairs)
    region = _ranges(args.region) if args.region else None
    bar = tqdm(total=template.n_expressions, desc="transfer", unit="expr", leave=False)
    result = transfer(template, target, pairs=pairs, rigid=args.rigid, contacts=not args.no_contacts,
                      region=region, source=str(args.target), progress=lambda i: bar.update(1))
    bar.close()
    new_map = transfer_map(mmap, template, result) if mmap is not None else None
    name = args.name or out.name
    with staged_output(out) as stage:
        paths = write_transfer(result, stage, marker_map=new_map, glb=args.glb, name=name,
                               units=mmap.units if mmap else "cm", leave_out=leave_out, template=str(tpath),
                               tables=tables)
    paths = final_paths(paths, stage, out)
    corr = result.correspondence
    t = result.timing
    if corr.same_topology:
        q = triangle_quality(result.bank, reference=template)
        qual = (f"flipped / collapsed triangles where the template's own expression has none: "
                f"{int(q['flipped'].sum())} / {int(q['collapsed'].sum())}")
    else:
        q, q0 = triangle_quality(result.bank), triangle_quality(template)
        qual = (f"flipped / collapsed triangle-expressions {int(q['flipped'].sum())} / {int(q['collapsed'].sum())} "
                f"(the template's own: {int(q0['flipped'].sum())} / {int(q0['collapsed'].sum())})")
    how = "vertex to vertex (same topology)" if corr.same_topology else \
        f"{len(pairs)} landmark pairs + non-rigid registration " \
        f"(mean distance {corr.registration.distance.mean():.4g} {mmap.units if mmap else 'units'})"
    print(f"transferred {template.n_expressions} expressions of {tpath} onto {args.target} "
          f"({result.bank.n_vertices} vertices): correspondence {how}; {len(result.rigid)} rigid parts, "
          f"{0 if result.contacts is None else len(result.contacts.target)} contact pairs")
    print(f"time {result.total_seconds:.2f} s: correspondence {result.correspondence_seconds:.2f} s, "
          f"factorisation {t.factorisation:.3f} s, {np.mean(t.per_expression) * 1e3:.1f} ms per expression; "
          + qual)
    print(f"wrote the bank (neutral + {result.bank.n_expressions} OBJs) to {paths['bank']}")
    print(f"wrote the character file to {paths['character']}"
          + (f" (with {tpath}'s {', '.join(f'[{t}]' for t in tables)})" if tpath.suffix.lower() == ".toml"
             else " (with the marker protocol's [filter], [solve], [neutral])")
          + ("" if new_map is not None else " (no marker map: give --map or a character template to bind one)"))
    if "map" in paths:
        print(f"wrote the carried marker map to {paths['map']}")
    if "glb" in paths:
        print(f"wrote the GLB to {paths['glb']}")
    print(f"check it: facebank check {paths['character']}" if new_map is not None else
          f"check it: facebank check {paths['bank']} --neutral neutral --map MAP.toml")
    return 0
