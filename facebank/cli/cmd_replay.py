"""``facebank replay SESSION --character a.toml --character b.toml -o OUT``: one recorded performance
through several characters, with the audio kept in sync; ``--edits`` re-exports edited curves."""

from __future__ import annotations

import argparse

from ._common import add_interchange_arguments


def register(sub) -> None:
    p = sub.add_parser(
        "replay", help="run a recorded session (.fbrec) through several characters and export each",
        description="Retarget a recorded live session onto each character and write its weights CSV, GLB and "
                    "the session audio (audio.wav, starting at the export's time 0). Without --character the "
                    "session's own live weights are exported. --edits applies per-shape curve edits "
                    "(scale, offset, keys); a folder's cached solve is reused, so edits re-export without "
                    "solving again.")
    p.add_argument("session", metavar="SESSION", help="recorded session (.fbrec)")
    p.add_argument("--character", action="append", default=[], metavar="FILE.toml",
                   help="a character file (repeatable)")
    p.add_argument("-o", "--out", default="facebank-replay", metavar="OUTDIR", help="output folder")
    p.add_argument("--edits", metavar="FILE", help="curve edits (TOML or JSON: [scale], [offset], [keys])")
    p.add_argument("--formats", default="csv,glb",
                   help="comma-separated: csv,json,glb,gltf,obj,fbx,usd,usda (default csv,glb)")
    add_interchange_arguments(p)
    p.add_argument("--head-node", metavar="NAME",
                   help="avatar characters: the node (or neck bone) that carries the head motion")
    p.add_argument("--resolve", action="store_true", help="solve again even if a cached solve matches")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import FacebankError
    from ..export import FORMATS, require_formats
    from ..live.replay import replay
    from ._common import check_output_dir, interchange_formats

    check_output_dir(args.out)
    formats = tuple(f.strip() for f in args.formats.split(",") if f.strip())
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise FacebankError(f"--formats: unknown format {bad[0]!r}" if bad else "--formats: none given"
                            f"; expected some of {', '.join(FORMATS)}")
    formats = tuple(dict.fromkeys(formats + tuple(interchange_formats(args))))
    require_formats(formats)  # a missing extra is named before anything is solved
    results = replay(args.session, args.character, args.out, edits=args.edits, formats=formats,
                     resolve=args.resolve, head_node=args.head_node)
    for name, paths in results.items():
        print(f"{name}: {paths['frames']} frames ({paths['solved']})")
        for key, value in paths.items():
            if key not in ("solved", "frames", "folder"):
                print(f"  {key}: {value}")
    return 0
