"""``facebank batch INPUTS... --character a.toml --character b.toml -o OUT``: an archive of takes through
several characters on Dask (``facebank.batch.run``), resumable; a LocalCluster or ``--scheduler ADDR``."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser(
        "batch", help="retarget an archive of takes onto several characters on Dask (resumable)",
        description="Run every (take, character) pair as one task on a Dask cluster: a LocalCluster of worker "
                    "processes started here (one per core, --workers N) or an existing one (--scheduler). Each "
                    "task writes OUT/<character>/<take>/ (weights, head.csv, confidence.csv; --glb, --fbx, "
                    "--usd, --report, --obj). OUT/batch.json records each task's input hash and outcome: a re-run skips the "
                    "tasks that are complete and unchanged. OUT/summary.csv sums up each character. A take that "
                    "carries too few of a character's markers is left out for that character (one line in the "
                    "summary; --strict fails it). Exits 1 when a task failed (its error is in the summary), 2 on "
                    "a user error.")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="take files (.trc .c3d .csv .fbrec), folders searched for them, or manifests "
                        "(.toml with [[take]] tables, or .csv with a 'take' column; per-take name, characters, options)")
    p.add_argument("--character", action="append", default=[], metavar="FILE.toml", required=True,
                   help="a character file (repeatable)")
    p.add_argument("-o", "--out", default="facebank-batch", metavar="OUTDIR", help="output folder (default facebank-batch)")
    g = p.add_argument_group("engine")
    g.add_argument("--workers", type=int, metavar="N", help="LocalCluster worker processes (default: one per core)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="submit to a running Dask scheduler (dask scheduler / dask worker) instead; its workers must "
                        "see the inputs and OUTDIR at the same paths")
    g.add_argument("--dashboard", metavar="HOST:PORT",
                   help="LocalCluster dashboard address (default 127.0.0.1:8787, another port when taken)")
    g.add_argument("--no-dashboard", action="store_true", help="no LocalCluster dashboard")
    g.add_argument("--redo", action="store_true", help="run every task again, complete or not")
    g.add_argument("--strict", action="store_true",
                   help="fail a task whose take the character's map cannot cover (default: leave that pair out, "
                        "one line in the summary)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    from ._common import add_solve_options

    add_solve_options(p)
    p.add_argument("--units", help="units of CSV takes that do not declare them")
    o = p.add_argument_group("outputs (besides the weights), as facebank solve")
    o.add_argument("--glb", action="store_true", help="the animated character as GLB")
    o.add_argument("--report", action="store_true", help="plots and a summary of each solve")
    o.add_argument("--obj", action="store_true", help="a rebuilt OBJ for every frame")
    o.add_argument("--obj-frames", metavar="LIST", help="rebuilt OBJs for these frames only, e.g. 0,10,20 or 0:100:5")
    from ._common import add_interchange_arguments

    add_interchange_arguments(o)
    o.add_argument("--arkit", action="store_true", help="ARKit-52 names in the weights files")
    o.add_argument("--head-node", metavar="NAME", help="avatar: the node that carries the head motion")
    p.set_defaults(func=run)


def _options(args: argparse.Namespace) -> dict:
    """The solve flags in the batch's file form (``facebank.batch.OPTIONS``); None = not given."""
    stab = args.stabilise
    return {"neutral_frame": args.neutral_frame, "neutral_take": args.neutral_take,
            "neutral_method": args.neutral_method, "stabilise": stab, "lowpass": args.lowpass,
            "smooth": args.smooth, "temporal": args.temporal, "method": args.method, "l1": args.l1,
            "rigid": args.rigid, "post": args.post, "noise": args.noise, "hold": args.hold,
            "allow_partial": True if args.allow_partial else None, "units": args.units,
            "plain": True if args.plain else None}


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def run(args: argparse.Namespace) -> int:
    from .. import batch
    from ..errors import FacebankError
    from ._common import check_output_dir, interchange_formats

    out = check_output_dir(args.out)
    interchange = interchange_formats(args)
    if args.obj and args.obj_frames:
        raise FacebankError("--obj and --obj-frames: give one (--obj writes every frame)")
    obj = True if args.obj else (args.obj_frames or False)
    if args.scheduler and (args.dashboard or args.no_dashboard):
        flag = "--dashboard" if args.dashboard else "--no-dashboard"
        raise FacebankError(f"{flag}: the cluster at {args.scheduler} has its own dashboard (dask scheduler "
                            "--dashboard-address)")
    if args.dashboard:
        from ..live.output import parse_hostport

        parse_hostport(args.dashboard, what="--dashboard")
    dashboard = None if args.no_dashboard else (args.dashboard or "127.0.0.1:8787")
    res = batch.run(args.inputs, args.character, out, options=_options(args), glb=args.glb, report=args.report,
                    obj=obj, arkit=args.arkit, head_node=args.head_node, interchange=interchange,
                    workers=args.workers,
                    scheduler=args.scheduler, dashboard=dashboard,
                    redo=args.redo, strict=args.strict, progress=not args.no_progress,
                    log=lambda m: print(m, flush=True))
    ran = len(res.ran)
    uncovered = f", {res.count('uncovered')} not covered" if res.count("uncovered") else ""
    counts = f"({res.count('done')} done, {res.count('failed')} failed, {res.count('skipped')} skipped{uncovered})"
    if ran:
        print(f"ran {_count(ran, 'task')} on {_count(res.workers, 'worker')} in {res.seconds:.1f} s "
              f"{counts}")
    else:
        known = " or known not covered" if res.count("uncovered") else ""
        print(f"nothing to run: every task is complete and unchanged{known} {counts}; --redo runs them again")
    print(batch.format_summary(res.summary))
    print(f"outputs: {res.out}/<character>/<take>/")
    print(f"manifest: {res.state_file}")
    print(f"summary: {res.summary_file}")
    return 1 if res.count("failed") else 0
