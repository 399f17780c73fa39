"""Retargeting quality on the shared AnimFace takes: the fitting protocol against the shipped baseline.

The protocol (issue 10), each fitted part fitted on the OTHER take only (train Cheeks -> test Eyebrows,
train Eyebrows -> test Cheeks):

1. registration from the training take's density neutral: a similarity from the pairs file, every
   marker bound to its closest face-surface point (``register.register_take``);
2. per-marker motion ratios fitted on the training take (``calibrate.fit_ratios``);
3. the test take: stabilised, 6 Hz zero-phase low-pass, its own density neutral, displacements carried
   by s Q (``FramePipeline.prepare``), solved with the L1 prior and six rigid nuisance
   columns (``calibrate.prior_solve``; ``facebank.Solver`` once it has ``l1``/``rigid``).

The peer in the same run is the shipped example as it was before (warped, snapped registration,
per-axis gains, frame-0 neutral, plain solve), given as a map with ``--baseline-map``.

Numbers (the issue's): marker residual RMS (mm, of the full model A w + R nu; the w-only residual
beside it), share of frames with any weight at a bound (hi, or lo where lo < 0), eye/brow mass on
Cheeks (mean per frame of sum |w| over eye*/brow* shapes), jaw mass on Eyebrows (jaw* shapes), mean
eyeWide_L/R on Eyebrows, jawOpen's correlation with the chin marker's drop (both takes).

    python benchmarks/quality.py [--shared ../shared/data] [--baseline-map OLD.toml] [--render DIR] [--per-side]
                                 [--halves]

``--halves``: takes that do not begin at rest. Each take is cut in two; each half is solved with the
ratios fitted on the other take and this take's other half (registration from CheeksMoCap, as shipped),
its density neutral started from frame 0 against from the registered rest face (the default).

The floor lines: the same design (binding, ratios, rigid columns) with no L1 term and no upper bounds,
per frame. No solve knob (beta, bounds, smoothness, low-pass) can take the residual below it: measured
1.547 mm (Cheeks) and 1.149 mm (Eyebrows), so the knobs only trade pegging against residual above that
wall; only a better design (binding, ratios) or bank moves it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from facebank import load_bank  # noqa: E402
from facebank.calibrate import fit_ratios, prior_solve  # noqa: E402
from facebank.formats.c3d import read_c3d  # noqa: E402
from facebank.register import read_pairs, register_take  # noqa: E402

# The example character's options, chosen by principle: leave-outs and bounds come from
# examples/animface-ict-character.toml (gaze and pupil shapes out: no iris markers; jawForward down to
# -0.5: performers retract the jaw); the solve and neutral options are these, until the character file
# carries them ([solve] l1, rigid; [neutral] method, bandwidth_mm):
#  - beta = 0.03 cm^2: the L1 term is the MAP form of a Laplace prior on each weight, so
#    beta = 2 sigma^2 / b with sigma the per-coordinate misfit a good solve leaves on real markers
#    (~0.8 mm: tracker noise plus the performer's and character's different skin) and b the mean weight
#    of a shape in use (~0.4): 2 * 0.08^2 / 0.4 = 0.032 cm^2. It keeps the bank's opposite pairs
#    (eyeBlink/eyeWide, jawOpen/mouthShrugLower) from switching on together to cancel;
#  - 6 Hz low-pass: facial motion has little energy above 5 Hz, marker noise does;
#  - 3 mm neutral bandwidth: the spread of a resting marker, under any gesture's motion.
CHARACTER = REPO / "examples" / "animface-ict-character.toml"
L1 = 0.03
LOWPASS_HZ = 6.0
BANDWIDTH_MM = 3.0
TAKES = ("CheeksMoCap", "EyebrowsMoCap")


def _spec() -> dict:
    import tomllib

    return tomllib.loads(CHARACTER.read_text())


def character_bank(ict: Path, *, bounds: bool = True):
    """The example character's bank as solved: ICT-FaceKit minus its leave_out, with its [bounds]
    (read from examples/animface-ict-character.toml, the one place they are chosen)."""
    spec = _spec()
    bank = load_bank(ict, neutral="generic_neutral_mesh")
    drop = set(spec["bank"].get("leave_out", []))
    bank = bank.subset([n for n in bank.names if n not in drop])
    if not bounds:
        return bank
    lo, hi = bank.lo.copy(), bank.hi.copy()
    for n, b in spec.get("bounds", {}).items():
        i = bank.index(n)
        lo[i], hi[i] = b.get("lo", lo[i]), b.get("hi", hi[i])
    return bank.with_bounds(lo=lo, hi=hi)


@dataclass
class Solved:
    weights: np.ndarray     # (T, N)
    residual: np.ndarray    # (T, K) marker residual of the full model, map units
    residual_w: np.ndarray  # (T, K) of A w alone
    chin_drop: np.ndarray   # (T,) downward displacement of the Chin marker, map units
    lo: np.ndarray
    hi: np.ndarray
    names: tuple
    marker_names: tuple
    displacements: np.ndarray | None = None  # (T, K, 3) the performer's, model units
    points: np.ndarray | None = None         # (K, 3) bound points on the neutral
    design: np.ndarray | None = None         # (3K, N) diag(m) A as solved
    row_weights: np.ndarray | None = None
    objective: np.ndarray | None = None      # (T,) the solve's objective


def character_options(ict: Path):
    """The example character's solve options ([solve], [filter], [neutral] of its file): what
    ``facebank solve examples/animface-ict-character.toml`` runs."""
    from facebank.character import load_character

    return load_character(CHARACTER, bank=load_bank(ict, neutral="generic_neutral_mesh")).options()


def solve_protocol(bank, mmap, take, options) -> Solved:
    """Solve one take through the one frame pipeline (``FramePipeline.from_map(bank, map).take``) with
    the character's options; the map's ratios are applied by its binding."""
    import warnings

    from facebank.pipeline import FramePipeline

    pipe = FramePipeline.from_map(bank, mmap, options=options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = pipe.take(take)
    if not res.solve.success:
        print(f"  warning: {int((res.solve.status != 0).sum())} frames did not reach the optimum")
    fit_w = np.einsum("tn,nkd->tkd", res.weights, res.binding.design(bank, 3).T.reshape(-1, res.binding.n_markers, 3))
    res_w = np.linalg.norm(fit_w - res.displacements, axis=2)
    chin = -res.displacements[:, res.binding.names.index("Chin"), 1]
    return Solved(res.weights, res.marker_residuals(), res_w, chin, bank.lo, bank.hi, bank.names, res.binding.names,
                  res.displacements, pipe.bound_points, res.binding.design(bank, 3), res.binding.row_weights(3),
                  np.asarray(res.solve.objective))


def verify(s: Solved, *, l1: float = L1, every: int = 25) -> float:
    """The peer: every ``every``-th frame re-solved with scipy's lsq_linear (bvls, tol 1e-12) on the
    equivalent problem (the L1 term of a one-signed weight is a shift of e; a weight with lo < 0 < hi
    is solved on both sides of 0). Returns the largest relative excess of facebank's objective over
    scipy's (<= ~1e-9 when the solve is exact)."""
    from scipy.optimize import lsq_linear

    from facebank.solve import rigid_columns

    B = np.hstack([s.design, rigid_columns(s.points, 3)]) * s.row_weights[:, None]
    n, nr = s.design.shape[1], 6
    lo = np.r_[s.lo, np.full(nr, -np.inf)]
    hi = np.r_[s.hi, np.full(nr, np.inf)]
    both = [j for j in range(n) if lo[j] < 0 < hi[j]]
    H = B.T @ B
    worst = 0.0
    for t in range(0, len(s.weights), every):
        e = s.displacements[t].ravel() * s.row_weights
        best = np.inf
        for signs in np.array(np.meshgrid(*[[1.0, -1.0]] * len(both))).reshape(len(both), -1).T:
            blo, bhi = lo.copy(), hi.copy()
            slope = np.r_[np.where(s.lo >= 0, 1.0, -1.0), np.zeros(nr)]
            for j, sg in zip(both, signs):
                slope[j] = sg
                (blo if sg > 0 else bhi)[j] = 0.0
            shift = B @ np.linalg.solve(H, l1 * slope / 2)
            x = lsq_linear(B, e - shift, bounds=(blo, bhi), method="bvls", tol=1e-12).x
            best = min(best, float(np.sum((B @ x - e) ** 2) + l1 * np.abs(x[:n]).sum()))
        worst = max(worst, (s.objective[t] - best) / best)
    return worst


def floor(s: Solved) -> tuple[float, float]:
    """The least any per-frame solve of this design can leave (mm RMS over the markers): the take's
    frames fitted with the same diag(m) A and rigid columns but no L1 term and no upper bounds (w >= lo
    only), and with no bounds at all (least squares). No choice of beta, bounds, smoothness or low-pass
    gets the marker residual below the first; only the design (binding, ratios) or the bank moves it."""
    from facebank.solve import rigid_columns

    T, K, _ = s.displacements.shape
    E = s.displacements.reshape(T, -1)
    sol = prior_solve(s.design, E, lo=s.lo, hi=np.full_like(s.hi, np.inf), row_weights=s.row_weights,
                      l1=0.0, rigid_points=s.points)
    lo_only = float(np.sqrt(np.nanmean(((sol.fit - E).reshape(T, K, 3) ** 2).sum(axis=2)))) * 10
    B = np.hstack([s.design, rigid_columns(s.points, 3)]) * s.row_weights[:, None]
    ok = np.isfinite(E).all(axis=1)
    X, *_ = np.linalg.lstsq(B, (E[ok] * s.row_weights).T, rcond=None)
    free = float(np.sqrt(np.mean((((B @ X).T / s.row_weights - E[ok]).reshape(-1, K, 3) ** 2).sum(axis=2)))) * 10
    return lo_only, free


def solve_baseline(ict: Path, map_path: Path, take) -> Solved:
    """The shipped example as it was: its map (gains, warped registration), stabilised, 6 Hz low-pass,
    frame-0 neutral, displacements carried by the map's ``linear`` and its gains, the plain bounded solve
    (no L1, no rigid columns), bounds [0, 1]."""
    from facebank import read_map
    from facebank.register import prepare_take

    bank = character_bank(ict, bounds=False)
    mmap = read_map(map_path)
    prep, _ = prepare_take(take, units=mmap.units, stable=mmap.extra["stabilise"]["markers"],
                           lowpass_hz=LOWPASS_HZ)
    prep = prep.select(list(mmap.names))
    binding = mmap.bind(bank)
    L = np.asarray(mmap.extra["registration"]["linear"], dtype=np.float64)
    gains = np.asarray([e.gain for e in mmap.markers], dtype=np.float64)
    pos = prep.positions.astype(np.float64)
    E = ((pos - pos[0][None]) @ L.T) * gains[None]
    A = binding.design(bank, 3)
    T, K = E.shape[:2]
    sol = prior_solve(A, E.reshape(T, -1), lo=bank.lo, hi=bank.hi, row_weights=binding.row_weights(3))
    r = np.linalg.norm((sol.fit - E.reshape(T, -1)).reshape(T, K, 3), axis=2)
    chin = -E[:, binding.names.index("Chin"), 1]
    return Solved(sol.weights, r, r, chin, bank.lo, bank.hi, bank.names, binding.names, E,
                  binding.points(bank.neutral))


def metrics(s: Solved, units: str = "cm") -> dict:
    to_mm = {"cm": 10.0, "mm": 1.0, "m": 1000.0}[units]
    w = s.weights
    span = np.where(np.isfinite(s.hi - s.lo), s.hi - s.lo, 1.0)
    at_hi = np.abs(w - s.hi) <= 1e-6 * span
    at_lo = (np.abs(w - s.lo) <= 1e-6 * span) & (s.lo < 0)
    names = s.names
    eye = [i for i, n in enumerate(names) if n.startswith(("eye", "brow"))]
    jaw = [i for i, n in enumerate(names) if n.startswith("jaw")]
    jo = names.index("jawOpen")
    corr = float(np.corrcoef(w[:, jo], s.chin_drop)[0, 1]) if w[:, jo].std() > 0 else float("nan")
    return {
        "residual_mm": float(np.sqrt(np.nanmean(s.residual ** 2))) * to_mm,
        "residual_w_mm": float(np.sqrt(np.nanmean(s.residual_w ** 2))) * to_mm,
        "pegged": float((at_hi | at_lo).any(axis=1).mean()),
        "eye_brow_mass": float(np.abs(w[:, eye]).sum(axis=1).mean()),
        "jaw_mass": float(np.abs(w[:, jaw]).sum(axis=1).mean()),
        "eyeWide_L": float(w[:, names.index("eyeWide_L")].mean()),
        "eyeWide_R": float(w[:, names.index("eyeWide_R")].mean()),
        "jawOpen_corr": corr,
        "weight_sum": float(np.abs(w).sum(axis=1).mean()),
    }


def run_protocol(shared: Path, *, l1: float = L1, rigid: bool = True, prior_mm: float = 1.0,
                 bandwidth_mm: float = BANDWIDTH_MM, neutral: str = "density", calibrate: bool = True,
                 verbose: bool = True, options=None, symmetric: bool = True, pitch: bool = False):
    """Cross-validated protocol: {test take name: (metrics, Solved, trained map)}; the test take is solved
    with ``options`` (default: the example character's)."""
    ict, anim = shared / "ict-facekit", shared / "animface"
    bank = character_bank(ict)
    options = options if options is not None else character_options(ict)
    pairs = read_pairs(REPO / "examples" / "animface-ict-pairs.toml", bank_path=ict)
    takes = {n: read_c3d(anim / f"{n}.c3d") for n in TAKES}
    out = {}
    for test in TAKES:
        train = [n for n in TAKES if n != test][0]
        t0 = time.perf_counter()
        reg = register_take(bank, takes[train], pairs, lowpass_hz=LOWPASS_HZ, bandwidth_mm=bandwidth_mm,
                            neutral_method=neutral)
        fit = fit_ratios(bank, reg.marker_map, takes[train], l1=l1, rigid=rigid, lowpass_hz=LOWPASS_HZ,
                         bandwidth_mm=bandwidth_mm, prior_mm=prior_mm, neutral=neutral,
                         max_iter=60 if calibrate else 0, symmetric=symmetric, pitch=pitch)
        s = solve_protocol(bank, fit.marker_map, takes[test], options)
        m = metrics(s)
        if verbose:
            lo_r, hi_r = fit.ratios.min(), fit.ratios.max()
            print(f"  train {train} -> test {test}: registration surface RMS {reg.rms * 10:.2f} mm, "
                  f"ratios {lo_r:.2f}..{hi_r:.2f} in {len(fit.history)} alternations "
                  f"({'converged' if fit.converged else 'not converged'})"
                  + (f", motion pitch {fit.pitch_deg:+.1f} deg" if pitch else "") + f", {time.perf_counter() - t0:.1f} s")
        out[test] = (m, s, fit.marker_map)
    return out


TARGETS = {"CheeksMoCap": {"residual_mm": 1.6, "pegged": 0.30, "eye_brow_mass": 0.7},
           "EyebrowsMoCap": {"residual_mm": 1.25, "pegged": 0.25, "jaw_mass": 0.10, "eyeWide_L": 0.25,
                             "eyeWide_R": 0.25}}


def half(take, h: int):
    """The first (h = 0) or second (h = 1) half of a take, its times from 0."""
    from facebank.take import Take

    T = take.n_frames
    a, b = (0, T // 2) if h == 0 else (T // 2, T)
    return Take(names=take.names, positions=take.positions[a:b], rate=take.rate, units=take.units,
                times=None if take.times is None else take.times[a:b] - take.times[a], source=f"{take.source}[{h}]")


def run_halves(shared: Path, **fit_kw) -> dict:
    """{label: {take: metrics averaged over its two halves}} for the frame-0 and registered-rest starts."""
    ict, anim = shared / "ict-facekit", shared / "animface"
    bank = character_bank(ict)
    options = character_options(ict)
    pairs = read_pairs(REPO / "examples" / "animface-ict-pairs.toml", bank_path=ict)
    takes = {n: read_c3d(anim / f"{n}.c3d") for n in TAKES}
    reg = register_take(bank, takes["CheeksMoCap"], pairs, lowpass_hz=LOWPASS_HZ, bandwidth_mm=BANDWIDTH_MM)
    out: dict = {}
    for label, neutral in (("density neutral from frame 0", 0), ("from the registered rest (default)", None)):
        rows = {}
        for n in TAKES:
            other = [m for m in TAKES if m != n][0]
            ms = []
            for h in (0, 1):
                fit = fit_ratios(bank, reg.marker_map, [takes[other], half(takes[n], 1 - h)], l1=L1,
                                 lowpass_hz=LOWPASS_HZ, bandwidth_mm=BANDWIDTH_MM, **fit_kw)
                opts = options.override(neutral=neutral) if neutral is not None else options
                ms.append(metrics(solve_protocol(bank, fit.marker_map, half(takes[n], h), opts)))
            rows[n] = {k: float(np.mean([m[k] for m in ms])) for k in ms[0]}
        out[label] = rows
    return out


def _print(title: str, results: dict) -> None:
    keys = ["residual_mm", "residual_w_mm", "pegged", "eye_brow_mass", "jaw_mass", "eyeWide_L", "eyeWide_R",
            "jawOpen_corr", "weight_sum"]
    print(title)
    print(f"  {'take':<15}" + "".join(f"{k:>14}" for k in keys))
    for take, m in results.items():
        print(f"  {take:<15}" + "".join(f"{m[k]:>14.3f}" for k in keys))


def render(shared: Path, results: dict, out_dir: Path, n_frames: int = 4) -> list[Path]:
    """Front views of the solved ICT face at each take's frames of largest marker motion (RMS
    displacement over the markers, picks at least 1 s apart), beside the neutral. Red dots: where the
    performer's markers ask the bound points to be (bound point + displacement); blue: where the solved
    face puts them. Returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from facebank.rebuild import Rebuilder

    bank = character_bank(shared / "ict-facekit")
    tris = bank.triangles
    tris = tris[np.all(tris < 9409, axis=1)]  # the face, without eyeballs and mouth interior
    rb = Rebuilder(bank)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    light = np.array([0.3, 0.4, 1.0])
    light /= np.linalg.norm(light)
    for take, (m, s, mmap) in results.items():
        binding = mmap.bind(bank, s.marker_names)
        score = np.sqrt(np.nanmean((s.displacements ** 2).sum(axis=2), axis=1))
        picks: list[int] = []
        for f in np.argsort(score)[::-1]:
            if all(abs(int(f) - p) > 60 for p in picks):
                picks.append(int(f))
            if len(picks) == n_frames:
                break
        frames = [None] + sorted(picks)
        fig, axes = plt.subplots(1, len(frames), figsize=(3.4 * len(frames), 4.8))
        for ax, f in zip(axes, frames):
            w = np.zeros(bank.n_expressions, np.float32) if f is None else s.weights[f].astype(np.float32)
            V = np.asarray(rb.batch(w[None])[0], dtype=np.float64)
            P = V[tris]
            nrm = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
            front = nrm[:, 2] > 0
            order = np.argsort(P[front][:, :, 2].mean(axis=1))
            shade = np.clip(nrm[front] @ light, 0, 1)[order]
            ax.add_collection(PolyCollection(P[front][order][:, :, :2], facecolors=plt.cm.gray(0.25 + 0.7 * shade),
                                             edgecolors="none"))
            if f is not None:
                target = s.points + s.displacements[f]
                solved = binding.points(V)
                ax.scatter(target[:, 0], target[:, 1], s=7, c="red", zorder=3)
                ax.scatter(solved[:, 0], solved[:, 1], s=7, c="dodgerblue", zorder=4)
            ax.set_xlim(-9, 9)
            ax.set_ylim(-12, 9)
            ax.set_aspect("equal")
            ax.axis("off")
            if f is None:
                ax.set_title(f"{take}, calibrated on the other take\nneutral (red: performer, blue: face)",
                             fontsize=8)
            else:
                top = np.argsort(np.abs(s.weights[f]))[::-1][:4]
                lab = "\n".join(f"{s.names[i]} {s.weights[f, i]:.2f}" for i in top)
                ax.set_title(f"frame {f} ({score[f] * 10:.1f} mm RMS)\n{lab}", fontsize=8)
        fig.tight_layout()
        fig.subplots_adjust(top=0.80)
        p = out_dir / f"{take}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_shared = Path(os.environ.get("FACEBANK_SHARED", REPO.parent / "shared")) / "data"
    ap.add_argument("--shared", type=Path, default=default_shared)
    ap.add_argument("--baseline-map", type=Path, help="the old shipped map, solved the old way as the peer")
    ap.add_argument("--render", type=Path, metavar="DIR", help="write front-view PNGs of the key frames here")
    ap.add_argument("--per-side", action="store_true",
                    help="one motion ratio per marker (calibrate.fit_ratios symmetric=False; default: mirror pairs share one)")
    ap.add_argument("--pitch", action="store_true",
                    help="calibration also fits the motion pitch (calibrate.fit_ratios pitch=True)")
    ap.add_argument("--halves", action="store_true",
                    help="also solve each take's halves (takes that do not begin at rest), both neutral starts")
    args = ap.parse_args()
    if args.halves:
        for label, rows in run_halves(args.shared, symmetric=not args.per_side, pitch=args.pitch).items():
            _print(f"halves, ratios fitted on the other take and this take's other half; {label}", rows)
    if args.baseline_map:
        anim = args.shared / "animface"
        base = {n: metrics(solve_baseline(args.shared / "ict-facekit", args.baseline_map, read_c3d(anim / f"{n}.c3d")))
                for n in TAKES}
        _print(f"baseline ({args.baseline_map}: warped + snapped registration, gains, frame-0 neutral, plain solve)",
               base)
    print("protocol (registration + ratios fitted on the other take; density neutral; L1 + rigid solve)")
    res = run_protocol(args.shared, symmetric=not args.per_side, pitch=args.pitch)
    _print("", {k: v[0] for k, v in res.items()})
    for take, (m, s, _) in res.items():
        lo_only, free = floor(s)
        print(f"  {take}: residual floor of this design: {lo_only:.3f} mm with w >= lo only (no L1, no upper "
              f"bound, per frame), {free:.3f} mm unbounded least squares; the protocol's {m['residual_mm']:.3f}")
    opts = character_options(args.shared / "ict-facekit")
    bank = character_bank(args.shared / "ict-facekit")
    for take, (_, s, mmap) in res.items():
        # scipy solves frames on their own: compare with the per-frame solve (no smoothness term)
        per_frame = solve_protocol(bank, mmap, read_c3d(args.shared / "animface" / f"{take}.c3d"),
                                   opts.override(smoothness=0.0) if opts.smoothness else opts)
        print(f"  {take}: objective vs scipy lsq_linear on every 25th frame (per-frame solve): worst relative "
              f"excess {verify(per_frame, l1=opts.l1):.2e}")
    print("targets: " + "; ".join(f"{t}: " + ", ".join(f"{k} <= {v}" for k, v in d.items())
                                  for t, d in TARGETS.items()))
    for take, d in TARGETS.items():
        bad = [k for k, v in d.items() if not res[take][0][k] <= v]
        print(f"  {take}: {'all met' if not bad else 'missed ' + ', '.join(bad)}")
    if args.render:
        for p in render(args.shared, res, args.render):
            print(f"wrote {p}")


if __name__ == "__main__":
    main()
