"""``facebank view BANK|CHARACTER``: the browser viewer on 127.0.0.1 (mask posing, bounds, gains, keys, timeline)."""

from __future__ import annotations

import argparse
import time
import warnings

from ..errors import FacebankError
from ._common import add_bank_arguments, load_inputs


def register(sub) -> None:
    p = sub.add_parser("view", help="open the character in the browser viewer (pose it with the mask, tune bounds)",
                       description="Serves a page on 127.0.0.1 showing the character shaded in 3D with its markers "
                                   "and mask; drag a mask point to re-solve the face, edit bounds and gains, store "
                                   "keys and scrub a take. BANK 'demo' views the embedded demo character.")
    add_bank_arguments(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--take", metavar="FILE", help="a take of markers (.trc, .c3d, .csv, .fbrec) solved for the timeline")
    src.add_argument("--session", metavar="FILE.fbrec", help="a recorded live session for the timeline")
    src.add_argument("--weights", metavar="FILE.csv", help="a weights CSV (frame,time,<names>) for the timeline")
    p.add_argument("--poses", metavar="POSES.toml",
                   help="the poses file of --take: read when it exists; 'Save pose' writes it "
                        "(default facebank-out/view/poses.toml)")
    p.add_argument("--port", type=int, default=8080, help="HTTP port of the page (default 8080; 0 = any free port)")
    p.add_argument("--ws-port", type=int, default=0, help="WebSocket port (default: any free port)")
    p.add_argument("--no-browser", action="store_true", help="print the URL only; do not open a browser")
    p.add_argument("--seconds", type=float, default=None, help=argparse.SUPPRESS)  # run for a while, then exit (tests)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..viewer import load_timeline, start_viewer

    character = None
    take = None
    timeline = None
    if args.bank == "demo":
        from ..demo import build_demo

        demo = build_demo()
        bank, mmap = demo.bank, demo.marker_map
        take = demo.take if not (args.session or args.weights or args.take) else None
    else:
        bank, mmap, character = load_inputs(args)
    if mmap is None:
        raise FacebankError("view: a marker map is needed for the mask: pass --map MAP.toml or a character file")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        binding = mmap.bind(bank)
    if args.poses and take is None and not args.take:
        raise FacebankError("--poses: poses are frames of a take; give --take TAKE too")
    if args.take:
        from ..formats import read_take

        take = read_take(args.take)
    elif args.session:
        timeline = load_timeline(args.session, bank, mmap, kind="session")
    elif args.weights:
        timeline = load_timeline(args.weights, bank, mmap, kind="weights")
    char_path = args.bank if character is not None else None
    viewer = start_viewer(bank, binding, port=args.port, ws_port=args.ws_port, character=character,
                          character_path=char_path, marker_map=mmap, timeline=timeline, take=take,
                          open_browser=not args.no_browser, poses_path=args.poses)
    viewer.session.on_saved(lambda what, paths: print(f"{what}: {', '.join(map(str, paths))}", flush=True))
    tl = viewer.session.timeline
    print(f"viewer: {bank.n_vertices} vertices, {bank.n_expressions} expressions, {binding.n_markers} markers"
          + (f"; timeline {tl.n_frames} frames from {tl.source}" if tl is not None else ""))
    print(f"viewer: {viewer.url}  (WebSocket {viewer.feed.url}); Ctrl-C to stop", flush=True)
    try:
        t_end = None if args.seconds is None else time.monotonic() + args.seconds
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    finally:
        viewer.stop()
    return 0
