"""``facebank calibrate map.toml TAKE [TAKE...] -o map.toml``: fit per-marker motion ratios on training takes."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..errors import FacebankError


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="fit per-marker performer/character motion ratios into a map",
                       description="Alternate exact solves of the weights (L1 prior, rigid nuisance, bounds) "
                                   "with closed-form per-marker motion ratios over the training takes; write "
                                   "them into the map's [calibration] ratios.")
    p.add_argument("map", metavar="MAP.toml", help="a registered marker map (facebank register)")
    p.add_argument("takes", nargs="+", metavar="TAKE", help="training takes of the performer (all 3D, or all 2D: fitted with 2D solves)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--bank", metavar="BANK", help="folder of OBJs or a .glb/.gltf")
    src.add_argument("--character", metavar="CHARACTER.toml",
                     help="a character file: its bank as solved (expressions left out, bounds)")
    p.add_argument("--neutral", default="neutral", metavar="NAME", help="neutral OBJ stem of a bank folder")
    p.add_argument("--leave-out", default="", metavar="A,B", help="expressions left out of the solve (with --bank)")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                   help="a weight's bounds (with --bank), e.g. jawForward=-0.5:1; repeatable")
    p.add_argument("--l1", type=float, default=None, metavar="BETA",
                   help="L1 prior beta, model units squared (default: the character's [solve] l1, else the "
                        "protocol's 3 mm^2 in the map's units: 0.03 for a map in cm)")
    p.add_argument("--no-rigid", action="store_true", help="no rigid-motion nuisance columns")
    p.add_argument("--lowpass", type=float, default=None, metavar="HZ",
                   help="zero-phase low-pass (default: the character's [filter] lowpass_hz, else 6; 0 = none)")
    p.add_argument("--bandwidth", type=float, default=None, metavar="MM",
                   help="density-neutral bandwidth, mm (default: the character's [neutral], else 3)")
    p.add_argument("--ratio-bounds", default="0.5,2", metavar="LO,HI", help="bounds of the ratios (default 0.5,2)")
    p.add_argument("--prior-mm", type=float, default=1.0, metavar="MM",
                   help="pull of the ratios toward their centre, millimetres of motion per frame (default 1)")
    p.add_argument("--per-side", action="store_true",
                   help="one ratio per marker (default: mirror pairs across the bank's x midplane share one)")
    p.add_argument("--pitch", action="store_true",
                   help="also fit the rotation of the performer's motion about the left-right axis "
                        "([registration] motion_pitch_deg): a closer fit, more weights at their bounds")
    p.add_argument("--poses", metavar="POSES.toml",
                   help="an animator's poses on frames of the (one) TAKE: the ratios are fitted so that those frames "
                        "solve to their poses, then a gain and threshold per posed expression where ratios are not "
                        "enough ([calibration] response)")
    p.add_argument("-o", "--out", required=True, metavar="MAP.toml",
                   help="the calibrated map; may be MAP itself (updated in place: calibrating again refits the "
                        "ratios, it does not compound them)")
    p.set_defaults(func=run)


def _defaults(args, units: str) -> None:
    """The solve the ratios are fitted under: the flags, else the character's own options (so a video
    character's prior, 0.3, is what its map is calibrated with), else the marker protocol's for the map's
    ``units`` (``options.protocol``)."""
    from ..options import protocol

    opts = None
    if args.character:
        from ..character import load_character

        opts = load_character(args.character).options()
    if args.l1 is None:
        args.l1 = opts.l1 if opts is not None and opts.l1 else protocol(units).l1
    if args.lowpass is None:
        args.lowpass = opts.lowpass_hz or 0 if opts is not None else protocol(units).lowpass_hz
    if args.bandwidth is None:
        args.bandwidth = opts.neutral_bandwidth if opts is not None else protocol(units).neutral_bandwidth
    if opts is not None and not opts.rigid:
        args.no_rigid = True


def _bank(args):
    if args.character:
        from ..character import load_character

        return load_character(args.character).solve_bank()
    from ._common import load_bank_any

    bank = load_bank_any(args.bank, args.neutral)
    drop = [n.strip() for n in args.leave_out.split(",") if n.strip()]
    unknown = [n for n in drop if n not in bank.names]
    if unknown:
        raise FacebankError(f"--leave-out: {unknown} are not expressions of {args.bank}")
    bank = bank.subset([n for n in bank.names if n not in drop]) if drop else bank
    lo, hi = bank.lo.copy(), bank.hi.copy()
    for spec in args.bound:
        try:
            name, rng = spec.split("=")
            a, b = (float(x) for x in rng.split(":"))
        except ValueError:
            raise FacebankError(f"--bound: expected NAME=LO:HI, got {spec!r}") from None
        if name not in bank.names:
            raise FacebankError(f"--bound: {name!r} is not an expression of the bank")
        if not (math.isfinite(a) and math.isfinite(b) and a <= b):
            raise FacebankError(f"--bound {spec}: expected finite numbers LO <= HI")
        lo[bank.index(name)], hi[bank.index(name)] = a, b
    return bank.with_bounds(lo=lo, hi=hi)


def run(args: argparse.Namespace) -> int:
    from ..calibrate import fit_ratios
    from ..formats import read_take
    from ..formats.maptoml import read_map
    from ..formats.maptoml import write_map
    from ._common import check_output_file

    out_path = check_output_file(args.out, suffixes=(".toml",))
    try:
        rb = tuple(float(x) for x in args.ratio_bounds.split(","))
        if len(rb) != 2:
            raise ValueError
    except ValueError:
        raise FacebankError(f"--ratio-bounds: expected LO,HI, got {args.ratio_bounds!r}") from None
    mmap = read_map(args.map)
    _defaults(args, mmap.units)
    bank = _bank(args)
    takes = [read_take(t) for t in args.takes]
    if args.poses:
        return _run_poses(args, bank, mmap, takes, rb)
    fit = fit_ratios(bank, mmap, takes, l1=args.l1, rigid=not args.no_rigid, bounds=rb,  # type: ignore[arg-type]
                     prior_mm=args.prior_mm, lowpass_hz=args.lowpass or None, bandwidth_mm=args.bandwidth,
                     symmetric=not args.per_side, pitch=args.pitch)
    m = fit.ratios
    print(f"fitted under l1 {args.l1:g}, {'rigid columns, ' if not args.no_rigid else ''}"
          f"low-pass {args.lowpass or 'none'}{' Hz' if args.lowpass else ''}, neutral bandwidth {args.bandwidth:g} mm")
    print(f"ratios over {sum(t.n_frames for t in takes)} frames of {len(takes)} take(s): "
          f"{m.min():.2f}..{m.max():.2f}, median {float(sorted(m)[len(m) // 2]):.2f}; "
          f"{len(fit.history)} alternations ({'converged' if fit.converged else 'iteration limit'}); "
          f"prior centre {fit.centre:.3f} (the typical ratio of the markers the takes move)")
    if args.pitch:
        print(f"motion pitch {fit.pitch_deg:+.1f} deg about the model's left-right axis")
    print("furthest from the centre:")
    for n, v in sorted(zip(fit.names, m), key=lambda x: -abs(x[1] - fit.centre))[:8]:
        print(f"  {n:<18} {v:.3f}")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out = write_map(out_path, fit.marker_map, header=(
        f"made by: facebank calibrate {args.map} {' '.join(args.takes)}\n"
        "([calibration] ratios scale the character's deltas per marker: A -> diag(m) A)"))
    same = Path(args.map).resolve() == out.resolve()
    print(f"wrote the map to {out}" + (" (in place of the input map: its [calibration] replaced, the ratios "
                                       "refitted from the bank's own motion)" if same else ""))
    return 0


def _run_poses(args, bank, mmap, takes, rb) -> int:
    from ..calibrate import fit_poses
    from ..formats.maptoml import write_map
    from ..poses import read_poses

    if len(takes) != 1:
        raise FacebankError(f"--poses: the poses are frames of one take; got {len(takes)} takes")
    take = takes[0]
    poses = read_poses(args.poses, rate=take.rate, n_frames=take.n_frames)
    fit = fit_poses(bank, mmap, take, poses, l1=args.l1, rigid=not args.no_rigid, bounds=rb,  # type: ignore[arg-type]
                    prior_mm=args.prior_mm, lowpass_hz=args.lowpass or None, bandwidth_mm=args.bandwidth,
                    symmetric=not args.per_side)
    m = fit.ratios
    print(f"fitted {len(poses)} poses of {args.poses} on {take.source}: ratios {m.min():.2f}..{m.max():.2f}, "
          f"{len(fit.response)} expressions with a response (gain, threshold)")
    print("pose   frame  largest error over its shapes: before -> after")
    for i, f in enumerate(fit.frames):
        print(f"  {i + 1:<4} {f:>6}  {fit.error_before[i]:.3f} -> {fit.error_after[i]:.3f}")
    for n, (g, o) in sorted(fit.response.items()):
        print(f"  response {n:<18} gain {g:.3f}, threshold {-o:.3f}")
    out = write_map(args.out, fit.marker_map, header=(
        f"made by: facebank calibrate {args.map} {args.takes[0]} --poses {args.poses}\n"
        "([calibration] ratios scale the character's deltas per marker; response: w -> gain w + offset)"))
    print(f"wrote the map to {out}")
    return 0
