"""``facebank live BANK|CHARACTER [--map MAP]``: drive a character in real time from a tracker or a phone."""

from __future__ import annotations

import argparse
import sys

from ..errors import FacebankError
from ._common import add_bank_arguments, load_inputs

_DEFAULT_PORT = {"facebank": 9000, "livelink": 11111, "facecap": 9000}


def register(sub) -> None:
    p = sub.add_parser(
        "live", help="real-time server: tracker or phone packets in, weights out (OSC/VMC, WebSocket), recorded",
        description="Listen for marker frames (facebank OSC) or ARKit weights (Live Link Face, Face Cap) on UDP, "
                    "solve each frame and publish the weights. Ctrl-C stops (the recording is closed cleanly).")
    add_bank_arguments(p)
    p.add_argument("--input", choices=["facebank", "livelink", "facecap"], default="facebank",
                   help="input protocol (default facebank: marker frames as OSC)")
    p.add_argument("--listen", metavar="HOST:PORT", help="UDP address to listen on (default 127.0.0.1:9000; "
                   "livelink: 127.0.0.1:11111)")
    p.add_argument("--vmc", default="127.0.0.1:39539", metavar="HOST:PORT",
                   help="VMC receiver of /VMC/Ext/Blend/Val and /VMC/Ext/Bone/Pos (Head, LeftEye, RightEye) "
                        "(default 127.0.0.1:39539)")
    p.add_argument("--no-vmc", action="store_true", help="send no VMC")
    p.add_argument("--osc", default="127.0.0.1:39541", metavar="HOST:PORT",
                   help="receiver of /facebank/weights, on its own port (default 127.0.0.1:39541)")
    p.add_argument("--no-osc", action="store_true", help="send no /facebank/weights")
    p.add_argument("--livelink-out", metavar="HOST:PORT",
                   help="also send Live Link Face packets (52 ARKit weights + head rotation) to Unreal's Live Link, "
                        "e.g. 127.0.0.1:11111")
    p.add_argument("--arkit", action="store_true",
                   help="send ARKit names over VMC (\"perfect sync\"): one value per ARKit name (L/R pairs ARKit "
                        "merges, browInnerUp and cheekPuff, as their mean); shapes without an ARKit name are left out")
    p.add_argument("--arkit-keep", action="store_true",
                   help="with --arkit: send the shapes without an ARKit name under their own names")
    p.add_argument("--ws", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                   help="serve the WebSocket feed for the browser viewer (default address 127.0.0.1:8765)")
    p.add_argument("--ws-origin", action="append", metavar="ORIGIN",
                   help="allow this page origin on the WebSocket (repeatable; default: same host only)")
    p.add_argument("--view", nargs="?", const=8080, type=int, metavar="PORT",
                   help="also serve the browser viewer on 127.0.0.1:PORT (default 8080), fed by this session")
    p.add_argument("--record", metavar="FILE.fbrec", help="record the session (crash-safe)")
    p.add_argument("--wav", metavar="FILE", help="a WAV fed into the recording in real time from the start")
    p.add_argument("--mic", action="store_true", help="record the microphone (needs the sounddevice package)")
    p.add_argument("--2d", dest="two_d", action="store_true",
                   help="markers carry x y only (a 3D character is then solved in the image plane)")
    p.add_argument("--units", help="units of the incoming markers (default: the map's units)")
    p.add_argument("--neutral-take", metavar="FILE", help="a take whose first frame is the neutral face "
                   "(default: the median of the first complete frames; /facebank/neutral re-captures)")
    p.add_argument("--filter", choices=["kalman", "one-euro", "none"],
                   help="causal marker filter with prediction (default: the character's [filter], else kalman)")
    p.add_argument("--max-gap", type=int, metavar="FRAMES",
                   help="frames a missing marker is bridged by prediction (default 8)")
    p.add_argument("--smooth", type=float, metavar="MU", help="temporal smoothness of the solve")
    p.add_argument("--neutral-frames", type=int, default=10, metavar="N",
                   help="complete frames whose per-marker median is the neutral face (default 10)")
    p.add_argument("--l1", type=float, metavar="BETA", help="sparsity prior beta * sum|w| (model units squared)")
    p.add_argument("--rigid", action=argparse.BooleanOptionalAction, default=None,
                   help="free rigid-motion columns absorb head motion stabilisation left")
    p.add_argument("--hold", choices=["last", "rest"], help="a frame with no marker: hold the last pose or rest")
    p.add_argument("--plain", action="store_true",
                   help="plain bounded least squares: no density neutral, filter, smoothness, L1 prior or rigid "
                        "columns (default: the marker protocol, or the character's [solve]/[filter]/[neutral])")
    p.add_argument("--arkit-map", metavar="FILE", help="phone inputs: TOML/JSON mapping {bank_expr = {arkitName = c}}")
    p.add_argument("--rate", type=float, default=0.0, metavar="HZ", help="nominal input rate (recorded)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--realtime", action="store_true",
                   help="serve under SCHED_FIFO (Linux, needs CAP_SYS_NICE): other processes cannot delay a frame")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.set_defaults(func=run)


def _out_names(character, bank) -> tuple[str, ...]:
    """The names of the weights the server publishes: the face's, then each accessory's as ``acc.name``."""
    if character is None:
        return tuple(bank.names)
    rig = character.rig()
    return tuple(rig.bank.names) + tuple(f"{a.name}.{n}" for a in rig.graph.accessories for n in a.bank.names)


def run(args: argparse.Namespace) -> int:
    from ..live.output import parse_hostport
    from ..live.server import LiveServer, read_arkit_mapping

    if args.record:
        from ._common import check_output_file

        check_output_file(args.record, "--record", (".fbrec",))
    bank, mmap, character = load_inputs(args)
    if args.input == "facebank" and mmap is None:
        raise FacebankError("live: marker input needs a marker map: pass --map MAP.toml or a character file")
    listen = parse_hostport(args.listen or f"127.0.0.1:{_DEFAULT_PORT[args.input]}", what="--listen")
    vmc = None if args.no_vmc else parse_hostport(args.vmc, what="--vmc")
    osc = None if args.no_osc else parse_hostport(args.osc, what="--osc")
    if osc is not None and osc == vmc:
        print(f"warning: --osc and --vmc are both {osc[0]}:{osc[1]}: the VMC receiver gets /facebank/weights too",
              file=sys.stderr)
    out_names = _out_names(character, bank)
    vmc_names = None
    if args.arkit_keep and not args.arkit:
        raise FacebankError("--arkit-keep: applies to --arkit (ARKit names over VMC); add --arkit")
    if args.arkit:
        from ..names import arkit_send_names

        vmc_names, lost = arkit_send_names(out_names, keep_other=args.arkit_keep)
        if lost:
            print(f"note: --arkit: {len(lost)} shapes have no ARKit name and are not sent over VMC: "
                  f"{', '.join(lost[:8])}{' ...' if len(lost) > 8 else ''} (--arkit-keep sends them by their names)")
    dims = 2 if args.two_d else (int(character.solve.dims) if character is not None else 3)
    if dims == 2 and character is not None and character.stabilise and args.input == "facebank":
        print(f"note: 2D markers: the character's head stabilisation ({', '.join(character.stabilise)}) needs 3D "
              "markers and is off", file=sys.stderr)
    neutral = None
    if args.neutral_take:
        from ..formats import read_take
        from ..pipeline import neutral_pose

        nt = read_take(args.neutral_take)
        names = (character.marker_map if character is not None else mmap).names
        absent = [n for n in names if n not in nt.names]
        if absent:
            raise FacebankError(f"--neutral-take {args.neutral_take}: lacks the map's markers {absent[:8]}")
        neutral = neutral_pose(nt.select(list(names)), 0)[:, :dims]
        if args.units is None and nt.units != "px":
            args.units = nt.units
    arkit_matrix = (read_arkit_mapping(args.arkit_map, (character.rig().bank if character is not None else bank).names)
                    if args.arkit_map else None)

    feed = None
    box: list = []  # the server, once built, answers the feed's client messages
    if args.ws:
        from ..live.wsfeed import WeightFeed

        host, port = parse_hostport(args.ws, what="--ws")
        feed = WeightFeed(host, port, allowed_origins=args.ws_origin,
                          on_message=lambda msg: box[0].on_feed_message(msg) if box else None)
    viewer = None
    if args.view is not None:
        from ..binding import Binding
        from ..viewer.server import start_viewer

        import numpy as np

        binding = (character.binding() if character is not None
                   else mmap.bind(bank) if mmap is not None else Binding.from_vertices(np.zeros(0, np.int32)))
        ws_port = parse_hostport(args.ws, what="--ws")[1] if args.ws else 0
        viewer = start_viewer(bank, binding, port=args.view, ws_port=ws_port, marker_map=mmap, character=character,
                              character_path=args.bank if character is not None else None,
                              on_message=lambda msg: box[0].on_feed_message(msg) if box else None)
        feed = viewer
    from ..options import protocol

    base = character.options() if character is not None else protocol(mmap.units if mmap is not None else "cm")
    options = (base.plain() if args.plain else base).override(l1=args.l1, rigid=args.rigid, hold=args.hold)
    outputs = []
    if args.livelink_out:
        from ..live.output import LiveLinkOutput

        host, port = parse_hostport(args.livelink_out, what="--livelink-out")
        out_names = (character.rig().bank.names if character is not None else bank.names)
        if character is not None:
            out_names = out_names + tuple(f"{a.name}.{n}" for a in character.rig().graph.accessories
                                          for n in a.bank.names)
        outputs.append(LiveLinkOutput(out_names, host, port, fps=int(args.rate) if args.rate else 60))
    interactive = sys.stderr.isatty()
    server = LiveServer(bank, mmap, character=character, input=args.input, listen=listen,
                        dims=dims, units=args.units, vmc=vmc, osc=osc, vmc_names=vmc_names,
                        feed=feed, outputs=outputs, options=options, filter=args.filter, max_gap=args.max_gap, neutral=neutral,
                        neutral_frames=args.neutral_frames, smoothness=args.smooth, arkit_matrix=arkit_matrix, status=not args.quiet,
                        status_interval=0.5 if interactive else 5.0, rate=args.rate, realtime=args.realtime)
    box.append(server)
    if viewer is not None:
        viewer.set_hello(server.hello())
        if server.solver is not None and character is None:
            viewer.session.on_bounds(lambda lo, hi: server.set_bounds(lo, hi))
            viewer.session.on_gains(lambda gains: server.set_gains(gains))
    recorder = wav = mic = None
    try:
        if feed is not None and viewer is None:
            feed.start()
        if args.record:
            from ..formats.fbrec import Recorder
            from ..live.recording import Microphone, WavFeeder

            fields = server.recorder_fields()
            recorder = Recorder(args.record, markers=fields["markers"], dims=fields["dims"], names=fields["names"],
                                units=fields["units"], rate=args.rate,
                                extra={"input": args.input, "bank": str(args.bank), "map": args.map})
            server.recorder = recorder
            if args.wav:
                wav = WavFeeder(args.wav, recorder).start()
            if args.mic:
                if not Microphone.available():
                    raise FacebankError("--mic: the sounddevice package is not installed (pip install sounddevice)")
                mic = Microphone(recorder).start()
        elif args.wav or args.mic:
            raise FacebankError("--wav/--mic: audio is recorded with the session; add --record FILE.fbrec")
        host, port = server.address
        print(f"listening: udp://{host}:{port} ({args.input} input, {len(server.marker_names)} markers, "
              f"{len(server.out_names)} expressions)")
        if vmc:
            bones = ["Head (when posed)"] + (["LeftEye", "RightEye"] if server.gaze is not None else [])
            print(f"VMC: {vmc[0]}:{vmc[1]} (/VMC/Ext/Blend/Val, /VMC/Ext/Bone/Pos {', '.join(bones)}, "
                  "/VMC/Ext/Blend/Apply)")
        if osc:
            print(f"/facebank/weights: {osc[0]}:{osc[1]}")
        if args.livelink_out:
            print(f"Live Link Face: {args.livelink_out}")
        if viewer is not None:
            print(f"viewer: {viewer.url} (WebSocket feed {viewer.feed.url})")
        elif feed is not None:
            print(f"WebSocket feed: {feed.url}")
        if recorder is not None:
            print(f"recording: {recorder.path}" + (f" (audio from {args.wav})" if args.wav else ""))
        sys.stdout.flush()
        try:
            server.serve(args.duration)
        except KeyboardInterrupt:
            print("", file=sys.stderr)
    finally:
        for source in (wav, mic):
            if source is not None:
                source.stop()
        stats = server.stats()
        server.stop()
        if recorder is not None:
            recorder.close(stats.__dict__)
        if viewer is not None:
            viewer.stop()
        elif feed is not None:
            feed.stop()
    drops = {k: v for k, v in stats.dropped.items() if v}
    print(f"frames: {stats.solved} solved of {stats.frames} received ({stats.packets} packets"
          + (f", {stats.superseded} superseded by newer ones" if stats.superseded else "")
          + (f", {stats.resyncs} resyncs" if stats.resyncs else "") + "); dropped: "
          + (", ".join(f"{k} {v}" for k, v in drops.items()) or "none"))
    if recorder is not None:
        print(f"recording: {recorder.path} ({recorder.frames_written} frames)")
    return 0
