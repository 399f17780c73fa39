"""``facebank track --video FILE | --camera N [--send HOST:PORT] [--out TAKE.csv]``: MediaPipe face mesh ->
``facebank live``, or a take for ``facebank solve`` (head motion removed in both; see ``facebank.track.video``)."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("track", help="track a face in a video or webcam with MediaPipe and stream it to facebank live",
                       description="Runs MediaPipe's face mesh (478 landmarks with irises) on each frame in its own "
                                   "process (.venv-track; see 'facebank track --setup') and sends the landmarks as "
                                   "markers over OSC /facebank/frame, in the order of --map, with the head's "
                                   "motion (scale, rotation, shift) removed; --out writes them as a CSV take. "
                                   "Solve a video take with --map ict-video's file and --stabilise none "
                                   "--neutral-method density --l1 0.3 --rigid --lowpass 6 (facebank.track.video).")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--video", metavar="FILE", help="a video file")
    src.add_argument("--camera", metavar="N", help="a camera index (0 = the first webcam)")
    src.add_argument("--image", metavar="FILE", help="a still image, repeated ('astronaut': scikit-image's)")
    src.add_argument("--setup", action="store_true", help="print the commands that set up .venv-track")
    p.add_argument("--map", default=None, metavar="MAP",
                   help="the live server's map: 'ict-video' (the video map), 'ict', 'demo' (shipped MediaPipe maps) "
                        "or a TOML with mpNNN markers "
                        "(default: all 478 landmarks in index order)")
    p.add_argument("--send", metavar="HOST:PORT", help="facebank live's address (its default is 127.0.0.1:9000)")
    p.add_argument("--save", metavar="FILE.npz", help="also save the landmarks (T, 478, 3) in pixels")
    p.add_argument("--out", metavar="TAKE.csv", help="write the markers as a facebank CSV take (map order and units, "
                                                   "head motion removed) for facebank solve, and the head's "
                                                   "rotation as TAKE.head.csv (facebank solve --head)")
    p.add_argument("--mirror", action="store_true",
                   help="the source is mirrored (a selfie camera): flip each image before tracking, so the "
                        "performer's left eye drives the character's left (default: a camera that is not "
                        "mirrored, the performer's left on the image's right)")
    p.add_argument("--peer", metavar="MODEL.task",
                   help="with --save: also save MediaPipe's own blendshape scores (its Face Landmarker task "
                        "model) beside the landmarks, to compare with")
    p.add_argument("--keep-head", action="store_true",
                   help="leave the head motion in (markers centred and scaled on the eye corners)")
    p.add_argument("--max-frames", type=int, help="stop after N frames")
    p.add_argument("--realtime", action="store_true", help="pace a video at its frame rate")
    p.add_argument("--quiet", action="store_true", help="no status line")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import FacebankError
    from ..track import SETUP, resolve_map, run_tracker

    if args.setup:
        print(SETUP.replace(" && ", "\n"))
        return 0
    if not (args.video or args.camera is not None or args.image):
        raise FacebankError("track: give a source: --video FILE, --camera N or --image FILE")
    from ..live.output import parse_hostport
    from ._common import check_output_file

    if args.send:
        parse_hostport(args.send, what="--send")
    if args.camera is not None and not args.camera.strip().isdigit():
        raise FacebankError(f"--camera: expected a camera index (0, 1, ...), got {args.camera!r}")
    for flag, value, suffix in (("--out", args.out, ".csv"), ("--save", args.save, ".npz")):
        if value:
            check_output_file(value, flag, (suffix,))
    argv: list[str] = []
    for flag, value in (("--video", args.video), ("--camera", args.camera), ("--image", args.image),
                        ("--send", args.send), ("--save", args.save), ("--out", args.out),
                        ("--peer", args.peer)):
        if value is not None:
            argv += [flag, str(value)]
    mp_map = resolve_map(args.map)
    if mp_map is not None:
        argv += ["--map", str(mp_map)]
    if args.max_frames is not None:
        argv += ["--max-frames", str(args.max_frames)]
    if args.peer and not args.save:
        raise FacebankError("track: --peer saves its scores with the landmarks; give --save FILE.npz")
    argv += ["--realtime"] * bool(args.realtime) + ["--quiet"] * bool(args.quiet) + ["--keep-head"] * bool(args.keep_head)
    argv += ["--mirror"] * bool(args.mirror)
    done = run_tracker(argv)
    if args.save and done.returncode == 0:
        print(f"landmarks: {args.save}")
    if args.out and done.returncode == 0:
        print(f"take: {args.out}")
    return done.returncode
