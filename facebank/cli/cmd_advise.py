"""``facebank advise BANK --neutral NAME -k 68 -o map.toml``: choose marker positions for a bank."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..errors import FacebankError
from ._common import add_source_arguments


def _vertex_list(text: str | None, what: str) -> np.ndarray | None:
    """'0:9409,12000,13000:13010' -> vertex indices (half-open ranges), or a file of integers."""
    if not text:
        return None
    p = Path(text)
    if p.is_file():
        try:
            return np.loadtxt(p, dtype=np.int64, ndmin=1)
        except ValueError as exc:
            raise FacebankError(f"--{what}: {p}: expected whitespace-separated vertex indices ({exc})") from None
    out: list[int] = []
    for part in text.split(","):
        try:
            if ":" in part:
                a, b = part.split(":")
                out += list(range(int(a), int(b)))
            else:
                out.append(int(part))
        except ValueError:
            raise FacebankError(f"--{what}: {part!r} is not a vertex index or start:stop range") from None
    return np.array(out, dtype=np.int64)


def register(sub) -> None:
    p = sub.add_parser("advise", help="choose K marker vertices that make the solve best conditioned",
                       description="Greedy optimal-design marker placement; writes the markers as a map.")
    p.add_argument("bank", metavar="BANK", help="folder of OBJ expressions, .glb/.gltf, or a character .toml")
    add_source_arguments(p)
    p.add_argument("-k", type=int, default=68, help="number of markers (default 68)")
    p.add_argument("-o", "--out", default="advised-map.toml", metavar="MAP.toml", help="map to write")
    p.add_argument("--criterion", choices=["D", "E"], default="D",
                   help="D-optimal (log det) or E-optimal (min eigenvalue)")
    p.add_argument("--dims", type=int, choices=[2, 3], default=3)
    p.add_argument("--candidates", metavar="LIST",
                   help="vertices markers may go on, e.g. 0:9409 (ICT's face) or a file of indices; default "
                        "all that move inside the face region the bank or character defines (a bank folder's "
                        "vertex_indices.json face vertices, sub-bank regions, the mesh parts of its map's "
                        "markers, less rigid items)")
    p.add_argument("--forbid", metavar="LIST", help="vertices where no marker may go (same syntax)")
    p.add_argument("--min-spacing", type=float, default=0.0, metavar="DIST",
                   help="minimum distance between markers on the neutral, model units (default 0)")
    p.add_argument("--compare", metavar="MAP.toml",
                   help="also evaluate this map (e.g. the landmarks in use) against the advice")
    p.add_argument("--units", default="cm", help="model units written into the map (default cm)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..advisor import advise, bank_face_vertices, candidate_vertices, character_face_region, evaluate, face_region
    from ..formats.maptoml import read_map, write_map
    from ._common import check_output_file, load_bank_any

    check_output_file(args.out, suffixes=(".toml",))
    path = Path(args.bank)
    units = args.units
    compare = read_map(args.compare) if args.compare else None
    if path.suffix.lower() == ".toml" and path.is_file():
        from ..character import load_character

        ch = load_character(path)
        bank = ch.solve_bank()
        units = ch.marker_map.units
        compare = compare or ch.marker_map
        region = character_face_region(ch, binding=ch.binding(), reach=None)
    else:
        bank = load_bank_any(path, args.neutral, args.mesh)
        region = face_region(bank, face_vertices=bank_face_vertices(path if path.is_dir() else None, bank.n_vertices))
    allowed = _vertex_list(args.candidates, "candidates")
    if allowed is None and region is not None:
        allowed = region.vertices
        print(f"markers inside the face region: {region.describe(bank.n_vertices)}")
    cand = candidate_vertices(bank, allowed=allowed, forbidden=_vertex_list(args.forbid, "forbid"))
    print(f"advising {args.k} markers on {bank.n_expressions} expressions from {len(cand)} candidate vertices "
          f"({args.criterion}-optimal)")
    adv = advise(bank, args.k, criterion=args.criterion, dims=args.dims, candidates=cand,
                 min_spacing=args.min_spacing)
    if adv.ignored:
        print(f"ignored (no candidate vertex moves with them): {', '.join(adv.ignored)}")
    mmap = adv.marker_map(units=units, source=str(args.out))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    header = (f"written by facebank advise: {args.k} markers, {args.criterion}-optimal, bank {path}\n"
              f"condition number of the design {adv.condition:.4g}")
    write_map(out, mmap, header=header)
    kept = bank if not adv.ignored else bank.subset([n for n in bank.names if n not in adv.ignored])
    rows = [evaluate(kept, mmap.bind(kept), dims=args.dims, name="advised")]
    if compare is not None:
        rows.append(evaluate(kept, compare.bind(kept), dims=args.dims, name=f"{compare.source}"))
    print(f"synthetic recovery on {kept.n_expressions} expressions (200 frames, noise 0.01 model units):")
    print(f"  {'map':<32s} {'K':>4s} {'rank':>5s} {'condition':>10s} {'weight RMSE':>12s} {'vertex RMSE':>12s}")
    for r in rows:
        print(f"  {r.name[-32:]:<32s} {r.n_markers:4d} {r.rank:5d} {r.condition:10.4g} {r.weight_rmse:12.4f} "
              f"{r.vertex_rmse:12.5f}")
    print(f"wrote the map to {out}")
    return 0
