"""An animator's poses teach the solve: weight error on the frames nobody posed, with 0, 3, 8, 16 poses.

    python benchmarks/poses.py [--shared ../shared/data] [--identity 3] [--seconds 20] [--animface]

A synthetic performer with known weights: another ICT-FaceKit identity than the character
(``ict-identities/identity00N.obj``) whose face moves by ICT-FaceKit's deltas scaled by a smooth field of
its own tissue (symmetric across the face: the mouth 1.35 times the character's, the brows 0.7 times,
the cheeks in between), so a marker's motion ratio is not the character's; the AnimFace marker set where
the example map binds it, in mm, a rigid head motion (+-4 degrees, +-8 mm), 0.3 mm of noise, a few shapes
at a time with rest between. A training take calibrates the map (``calibrate.fit_ratios``, the protocol's
ratios: the no-pose baseline); a test take that starts mid-gesture (frame 0 is not a neutral face) is
solved with the character's protocol (``examples/animface-ict-character.toml``: L1 prior, rigid columns,
density neutral, 6 Hz low-pass).

Then n = 3, 8, 16 frames of the test take are posed with their true weights (every shape: what an
animator's pose in the viewer stores), the frames that ``poses.suggest_frames`` lists first on the
baseline solve, and the map is fitted to them (``calibrate.fit_poses``: ratios on the posed frames, a
response per expression where ratios are not enough). Printed: the weight RMSE over the frames not posed
(every shape of the solve bank), the share of active frames whose largest weight is the true largest,
and the fit's time.

``--animface``: the shared takes, which have no known weights. Each take is solved with the map
registered and calibrated on the other take (cross-take, the protocol of ``benchmarks/quality.py``) and
with ratios fitted on the take itself (in-take: the ceiling a calibration can reach); then 8 frames the
tool suggests on the cross-take solve are posed with the in-take solve's weights there (what an animator
who agrees with the in-take solve would pose) and the cross-take map is fitted to them. Printed: marker
residual (mm) and frames at a bound for the three.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CHARACTER = REPO / "examples" / "animface-ict-character.toml"
ACTIVE = 0.2


def gestures(n_shapes: int, frames: int, rate: float, rng, *, start_mid: bool) -> np.ndarray:
    """Known weights (T, N): gestures of one to three shapes (amplitude 0.3-1, 0.25 s ramps, 0.3-0.8 s
    holds) with 0.5-1.2 s of rest between; ``start_mid`` begins inside a gesture."""
    W = np.zeros((frames, n_shapes))
    ramp = int(0.25 * rate)
    t = 0 if start_mid else int(rng.uniform(0.5, 1.2) * rate)
    while t < frames:
        hold = int(rng.uniform(0.3, 0.8) * rate)
        shapes = rng.choice(n_shapes, size=rng.integers(1, 4), replace=False)
        amp = rng.uniform(0.3, 1.0, len(shapes))
        env = np.r_[np.linspace(0, 1, ramp), np.ones(hold), np.linspace(1, 0, ramp)]
        if start_mid and t == 0:
            env = env[ramp + hold // 2:]
        seg = slice(t, min(frames, t + len(env)))
        W[seg, shapes] = np.maximum(W[seg, shapes], env[: seg.stop - seg.start, None] * amp[None])
        t = seg.stop + int(rng.uniform(0.5, 1.2) * rate)
    return W


def tissue(points: np.ndarray) -> np.ndarray:
    """The performer's motion per unit of the character's at each point (cm): 1.35 at the mouth, 0.7 at
    the brows, smooth between, the same on both sides of the face."""
    y = points[:, 1]
    mouth = 1.0 / (1.0 + np.exp((y + 2.0) / 1.0))      # ~1 below the nose
    brows = 1.0 / (1.0 + np.exp(-(y - 3.5) / 1.0))     # ~1 above the eyes
    side = 0.1 * np.cos(points[:, 0] / 3.0)             # cheeks a little stiffer than the midline
    return 1.0 + 0.35 * mouth - 0.3 * brows + side


def performer_take(bank, identity, binding, W, rate, rng, source):
    from defaults import head_motion  # the known-weights performer's head motion (benchmarks/defaults.py)

    from facebank.take import Take

    p0 = binding.points(identity[None])[0]                 # (K, 3) cm, on the performer's head
    d = binding.points(bank.neutral[None] + bank.deltas) - binding.points(bank.neutral[None])  # (N, K, 3)
    d = d * tissue(p0)[None, :, None]
    pos = (p0[None] + np.einsum("tn,nkd->tkd", W, d)) * 10.0  # mm
    R, shift = head_motion(len(W), rate, rng)
    c = pos[0].mean(axis=0)
    pos = np.einsum("tij,tkj->tki", R, pos - c) + c + shift[:, None]
    pos += rng.normal(0.0, 0.3, pos.shape)
    return Take(names=binding.names, positions=pos.astype(np.float32), rate=rate, units="mm", source=source)


def scores(W: np.ndarray, truth: np.ndarray, free: np.ndarray) -> tuple[float, float]:
    rmse = float(np.sqrt(np.mean((W[free] - truth[free]) ** 2)))
    active = free & (truth.max(axis=1) > ACTIVE)
    right = float((W[active].argmax(axis=1) == truth[active].argmax(axis=1)).mean())
    return rmse, right


def animface(shared: Path, n_poses: int = 8) -> None:
    """Cross-take, in-take and cross-take + ``n_poses`` poses on the shared AnimFace takes."""
    sys.path.insert(0, str(Path(__file__).parent))
    import quality as q

    from facebank.calibrate import fit_poses
    from facebank.poses import Pose, suggest_frames

    ict, anim = shared / "ict-facekit", shared / "animface"
    bank = q.character_bank(ict)
    opts = q.character_options(ict)
    pairs = q.read_pairs(REPO / "examples" / "animface-ict-pairs.toml", bank_path=ict)
    takes = {n: q.read_c3d(anim / f"{n}.c3d") for n in q.TAKES}
    fit_kw = dict(l1=q.L1, rigid=True, lowpass_hz=q.LOWPASS_HZ, bandwidth_mm=q.BANDWIDTH_MM)
    print(f"\n{'AnimFace':<14} {'solve':<44} {'residual mm':>11} {'at a bound':>11} {'fit':>7}")
    for test in q.TAKES:
        train = [n for n in q.TAKES if n != test][0]
        reg = q.register_take(bank, takes[train], pairs, lowpass_hz=q.LOWPASS_HZ, bandwidth_mm=q.BANDWIDTH_MM)
        cross = q.fit_ratios(bank, reg.marker_map, takes[train], **fit_kw).marker_map
        within = q.fit_ratios(bank, reg.marker_map, takes[test], **fit_kw).marker_map
        s_cross = q.solve_protocol(bank, cross, takes[test], opts)
        s_in = q.solve_protocol(bank, within, takes[test], opts)
        res = np.sqrt(np.nanmean(s_cross.residual ** 2, axis=1))
        frames = suggest_frames(s_cross.weights, res, bank.lo, bank.hi, n_poses)
        poses = [Pose(f, dict(zip(bank.names, s_in.weights[f]))) for f in frames]
        t0 = time.perf_counter()
        posed = fit_poses(bank, cross, takes[test], poses, **fit_kw).marker_map
        dt = time.perf_counter() - t0
        s_pose = q.solve_protocol(bank, posed, takes[test], opts)
        for label, sv, d in ((f"cross-take (calibrated on {train})", s_cross, 0.0),
                             ("in-take (calibrated on the take itself)", s_in, 0.0),
                             (f"cross-take + {n_poses} poses of the in-take solve", s_pose, dt)):
            m = q.metrics(sv)
            print(f"{test:<14} {label:<44} {m['residual_mm']:>11.3f} {m['pegged']:>11.1%} {d:>6.1f}s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--identity", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--animface", action="store_true", help="also the shared AnimFace takes (see above)")
    args = ap.parse_args()

    from facebank.calibrate import fit_poses, fit_ratios
    from facebank.character import load_character
    from facebank.formats.obj import read_obj
    from facebank.pipeline import FramePipeline
    from facebank.poses import Pose, suggest_frames
    from facebank.register import with_tables

    ident_path = args.shared / "ict-identities" / f"identity{args.identity:03d}.obj"
    if not ident_path.exists():
        raise SystemExit(f"poses: {ident_path} not found (set --shared)")
    warnings.simplefilter("ignore")
    ch = load_character(CHARACTER)
    bank = ch.solve_bank()
    opts = ch.options()
    # the example's markers and head stabilisation, none of its performer's registration or ratios
    mmap = with_tables(ch.marker_map, {"stabilise": {"markers": list(ch.marker_map.stabilise)}})
    binding = mmap.bind(bank)
    ident = read_obj(ident_path).vertices.astype(np.float64)
    rate, frames = 60.0, int(args.seconds * 60)
    rng = np.random.default_rng(args.identity)
    N = len(bank.names)
    train = performer_take(bank, ident, binding, gestures(N, frames, rate, rng, start_mid=False), rate, rng, "train")
    truth = gestures(N, frames, rate, rng, start_mid=True)
    test = performer_take(bank, ident, binding, truth, rate, rng, "test")
    print(f"performer: identity {args.identity}, {N} shapes, {len(binding.names)} markers, {frames} frames a take "
          f"at {rate:g} Hz; motion ratio {tissue(binding.points(ident[None])[0]).min():.2f}.."
          f"{tissue(binding.points(ident[None])[0]).max():.2f} of the character's")
    t0 = time.perf_counter()
    cal = fit_ratios(bank, mmap, [train], l1=opts.l1, rigid=opts.rigid, lowpass_hz=opts.lowpass_hz,
                     bandwidth_mm=opts.neutral_bandwidth).marker_map
    print(f"baseline: ratios fitted on the training take ({time.perf_counter() - t0:.1f} s)")

    def solve(m):
        return FramePipeline.from_map(bank, m, options=opts).take(test)

    base = solve(cal)
    rows = [("no poses (calibrated on a training take)", *scores(base.weights, truth, np.ones(frames, bool)), 0.0)]
    suggested = suggest_frames(base.weights, base.confidence.residual, bank.lo, bank.hi, 16)
    for n in (3, 8, 16):
        posed = suggested[:n]
        poses = [Pose(f, dict(zip(bank.names, truth[f]))) for f in posed]
        t0 = time.perf_counter()
        fit = fit_poses(bank, cal, test, poses, l1=opts.l1, rigid=opts.rigid, lowpass_hz=opts.lowpass_hz,
                        bandwidth_mm=opts.neutral_bandwidth)
        dt = time.perf_counter() - t0
        free = np.ones(frames, bool)
        free[posed] = False
        rows.append((f"{n} poses (frames {', '.join(map(str, posed[:4]))}{', ...' if n > 4 else ''})",
                     *scores(solve(fit.marker_map).weights, truth, free), dt))
    base_rmse = rows[0][1]
    print(f"\n{'':<46} {'weight RMSE':>12} {'x baseline':>10} {'right top shape':>16} {'fit':>7}")
    for label, rmse, right, dt in rows:
        print(f"{label:<46} {rmse:>12.4f} {rmse / base_rmse:>10.2f} {right:>16.1%} {dt:>6.1f}s")
    print("\n(RMSE over the frames not posed; right top shape: frames whose true largest weight > 0.2)")
    if args.animface:
        animface(args.shared)


if __name__ == "__main__":
    main()
